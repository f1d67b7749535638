"""mango_learn: goal-conditioned offline multi-agent RL baselines trained from Mango shards.

The learner's rooms (docs/architecture.md draws their imports):

- ``agents/``: one algorithm per file and the ``AGENTS`` registry; ``nets``: networks and image encoders; ``batch``:
  what a batch holds and where each agent's columns sit; ``sampler``: the batch sampler over a dataset.
- ``ranges``: what each config field may hold and the one check; ``config``: the run configuration (the algorithm's,
  the sampler's and the training loop's configs, OGBench's per-dataset overrides, ``--set``, a run's config read
  back with its algorithm and dataset).
- ``run_files``: the run directory (its files, config and checkpoint I/O, lock and replacement rules, and how errors
  name the caller's settings), shared by training, evaluation, the expert, ``report`` and ``sweep``.
- ``training/``: ``loop`` (a run started or resumed, the loop, checkpoints), ``compiled`` (the step as one graph) and
  ``fitting`` (``fit``: training with the simulator as its evaluator, where training meets evaluation); its settings
  are typed keyword arguments (``fit("gcmbc", ds, out, hidden=(512, 512), precision="bf16")``).
- ``evaluation/``: ``policy`` (acting with a run), ``multi_goal`` (``evaluate``, OGBench's protocol), ``env_pool``
  (simulators in worker processes), ``manipulation`` (closed loop on held-out demonstrations); no training code.
- ``expert/``: the SAC ant expert (``mango_data.sim.actor`` reads its weights without this package).
- ``report``, ``sweep``: aggregated evaluations and grids of runs; ``cli``: the thin command line; ``threads``.

docs/python.md shows ``fit``, ``load_policy`` and the sampler in use; ``parse_sets`` reads ``--set key=value``
texts into the ``sets`` that ``fit`` takes; ``TrainConfig`` and ``ExpertConfig`` (``settings``, importable without
torch) hold the training loop's and the expert's settings. These are what the command line uses.

The learner needs the ``learn`` extra (PyTorch), and evaluation the ``sim`` extra (MuJoCo, OGBench); without them
``import mango_learn`` and ``mango-learn --help`` still work, and a command that needs one says which to install.
"""

from mango_learn.settings import ExpertConfig, TrainConfig  # torch-free: the command line's defaults and help
from mango_learn.version import __version__

__all__ = ["ExpertConfig", "Policy", "TrainConfig", "__version__", "agents", "evaluate", "fit", "load_policy",
           "parse_sets"]  # fmt: skip

try:
    from mango_learn import agents
    from mango_learn.config import parse_sets
    from mango_learn.evaluation.multi_goal import evaluate
    from mango_learn.evaluation.policy import Policy, load_policy
    from mango_learn.training.fitting import fit
except ModuleNotFoundError as exc:  # a data-only install: the CLI says which extra to install
    if exc.name != "torch":
        raise

    def __getattr__(name: str):
        if name in __all__:
            raise ModuleNotFoundError(f"mango_learn.{name} needs PyTorch, which is not installed: "
                                      "pip install torch==2.13.0 'mango[learn]'", name="torch")  # fmt: skip
        raise AttributeError(f"module 'mango_learn' has no attribute {name!r}")
