"""Many recipes at once: `mango-data convert --recipe 'antmaze-*' --out DIR [--executor ray]`.

Each recipe the pattern matches becomes ``DIR/<recipe>``, converted with the recipe's own settings (its
factorization, discount, image size and goal stages; OGBench's goal sampling and the sparse goal reward), exactly as
``mango-data convert --recipe NAME --out DIR/NAME`` would. With ``executor="ray"`` each conversion is one Ray task
(a local ``ray.init()`` or an existing cluster's address) asking for ``cpus`` CPUs; ``serial`` converts them one after
another. A recipe that fails (its source file missing, say) is reported in one line and the others go on; recipes
already converted are left alone unless ``force`` (a finished dataset at the output is recognised by its manifest).
"""

from __future__ import annotations

import fnmatch
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mango_data.errors import MangoError


@dataclass(frozen=True)
class RecipeJob:
    recipe: str
    out: str
    source_dir: str | None = None
    split: str = "train"
    seed: int = 0
    shard_rows: int = 1_000_000
    workers: int | None = None
    force: bool = False
    resume: bool = False


def match_recipes(pattern: str) -> list[str]:
    from mango_data.recipes import recipes

    names = [n for n in recipes() if fnmatch.fnmatchcase(n, pattern)]
    if not names:
        raise MangoError(f"--recipe {pattern!r} matches no recipe; `mango-data recipes` lists the 47")
    return names


def convert_recipe(job: RecipeJob) -> dict[str, Any]:
    """One recipe with its own settings; returns the manifest."""
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.recipes import find_source, get_recipe
    from mango_data.relabel import GoalSampling, GoalStages

    rec = get_recipe(job.recipe)
    source = find_source(rec, job.source_dir, job.split)
    goals = GoalSampling(discount=rec.discount)
    if rec.kind == "manipulation":
        from mango_data.convert.entities import EntityOptions, convert_entities

        options = EntityOptions(image_size=rec.image_size, seed=job.seed, goals=goals,
                                goal_stages=GoalStages.parse(rec.goal_stages) if rec.goal_stages else None,
                                shard_rows=job.shard_rows, workers=job.workers, force=job.force,
                                resume=job.resume)  # fmt: skip
        return convert_entities([source], job.out, options, recipe=rec)
    options = ConvertOptions(factorization=rec.factorization, seed=job.seed, goals=goals, shard_rows=job.shard_rows,
                             workers=job.workers, force=job.force, resume=job.resume)  # fmt: skip
    return convert(source, job.out, options, recipe=rec)


def run_job(job: RecipeJob) -> dict[str, Any]:
    """``convert_recipe`` with its outcome as data: done / exists / failed (never raises a MangoError)."""
    start = time.perf_counter()
    out = Path(job.out)
    if (out / "manifest.json").exists() and not (job.force or job.resume):
        return {"recipe": job.recipe, "out": job.out, "status": "exists", "wall_s": 0.0}
    try:
        manifest = convert_recipe(job)
    except MangoError as e:
        return {**_failed(job, str(e)), "wall_s": round(time.perf_counter() - start, 1)}
    return {"recipe": job.recipe, "out": job.out, "status": "done", "rows": manifest["rows"],
            "content_sha256": manifest["content_sha256"], "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip


def _failed(job: RecipeJob, message: str) -> dict[str, Any]:
    return {"recipe": job.recipe, "out": job.out, "status": "failed", "error": message, "wall_s": 0.0}


def convert_many(jobs: list[RecipeJob], executor: str = "serial", address: str | None = None, cpus: float = 1.0,
                 log: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Run every job; returns their outcomes in the order given."""
    outcomes: dict[str, dict] = {}

    def done(outcome: dict) -> None:
        outcomes[outcome["recipe"]] = outcome
        if log is not None:
            log(outcome)

    if executor == "serial":
        for job in jobs:
            done(run_job(job))
    elif executor == "ray":
        from mango_data.ray_tasks import run_on_ray

        run_on_ray(run_job, jobs, done, _failed, cpus=cpus, address=address)
    else:
        raise MangoError(f"--executor {executor!r}: expected serial or ray")
    return [outcomes[job.recipe] for job in jobs]


def convert_pattern(pattern: str, out: str | Path, source_dir: str | Path | None = None, split: str = "train",
                    seed: int = 0, shard_rows: int = 1_000_000, workers: int | None = None, force: bool = False,
                    resume: bool = False, executor: str = "serial", address: str | None = None,
                    log: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Every recipe ``pattern`` matches, each into ``out/<recipe>``; returns their outcomes in recipe order."""
    jobs = [RecipeJob(name, f"{str(out).rstrip('/')}/{name}", source_dir, split, seed, shard_rows, workers, force,
                      resume) for name in match_recipes(pattern)]  # fmt: skip
    return convert_many(jobs, executor, address, log=log)
