"""`mango-learn sweep SPEC.toml`: a grid of tasks × algorithms × seeds, trained and evaluated as independent runs on
Ray (a local ``ray.init()`` on one machine, or an existing cluster's address), then aggregated by `mango-learn
report`.

The spec is TOML, parsed as data (nothing in it is executed)::

    out = "runs/grid"                      # run directories: <out>/<task>/<algo>/seed-<s>
    data_dir = "data"                      # task t is the dataset <data_dir>/<t> (what `convert --recipe` writes)
    tasks = ["antmaze-medium-*-2x4"]       # recipe names; shell-style patterns match the 47 recipes
    algos = ["gcmbc", "ihiql"]
    seeds = [0, 1, 2]
    steps = 1_000_000
    eval_episodes = 50                     # per goal, at the end (OGBench's protocol)
    eval_goals = [1, 2, 3, 4, 5]           # the task's evaluation goals

    [train]                                # any `mango-learn fit` setting: batch_size, precision, device, ...
    precision = "bf16"

    [set]                                  # `--set` overrides for every run
    hidden = "512,512,512"

    [resources]                            # what each run asks Ray for
    cpus = 1
    gpus = 0

    [ray]
    address = "auto"                       # omit for a local Ray on this machine

Every run is one Ray task with its CPU/GPU request. A run whose ``RESULT.json`` records the full number of steps is
finished and skipped when the sweep is started again; a run with a checkpoint resumes from it (exactly: see
``mango_learn.train``); any other run starts afresh. One run failing (a bad dataset, say) does not stop the
others: its one-line error is reported and the sweep exits non-zero at the end.
"""

from __future__ import annotations

import fnmatch
import json
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from mango_data.errors import MangoError

RESULT = "RESULT.json"
KEYS = {"out", "data_dir", "tasks", "datasets", "algos", "seeds", "steps", "eval_episodes", "eval_goals", "train",
        "set", "resources", "ray"}  # fmt: skip


@dataclass(frozen=True)
class RunSpec:
    task: str  # the task's name (a recipe, or the dataset directory's name)
    dataset: str  # the dataset's path or URL
    algo: str
    seed: int
    out: str  # this run's directory
    steps: int
    eval_episodes: int
    eval_goals: tuple[int, ...] = (1, 2, 3, 4, 5)
    train: dict[str, Any] = field(default_factory=dict)
    sets: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class SweepSpec:
    out: Path
    runs: tuple[RunSpec, ...]
    cpus: float = 1.0  # Ray resources per run
    gpus: float = 0.0
    address: str | None = None  # Ray cluster address; None: a local Ray


