"""mango_learn: goal-conditioned offline multi-agent RL baselines trained from Mango shards.

- ``run``: the run directory — its file names, config and checkpoint I/O, lock and replacement rules, the algorithm
  lookup and the run's dataset. ``train``, ``policy``, ``evaluate``, ``expert``, ``report`` and ``sweep`` use it.
- ``checks``, ``config``: values and run configuration; ``data``: the batch sampler; ``nets``, ``agents``: networks
  and algorithms.
- ``train``: a run started or resumed, the training loop (its periodic evaluator is passed in) and checkpoints.
- ``policy``: acting with a run; ``evaluate``: scoring a policy in the simulator (imports no training code).
- ``fitting``: ``fit``, the training loop with ``evaluate`` as its evaluator (the one module that joins the two);
  its settings are typed keyword arguments (``fit("gcmbc", ds, out, hidden=(512, 512), precision="bf16")``).
  docs/python.md shows ``fit``, ``load_policy`` and the sampler in use.
- ``expert``: the SAC ant expert (``mango_data.sim.actor`` reads its weights without this package).
- ``report``, ``sweep``: aggregated evaluations and grids of runs; ``cli``: the thin command line.

The learner needs the ``learn`` extra (PyTorch), and evaluation the ``sim`` extra (MuJoCo, OGBench); without them
``import mango_learn`` and ``mango-learn --help`` still work, and a command that needs one says which to install.
"""

from mango_learn.version import __version__

__all__ = ["Policy", "__version__", "agents", "evaluate", "fit", "load_policy"]

try:
    from mango_learn import agents
    from mango_learn.evaluate import evaluate
    from mango_learn.fitting import fit
    from mango_learn.policy import Policy, load_policy
except ModuleNotFoundError as exc:  # a data-only install: the CLI says which extra to install
    if exc.name != "torch":
        raise

    def __getattr__(name: str):
        if name in __all__:
            raise ModuleNotFoundError(f"mango_learn.{name} needs PyTorch, which is not installed: "
                                      "pip install torch==2.13.0 'mango[learn]'", name="torch")  # fmt: skip
        raise AttributeError(f"module 'mango_learn' has no attribute {name!r}")
