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
``mango_learn.training.loop``); any other run starts afresh. One run failing (a bad dataset, say) does not stop the
others: its one-line error is reported and the sweep exits non-zero at the end.
"""

from __future__ import annotations

import fnmatch
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_learn import ranges
from mango_learn.config import get_agent_class
from mango_learn.run_files import CHECKPOINT, CONFIG, RESULT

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
    """Parse and check a sweep spec; relative paths in it are relative to the spec file. Every key is type- and
    range-checked (a one-line MangoError naming the file and the key): a string where a list belongs, a duplicate
    seed or algorithm (two runs in one directory), a [train] or [set] value a run would refuse."""
    path = files.local_path(path, "SPEC")
    if not files.exists(path):
        raise MangoError(f"{path}: no such sweep spec")
    raw = files.read_toml(path, "sweep spec")
    where = str(path)
    unknown = sorted(set(raw) - KEYS)
    if unknown:
        raise MangoError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(KEYS))}")
    base = path.parent

    from mango_learn.agents import AGENTS
    from mango_learn.config import TrainConfig

    algos = _names(where, raw, "algos", "an algorithm")
    for algo in algos:
        if algo not in AGENTS:
            raise MangoError(f"{where}: unknown algorithm {algo!r}; known: {', '.join(AGENTS)}")
    seeds = [numbers.seed(x, f"{where}: seeds") for x in _list(where, raw, "seeds")]
    _distinct(where, "seeds", seeds, "seed")
    if "steps" not in raw:
        raise MangoError(f"{where}: missing 'steps'")
    steps = numbers.count(raw["steps"], f"{where}: 'steps'")
    episodes = numbers.count(raw.get("eval_episodes", 50), f"{where}: 'eval_episodes'")
    goals = [numbers.integer(g, f"{where}: 'eval_goals' (goal numbers)", 1, 1 << 20)
             for g in _list(where, raw, "eval_goals", [1, 2, 3, 4, 5])]  # fmt: skip
    _distinct(where, "eval_goals", goals, "goal")
    tasks = _tasks(path, raw, base)
    if "out" not in raw:
        raise MangoError(f"{where}: missing 'out'")
    out = base / files.local_path(_text(where, raw["out"], "'out'"), f"{where}: 'out'")

    train_types = ranges.hints(TrainConfig)
    allowed = set(train_types) - {"steps", "seed"}
    train = {}
    for key, value in _table(where, raw, "train").items():
        if key not in allowed:
            raise MangoError(f"{where}: [train] {key!r} is not a training setting; known: {', '.join(sorted(allowed))}"
                             + (" (steps and seeds are top-level keys)" if key in ("steps", "seed") else ""))
        train[key] = ranges.check_value(f"{where}: [train] {key}", value, train_types[key])
    sets = {k: _set_text(where, k, v) for k, v in _table(where, raw, "set").items()}
    _check_sets(where, algos, sets)
    resources = _table(where, raw, "resources")
    extra = sorted(set(resources) - {"cpus", "gpus"})
    if extra:
        raise MangoError(f"{where}: [resources] {extra[0]!r} is not a resource; known: cpus, gpus")
    cpus = numbers.real(resources.get("cpus", 1), f"{where}: [resources] cpus", 0.0, lo_open=True)
    gpus = numbers.real(resources.get("gpus", 0), f"{where}: [resources] gpus", 0.0)
    ray = _table(where, raw, "ray")
    extra = sorted(set(ray) - {"address"})
    if extra:
        raise MangoError(f"{where}: [ray] {extra[0]!r} is not a Ray setting; known: address")
    address = _text(where, ray["address"], "[ray] address") if "address" in ray else None
    runs = tuple(
        RunSpec(task, dataset, algo, seed, str(out / task / algo / f"seed-{seed}"), steps, episodes, tuple(goals),
                train, sets)
        for task, dataset in tasks
        for algo in algos
        for seed in seeds
    )
    return SweepSpec(out, runs, cpus, gpus, address)


def _text(where: str, value: object, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise MangoError(f"{where}: {what} must be a non-empty string, got {value!r}")
    return value


def _list(where: str, raw: dict, key: str, default: list | None = None) -> list:
    value = raw.get(key, default)
    if value is None:
        raise MangoError(f"{where}: missing {key!r}")
    if not isinstance(value, list) or not value:
        kind = "a string" if isinstance(value, str) else repr(value)
        raise MangoError(f"{where}: {key!r} must be a non-empty list, got {kind} (write {key} = [...])")
    return value


def _names(where: str, raw: dict, key: str, what: str) -> list[str]:
    values = _list(where, raw, key)
    for v in values:
        _text(where, v, f"{key!r}: {what}")
    _distinct(where, key, values, what.split()[-1])
    return values


def _distinct(where: str, key: str, values: list, what: str) -> None:
    seen = set()
    for v in values:
        if v in seen:
            raise MangoError(f"{where}: {key!r} lists {what} {v!r} twice (its runs would share a directory)")
        seen.add(v)


def _table(where: str, raw: dict, key: str) -> dict:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise MangoError(f"{where}: [{key}] must be a table, got {value!r}")
    return value


def _set_text(where: str, key: str, value: object) -> str:
    """A [set] value as the text ``--set key=value`` would give (TOML lists of integers as ``512,512``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list) and value and all(isinstance(x, int) and not isinstance(x, bool) for x in value):
        return ",".join(map(str, value))
    raise MangoError(f"{where}: [set] {key}: expected a string, a number, true/false or a list of integers, "
                     f"got {value!r}")  # fmt: skip


