"""Learning check: does the pipeline learn? PointMaze 2x1, trained a few minutes on a CPU, scored in the simulator.

A navigate-style dataset is simulated with OGBench's PointMaze and the shortest-path waypoint oracle plus noise
(``mango-data example pointmaze-medium-navigate-v0``, in OGBench's file format), converted under the ``2x1``
factorization (agent 0 pushes along x, agent 1 along y; both see the position), and each algorithm is trained with
the same budget (steps, batch, networks) for several seeds, evaluated on PointMaze's five goals during training and
at the end, against a uniformly random policy. One JSON object goes to stdout, progress to stderr.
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


def log(message: str) -> None:
    print(f"[learning check] {message}", file=sys.stderr, flush=True)


def dataset(workdir: Path, episodes: int) -> Path:
    from mango_data.convert import ConvertOptions, convert
    from mango_data.examples import make_example

    src = workdir / f"{DATASET}-{episodes}" / f"{DATASET}.npz"
    out = workdir / f"pointmaze-{episodes}-2x1"
    if not out.exists():
        if not src.exists():
            log(f"simulating {episodes} episodes of {DATASET}")
            make_example(DATASET, src, episodes=episodes, episode_rows=1001, seed=0, force=True)
        convert(src, out, ConvertOptions("2x1"))
    return out


class RandomPolicy:
    state_dim = 2

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act_from_state(self, state: np.ndarray, goal_state: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(len(state), 2)).astype(np.float32)


def main(argv: list[str] | None = None) -> None:
    import mango_learn
    from mango_learn.evaluate import run_tasks

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-learning-check"))
    p.add_argument("--episodes", type=int, default=200, help="dataset episodes of 1001 rows (default 200)")
    p.add_argument("--algos", default="gcmbc,ihiql")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10, help="per task, during training")
    p.add_argument("--final-episodes", type=int, default=20, help="per task, at the end")
    args = p.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    data = dataset(args.workdir, args.episodes)
    seeds = [int(s) for s in args.seeds.split(",")]
    result: dict = {
        "benchmark": "learning_check",
        "env": ENV,
        "dataset": {"episodes": args.episodes, "rows": args.episodes * 1001, "factorization": "2x1"},
        "budget": {"steps": args.steps, "batch_size": args.batch_size, "hidden": args.hidden},
        "algos": {},
    }
    random_scores = []
    for s in seeds:
        tasks = run_tasks(RandomPolicy(s), ENV, episodes=args.final_episodes, seed=100 + s)
        random_scores.append(float(np.mean([r.success for r in tasks])))
    result["random_policy"] = {"success_mean": float(np.mean(random_scores)), "per_seed": random_scores}
    log(f"random policy: {np.mean(random_scores):.3f}")
    for algo in args.algos.split(","):
        runs = []
        for seed in seeds:
            out = args.workdir / "runs" / f"{algo}-s{seed}"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            mango_learn.fit(algo, str(data), out, steps=args.steps, batch_size=args.batch_size, seed=seed,
                            sets={"hidden": args.hidden}, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                            log_every=args.eval_every)  # fmt: skip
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