def load_spec(path: str | Path) -> SweepSpec:
    """Parse and check a sweep spec; relative paths in it are relative to the spec file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MangoError(f"{path}: no such sweep spec") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise MangoError(f"{path}: not valid TOML ({e})") from None
    unknown = sorted(set(raw) - KEYS)
    if unknown:
        raise MangoError(f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(KEYS))}")
    base = path.parent

    def need(key: str, kind: type, default: Any = None) -> Any:
        value = raw.get(key, default)
        if value is None:
            raise MangoError(f"{path}: missing {key!r}")
        if kind is list and not (isinstance(value, list) and value):
            raise MangoError(f"{path}: {key!r} must be a non-empty list")
        if kind in (int, str) and (not isinstance(value, kind) or isinstance(value, bool)):
            raise MangoError(f"{path}: {key!r} must be a {kind.__name__}, got {value!r}")
        if kind is dict and not isinstance(value, dict):
            raise MangoError(f"{path}: [{key}] must be a table")
        return value

    from mango_learn.agents import AGENTS

    algos = need("algos", list)
    for algo in algos:
        if algo not in AGENTS:
            raise MangoError(f"{path}: unknown algorithm {algo!r}; known: {', '.join(AGENTS)}")
    seeds = need("seeds", list)
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise MangoError(f"{path}: 'seeds' must be integers")
    steps, episodes = need("steps", int), need("eval_episodes", int, 50)
    if steps < 1 or episodes < 1:
        raise MangoError(f"{path}: 'steps' and 'eval_episodes' must be ≥ 1")
    goals = need("eval_goals", list, [1, 2, 3, 4, 5])
    if not all(isinstance(g, int) and not isinstance(g, bool) and g >= 1 for g in goals):
        raise MangoError(f"{path}: 'eval_goals' must be goal numbers (1-5)")
    tasks = _tasks(path, raw, base)
    out = base / need("out", str)
    train, sets = need("train", dict, {}), {k: str(v) for k, v in need("set", dict, {}).items()}
    from mango_learn.config import TrainConfig

    allowed = {f.name for f in fields(TrainConfig)} - {"steps", "seed"}
    for key in train:
        if key not in allowed:
            raise MangoError(f"{path}: [train] {key!r} is not a training setting; known: {', '.join(sorted(allowed))}"
                             + (" (steps and seeds are top-level keys)" if key in ("steps", "seed") else ""))
    resources, ray = need("resources", dict, {}), need("ray", dict, {})
    runs = tuple(
        RunSpec(task, dataset, algo, seed, str(out / task / algo / f"seed-{seed}"), steps, episodes, tuple(goals),
                train, sets)
        for task, dataset in tasks
        for algo in algos
        for seed in seeds
    )
    try:
        cpus, gpus = float(resources.get("cpus", 1)), float(resources.get("gpus", 0))
    except (TypeError, ValueError):
        raise MangoError(f"{path}: [resources] cpus and gpus must be numbers") from None
    return SweepSpec(out, runs, cpus, gpus, ray.get("address"))


def _tasks(path: Path, raw: dict, base: Path) -> list[tuple[str, str]]:
    """(task name, dataset location) from ``tasks`` (recipe patterns under ``data_dir``) and/or ``datasets``."""
    from mango_data.recipes import recipes

    found: list[tuple[str, str]] = []
    if "tasks" in raw:
        if "data_dir" not in raw:
            raise MangoError(f"{path}: 'tasks' needs 'data_dir', where the converted datasets are")
        names = list(recipes())
        for pattern in raw["tasks"]:
            matched = [n for n in names if fnmatch.fnmatchcase(n, str(pattern))]
            if not matched:
                raise MangoError(f"{path}: task {pattern!r} matches no recipe (see `mango-data recipes`)")
            found += [(n, str(base / raw["data_dir"] / n)) for n in matched]
    for location in raw.get("datasets", []):
        location = str(location)
        full = location if "://" in location else str(base / location)
        found.append((Path(location.rstrip("/")).name, full))
    if not found:
        raise MangoError(f"{path}: give 'tasks' (with 'data_dir') or 'datasets'")
    names = [n for n, _ in found]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise MangoError(f"{path}: task {duplicates[0]!r} is listed twice")
    return found


def status(run: RunSpec) -> str:
    """finished | partial (has a checkpoint) | new."""
    out = Path(run.out)
    try:
        if json.loads((out / RESULT).read_text()).get("step") == run.steps:
            return "finished"
    except (FileNotFoundError, ValueError):
        pass
    return "partial" if (out / "checkpoint.pt").exists() else "new"


def execute(run: RunSpec, threads: int | None = None) -> dict[str, Any]:
    """Train (or resume) and evaluate one run; returns its summary (never raises a MangoError: it is reported)."""
    import torch

    import mango_learn

    if threads:
        torch.set_num_threads(threads)
    start = time.perf_counter()
    state = status(run)
    summary: dict[str, Any] = {"task": run.task, "algo": run.algo, "seed": run.seed, "out": run.out, "was": state}
    if state == "finished":
        result = json.loads((Path(run.out) / RESULT).read_text())
        return {**summary, "status": "skipped", "overall_success": result["overall_success"], "wall_s": 0.0}
    try:
        if state == "partial":
            mango_learn.fit(run.algo, run.dataset, run.out, steps=run.steps, resume_run=True)
        else:
            out = Path(run.out)
            force = out.exists() and (out / "config.json").exists()  # only ever a run directory of this sweep
            mango_learn.fit(run.algo, run.dataset, run.out, steps=run.steps, seed=run.seed, sets=dict(run.sets),
                            force=force, **run.train)  # fmt: skip
        result = mango_learn.evaluate(run.out, tasks=run.eval_goals, episodes=run.eval_episodes, seed=run.seed,
                                      out=Path(run.out) / RESULT)  # fmt: skip
    except MangoError as e:
        return {**summary, "status": "failed", "error": str(e), "wall_s": round(time.perf_counter() - start, 1)}
    return {**summary, "status": "done", "overall_success": result["overall_success"],
            "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip


def sweep(spec: SweepSpec, executor: str = "ray", report_to: str | Path | None = None,
          log: Callable[[str], None] | None = None) -> tuple[list[dict], str]:  # fmt: skip
    """Run every run of ``spec`` (``executor`` ray or serial); returns the run summaries and the report table."""
    from mango_learn.report import report

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    todo = list(spec.runs)
    summaries: list[dict] = []

    def done(summary: dict) -> None:
        summaries.append(summary)
        what = (f"success {summary['overall_success']:.3f}" if "overall_success" in summary
                else f"FAILED: {summary.get('error')}")  # fmt: skip
        log(f"[{len(summaries)}/{len(todo)}] {summary['task']} {summary['algo']} seed {summary['seed']}: "
            f"{summary['status']}, {what} ({summary['wall_s']:.0f}s)")  # fmt: skip

    if executor == "serial":
        for run in todo:
            done(execute(run))
    elif executor == "ray":
        from mango_data.ray_tasks import run_on_ray

        def failed(run: RunSpec, message: str) -> dict:
            return {"task": run.task, "algo": run.algo, "seed": run.seed, "out": run.out, "status": "failed",
                    "error": message, "wall_s": 0.0}  # fmt: skip

        # each run's torch gets as many threads as it asked CPUs for: oversubscribed threads stall each other
        run_on_ray(execute, todo, done, failed, cpus=spec.cpus, gpus=spec.gpus, address=spec.address,
                   extra_args=(max(1, int(spec.cpus)),))  # fmt: skip
    else:
        raise MangoError(f"--executor {executor!r}: expected ray or serial")
    finished = [s["out"] for s in summaries if s["status"] in ("done", "skipped")]
    table = report(finished, out=report_to or spec.out / "report.md") if finished else ""
    return summaries, table