def _check_sets(where: str, algos: list[str], sets: dict[str, str]) -> None:
    """Every [set] value as each algorithm's run would parse it (before any run starts)."""
    from mango_learn.config import TrainConfig, build_config

    for algo in algos:
        try:
            build_config(algo, get_agent_class(algo), {}, sets, TrainConfig())
        except MangoError as exc:
            raise MangoError(f"{where}: [set] for {algo}: {exc}") from None


def _tasks(path: Path, raw: dict, base: Path) -> list[tuple[str, str]]:
    """(task name, dataset location) from ``tasks`` (recipe patterns under ``data_dir``) and/or ``datasets``; each
    task name is one directory of the sweep, so it must be a single path component."""
    from mango_data.recipes import recipes

    where = str(path)
    found: list[tuple[str, str]] = []
    if "tasks" in raw:
        if "data_dir" not in raw:
            raise MangoError(f"{where}: 'tasks' needs 'data_dir', where the converted datasets are")
        data_dir = _text(where, raw["data_dir"], "'data_dir'")
        names = list(recipes())
        for pattern in _names(where, raw, "tasks", "a task pattern"):
            matched = [n for n in names if fnmatch.fnmatchcase(n, pattern)]
            if not matched:
                raise MangoError(f"{where}: task {pattern!r} matches no recipe (see `mango-data recipes`)")
            for n in matched:
                location = f"{data_dir.rstrip('/')}/{n}" if files.is_url(data_dir) else str(base / data_dir / n)
                found.append((files.component(n, "task", where), location))
    if "datasets" in raw:
        for location in _names(where, raw, "datasets", "a dataset"):
            full = location if files.is_url(location) else str(base / location)
            name = location.rstrip("/").rsplit("/", 1)[-1]
            found.append((files.component(name, "dataset name (the task's directory)", where), full))
    if not found:
        raise MangoError(f"{where}: give 'tasks' (with 'data_dir') or 'datasets'")
    names = [n for n, _ in found]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise MangoError(f"{where}: task {duplicates[0]!r} is listed twice")
    return found


def status(run: RunSpec) -> str:
    """finished | partial (has a checkpoint) | new."""
    out = Path(run.out)
    result = _result(out)
    if result is not None and result.get("step") == run.steps:
        return "finished"
    return "partial" if files.exists(out / CHECKPOINT) else "new"


