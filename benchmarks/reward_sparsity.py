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
goal-directed). ``--dataset DIR`` replaces the env's made-up dataset with a Mango dataset of your own for that env,
e.g. the expert navigate data (``mango-data collect antmaze-medium-v0 --kind navigate --episodes 1000``, then
``mango-data convert ... --factorization 2x4``). Scores are OGBench's protocol on each env's five goals. ``--parallel
N`` trains N runs side by side (each in its own process with ``--threads`` torch threads). One JSON object goes to
stdout (also ``--json``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import multiprocessing
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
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


def manifest_factorization(manifest: dict) -> str | None:
    """The factorization a dataset was converted under, wherever its manifest records it."""
    if isinstance(manifest.get("factorization"), str):
        return manifest["factorization"]
    for value in manifest.values():
        found = manifest_factorization(value) if isinstance(value, dict) else None
        if found:
            return found
    return None


def reward_sets(env: str) -> dict[str, dict[str, str]]:
    _, _, near, far = ENVS[env]
    return {
        "sparse": {},
        "shaped-near": {"reward": "shaped", "shaped_radius": str(near)},
        "shaped-far": {"reward": "shaped", "shaped_radius": str(far)},
    }


def compare_rewards(runs: dict) -> list[dict]:
    """Per algorithm, each shaped reward against the sparse one: Welch's t-test (scipy) on the per-seed success."""
    from scipy import stats

    out = []
    for key, sparse in runs.items():
        algo, reward = key.split("/")
        if reward != "sparse":
            continue
        for other_key, shaped in runs.items():
            if other_key.split("/")[0] != algo or other_key == key:
                continue
            a = [r["final_success"] for r in shaped["runs"]]
            b = [r["final_success"] for r in sparse["runs"]]
            if len(a) < 2 or len(b) < 2:
                t, pv = None, None
            elif np.std(a) == 0 and np.std(b) == 0:
                t, pv = None, 1.0 if np.mean(a) == np.mean(b) else 0.0
            else:
                t, pv = (float(x) for x in stats.ttest_ind(a, b, equal_var=False))
            out.append({"algo": algo, "shaped": other_key.split("/")[1], "shaped_minus_sparse": float(np.mean(a) -
                        np.mean(b)), "welch_t": t, "p": pv, "seeds": [len(a), len(b)]})  # fmt: skip
    return out


def train_one(job: dict) -> dict:
    """One (env, algo, reward, seed) run: train, then evaluate with OGBench's protocol. Its result is also kept as
    ``WORKDIR/runs/<name>.json`` (``--reuse`` picks it up instead of training again)."""
    import mango_learn

    if job["threads"]:
        import torch

        torch.set_num_threads(job["threads"])
    out, seed, steps = Path(job["out"]), job["seed"], job["steps"]
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    mango_learn.fit(job["algo"], job["data"], out, steps=steps, batch_size=job["batch_size"], seed=seed,
                    sets=job["sets"], log_every=max(steps // 10, 1))  # fmt: skip
    train_s = time.perf_counter() - start
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    final = mango_learn.evaluate(out, episodes=job["final_episodes"], seed=100 + seed)
    result = {"seed": seed, "train_s": round(train_s, 1), "eval_s": round(time.perf_counter() - start - train_s, 1),
              "final_success": final["overall_success"], "final_per_task": [t["success"] for t in final["tasks"]],
              "final_distance": float(np.mean([t["final_distance"] for t in final["tasks"]])),
              "min_distance": float(np.mean([t["min_distance"] for t in final["tasks"]])),
              "last_metrics": {k: round(v, 4) for k, v in last.items() if k != "step"}}  # fmt: skip
    Path(job["result"]).write_text(json.dumps(result))
    log(f"{job['name']}: {final['overall_success']:.3f} ({train_s:.0f}s train)")
    return result


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-reward-sparsity"))
    p.add_argument("--envs", default="pointmaze", help="comma list of pointmaze, antmaze")
    p.add_argument("--dataset", type=Path, help="a Mango dataset to use instead of the made-up one (one --envs only; "
                   "e.g. antmaze-medium-navigate collected with the expert, converted under 2x4)")  # fmt: skip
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
    p.add_argument("--parallel", type=int, default=1, help="runs side by side, each in its own process")
    p.add_argument("--threads", type=int, default=0, help="torch threads per run (0: torch's default; use 1 with "
                   "--parallel 2 on 2 cores)")  # fmt: skip
    p.add_argument("--reuse", action="store_true", help="reuse the results of runs already in WORKDIR/runs")
    p.add_argument("--no-train", action="store_true", help="train nothing: aggregate the results already in "
                   "WORKDIR/runs (missing runs are left out and listed)")  # fmt: skip
    p.add_argument("--json", type=Path, help="also write the result here")
    args = p.parse_args(argv)
    envs = args.envs.split(",")
    if args.dataset is not None and len(envs) != 1:
        p.error("--dataset goes with exactly one --envs")
    args.workdir.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    wall = time.perf_counter()
    result: dict = {
        "benchmark": "reward_sparsity",
        "budget": {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "hidden": args.hidden,
            "seeds": seeds,
            "final_episodes_per_task": args.final_episodes,
            "parallel_runs": args.parallel,
            "threads_per_run": args.threads,
        },
        "envs": {},
    }
    import mango_data

    jobs, meta = [], {}
    for env in envs:
        env_id, factorization, near, far = ENVS[env]
        if args.dataset is not None:
            data = args.dataset
        elif env == "pointmaze":
            data = learning_check().dataset(args.workdir, args.point_episodes)
        else:
            data = antmaze_dataset(args.workdir, args.ant_episodes, args.ant_rows)
        ds = mango_data.open(str(data))
        factorization = manifest_factorization(ds.manifest) or factorization
        meta[env] = {
            "env": env_id,
            "factorization": factorization,
            "dataset": str(data),
            "source": (ds.manifest.get("dataset") or {}).get("name"),
            "rows": ds.manifest["rows"],
            "episodes": ds.manifest["episodes"],
            "radii": {"near": near, "far": far},
            "runs": {},
        }
        for algo in args.algos.split(","):
            for reward in args.rewards.split(","):
                for seed in seeds:
                    name = f"{env}-{algo}-{reward}-s{seed}"
                    jobs.append({"env": env, "algo": algo, "reward": reward, "seed": seed, "name": name,
                                 "data": str(data), "out": str(args.workdir / "runs" / name),
                                 "result": str(args.workdir / "runs" / f"{name}.json"), "steps": args.steps,
                                 "batch_size": args.batch_size, "final_episodes": args.final_episodes,
                                 "sets": {"hidden": args.hidden, **reward_sets(env)[reward]},
                                 "threads": args.threads})  # fmt: skip
    (args.workdir / "runs").mkdir(parents=True, exist_ok=True)
    todo = [] if args.no_train else [j for j in jobs if not (args.reuse and Path(j["result"]).exists())]
    if args.parallel > 1 and len(todo) > 1:
        with ProcessPoolExecutor(args.parallel, mp_context=multiprocessing.get_context("spawn")) as pool:
            list(pool.map(train_one, todo))
    else:
        for job in todo:
            train_one(job)
    result["left_out"] = [j["name"] for j in jobs if not Path(j["result"]).exists()]
    for job in jobs:
        if not Path(job["result"]).exists():
            continue
        run = json.loads(Path(job["result"]).read_text())
        meta[job["env"]]["runs"].setdefault(f"{job['algo']}/{job['reward']}", []).append(run)
    for env, out_env in meta.items():
        for key, runs in out_env["runs"].items():
            finals = [r["final_success"] for r in runs]
            out_env["runs"][key] = {
                "final_mean": float(np.mean(finals)),
                "final_std": float(np.std(finals)),
                "final_distance_mean": float(np.mean([r["final_distance"] for r in runs])),
                "min_distance_mean": float(np.mean([r["min_distance"] for r in runs])),
                "runs": runs,
            }
        out_env["comparisons"] = compare_rewards(out_env["runs"])
        result["envs"][env] = out_env
    result["wall_s"] = round(time.perf_counter() - wall, 1)
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
