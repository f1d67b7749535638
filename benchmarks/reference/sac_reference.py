"""Golden reference numbers from OGBench's own JAX SAC agent (``impls/agents/sac.py``, the learner of its ant
expert), for ``tests/test_reference_sac.py``: Mango's SAC (``mango_learn/agents/sac.py``) must reproduce them.

This builds OGBench's SAC agent from its default config with small sizes, replaces its initial parameters by
deterministic draws (OGBench's initialization plus Gaussian noise, so that biases are not zero, α is not 1 and the
target critic differs from the online one), draws two batches of transitions deterministically, and records, as
data only:

- the parameters, both batches and the config used (``sac.json``, with OGBench's unmodified defaults beside it, and
  the mean, std and largest |entry| of each of OGBench's initial parameters before the noise);
- for each of two ``agent.update`` steps (on batch 1, then on batch 2): every loss and metric of ``total_loss`` with
  the PRNG key that ``update`` passes it, the gradient of the total loss wrt every trainable parameter, and the
  parameters after the step (OGBench's Adam step and its target update);
- the randomness of each step: SAC samples a reparameterized tanh-Gaussian action for the critic's target (at the
  next observations) and for the actor loss (at the observations). For each, the standard normal noise ε that
  distrax drew (``jax.random.normal`` of the same key and shape: checked here to reproduce distrax's sample), and
  distrax's sampled action tanh(μ + σ ε) and its log-density, so the test can replay ε on Mango's side;
- the evaluation actions (``sample_actions`` at temperature 0, how OGBench's data generator drives the expert);
- a clip probe: the actor's sample, log-density and its gradient at observations large enough that some log stds
  are clipped at −5 and some at 2 (the batches clip none).

How it was run (the fixtures ``tests/reference/sac/sac.{npz,json}``; about 20 s on 2 shared CPU cores, mostly JIT
compiles), with the checkout and venv that ``ogbench_reference.py`` describes::

    /tmp/ogbench-jax-venv/bin/python benchmarks/reference/sac_reference.py \\
        --ogbench /tmp/ogbench-checkout --commit 1d4140997f60c52c6fb0702ec100dc988b18c548 --out tests/reference/

The script imports nothing from Mango (only its sibling ``ogbench_reference.py``, for the shared helpers) and runs
JAX on the CPU in fp32. Re-running it with the same versions gives the same numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import ogbench_reference as common  # the shared helpers: flatten, perturbed, provenance

OBS_DIM = 6
ACTION_DIM = 2
BATCH_SIZE = 8
HIDDEN = (16, 16)  # actor and critic hidden widths (OGBench: 256, 256)
SEED = 0  # the agent's create() seed and the numpy generator's
PARAM_NOISE = 0.1  # std of the Gaussian noise added to every initial parameter (log α included)
TARGET_NOISE = 0.05  # std of the extra noise that makes the target critic differ from the online one
TERMINAL_ROWS = (1, 6)  # rows whose transition ended the episode (mask 0: no bootstrap)
PROBE_SCALE = 60.0  # the clip probe's observations: batch 1's, scaled until the log std leaves [−5, 2] both ways


def small_config(module):
    """SAC's default config with small networks and batch; every other hyperparameter stays OGBench's."""
    config = module.get_config()
    config.batch_size = BATCH_SIZE
    config.actor_hidden_dims = HIDDEN
    config.value_hidden_dims = HIDDEN
    return config


def draw_batch(rng):
    """One replay batch with the keys SAC reads, float32."""
    obs = rng.normal(size=(BATCH_SIZE, OBS_DIM))
    masks = np.ones(BATCH_SIZE)
    masks[list(TERMINAL_ROWS)] = 0.0
    batch = {
        "observations": obs,
        "actions": rng.uniform(-0.95, 0.95, size=(BATCH_SIZE, ACTION_DIM)),
        "rewards": rng.normal(size=BATCH_SIZE),
        "masks": masks,
        "next_observations": obs + 0.3 * rng.normal(size=obs.shape),
    }
    return {k: np.asarray(v, dtype=np.float32) for k, v in batch.items()}


def record_step(agent, batch, tag):
    """Losses, metrics, gradients and the sampling noise of ``agent.update(batch)``, then the step itself."""
    import jax

    _, key = jax.random.split(agent.rng)  # the key update() hands to total_loss
    loss, info = agent.total_loss(batch, agent.network.params, rng=key)
    grads = jax.grad(lambda p: agent.total_loss(batch, p, rng=key)[0])(agent.network.params)
    grads = {k: v for k, v in grads.items() if not k.startswith("modules_target_")}
    for k, v in common.flatten(grads, "").items():
        if not np.isfinite(v).all():
            raise RuntimeError(f"non-finite gradient {k}")
    _, actor_key, critic_key = jax.random.split(key, 3)  # as total_loss splits it
    arrays = {}
    for which, k, obs in (("critic", critic_key, batch["next_observations"]),
                          ("actor", actor_key, batch["observations"])):  # fmt: skip
        dist = agent.network.select("actor")(obs)
        actions, log_probs = dist.sample_and_log_prob(seed=k)
        noise = jax.random.normal(k, actions.shape)  # distrax's standard normal draw for this key
        base = dist.distribution
        replay = np.tanh(np.asarray(base.loc) + np.asarray(noise) * np.asarray(base.scale_diag))
        if np.abs(replay - np.asarray(actions)).max() > 1e-6:
            raise RuntimeError(f"{tag} {which}: jax.random.normal does not reproduce distrax's sample")
        arrays[f"{tag}/noise/{which}"] = np.asarray(noise, np.float32)
        arrays[f"{tag}/sampled_actions/{which}"] = np.asarray(actions, np.float32)
        arrays[f"{tag}/log_probs/{which}"] = np.asarray(log_probs, np.float32)
    new_agent, update_info = agent.update(batch)
    for k, v in info.items():  # update() saw the same key, so the same numbers (it adds grad/* norms)
        if not np.allclose(np.asarray(update_info[k]), np.asarray(v), rtol=1e-6, atol=1e-7):
            raise RuntimeError(f"{tag}: update() metric {k} is not total_loss's")
    arrays.update({
        f"{tag}/loss": np.float32(loss),
        **{f"{tag}/info/{k}": np.float32(v) for k, v in info.items()},
        **common.flatten(grads, f"{tag}/grads/"),
        **common.flatten(new_agent.network.params, f"{tag}/params_after/"),
    })  # fmt: skip
    return new_agent, arrays, sorted(info)


def clip_probe(agent, obs):
    """The actor's sample, log-density and the gradient of the mean log-density wrt the actor at observations where
    some log stds are clipped at −5 and some at 2 (the fixture's batches clip none)."""
    import jax

    key = jax.random.PRNGKey(SEED + 1)

    def log_prob(actor_params):
        params = {**agent.network.params, "modules_actor": actor_params}
        dist = agent.network.select("actor")(obs, params=params)
        actions, log_probs = dist.sample_and_log_prob(seed=key)
        return log_probs.mean(), (actions, log_probs, dist.distribution.scale_diag)

    grads, (actions, log_probs, scale) = jax.grad(log_prob, has_aux=True)(agent.network.params["modules_actor"])
    log_std = np.log(np.asarray(scale))
    if not (np.isclose(log_std, -5.0).any() and np.isclose(log_std, 2.0).any()):
        raise RuntimeError(f"clip probe: log std in [{log_std.min():.3g}, {log_std.max():.3g}], not clipped both ways")
    return {
        "probe/observations": obs,
        "probe/noise": np.asarray(jax.random.normal(key, actions.shape), np.float32),
        "probe/sampled_actions": np.asarray(actions, np.float32),
        "probe/log_probs": np.asarray(log_probs, np.float32),
        **common.flatten({"modules_actor": grads}, "probe/grads/"),
    }


def reference():
    """Everything recorded: (arrays, json record)."""
    import jax
    from agents import sac as module

    config = small_config(module)
    rng = np.random.default_rng([SEED, 7])
    ex_obs = np.zeros((1, OBS_DIM), np.float32)
    ex_act = np.zeros((1, ACTION_DIM), np.float32)
    agent = module.SACAgent.create(SEED, ex_obs, ex_act, config)

    init = common.flatten({k: v for k, v in agent.network.params.items() if not k.startswith("modules_target_")}, "")
    init_stats = {k: {"mean": float(v.mean()), "std": float(v.std()), "max_abs": float(np.abs(v).max())}
                  for k, v in init.items()}  # fmt: skip
    params = common.perturbed(dict(agent.network.params), rng, PARAM_NOISE)
    params["modules_target_critic"] = common.perturbed(params["modules_critic"], rng, TARGET_NOISE)
    network = agent.network.replace(params=params, opt_state=agent.network.tx.init(params))
    agent = agent.replace(network=network)
    batch1, batch2 = draw_batch(rng), draw_batch(rng)

    eval_actions = agent.sample_actions(batch1["observations"], seed=jax.random.PRNGKey(SEED), temperature=0.0)
    probe = clip_probe(agent, np.float32(PROBE_SCALE) * batch1["observations"])
    step1, arrays1, metrics = record_step(agent, batch1, "step1")
    _, arrays2, _ = record_step(step1, batch2, "step2")
    arrays = {
        **{f"batch1/{k}": v for k, v in batch1.items()},
        **{f"batch2/{k}": v for k, v in batch2.items()},
        **common.flatten(params, "params/"),
        "eval_actions": np.asarray(eval_actions, dtype=np.float32),
        **arrays1,
        **arrays2,
        **probe,
    }
    record = {
        "agent": "sac",
        "agent_class": module.SACAgent.__name__,
        "config": config.to_dict(),
        "ogbench_defaults": module.get_config().to_dict(),
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "seed": SEED,
        "param_noise": PARAM_NOISE,
        "target_noise": TARGET_NOISE,
        "terminal_rows": list(TERMINAL_ROWS),
        "probe_scale": PROBE_SCALE,
        "init_stats": init_stats,
        "metrics": metrics,
        "contents": {
            "batch1/*, batch2/*": "the two batches, OGBench's key names",
            "params/*": "parameters before the first step (flax paths, the critic ensemble on a leading axis of 2)",
            "eval_actions": "sample_actions(batch1 observations, temperature=0) before the first step",
            "stepK/loss, stepK/info/*": "total loss and every metric of total_loss(batchK) with update()'s key",
            "stepK/grads/*": "gradient of that total loss wrt every trainable parameter",
            "stepK/noise/critic, stepK/noise/actor": "the standard normal noise of the next-action sample (critic "
                                                     "target, at next_observations) and of the actor's sample",
            "stepK/sampled_actions/*, stepK/log_probs/*": "distrax's tanh-Gaussian samples and log-densities",
            "stepK/params_after/*": "parameters after update(batchK), target update included",
            "probe/*": "the actor at PROBE_SCALE × batch1 observations (log stds clipped both ways), before the "
                       "first step: noise (key PRNGKey(seed + 1)), sampled actions, log-densities, and the gradient "
                       "of the mean log-density wrt the actor",
        },
    }  # fmt: skip
    return arrays, record


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ogbench", type=Path, required=True, help="an OGBench checkout (holding impls/)")
    parser.add_argument("--out", type=Path, required=True, help="fixtures go to OUT/sac/")
    parser.add_argument("--commit", default=None, help="the checkout's OGBench commit (when not a git work tree)")
    args = parser.parse_args(argv)

    impls = common.import_impls(parser, args.ogbench, "sac.py")
    out = args.out / "sac"
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    arrays, record = reference()
    np.savez_compressed(out / "sac.npz", **arrays)
    prov = {**common.provenance(impls, args.commit), "generator": "benchmarks/reference/sac_reference.py"}
    record = {**record, **prov, "command": "python benchmarks/reference/sac_reference.py --ogbench DIR "
              f"--commit {prov['ogbench_commit']} --out tests/reference/"}  # fmt: skip
    (out / "sac.json").write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    size = (out / "sac.npz").stat().st_size
    print(f"sac: step-1 loss {float(arrays['step1/loss']):.6g}, {len(arrays)} arrays, {size / 1024:.0f} KiB, "
          f"{time.perf_counter() - start:.1f} s", file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    main()
