"""Benchmark of mango-learn's simulator evaluation (OGBench's protocol) against the cost of the simulator alone.

What is measured:

- The policy: a real run directory, ``mango_learn.fit("gcmbc", ...)`` with OGBench's default networks (hidden
  512,512,512) trained ``TRAIN_STEPS`` steps (batch 256) on a small 2x4 antmaze-medium dataset
  (``mango_data.sim.examples.make_example`` of 4 episodes x 201 rows, converted with
  ``mango_data.convert.joint.convert``), loaded with ``mango_learn.load_policy`` (CPU). Dataset and run are cached
  in the work directory. Such a policy practically never reaches a goal, so every episode runs until the time limit
  (1000 steps); the exact number of env steps the evaluation made (the sum over tasks of episodes x mean_length) is
  recorded as ``env_steps``.
- The evaluation (``eval_s``): the wall time of ``multi_goal.run_tasks(policy, env, tasks, episodes, seed)``
  (5 tasks x 50 episodes by default), construction of its env instances included. The policy is wrapped so that the
  time spent inside ``act_from_state`` (``policy_s``, its share of ``eval_s``) is summed as well.
- The limit (``sim_s``): the simulator alone, in a plain Python loop: ``make_env`` the same number of env instances
  of the same env id, then for every task ``reset(seed=..., options={'task_id': k})`` each instance (the seeds
  ``run_tasks`` uses) and make exactly as many ``env.step`` calls as the evaluation made, with fixed random actions
  drawn in advance (uniform in [-1, 1]); no policy. ``ratio = eval_s / sim_s``; the goal is ``ratio <= 1.3``.
  ``make_s``, ``reset_s`` and ``step_s`` split ``sim_s``.
- ``parallel``: the same evaluation again with its simulators split over ``--workers`` processes
  (``run_tasks(..., workers=N)``), its wall time and ratio to the one-core ``sim_s``, and whether its result equals
  the one-process result (it must).
- The reference (``sequential``): OGBench's own kind of loop, one env and one episode at a time, one policy call per
  step with a batch of one (``policy.act_from_state(state[None], goal[None])``), on ``--sequential-episodes`` episodes
  per task, against the same number of pure ``env.step`` calls on that one env (random actions, the same resets).
  Both loops exclude the env's construction. Its ``ratio`` (the loop's wall time over the pure simulator's) is what a
  full-size sequential evaluation would cost relative to the simulator; ``extrapolated_eval_s`` scales its wall time
  to the full evaluation's ``env_steps``. OGBench's own sequential loop costs about 2.8x the simulator.

``--torch-threads N`` sets torch's intra-op threads first (by default torch's own choice, as ``mango-learn eval``
runs); ``torch_threads`` and the load averages before and after are recorded, since other processes competing for
the CPUs slow multi-threaded policy calls far more than single-threaded ones. Before anything is timed, one env is
built and the policy is called a few times at each batch size, so that imports and first-call costs fall outside the
measurements. One JSON object goes to stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

DATASET = "antmaze-medium-navigate-v0"
DATASET_EPISODES = 4
DATASET_EPISODE_ROWS = 201
FACTORIZATION = "2x4"
ALGO = "gcmbc"
TRAIN_STEPS = 5
TRAIN_BATCH = 256
SEED = 0
GOAL = {"ratio": 1.3}
REFERENCE = {"ogbench_sequential_ratio": 2.8}


def log(message: str) -> None:
    print(f"[bench eval] {message}", file=sys.stderr, flush=True)


def trained_run(workdir: Path) -> Path:
    """A GCMBC run directory trained a few steps on a small 2x4 antmaze-medium dataset (everything cached)."""
    from mango_learn.run_files import CHECKPOINT

    run = workdir / f"run-{ALGO}-{TRAIN_STEPS}"
    if (run / CHECKPOINT).exists():
        log(f"reusing run {run}")
        return run
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.sim.examples import make_example

    source = workdir / f"{DATASET}-{DATASET_EPISODES}x{DATASET_EPISODE_ROWS}.npz"
    if not source.exists():
        log(f"simulating {DATASET_EPISODES} x {DATASET_EPISODE_ROWS} rows of {DATASET} into {source}")
        make_example(DATASET, source, episodes=DATASET_EPISODES, episode_rows=DATASET_EPISODE_ROWS, seed=0, force=True)
    dataset = workdir / f"{DATASET}-{FACTORIZATION}"
    if not dataset.exists():
        log(f"converting to {dataset}")
        convert(source, dataset, ConvertOptions(FACTORIZATION, force=True))
    import mango_learn

    log(f"training {ALGO} for {TRAIN_STEPS} steps into {run}")
    mango_learn.fit(ALGO, str(dataset), run, steps=TRAIN_STEPS, batch_size=TRAIN_BATCH, force=True, device="cpu")
    return run


class TimedPolicy:
    """``policy`` with the seconds spent in ``act_from_state`` and the number of calls counted."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.state_dim: int = policy.state_dim
        self.seconds = 0.0
        self.calls = 0

    def act_from_state(self, state: np.ndarray, goal_state: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        out = self.policy.act_from_state(state, goal_state)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def reset_seed(seed: int, task: int, episode: int) -> int:
    """The seed ``run_tasks`` resets episode ``episode`` of task ``task`` with."""
    return seed * 100_000 + task * 1000 + episode


def quotas(total: int, episodes: int) -> list[int]:
    """``total`` steps spread over ``episodes`` episodes as evenly as possible."""
    q, r = divmod(total, episodes)
    return [q + (e < r) for e in range(episodes)]


@dataclass(frozen=True)
class SimTiming:
    make_s: float
    reset_s: float
    step_s: float
    steps: int
    resets: int

    @property
    def seconds(self) -> float:
        return self.make_s + self.reset_s + self.step_s


def pure_simulator(env_id: str, tasks: tuple[int, ...], episodes: int, steps_per_task: list[int],
                   seed: int) -> SimTiming:  # fmt: skip
    """``episodes`` env instances stepped ``steps_per_task[i]`` times in all on task ``tasks[i]``, fixed random
    actions, no policy; the time spent making, resetting and stepping them."""
    from mango_learn.evaluation.env_pool import make_env, numpy_seed

    start = time.perf_counter()
    envs = [make_env(env_id) for _ in range(episodes)]
    make_s = time.perf_counter() - start
    low, high = envs[0].action_space.low, envs[0].action_space.high
    per_env = [quotas(total, episodes) for total in steps_per_task]
    longest = max(max(q) for q in per_env)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(low, high, size=(longest, episodes, low.shape[0])).astype(np.float32)
    reset_s = step_s = 0.0
    steps = resets = 0
    global_state = np.random.get_state()
    try:
        for k, quota in zip(tasks, per_env, strict=True):
            start = time.perf_counter()
            for e, env in enumerate(envs):
                np.random.seed(numpy_seed(seed, k, e))
                env.reset(seed=reset_seed(seed, k, e), options={"task_id": k})
            reset_s += time.perf_counter() - start
            resets += episodes
            start = time.perf_counter()
            for t in range(longest):
                for e, env in enumerate(envs):
                    if t < quota[e]:
                        _, _, terminated, truncated, _ = env.step(actions[t, e])
                        if (terminated or truncated) and t + 1 < quota[e]:  # a quota outlasts an episode
                            env.reset(options={"task_id": k})
                            resets += 1
            step_s += time.perf_counter() - start
            steps += sum(quota)
    finally:
        np.random.set_state(global_state)
        for env in envs:
            env.close()
    return SimTiming(make_s, reset_s, step_s, steps, resets)


@dataclass(frozen=True)
class Sequential:
    episodes_per_task: int
    env_steps: int
    wall_s: float  # the loop with the policy (env construction excluded)
    policy_s: float
    sim_s: float  # the same resets and env.step calls with random actions, no policy
    successes: int


def sequential(policy, env_id: str, tasks: tuple[int, ...], episodes: int, seed: int) -> Sequential:
    """OGBench's kind of loop (one env, one episode at a time, a batch of one per policy call), then the same resets
    and as many random-action steps on the same env, without the policy."""
    from mango_learn.evaluation.env_pool import make_env

    env = make_env(env_id)
    timed = TimedPolicy(policy)
    lengths: list[int] = []
    successes = 0
    global_state = np.random.get_state()
    try:
        start = time.perf_counter()
        for k in tasks:
            np.random.seed(seed * 1000 + k)
            for e in range(episodes):
                ob, info = env.reset(seed=reset_seed(seed, k, e), options={"task_id": k})
                goal = np.asarray(info["goal"], np.float32)
                done, length = False, 0
                while not done:
                    action = np.clip(timed.act_from_state(np.asarray(ob, np.float32)[None], goal[None])[0], -1.0, 1.0)
                    ob, _, terminated, truncated, info = env.step(action)
                    done = terminated or truncated
                    length += 1
                lengths.append(length)
                successes += bool(info["success"])
        wall_s = time.perf_counter() - start

        low, high = env.action_space.low, env.action_space.high
        actions = np.random.default_rng(seed).uniform(low, high, size=(max(lengths), low.shape[0])).astype(np.float32)
        start = time.perf_counter()
        i = 0
        for k in tasks:
            np.random.seed(seed * 1000 + k)
            for e in range(episodes):
                env.reset(seed=reset_seed(seed, k, e), options={"task_id": k})
                for t in range(lengths[i]):
                    env.step(actions[t])
                i += 1
        sim_s = time.perf_counter() - start
    finally:
        np.random.set_state(global_state)
        env.close()
    return Sequential(episodes, sum(lengths), wall_s, timed.seconds, sim_s, successes)


def parse_tasks(text: str) -> tuple[int, ...]:
    try:
        tasks = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tasks {text!r}: expected comma-separated task ids, e.g. 1,2,3") from None
    if not tasks:
        raise argparse.ArgumentTypeError("--tasks: no task given")
    return tasks


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="antmaze-medium-v0", help="OGBench simulator id (default antmaze-medium-v0)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task (default 50)")
    parser.add_argument("--tasks", type=parse_tasks, default=(1, 2, 3, 4, 5), help="task ids (default 1,2,3,4,5)")
    parser.add_argument("--workdir", type=Path, help="where the dataset and run are built and cached (default: temp)")
    parser.add_argument(
        "--sequential-episodes", type=int, default=2, help="episodes per task of the sequential reference (default 2)"
    )
    parser.add_argument("--workers", type=lambda t: [int(x) for x in t.split(",") if x], default=[2],
                        help="also evaluate with the simulators in this many worker processes (comma list; "
                        "default 2; '' for none)")  # fmt: skip
    parser.add_argument(
        "--torch-threads", type=int, default=0, help="torch.set_num_threads before anything runs (default 0: torch's)"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.sequential_episodes < 0 or args.torch_threads < 0:
        parser.error("need --episodes >= 1, --sequential-episodes >= 0 and --torch-threads >= 0")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-eval-"))
    workdir.mkdir(parents=True, exist_ok=True)
    log(f"work directory {workdir}")
    run = trained_run(workdir)

    import torch

    from mango_learn import load_policy
    from mango_learn.evaluation.env_pool import make_env
    from mango_learn.evaluation.multi_goal import run_tasks

    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    load_before = os.getloadavg()
    policy = load_policy(run)
    # Warm up: imports, the first env, the first policy calls at both batch sizes.
    env = make_env(args.env)
    ob, info = env.reset(seed=0, options={"task_id": args.tasks[0]})
    state, goal = np.asarray(ob, np.float32)[None], np.asarray(info["goal"], np.float32)[None]
    env.close()
    for _ in range(3):
        policy.act_from_state(state, goal)
        policy.act_from_state(np.repeat(state, args.episodes, 0), np.repeat(goal, args.episodes, 0))

    n_episodes = args.episodes * len(args.tasks)
    log(f"evaluation: {len(args.tasks)} tasks x {args.episodes} episodes on {args.env}")
    timed = TimedPolicy(policy)
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if done == total or now - last[0] > 10:
            last[0] = now
            log(f"  {done}/{total} episodes, {now - eval_start:.0f}s")

    eval_start = time.perf_counter()
    results = run_tasks(timed, args.env, args.tasks, args.episodes, SEED, progress)
    eval_s = time.perf_counter() - eval_start
    parallel = []  # the same evaluation with the simulators in worker processes (mango_learn.evaluation.env_pool)
    for workers in args.workers:
        start = time.perf_counter()
        same = run_tasks(policy, args.env, args.tasks, args.episodes, SEED, workers=workers)
        parallel.append({"workers": workers, "eval_s": round(time.perf_counter() - start, 3),
                         "same_result": same == results})  # fmt: skip
        log(f"evaluation with {workers} simulator workers: {parallel[-1]['eval_s']:.1f}s")
    steps_per_task = [round(r.episodes * r.mean_length) for r in results]
    env_steps = sum(steps_per_task)
    log(f"evaluation: {eval_s:.1f}s for {env_steps} env steps ({timed.calls} policy calls, {timed.seconds:.1f}s)")

    log(f"pure simulator: {args.episodes} envs, {env_steps} random-action steps")
    sim = pure_simulator(args.env, args.tasks, args.episodes, steps_per_task, SEED)
    assert sim.steps == env_steps
    log(
        f"pure simulator: {sim.seconds:.1f}s (make {sim.make_s:.1f}s, reset {sim.reset_s:.1f}s, step {sim.step_s:.1f}s)"
    )

    seq = None
    if args.sequential_episodes:
        log(f"sequential reference: {len(args.tasks)} tasks x {args.sequential_episodes} episodes, batch of one")
        seq = sequential(policy, args.env, args.tasks, args.sequential_episodes, SEED)
        log(f"sequential: {seq.wall_s:.1f}s with the policy, {seq.sim_s:.1f}s simulator alone")

    ratio = eval_s / sim.seconds
    result: dict = {
        "benchmark": "eval",
        "env": args.env,
        "tasks": list(args.tasks),
        "episodes_per_task": args.episodes,
        "episodes": n_episodes,
        "policy": {
            "algo": policy.config["algo"],
            "hidden": list(policy.config["agent"]["hidden"]),
            "train_steps": TRAIN_STEPS,
            "factorization": policy.config["dataset"]["factorization"],
            "n_agents": policy.n_agents,
            "state_dim": policy.state_dim,
            "device": str(policy.device),
            "run": str(run),
        },
        "results": [asdict(r) for r in results],
        "overall_success": float(np.mean([r.success for r in results])),
        "env_steps": env_steps,
        "eval_s": round(eval_s, 3),
        "eval_steps_per_s": round(env_steps / eval_s),
        "policy_calls": timed.calls,
        "policy_s": round(timed.seconds, 3),
        "policy_share": round(timed.seconds / eval_s, 4),
        "policy_ms_per_call": round(1000 * timed.seconds / max(timed.calls, 1), 3),
        "eval_rest_s": round(eval_s - timed.seconds - sim.seconds, 3),
        "limit": "the same env instances made, reset per task and stepped as often with random actions, no policy",
        "sim_s": round(sim.seconds, 3),
        "sim_steps_per_s": round(env_steps / sim.seconds),
        "sim": {
            "make_s": round(sim.make_s, 3),
            "reset_s": round(sim.reset_s, 3),
            "step_s": round(sim.step_s, 3),
            "steps": sim.steps,
            "resets": sim.resets,
            "step_only_steps_per_s": round(sim.steps / sim.step_s),
        },
        "ratio": round(ratio, 4),
        "parallel": [{**p, "ratio": round(p["eval_s"] / sim.seconds, 4)} for p in parallel],
        "sequential": None
        if seq is None
        else {
            "episodes_per_task": seq.episodes_per_task,
            "env_steps": seq.env_steps,
            "successes": seq.successes,
            "wall_s": round(seq.wall_s, 3),
            "steps_per_s": round(seq.env_steps / seq.wall_s),
            "policy_s": round(seq.policy_s, 3),
            "policy_share": round(seq.policy_s / seq.wall_s, 4),
            "policy_ms_per_call": round(1000 * seq.policy_s / seq.env_steps, 3),
            "sim_s": round(seq.sim_s, 3),
            "sim_steps_per_s": round(seq.env_steps / seq.sim_s),
            "ratio": round(seq.wall_s / seq.sim_s, 4),
            "extrapolated_eval_s": round(seq.wall_s * env_steps / seq.env_steps, 1),
        },
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1_5_15": {
            "before": [round(x, 2) for x in load_before],
            "after": [round(x, 2) for x in os.getloadavg()],
        },
        "reference": REFERENCE,
        "goal": GOAL,
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
