"""`mango-learn fit`: a run started (or resumed), trained, and evaluated in the simulator along the way.

This is where training meets evaluation: ``mango_learn.train`` runs the loop and calls the evaluator it is handed;
``evaluate_in_simulator`` (``mango_learn.evaluate.run_tasks`` on the live networks) is the one ``fit`` hands it.
Neither ``train`` nor ``evaluate`` imports the other.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mango_data import numbers
from mango_data.errors import MangoError
from mango_learn import checks
from mango_learn.config import TrainConfig
from mango_learn.evaluate import run_tasks
from mango_learn.policy import Policy
from mango_learn.run import get_agent_class
from mango_learn.train import Evaluator, Progress, Run, check_unchanged, describe, resume, start, train


def fit(
    algo: str,
    dataset: str,
    out: str | Path,
    steps: int | None = None,
    resume_run: bool = False,
    force: bool = False,
    sets: dict[str, str] | None = None,
    progress: Progress | None = None,
    announce: Callable[[str], None] | None = None,
    evaluator: Evaluator | None = None,
    **train_settings: Any,
) -> Run:
    """Train ``algo`` on ``dataset`` into the run directory ``out`` (``resume_run``: continue it to ``steps``).

    ``train_settings`` are TrainConfig fields (batch_size, seed, device, precision, log_every, checkpoint_every);
    ``sets`` are ``--set`` style overrides of any agent or sampler field. Every value is checked (type and range) and
    the run directory is locked while it trains. Every ``eval_every`` steps ``evaluator`` scores the networks
    (default: ``evaluate_in_simulator``)."""
    if steps is not None:
        steps = numbers.count(steps, "--steps")
    if sets is not None and not (isinstance(sets, dict) and all(isinstance(k, str) for k in sets)):
        raise MangoError(f"sets: expected a dict of setting names to values, got {type(sets).__name__}")
    if not isinstance(algo, str) or not isinstance(dataset, str | os.PathLike):
        raise MangoError(f"fit: algo and dataset must be strings, got {algo!r} and {dataset!r}")
    if resume_run:
        check_unchanged(out, algo or None, dataset or None, sets or {}, train_settings)
        run = resume(out, steps, algo=algo or None)
    else:
        known = {f.name for f in dataclasses.fields(TrainConfig)} - {"steps"}
        unknown = sorted(set(train_settings) - known)
        if unknown:
            raise MangoError(f"fit: unknown training setting {unknown[0]!r}; known: {', '.join(sorted(known))}")
        defaults = get_agent_class(algo).train_defaults
        tc = TrainConfig(**({"steps": steps} if steps is not None else {}), **{**defaults, **train_settings})
        checks.check_config(tc, "train")
        run = start(algo, str(dataset), out, tc, sets, force=force)
    try:
        if announce is not None:
            announce(describe(run))
        train(run, progress, evaluator or evaluate_in_simulator)
    finally:
        run.release()
    return run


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
