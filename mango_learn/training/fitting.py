"""`mango-learn fit` and ``mango_learn.fit``: a run started (or resumed), trained, and evaluated in the simulator along
the way.

This is where training meets evaluation: ``mango_learn.training.loop`` runs the loop and calls the evaluator it is
handed; ``evaluate_in_simulator`` (``mango_learn.evaluation.multi_goal.run_tasks`` on the live networks) is the one
``fit`` hands it. Neither the loop nor the evaluation imports the other.

``fit`` is a Python function first: its settings are typed keyword arguments checked here, once, against the config
fields' declared ranges (``mango_learn.ranges``), and its errors name its arguments (``resume=True``, ``out``). The
command line calls it with ``words="cli"``: the code below is handed those terms (``run_files.Terms``) and words
its errors with the command's flags (``--resume``, ``--out``) instead, so no message is rewritten on its way up.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_learn import ranges
from mango_learn.config import TrainConfig, get_agent_class, open_dataset, parse_value, saved_config
from mango_learn.evaluation.multi_goal import run_tasks
from mango_learn.evaluation.policy import Policy
from mango_learn.run_files import CLI_TERMS, CONFIG, PYTHON_TERMS, read_config, run_dir
from mango_learn.sampler import SamplerConfig
from mango_learn.training.loop import Evaluator, Progress, Run, describe, start, train
from mango_learn.training.loop import resume as resume_run_at

Words = Literal["python", "cli"]


def fit(
    algo: str,
    dataset: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    *,
    steps: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    hidden: Sequence[int] | None = None,
    seed: int | None = None,
    device: Literal["auto", "cpu", "cuda"] | None = None,
    precision: Literal["fp32", "bf16"] | None = None,
    discount: float | None = None,
    goals: Literal["relabel", "stored"] | None = None,
    log_every: int | None = None,
    checkpoint_every: int | None = None,
    eval_every: int | None = None,
    eval_episodes: int | None = None,
    eval_env: str | None = None,
    compile: bool | str | None = None,
    resume: bool = False,
    force: bool = False,
    sets: Mapping[str, Any] | None = None,
    progress: Progress | None = None,
    announce: Callable[[str], None] | None = None,
    evaluator: Evaluator | None = None,
    words: Words = "python",
    resume_run: bool = False,
    **settings: Any,
) -> Run:
    """Train ``algo`` on ``dataset`` into the run directory ``out`` and return the finished ``Run``.

    Args:
        algo: gcmbc, icrl, ihiql, hiql-ctde, gcomiga, gcomar, igcivl or gcivl-ctde.
        dataset: a Mango dataset's path or URL (not needed with ``resume``).
        out: the run directory (local); it must not exist, be empty, or (``force``) hold a run to replace.
        steps: gradient steps in all (default 1,000,000; with ``resume``, the new total).
        batch_size, seed, device ("auto" | "cpu" | "cuda"), precision ("fp32" | "bf16"), log_every,
            checkpoint_every, eval_every, eval_episodes, eval_env, compile: the training loop's settings
            (``TrainConfig``; ``eval_every > 0`` evaluates in the simulator every that many steps).
        lr, hidden (MLP widths, e.g. ``(512, 512)``), discount (the agent's and the goal sampler's), goals
            ("relabel" | "stored"): the most used agent and sampler settings.
        **settings: any other field of the algorithm's config (e.g. ``expectile=0.9``), of ``SamplerConfig``
            (``value_p_cur=0.3``, ``subgoal_steps=10``) or of ``TrainConfig``, by name, as a typed value.
        resume: continue the run at ``out`` to ``steps`` with its own config; any other setting given must equal
            the run's (so the original call may be repeated), and one that differs is refused, named.
        force: replace the run at ``out`` (only a mango-learn run is ever replaced).
        sets: ``--set`` style overrides, ``"key"`` or ``"section.key"`` to a text parsed as ``--set`` parses it
            (``{"hidden": "32,32"}``) or a value; their errors are worded as ``--set``'s.
        progress: called as ``progress(step, total, metrics)`` every 10 steps; announce: called once with what is
            about to be trained; evaluator: scores the networks every ``eval_every`` steps (default:
            ``evaluate_in_simulator``).
        words: the vocabulary of error messages: "python" (argument names) or "cli" (the command's flags).
        resume_run: the former name of ``resume``.

    A setting left ``None`` keeps its default, after the algorithm's own defaults and OGBench's per-dataset
    overrides. Every value is checked (type and range; ``mango_learn.ranges``) before anything is written, and a
    bad one is a ``MangoError`` naming the argument. The run directory is locked while it trains."""
    terms = CLI_TERMS if _vocabulary(words) == "cli" else PYTHON_TERMS
    cli = terms.cli
    given = dict(batch_size=batch_size, lr=lr, hidden=hidden, seed=seed, device=device, precision=precision,
                 discount=discount, goals=goals, log_every=log_every, checkpoint_every=checkpoint_every,
                 eval_every=eval_every, eval_episodes=eval_episodes, eval_env=eval_env, compile=compile)  # fmt: skip
    given = {k: v for k, v in {**given, **settings}.items() if v is not None}
    if not isinstance(algo, str):
        raise MangoError(f"fit: algo must be a string, got {algo!r}")
    if dataset is not None and not isinstance(dataset, str | os.PathLike):
        raise MangoError(f"fit: dataset must be a path or URL, got {dataset!r}")
    if out is None:
        raise MangoError("fit: give out, the run directory")
    out = run_dir(out, terms.name("out"))
    if steps is not None:
        steps = numbers.count(steps, terms.name("steps"))
    sets = _check_sets(sets)
    agent_cls = get_agent_class(algo)
    train_values, overrides = _typed(algo, agent_cls, given, sets)
    if resume or resume_run:
        _refuse_changes(out, algo, dataset, train_values, {**sets, **overrides}, cli)
        run = resume_run_at(out, steps, algo=algo, terms=terms)
    else:
        if not dataset:
            raise MangoError("give the DATASET to train on (or --resume an existing run)" if cli else
                             "fit: give the dataset to train on (or resume=True to continue the run at out)")
        # every value is checked: steps above, the rest by _typed, the algorithm's own defaults are in range
        tc = TrainConfig(**({"steps": steps} if steps is not None else {}),
                         **{**agent_cls.train_defaults, **train_values})  # fmt: skip
        run = start(algo, os.fspath(dataset), out, tc, {**sets, **overrides}, force=force, terms=terms)
    try:
        if announce is not None:
            announce(describe(run))
        train(run, progress, evaluator or evaluate_in_simulator)
    finally:
        run.release()
    return run


def _vocabulary(words: object) -> str:
    if words not in ("python", "cli"):
        raise MangoError(f"fit: words must be 'python' or 'cli', got {words!r}")
    return str(words)


def _check_sets(sets: object) -> dict[str, Any]:
    if sets is None:
        return {}
    if not (isinstance(sets, Mapping) and all(isinstance(k, str) for k in sets)):
        raise MangoError(f"sets: expected a dict of setting names to values, got {type(sets).__name__}")
    return dict(sets)


def _sections(agent_cls: type) -> dict[str, dict[str, Any]]:
    """Each config section's fields and their annotations (ranges included)."""
    return {"agent": ranges.hints(agent_cls.Config), "sampler": ranges.hints(SamplerConfig),
            "train": ranges.hints(TrainConfig)}  # fmt: skip


def _typed(algo: str, agent_cls: type, given: dict[str, Any], sets: dict[str, Any]) -> tuple[dict, dict]:
    """The typed settings, checked: (TrainConfig fields, agent and sampler fields as ``section.name`` → value;
    ``discount`` stays unqualified: it sets the agent's and the sampler's)."""
    sections = _sections(agent_cls)
    in_sets = {key.rpartition(".")[2] for key in sets}
    train_values: dict[str, Any] = {}
    overrides: dict[str, Any] = {}
    for name, value in given.items():
        owners = [s for s, fields in sections.items() if name in fields]
        if not owners or name == "steps":
            known = sorted({f for fields in sections.values() for f in fields} - {"steps"})
            raise MangoError(f"fit: unknown setting {name!r} for {algo}; known: {', '.join(known)}")
        if name in in_sets:
            raise MangoError(f"fit: {name} is given twice, as {name}= and in sets")
        checked = ranges.check_value(name, value, sections[owners[0]][name])
        if owners == ["train"]:
            train_values[name] = checked
        else:
            overrides[name if len(owners) > 1 else f"{owners[0]}.{name}"] = checked
    return train_values, overrides


def _refuse_changes(out: Path, algo: str, dataset: object, train_values: dict, overrides: dict, cli: bool) -> None:
    """With ``resume``: every setting given must equal the run's own; the ones that differ are refused, named."""
    if not files.exists(out / CONFIG) or not (train_values or overrides or dataset):
        return  # nothing to compare (resume reports a missing run itself)
    saved_algo, cfg, record = saved_config(out, read_config(out))
    if saved_algo != algo:
        return  # resume refuses it, naming both
    sections = _sections(get_agent_class(algo))
    objects = {"agent": cfg.agent, "sampler": cfg.sampler, "train": cfg.train}
    differ = []
    wanted = {f"train.{k}": v for k, v in train_values.items()}
    for key, value in overrides.items():
        section, _, name = key.rpartition(".")
        owners = [section] if section else [s for s, fields in sections.items() if name in fields]
        if not owners:
            raise MangoError(f"--set {key}: unknown setting for {algo}")
        wanted.update({f"{s}.{name}": value for s in owners})
    for key, value in wanted.items():
        section, _, name = key.partition(".")
        if section not in sections or name not in sections[section]:
            raise MangoError(f"--set {key}: unknown setting for {algo}")
        hint = sections[section][name]
        value = parse_value(key, value, hint) if isinstance(value, str) else ranges.check_value(key, value, hint)
        if getattr(objects[section], name) != value:
            differ.append(f"{name} (the run has {getattr(objects[section], name)!r}, given {value!r})")
    if dataset and open_dataset(os.fspath(dataset)).content_sha256 != record["content_sha256"]:
        differ.append(f"dataset ({dataset} is not the dataset the run was trained on, {record['path']})")
    if differ:
        resume, steps = ("--resume", "--steps") if cli else ("resume=True", "steps")
        raise MangoError(f"{out}: {resume} continues the run with its own config, and these differ from it: "
                         f"{'; '.join(differ)}; only {steps} may change")  # fmt: skip


def evaluate_in_simulator(run: Run) -> dict[str, float]:
    """Success rates of the current networks on the env's tasks (``eval_episodes`` each); training state is not
    touched (the policy is deterministic, the simulator's randomness is its own)."""
    tc = run.config.train
    env_id = tc.eval_env or run.dataset.get("env")
    if not env_id:
        raise MangoError(f"{run.dataset['name']}: names no simulator; set train.eval_env to evaluate during fit")
    policy = Policy(run.agent, run.sampler.layout, {"algo": run.config.algo, "dataset": run.dataset})
    try:
        results = run_tasks(policy, env_id, episodes=tc.eval_episodes, seed=run.step)
    finally:
        run.agent.train()
    scores = {f"eval/task_{r.task_id}": r.success for r in results}
    scores["eval/overall_success"] = sum(r.success for r in results) / len(results)
    return scores
