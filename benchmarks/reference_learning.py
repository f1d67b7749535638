"""Equal-budget learning comparison: OGBench's own agents vs Mango's, on the same ``.npz``, scored the same way.

One PointMaze navigate dataset is made with ``mango-data collect pointmaze-medium-v0 --kind navigate`` and
converted to Mango under ``1x2`` (the single-agent bridge: one agent, both action dimensions) and ``2x1`` (agent 0
pushes along x, agent 1 along y). Then, at the same budget (gradient steps, batch, MLP widths; every other
hyperparameter at each framework's OGBench default):

- OGBench's GCBC and HIQL (JAX, from an OGBench checkout's ``impls/``) train on the ``.npz`` loaded as OGBench's
  ``main.py`` loads it (``ogbench.utils.load_dataset(..., compact_dataset=True)`` → ``Dataset.create`` →
  ``GCDataset`` / ``HGCDataset`` with the agent's default config), in a subprocess under the JAX venv: this same
  file, ``--ogbench-worker``, which imports OGBench's agents, datasets and ``evaluate`` from the checkout;
- Mango's GCMBC and IHIQL train on the ``1x2`` dataset, and IHIQL also on ``2x1`` (``mango_learn.fit``).

Both are scored with OGBench's protocol: the five evaluation goals, ``reset(options=dict(task_id=k))``, goal =
``info['goal']``, deterministic actions, success at the episode's end — OGBench's own ``evaluate`` for its agents,
``mango-learn``'s evaluator (the same protocol) for Mango's. Per (framework, algorithm) several seeds; the
OGBench-vs-Mango difference is tested with Welch's t-test (scipy) on the per-seed overall success.

``--env antmaze`` does the same on the benchmark's own task: antmaze-medium-navigate collected with ``mango-data
collect antmaze-medium-v0 --kind navigate --episodes 1000`` (the shipped SAC expert steered by the BFS oracle) and
converted under ``1x8`` (the bridge), ``2x4`` and ``4x2``; OGBench's HIQL (hyperparameters.sh's values for
antmaze-medium-navigate: α_high = α_low = 3, subgoal_steps 25) against Mango's IHIQL on each of the three, and
Mango's HIQL-CTDE on ``2x4`` beside its IHIQL (the paper's ordering IHIQL > HIQL-CTDE, also Welch-tested).

One JSON object goes to stdout (also ``--json``), progress to stderr; ``--png`` gets the learning curves.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# per --env: simulator, dataset name, factorizations converted, runs, compared pairs, defaults
ENVS = {
    "pointmaze": {
        "env": "pointmaze-medium-v0",
        "dataset": "pointmaze-medium-navigate-v0",
        "prefix": "pm",
        "factorizations": ("1x2", "2x1"),
        # (framework, algorithm, factorization) → label framework-algorithm[-factorization]
        "runs": [
            ("ogbench", "hiql", None),
            ("mango", "ihiql", "1x2"),
            ("mango", "ihiql", "2x1"),
            ("ogbench", "gcbc", None),
            ("mango", "gcmbc", "1x2"),
        ],
        "pairs": [  # (OGBench label, Mango label) compared
            ("ogbench-gcbc", "mango-gcmbc-1x2"),
            ("ogbench-hiql", "mango-ihiql-1x2"),
            ("ogbench-hiql", "mango-ihiql-2x1"),
        ],
        "orderings": [],  # (label expected better, label expected worse), Mango vs Mango
        "hiql_alpha": 3.0,  # hyperparameters.sh for pointmaze-medium-navigate-v0 (equal to the defaults)
        "plots": {
            "GCBC (OGBench) vs GCMBC (Mango)": ["ogbench-gcbc", "mango-gcmbc-1x2"],
            "HIQL (OGBench) vs IHIQL (Mango)": ["ogbench-hiql", "mango-ihiql-1x2", "mango-ihiql-2x1"],
        },
        "defaults": {"episodes": 200, "steps": 4000, "eval_every": 2000},
    },
    "antmaze": {
        "env": "antmaze-medium-v0",
        "dataset": "antmaze-medium-navigate-v0",
        "prefix": "ant",
        "factorizations": ("1x8", "2x4", "4x2"),
        "runs": [
            ("ogbench", "hiql", None),
            ("mango", "ihiql", "1x8"),
            ("mango", "ihiql", "2x4"),
            ("mango", "ihiql", "4x2"),
            ("mango", "hiql-ctde", "2x4"),
            ("ogbench", "gcivl", None),
            ("mango", "igcivl", "1x8"),
        ],
        "pairs": [
            ("ogbench-hiql", "mango-ihiql-1x8"),
            ("ogbench-hiql", "mango-ihiql-2x4"),
            ("ogbench-hiql", "mango-ihiql-4x2"),
            ("ogbench-gcivl", "mango-igcivl-1x8"),
        ],
        "orderings": [("mango-ihiql-2x4", "mango-hiql-ctde-2x4")],
        "hiql_alpha": 3.0,  # hyperparameters.sh for antmaze-medium-navigate-v0: --agent.high_alpha=3.0 low_alpha=3.0
        "plots": {
            "HIQL (OGBench) vs IHIQL (Mango)": ["ogbench-hiql", *(f"mango-ihiql-{f}" for f in ("1x8", "2x4", "4x2"))],
            "IHIQL vs HIQL-CTDE (Mango, 2x4)": ["mango-ihiql-2x4", "mango-hiql-ctde-2x4"],
            "GCIVL (OGBench) vs IGCIVL (Mango)": ["ogbench-gcivl", "mango-igcivl-1x8"],
        },
        "defaults": {"episodes": 1000, "steps": 6000, "eval_every": 3000},  # what docs/fidelity.md ran
    },
}


def log(message: str) -> None:
    print(f"[reference learning] {message}", file=sys.stderr, flush=True)


def label(framework: str, algo: str, fact: str | None) -> str:
    return f"{framework}-{algo}" + (f"-{fact}" if fact else "")


# ---------------------------------------------------------------- OGBench side (runs under the JAX venv)


def ogbench_worker(args: argparse.Namespace) -> None:
    """Train one OGBench agent as OGBench's impls/main.py does, evaluating with its own ``evaluate``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(Path(args.checkout) / "impls"))
    import importlib.util
    import random

    import numpy as np
    import ogbench
    from agents import agents
    from utils.datasets import Dataset, GCDataset, HGCDataset
    from utils.evaluation import evaluate

    spec = importlib.util.spec_from_file_location("agent_config", Path(args.checkout) / "impls/agents" /
                                                  f"{args.algo}.py")  # fmt: skip
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config()
    hidden = tuple(int(h) for h in args.hidden.split(","))
    config["batch_size"] = args.batch_size
    config["actor_hidden_dims"] = hidden
    if "value_hidden_dims" in config:
        config["value_hidden_dims"] = hidden
    spec_env = ENVS[args.env]
    if args.algo == "hiql":  # hyperparameters.sh's values for this dataset
        config["high_alpha"], config["low_alpha"] = spec_env["hiql_alpha"], spec_env["hiql_alpha"]

    env = ogbench.make_env_and_datasets(spec_env["dataset"], env_only=True)
    raw = ogbench.utils.load_dataset(args.npz, compact_dataset=True)  # as make_env_and_datasets(compact_dataset=True)
    dataset_class = {"GCDataset": GCDataset, "HGCDataset": HGCDataset}[config["dataset_class"]]
    train_dataset = dataset_class(Dataset.create(**raw), config)
    env.reset()

    random.seed(args.seed)
    np.random.seed(args.seed)
    example = train_dataset.sample(1)
    agent = agents[config["agent_name"]].create(args.seed, example["observations"], example["actions"], config)
    task_infos = env.unwrapped.task_infos
    losses, curve, final_tasks = [], [], []
    start = time.perf_counter()
    for i in range(1, args.steps + 1):
        batch = train_dataset.sample(config["batch_size"])
        agent, info = agent.update(batch)
        if i % args.log_every == 0 or i == args.steps:
            losses.append([i, {k: float(v) for k, v in info.items()}])
        if i % args.eval_every == 0 or i == args.steps:
            tasks = []
            for task_id in range(1, len(task_infos) + 1):
                stats, _, _ = evaluate(agent=agent, env=env, task_id=task_id, config=config,
                                       num_eval_episodes=args.eval_episodes, num_video_episodes=0,
                                       eval_temperature=0)  # fmt: skip
                tasks.append(float(stats["success"]))
            curve.append([i, float(np.mean(tasks))])
            final_tasks = tasks
            print(f"[ogbench {args.algo} s{args.seed}] step {i}: success {np.mean(tasks):.3f} "
                  f"({time.perf_counter() - start:.0f}s)", file=sys.stderr, flush=True)  # fmt: skip
    out = {"train_s": round(time.perf_counter() - start, 1), "curve": curve, "final_success": curve[-1][1],
           "final_per_task": final_tasks, "losses": losses,
           "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in config.to_dict().items()}}  # fmt: skip
    Path(args.result).write_text(json.dumps(out))


# ---------------------------------------------------------------- Mango side


def mango_worker(args: argparse.Namespace) -> None:
    import torch

    import mango_learn

    torch.set_num_threads(1)
    out = Path(args.result).with_suffix("")
    start = time.perf_counter()
    mango_learn.fit(args.algo, args.dataset, out, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
                    hidden=[int(h) for h in args.hidden.split(",")], eval_every=args.eval_every,
                    eval_episodes=args.eval_episodes, log_every=args.log_every, force=True)  # fmt: skip
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    curve = [[x["step"], x["eval/overall_success"]] for x in lines if "eval/overall_success" in x]
    last = [x for x in lines if "eval/overall_success" in x][-1]
    per_task = [float(last[f"eval/task_{k}"]) for k in range(1, 6)]
    losses = [[x["step"], {k: v for k, v in x.items() if k != "step"}] for x in lines if "loss" in x]
    result = {"train_s": round(time.perf_counter() - start, 1), "curve": curve, "final_success": curve[-1][1],
              "final_per_task": per_task, "losses": losses, "eval_keys": sorted(last)}  # fmt: skip
    Path(args.result).write_text(json.dumps(result))


# ---------------------------------------------------------------- driver


def run(cmd: list[str], env: dict | None = None) -> None:
    log(" ".join(cmd))
    subprocess.run(cmd, check=True, env=env)


def make_data(args: argparse.Namespace) -> tuple[Path, dict[str, Path]]:
    spec = ENVS[args.env]
    npz = args.workdir / "data" / f"{spec['dataset']}.npz"
    if not npz.exists():
        run(["mango-data", "collect", spec["env"], "--kind", "navigate", "--episodes", str(args.episodes),
             "--episode-steps", str(args.episode_steps), "--val-episodes", "0", "--seed", "0", "--workers", "2",
             "--out", str(npz), "-q"])  # fmt: skip
    converted = {}
    for fact in spec["factorizations"]:
        out = args.workdir / "data" / f"{spec['prefix']}-{fact}"
        if not out.exists():
            run(["mango-data", "convert", str(npz), "--factorization", fact, "--out", str(out), "--workers", "2",
                 "-q"])  # fmt: skip
        converted[fact] = out
    return npz, converted


def reuse_runs(previous: Path, runs_dir: Path, only: set[str] | None) -> set[str]:
    """Write the per-seed results of ``previous`` (a result JSON of this script) for every label not in ``only`` as
    ``runs_dir``'s result files, where none exists: those runs are then aggregated as recorded, not rerun. Returns
    the labels reused."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    reused = set()
    for name, entry in json.loads(previous.read_text())["runs"].items():
        if only and name in only:
            continue
        reused.add(name)
        for record in entry["runs"]:
            record = dict(record)
            res = runs_dir / f"{name}-s{record.pop('seed')}.json"
            if not res.exists():
                res.write_text(json.dumps(record))
                log(f"{name}: reusing {previous.name}'s seed result ({res.name})")
    return reused


def welch(a: list[float], b: list[float]) -> dict:
    import numpy as np
    from scipy import stats

    a_, b_ = np.asarray(a), np.asarray(b)
    if len(a_) < 2 or len(b_) < 2:  # no test with one seed on a side
        return {"t": None, "p": None}
    if a_.std() == 0 and b_.std() == 0:
        return {"t": None, "p": 1.0 if a_.mean() == b_.mean() else 0.0}
    t, p = stats.ttest_ind(a_, b_, equal_var=False)
    return {"t": float(t), "p": float(p)}


def one_sided(w: dict) -> float | None:
    """Welch's one-sided p for "the first mean is larger" from the two-sided result."""
    if w["t"] is None:
        return None if w["p"] is None else w["p"]
    return w["p"] / 2 if w["t"] > 0 else 1 - w["p"] / 2


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = ENVS[result["env_key"]]["plots"]
    fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 4), sharey=True)
    for ax, (title, names) in zip(axes, groups.items(), strict=True):
        for name in [n for n in names if n in result["runs"]]:
            runs = result["runs"][name]["runs"]
            steps = [s for s, _ in runs[0]["curve"]]
            ys = np.array([[v for _, v in r["curve"]] for r in runs]) * 100
            mean, std = ys.mean(0), ys.std(0)
            ax.plot(steps, mean, marker="o", label=f"{name} ({len(runs)} seeds)")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("gradient steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("success % (5 goals, mean ± std over seeds)")
    b = result["budget"]
    fig.suptitle(f"{result['dataset']['name']} (mango-data collect, {result['dataset']['episodes']} episodes): "
                 f"equal budget, {b['steps']} steps, batch {b['batch_size']}, MLP {b['hidden']}",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--env",
        choices=list(ENVS),
        default="pointmaze",
        help="pointmaze (PointMaze medium navigate; the "
        "default) or antmaze (antmaze-medium navigate: OGBench HIQL vs IHIQL 1x8/2x4/4x2, HIQL-CTDE 2x4)",
    )
    p.add_argument("--workdir", type=Path, help="[default: /tmp/mango-reference-learning, antmaze: "
                   "/tmp/mango-reference-learning-antmaze]")  # fmt: skip
    p.add_argument("--checkout", default="/tmp/ogbench-checkout", help="OGBench checkout (with impls/)")
    p.add_argument(
        "--jax-python",
        default="/tmp/ogbench-jax-venv/bin/python",
        help="Python of a venv with jax, flax, optax, distrax, ml_collections, ogbench",
    )
    p.add_argument("--episodes", type=int, help="dataset episodes [default: pointmaze 200, antmaze 1000]")
    p.add_argument("--episode-steps", type=int, default=1001)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, help="gradient steps [default: pointmaze 4000, antmaze 6000]")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256", help="MLP widths, both frameworks, actor and value")
    p.add_argument("--eval-every", type=int, help="[default: pointmaze 2000, antmaze 3000]")
    p.add_argument("--eval-episodes", type=int, default=10, help="per goal, at each evaluation (the last = final)")
    p.add_argument("--log-every", type=int, default=250)
    p.add_argument("--parallel", type=int, default=2, help="runs side by side (one thread each)")
    p.add_argument("--only", help="comma-separated labels to run, e.g. ogbench-gcbc,mango-gcmbc-1x2")
    p.add_argument(
        "--no-train",
        action="store_true",
        help="launch nothing: aggregate the run results already in WORKDIR/runs (missing seeds left out)",
    )
    p.add_argument("--reuse-runs", type=Path, metavar="JSON",
                   help="a result JSON of this script: its runs of labels not in --only become WORKDIR/runs' result "
                   "files (where none exists), so one side can be rerun against the other's recorded seeds")
    p.add_argument("--json", type=Path, help="also write the result here")
    p.add_argument("--png", type=Path, help="learning curves")
    # worker modes (internal)
    p.add_argument("--ogbench-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--mango-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--algo", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    p.add_argument("--npz", help=argparse.SUPPRESS)
    p.add_argument("--dataset", help=argparse.SUPPRESS)
    p.add_argument("--result", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    for key, value in ENVS[args.env]["defaults"].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.workdir is None:
        suffix = "" if args.env == "pointmaze" else f"-{args.env}"
        args.workdir = Path(f"/tmp/mango-reference-learning{suffix}")
    if args.ogbench_worker:
        return ogbench_worker(args)
    if args.mango_worker:
        return mango_worker(args)

    import numpy as np

    wall = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    npz, converted = make_data(args)  # (with --no-train: already there)
    spec = ENVS[args.env]
    seeds = [int(s) for s in args.seeds.split(",")]
    common = ["--env", args.env, "--steps", str(args.steps), "--batch-size", str(args.batch_size),
              "--hidden", args.hidden, "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
              "--log-every", str(args.log_every)]  # fmt: skip
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl",
                  "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
                  "JAX_PLATFORMS": "cpu"}  # fmt: skip
    only = set(args.only.split(",")) if args.only else None
    reused = reuse_runs(args.reuse_runs, args.workdir / "runs", only) if args.reuse_runs else set()
    jobs = []
    for framework, algo, fact in spec["runs"]:
        name = label(framework, algo, fact)
        if only and name not in only and name not in reused:
            continue
        for seed in seeds:
            res = args.workdir / "runs" / f"{name}-s{seed}.json"
            res.parent.mkdir(parents=True, exist_ok=True)
            if framework == "ogbench":
                cmd = [args.jax_python, __file__, "--ogbench-worker", "--checkout", args.checkout, "--npz", str(npz)]
            else:
                cmd = [sys.executable, __file__, "--mango-worker", "--dataset", str(converted[fact])]
            cmd += ["--algo", algo, "--seed", str(seed), "--result", str(res), *common]
            jobs.append((name, seed, res, cmd))

    def work(job):
        name, seed, res, cmd = job
        if not res.exists():
            if args.no_train or name in reused:
                log(f"{name} seed {seed}: no result, left out")
                return None
            run(cmd, env=one_thread)
        r = json.loads(res.read_text())
        log(f"{name} seed {seed}: final {r['final_success']:.3f} ({r['train_s']:.0f}s incl. evaluations)")
        return name, seed, r

    with ThreadPoolExecutor(args.parallel) as pool:
        done = [d for d in pool.map(work, jobs) if d is not None]

    result: dict = {
        "benchmark": "reference_learning",
        "env_key": args.env,
        "env": spec["env"],
        "dataset": {
            "name": spec["dataset"],
            "episodes": args.episodes,
            "episode_steps": args.episode_steps,
            "rows": args.episodes * args.episode_steps,
            "made_with": "mango-data collect --kind navigate",
        },
        "budget": {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "hidden": args.hidden,
            "seeds": seeds,
            "parallel_runs": args.parallel,
            "eval_every": args.eval_every,
            "eval_episodes_per_goal": args.eval_episodes,
        },
        "protocol": "OGBench: tasks 1-5, reset(options=dict(task_id=k)), goal=info['goal'], deterministic actions, "
        "success at episode end; final = the evaluation at the last step",
        "runs": {},
        "comparisons": [],
        "test": "Welch's t-test, scipy.stats.ttest_ind(ogbench, mango, equal_var=False), on per-seed overall success; "
        "within seed noise: p >= 0.05",
    }
    for name in dict.fromkeys(n for n, _, _ in done):
        runs = [dict(seed=s, **r) for n, s, r in done if n == name]
        finals = [r["final_success"] for r in runs]
        per_task = np.array([r["final_per_task"] for r in runs])
        several = len(runs) > 1  # a standard deviation needs two seeds
        result["runs"][name] = {"final_mean": float(np.mean(finals)),
                                "final_std": float(np.std(finals, ddof=1)) if several else None,
                                "per_task_mean": per_task.mean(0).tolist(),
                                "per_task_std": per_task.std(0, ddof=1).tolist() if several else None,
                                "train_s_mean": float(np.mean([r["train_s"] for r in runs])), "runs": runs}  # fmt: skip
    for a, b in spec["pairs"]:
        if a in result["runs"] and b in result["runs"]:
            fa = [r["final_success"] for r in result["runs"][a]["runs"]]
            fb = [r["final_success"] for r in result["runs"][b]["runs"]]
            w = welch(fa, fb)
            result["comparisons"].append({"ogbench": a, "mango": b, "diff": float(np.mean(fb) - np.mean(fa)),
                                          "welch_t": w["t"], "p": w["p"],
                                          "within_seed_noise": None if w["p"] is None else w["p"] >= 0.05})  # fmt: skip
    result["orderings"] = []
    for better, worse in spec["orderings"]:
        if better in result["runs"] and worse in result["runs"]:
            fa = [r["final_success"] for r in result["runs"][better]["runs"]]
            fb = [r["final_success"] for r in result["runs"][worse]["runs"]]
            w = welch(fa, fb)
            result["orderings"].append({"expected_better": better, "expected_worse": worse,
                                        "diff": float(np.mean(fa) - np.mean(fb)), "welch_t": w["t"], "p": w["p"],
                                        "p_one_sided": one_sided(w), "holds": float(np.mean(fa)) > float(np.mean(fb)),
                                        "significant": None if w["p"] is None else w["p"] < 0.05})  # fmt: skip
    present = {(n, s) for n, s, _ in done}
    result["left_out"] = [f"{n} seed {s}" for n, s, _, _ in jobs if (n, s) not in present]
    result["wall_s"] = round(time.perf_counter() - wall, 1)  # this call's (with --no-train: aggregation only)
    result["train_s_sum"] = round(sum(r["train_s"] for _, _, r in done), 1)
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    if args.png:
        plot(result, args.png)
    print(text)


if __name__ == "__main__":
    main()