def _result(out: Path) -> dict | None:
    """The run's RESULT.json, or None when it is missing or unreadable (the run is then trained again)."""
    try:
        result = files.read_json(out / RESULT, "sweep result", limit=64 << 20)
    except MangoError:
        return None
    return result if isinstance(result, dict) else None


def execute(run: RunSpec, threads: int | None = None) -> dict[str, Any]:
    """Train (or resume) and evaluate one run; returns its summary (never raises a MangoError: it is reported)."""
    import torch

    from mango_learn.evaluation.multi_goal import evaluate
    from mango_learn.training.fitting import fit

    if threads:
        torch.set_num_threads(threads)
    train = {"threads": threads, **run.train} if threads else dict(run.train)  # a spec's own threads win
    start = time.perf_counter()
    state = status(run)
    summary: dict[str, Any] = {"task": run.task, "algo": run.algo, "seed": run.seed, "out": run.out, "was": state}
    if state == "finished":
        result = _result(Path(run.out)) or {}
        return {**summary, "status": "skipped", "overall_success": result.get("overall_success", float("nan")),
                "wall_s": 0.0}  # fmt: skip
    try:
        _check_evaluable(run)  # before training: a run whose score can never be measured is not trained
        if state == "partial":
            fit(run.algo, run.dataset, run.out, steps=run.steps, resume_run=True)
        else:
            out = Path(run.out)
            force = files.exists(out / CONFIG)  # a run of this sweep (`fit` refuses anything that is not a run)
            fit(run.algo, run.dataset, run.out, steps=run.steps, seed=run.seed, sets=dict(run.sets), force=force,
                **train)  # fmt: skip
        result = evaluate(run.out, tasks=run.eval_goals, episodes=run.eval_episodes, seed=run.seed,
                          out=Path(run.out) / RESULT, threads=threads or 0)  # fmt: skip
    except MangoError as e:
        return {**summary, "status": "failed", "error": str(e), "wall_s": round(time.perf_counter() - start, 1)}
    return {**summary, "status": "done", "overall_success": result["overall_success"],
            "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip


def _check_evaluable(run: RunSpec) -> None:
    """A MangoError unless ``run``'s dataset names a simulator that ``evaluate`` can make."""
    import mango_data
    from mango_learn.evaluation.env_pool import make_env

    env_id = (mango_data.open(run.dataset).manifest.get("dataset") or {}).get("env")
    if not env_id:
        raise MangoError(f"{run.dataset}: names no simulator, so runs on it cannot be evaluated; convert it with "
                         "--env (e.g. antmaze-medium-v0)")  # fmt: skip
    make_env(env_id).close()


def finished_runs(out: Path) -> list[str]:
    """Every run directory under ``out`` with a sweep result (from this spec or an earlier one into ``out``)."""
    found = []
    for directory, _, names in os.walk(out, followlinks=False):
        if RESULT in names and _result(Path(directory)) is not None:
            found.append(directory)
    return sorted(found)


def sweep(spec: SweepSpec, executor: str = "ray", report_to: str | Path | None = None,
          log: Callable[[str], None] | None = None) -> tuple[list[dict], str]:  # fmt: skip
    """Run every run of ``spec`` (``executor`` ray or serial); returns the run summaries and the report table."""
    from mango_learn.report import report

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    todo = list(spec.runs)
    summaries: list[dict] = []

    def done(summary: dict) -> None:
        summaries.append(summary)
        what = (f"{summary['status']}, success {summary['overall_success']:.3f}" if "overall_success" in summary
                else f"{summary['status']}: {summary.get('error')}")  # fmt: skip
        log(f"[{len(summaries)}/{len(todo)}] {summary['task']} {summary['algo']} seed {summary['seed']}: {what} "
            f"({summary['wall_s']:.0f}s)")  # fmt: skip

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
    ours = [s["out"] for s in summaries if s["status"] in ("done", "skipped")]
    finished = sorted(set(ours) | set(finished_runs(Path(spec.out))))  # report.md covers every run in the directory
    table = report(finished, out=report_to or Path(spec.out) / "report.md") if finished else ""
    return summaries, table
