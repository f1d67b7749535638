"""Golden reference numbers from OGBench's own JAX agents (GCBC, GCIVL, HIQL, CRL), for
``tests/test_reference_ogbench.py``: with one agent holding the whole body, Mango's GCMBC, IGCIVL, IHIQL and ICRL must
reproduce them.

For each agent this builds OGBench's agent (``impls/agents/<name>.py``) with small networks, replaces its initial
parameters by deterministic draws (OGBench's initialization plus Gaussian noise, so that biases and LayerNorm
parameters are not at their constant initial values and the target value net differs from the online one), draws
two batches deterministically, and records, as data only:

- the parameters, both batches and the config used (``<name>.json``, with OGBench's unmodified defaults beside it,
  and the mean, std and largest |entry| of each of OGBench's initial parameters before the noise);
- every loss and metric of ``total_loss`` on batch 1, and the gradient of the total loss wrt every trainable parameter;
- the evaluation actions (``sample_actions`` at temperature 0, OGBench's evaluation setting) on batch 1;
- the parameters after one ``agent.update`` on batch 1 (OGBench's Adam step and its target update), and the metrics
  and parameters of a second ``update`` on batch 2 (Adam's moments at step 2).

No randomness enters these losses: every actor has ``const_std=True`` and CRL's DDPG+BC actor then uses the mode, so
the agents' PRNG keys are never used.

How it was run (the fixtures in ``tests/reference/ogbench/``; 45–90 s on 2 shared CPU cores, mostly JIT compiles)::

    mkdir -p /tmp/ogbench-checkout
    git -C /work/.mirror/seohongpark+ogbench/repo archive HEAD impls | tar -x -C /tmp/ogbench-checkout
    python3 -m venv /tmp/ogbench-jax-venv
    /tmp/ogbench-jax-venv/bin/pip install "jax[cpu]" flax optax distrax ml_collections
    /tmp/ogbench-jax-venv/bin/python benchmarks/reference/ogbench_reference.py \\
        --ogbench /tmp/ogbench-checkout --commit 1d4140997f60c52c6fb0702ec100dc988b18c548 --out tests/reference/

(ogbench 1d41409, jax/jaxlib 0.10.2, flax 0.12.8, optax 0.2.9, distrax 0.1.9, numpy 2.4.6, Python 3.11.7; each
fixture's JSON records the versions that made it). ``--ogbench`` is any OGBench checkout (the directory holding
``impls/``, or ``impls/`` itself); ``--commit`` is recorded when the checkout is not a git work tree. The script
imports nothing from Mango and needs none of Mango's dependencies; it runs JAX on the CPU in fp32. Re-running it
with the same versions gives the same numbers.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

AGENTS = ("gcbc", "gcivl", "hiql", "crl")
OBS_DIM = 6
ACTION_DIM = 2
BATCH_SIZE = 8
HIDDEN = (16, 16)  # every MLP's hidden widths (OGBench: 512, 512, 512)
LATENT_DIM = 16  # CRL's phi / psi width (OGBench: 512)
SEED = 0  # the agent's create() seed and the numpy generator's
PARAM_NOISE = 0.1  # std of the Gaussian noise added to every initial parameter
TARGET_NOISE = 0.05  # std of the extra noise that makes the target value net differ from the online one
SUCCESS_ROWS = (0, 3)  # rows whose value goal is their own observation (reward at the goal, mask 0)


def small_config(module):
    """The agent's default config with small networks and batch; every other hyperparameter stays OGBench's."""
    config = module.get_config()
    config.batch_size = BATCH_SIZE
    config.actor_hidden_dims = HIDDEN
    if "value_hidden_dims" in config:
        config.value_hidden_dims = HIDDEN
    if "latent_dim" in config:
        config.latent_dim = LATENT_DIM
    return config


def draw_batch(rng, name, config):
    """One batch with every key the agent reads (GCDataset's, or HGCDataset's for HIQL), float32."""
    obs = rng.normal(size=(BATCH_SIZE, OBS_DIM))
    batch = {
        "observations": obs,
        "next_observations": obs + 0.3 * rng.normal(size=obs.shape),
        "actions": rng.uniform(-0.95, 0.95, size=(BATCH_SIZE, ACTION_DIM)),
        "value_goals": rng.normal(size=obs.shape),
        "actor_goals": rng.normal(size=obs.shape),
    }
    success = np.zeros(BATCH_SIZE)
    success[list(SUCCESS_ROWS)] = 1.0
    batch["value_goals"][list(SUCCESS_ROWS)] = obs[list(SUCCESS_ROWS)]
    batch["masks"] = 1.0 - success
    batch["rewards"] = success - (1.0 if config["gc_negative"] else 0.0)
    if name == "hiql":
        batch["low_actor_goals"] = rng.normal(size=obs.shape)
        batch["high_actor_goals"] = batch.pop("actor_goals")
        batch["high_actor_targets"] = rng.normal(size=obs.shape)
    return {k: np.asarray(v, dtype=np.float32) for k, v in batch.items()}


def flatten(tree, prefix):
    """A parameter tree as ``{prefix/modules_x/.../kernel: array}``."""
    import jax

    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + "/".join(str(k.key) for k in path): np.asarray(v, dtype=np.float32) for path, v in leaves}


def perturbed(tree, rng, scale):
    import jax

    return jax.tree_util.tree_map(lambda p: p + scale * rng.normal(size=p.shape).astype(np.float32), tree)


def reference(name):
    """Everything recorded for one agent: (arrays, json record)."""
    import jax

    module = importlib.import_module(f"agents.{name}")
    agent_cls = importlib.import_module("agents").agents[name]
    config = small_config(module)
    rng = np.random.default_rng([SEED, AGENTS.index(name)])
    ex_obs = np.zeros((1, OBS_DIM), np.float32)
    ex_act = np.zeros((1, ACTION_DIM), np.float32)
    agent = agent_cls.create(SEED, ex_obs, ex_act, config)

    init = flatten({k: v for k, v in agent.network.params.items() if not k.startswith("modules_target_")}, "")
    init_stats = {k: {"mean": float(v.mean()), "std": float(v.std()), "max_abs": float(np.abs(v).max())}
                  for k, v in init.items()}  # fmt: skip
    params = perturbed(dict(agent.network.params), rng, PARAM_NOISE)
    if "modules_target_value" in params:
        params["modules_target_value"] = perturbed(params["modules_value"], rng, TARGET_NOISE)
    network = agent.network.replace(params=params, opt_state=agent.network.tx.init(params))
    agent = agent.replace(network=network)
    batch1, batch2 = draw_batch(rng, name, config), draw_batch(rng, name, config)

    loss, info = agent.total_loss(batch1, agent.network.params)
    grads = jax.grad(lambda p: agent.total_loss(batch1, p)[0])(agent.network.params)
    grads = {k: v for k, v in grads.items() if not k.startswith("modules_target_")}
    for k, v in flatten(grads, "").items():
        if not np.isfinite(v).all():
            raise RuntimeError(f"{name}: non-finite gradient {k}")
    goals = batch1["high_actor_goals" if name == "hiql" else "actor_goals"]
    actions = agent.sample_actions(batch1["observations"], goals, seed=jax.random.PRNGKey(SEED), temperature=0.0)
    step1, _ = agent.update(batch1)
    loss2, info2 = step1.total_loss(batch2, step1.network.params)
    step2, _ = step1.update(batch2)

    arrays = {
        **{f"batch/{k}": v for k, v in batch1.items()},
        **{f"batch2/{k}": v for k, v in batch2.items()},
        **flatten(params, "params/"),
        **flatten(grads, "grads/"),
        **flatten(step1.network.params, "params_step1/"),
        **flatten(step2.network.params, "params_step2/"),
        "eval_actions": np.asarray(actions, dtype=np.float32),
        "loss": np.float32(loss),
        "loss2": np.float32(loss2),
        **{f"info/{k}": np.float32(v) for k, v in info.items()},
        **{f"info2/{k}": np.float32(v) for k, v in info2.items()},
    }
    record = {
        "agent": name,
        "agent_class": agent_cls.__name__,
        "config": config.to_dict(),
        "ogbench_defaults": module.get_config().to_dict(),
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "seed": SEED,
        "param_noise": PARAM_NOISE,
        "target_noise": TARGET_NOISE if "modules_target_value" in params else None,
        "success_rows": list(SUCCESS_ROWS),
        "init_stats": init_stats,
        "metrics": sorted(info),
        "contents": {
            "batch/*, batch2/*": "the two batches, OGBench's key names",
            "params/*": "parameters before the first step (flax paths, ensembles on a leading axis of 2)",
            "grads/*": "gradient of the total loss on batch 1 wrt every trainable parameter",
            "params_step1/*": "parameters after agent.update(batch1), target update included",
            "params_step2/*": "parameters after a second update, on batch 2",
            "eval_actions": "sample_actions(batch observations, actor goals, temperature=0) before the first step",
            "loss, info/*": "total loss and every metric of total_loss(batch1) before the first step",
            "loss2, info2/*": "the same on batch 2 after the first step",
        },
    }
    return arrays, record


def provenance(impls, commit):
    import distrax
    import flax
    import jax
    import optax

    if commit is None:
        try:
            commit = subprocess.run(['git', '-C', str(impls), 'rev-parse', 'HEAD'], check=True, capture_output=True,
                                    text=True).stdout.strip()  # fmt: skip
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown (pass --commit)"
    return {
        'ogbench_commit': commit,
        'versions': {'python': platform.python_version(), 'jax': jax.__version__, 'flax': flax.__version__,
                     'optax': optax.__version__, 'distrax': distrax.__version__, 'numpy': np.__version__},
        'device': jax.devices()[0].platform,
        'generator': 'benchmarks/reference/ogbench_reference.py',
    }  # fmt: skip


def import_impls(parser: argparse.ArgumentParser, checkout: Path, agent_file: str) -> Path:
    """The checkout's ``impls/`` put on the path (``agent_file`` must be in its agents/), with JAX on the CPU at full
    fp32 matmul precision; a usage error if it is not an OGBench checkout."""
    impls = checkout / "impls" if (checkout / "impls").is_dir() else checkout
    if not (impls / "agents" / agent_file).is_file():
        parser.error(f"--ogbench {checkout}: no impls/agents/{agent_file} there; give an OGBench checkout")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, str(impls))
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")  # fp32 matmuls on every backend
    return impls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ogbench", type=Path, required=True, help="an OGBench checkout (holding impls/)")
    parser.add_argument("--out", type=Path, required=True, help="fixtures go to OUT/ogbench/")
    parser.add_argument("--commit", default=None, help="the checkout's OGBench commit (when not a git work tree)")
    parser.add_argument("--agents", default=",".join(AGENTS), help="comma-separated subset of " + ", ".join(AGENTS))
    args = parser.parse_args(argv)

    impls = import_impls(parser, args.ogbench, "hiql.py")
    out = args.out / "ogbench"
    out.mkdir(parents=True, exist_ok=True)
    common = provenance(impls, args.commit)
    for name in args.agents.split(","):
        if name not in AGENTS:
            parser.error(f"--agents: {name!r} is not one of {', '.join(AGENTS)}")
        start = time.perf_counter()
        arrays, record = reference(name)
        np.savez_compressed(out / f"{name}.npz", **arrays)
        record = {**record, **common, 'command': 'python benchmarks/reference/ogbench_reference.py --ogbench DIR '
                  f'--commit {common["ogbench_commit"]} --out tests/reference/'}  # fmt: skip
        (out / f"{name}.json").write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        size = (out / f"{name}.npz").stat().st_size
        print(f'{name}: loss {float(arrays["loss"]):.6g}, {len(arrays)} arrays, {size / 1024:.0f} KiB, '
              f'{time.perf_counter() - start:.1f} s', file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    main()
