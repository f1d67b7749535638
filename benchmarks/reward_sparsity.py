"""Reward-sparsity experiment (the MangoBench paper's §5.4): does the sparse goal reward explain why offline-MARL
methods fail on goal-conditioned data?

The same GCOMIGA (and any other ``--algos``) is trained on the same relabeled goals with three rewards, everything
else equal (data, goals, masks, budget, seeds):

- ``sparse``: the benchmark's goal reward, 0 at the goal and −1 elsewhere;
- ``shaped-near``: ``mango_data.relabel.shaped_goal_reward`` with a radius of about one maze cell (dense only near
  the goal; the paper's R1);
- ``shaped-far``: the same with a radius as wide as the maze (dense everywhere; the paper's R2).

Environments: PointMaze 2x1 (the learning check's dataset: oracle navigation, ``benchmarks/learning_check.py``) and
optionally antmaze-medium 2x4 from the ant simulator (``mango-data example``'s trotting ant: random gaits, not
goal-directed). Scores are OGBench's protocol on each env's five goals. One JSON object goes to stdout.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ENVS = {
    # name: (env id, factorization, near radius, far radius) — radii in xy units; both mazes have 4-unit cells
    "pointmaze": ("pointmaze-medium-v0", "2x1", 4.0, 24.0),
    "antmaze": ("antmaze-medium-v0", "2x4", 4.0, 24.0),
}


def log(message: str) -> None:
    print(f"[reward sparsity] {message}", file=sys.stderr, flush=True)


def learning_check():
    path = Path(__file__).resolve().with_name("learning_check.py")
    spec = importlib.util.spec_from_file_location("mango_bench_learning_check", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def antmaze_dataset(workdir: Path, episodes: int, rows: int) -> Path:
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.sim.examples import make_example

    src = workdir / f"antmaze-medium-navigate-v0-{episodes}x{rows}" / "antmaze-medium-navigate-v0.npz"
    out = workdir / f"antmaze-{episodes}x{rows}-2x4"
    if not out.exists():
        if not src.exists():
            log(f"simulating {episodes} ant episodes of {rows} rows")
            make_example("antmaze-medium-navigate-v0", src, episodes=episodes, episode_rows=rows, seed=0, force=True)
        convert(src, out, ConvertOptions("2x4"))
    return out


def reward_sets(env: str) -> dict[str, dict[str, str]]:
    _, _, near, far = ENVS[env]
    return {
        "sparse": {},
        "shaped-near": {"reward": "shaped", "shaped_radius": str(near)},
        "shaped-far": {"reward": "shaped", "shaped_radius": str(far)},
    }


def main(argv: list[str] | None = None) -> None:
    import mango_learn

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-reward-sparsity"))
    p.add_argument("--envs", default="pointmaze", help="comma list of pointmaze, antmaze")
    p.add_argument("--algos", default="gcomiga")
    p.add_argument("--rewards", default="sparse,shaped-near,shaped-far")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--final-episodes", type=int, default=20, help="per task, at the end")
    p.add_argument("--point-episodes", type=int, default=200, help="PointMaze dataset episodes of 1001 rows")
    p.add_argument("--ant-episodes", type=int, default=100, help="antmaze dataset episodes")
    p.add_argument("--ant-rows", type=int, default=501, help="rows per antmaze episode")
    args = p.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    result: dict = {
        "benchmark": "reward_sparsity",
        "budget": {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "hidden": args.hidden,
            "seeds": seeds,
            "final_episodes_per_task": args.final_episodes,
        },
        "envs": {},
    }
    for env in args.envs.split(","):
        env_id, factorization, near, far = ENVS[env]
        if env == "pointmaze":
            data = learning_check().dataset(args.workdir, args.point_episodes)
        else:
            data = antmaze_dataset(args.workdir, args.ant_episodes, args.ant_rows)
        import mango_data

        ds = mango_data.open(str(data))
        out_env: dict = {
            "env": env_id,
            "factorization": factorization,
            "rows": ds.manifest["rows"],
            "episodes": ds.manifest["episodes"],
            "radii": {"near": near, "far": far},
            "runs": {},
        }
        for algo in args.algos.split(","):
            for reward in args.rewards.split(","):
                sets = {"hidden": args.hidden, **reward_sets(env)[reward]}
                runs = []
                for seed in seeds:
                    out = args.workdir / "runs" / f"{env}-{algo}-{reward}-s{seed}"
                    shutil.rmtree(out, ignore_errors=True)
                    start = time.perf_counter()
                    mango_learn.fit(algo, str(data), out, steps=args.steps, batch_size=args.batch_size, seed=seed,
                                    sets=sets, log_every=max(args.steps // 10, 1))  # fmt: skip
                    train_s = time.perf_counter() - start
                    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
                    final = mango_learn.evaluate(out, episodes=args.final_episodes, seed=100 + seed)
                    runs.append({"seed": seed, "train_s": round(train_s, 1), "final_success": final["overall_success"],
                                 "final_per_task": [t["success"] for t in final["tasks"]],
                                 "final_distance": float(np.mean([t["final_distance"] for t in final["tasks"]])),
                                 "min_distance": float(np.mean([t["min_distance"] for t in final["tasks"]])),
                                 "last_metrics": {k: round(v, 4) for k, v in last.items() if k != "step"}})  # fmt: skip
                    log(f"{env} {algo} {reward} seed {seed}: {final['overall_success']:.3f} ({train_s:.0f}s train)")
                finals = [r["final_success"] for r in runs]
                out_env["runs"][f"{algo}/{reward}"] = {
                    "final_mean": float(np.mean(finals)),
                    "final_std": float(np.std(finals)),
                    "final_distance_mean": float(np.mean([r["final_distance"] for r in runs])),
                    "min_distance_mean": float(np.mean([r["min_distance"] for r in runs])),
                    "runs": runs,
                }
        result["envs"][env] = out_env
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
