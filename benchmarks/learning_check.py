"""Learning check: does the pipeline learn? Trained on a CPU budget, scored in the simulator on the five goals.

Tasks (``--task``):

- ``pointmaze``: a navigate-style dataset from OGBench's PointMaze and the shortest-path waypoint oracle plus noise
  (``mango-data example pointmaze-medium-navigate-v0``), under the ``2x1`` factorization (agent 0 pushes along x,
  agent 1 along y; both see the position);
- ``antmaze``: the benchmark's own task, antmaze-medium-navigate, collected as OGBench did (``mango-data collect
  antmaze-medium-v0 --kind navigate``, 1000 × 1001 steps, the shipped SAC expert steered by the BFS oracle, noise
  0.2), under ``2x4`` (front legs / back legs);
- ``lift-barrier``, ``place-food``: Mango's two-arm ManiSkill tasks, from demonstrations its planner collects, with
  images and with ``images=false``, scored closed loop on held-out demonstrations beside random and still policies
  (``benchmarks/manipulation_check.py``; needs the maniskill extra and Vulkan).

Each algorithm is trained with the same budget (steps, batch, networks) for several seeds, evaluated during
training and at the end, against a uniformly random policy. One JSON object goes to stdout, progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

DATASET = "pointmaze-medium-navigate-v0"
ENV = "pointmaze-medium-v0"
TASKS = {  # task → (simulator, factorization, action dimensions, default episodes)
    "pointmaze": (ENV, "2x1", 2, 200),
    "antmaze": ("antmaze-medium-v0", "2x4", 8, 1000),
}


def log(message: str) -> None:
    print(f"[learning check] {message}", file=sys.stderr, flush=True)


def dataset(workdir: Path, task: str, episodes: int, workers: int) -> Path:
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.sim.collect import collect, make_spec
    from mango_data.sim.examples import make_example

    env, factorization, _, _ = TASKS[task]
    if task == "pointmaze":
        src = workdir / f"{DATASET}-{episodes}" / f"{DATASET}.npz"
        out = workdir / f"pointmaze-{episodes}-2x1"
    else:
        src = workdir / f"antmaze-medium-navigate-{episodes}" / "antmaze-medium-navigate-v0.npz"
        out = workdir / f"antmaze-medium-navigate-{episodes}-2x4"
    if not out.exists():
        if not src.exists():
            log(f"simulating {episodes} episodes of {task}")
            src.parent.mkdir(parents=True, exist_ok=True)
            if task == "pointmaze":
                make_example(DATASET, src, episodes=episodes, episode_rows=1001, seed=0, force=True)
            else:
                collect(make_spec(env, "navigate", episodes, val_episodes=0), src, workers=workers, force=True)
        convert(src, out, ConvertOptions(factorization=factorization, workers=workers))
    return out


class RandomPolicy:
    def __init__(self, seed: int, state_dim: int, action_dim: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.state_dim, self.action_dim = state_dim, action_dim

    def act_from_state(self, state: np.ndarray, goal_state: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(len(state), self.action_dim)).astype(np.float32)


def main(argv: list[str] | None = None) -> None:
    import mango_learn
    from mango_learn.evaluation.multi_goal import run_tasks

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=[*TASKS, "lift-barrier", "place-food"], default="pointmaze")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-learning-check"))
    p.add_argument("--episodes", type=int, help="dataset episodes of 1001 rows (pointmaze 200, antmaze 1000)")
    p.add_argument("--workers", type=int, default=2, help="collection and conversion processes")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default; use 1 per process "
                   "when several share the cores: oversubscribed threads make small steps many times slower)")
    p.add_argument("--random-episodes", type=int, help="per goal for the random policy [default: --final-episodes; "
                   "0: skip it]")
    p.add_argument("--algos", default="gcmbc,ihiql")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10, help="per task, during training")
    p.add_argument("--final-episodes", type=int, default=20, help="per task, at the end (manipulation: held-out "
                   "demonstrations)")
    p.add_argument("--camera-size", type=int, default=64, help="manipulation: cameras are recorded SxS")
    p.add_argument("--image-size", type=int, default=64, help="manipulation: the agents see SxS frames")
    p.add_argument("--modes", default="images,state", help="manipulation: train with images, without, or both "
                   "(state alone: demonstrations recorded without cameras)")
    p.add_argument("--noise", type=float, default=0.0, help="manipulation: std (rad) of the planner's joint-target "
                   "noise in the training demonstrations (held-out ones are clean)")
    p.add_argument("--gripper-noise", type=float, default=0.0, help="manipulation: std of the planner's gripper "
                   "noise in the training demonstrations")
    p.add_argument("--goal-stages", default="success", help="manipulation: also score every run on the held-out "
                   "demonstrations' goal stages one after another (the paper's multi-goal evaluation); '' for none")
    args = p.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.task not in TASKS:
        sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script: its sibling module
        from manipulation_check import run

        print(json.dumps(run(args), indent=1))
        return
    args.workdir.mkdir(parents=True, exist_ok=True)
    env, factorization, action_dim, default_episodes = TASKS[args.task]
    episodes = args.episodes or default_episodes
    data = dataset(args.workdir, args.task, episodes, args.workers)
    seeds = [int(s) for s in args.seeds.split(",")]
    result: dict = {
        "benchmark": "learning_check",
        "task": args.task,
        "env": env,
        "dataset": {"episodes": episodes, "rows": episodes * 1001, "factorization": factorization},
        "budget": {"steps": args.steps, "batch_size": args.batch_size, "hidden": args.hidden,
                   "precision": args.precision},
        "algos": {},
    }
    random_scores = []
    random_episodes = args.final_episodes if args.random_episodes is None else args.random_episodes
    for s in seeds if random_episodes else []:
        policy = RandomPolicy(s, 2 if args.task == "pointmaze" else 29, action_dim)
        tasks = run_tasks(policy, env, episodes=random_episodes, seed=100 + s)
        random_scores.append(float(np.mean([r.success for r in tasks])))
    if random_scores:
        result["random_policy"] = {"success_mean": float(np.mean(random_scores)), "per_seed": random_scores,
                                   "episodes_per_goal": random_episodes}  # fmt: skip
        log(f"random policy: {np.mean(random_scores):.3f}")
    for algo in args.algos.split(","):
        runs = []
        for seed in seeds:
            out = args.workdir / f"runs-{args.task}" / f"{algo}-s{seed}"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            mango_learn.fit(algo, str(data), out, steps=args.steps, batch_size=args.batch_size, seed=seed,
                            sets={"hidden": args.hidden}, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                            log_every=args.eval_every, precision=args.precision)  # fmt: skip
            train_s = time.perf_counter() - start
            lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
            curve = [[x["step"], x["eval/overall_success"]] for x in lines if "eval/overall_success" in x]
            final = mango_learn.evaluate(out, episodes=args.final_episodes, seed=100 + seed)
            runs.append({"seed": seed, "train_s": round(train_s, 1), "curve": curve,
                         "final_success": final["overall_success"],
                         "final_per_task": [t["success"] for t in final["tasks"]]})  # fmt: skip
            log(f"{algo} seed {seed}: final {final['overall_success']:.3f} ({train_s:.0f}s incl. evaluations)")
        finals = [r["final_success"] for r in runs]
        result["algos"][algo] = {"final_mean": float(np.mean(finals)), "final_std": float(np.std(finals)), "runs": runs}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
