"""Curation: new datasets made of whole episodes of existing ones — split, subsample, filter, merge.

Every result is a complete, valid Mango dataset with its own manifest; ``params.derived_from`` records the
operation and each parent's name and ``content_sha256`` (so it is part of the result's own hash). Rows keep their
values; what depends on row numbers is rebuilt:

- ``data/goal_index``: a goal inside the kept episodes is moved to its new row. A goal in a dropped episode (a
  relabeled *random* goal can lie anywhere in the parent) is replaced by a uniformly random row of the result, drawn
  with ``numpy.random.default_rng(seed)`` — the same kind of goal OGBench's random-goal draw gives, so the goal mix
  stays the parent's. ``data/goal``, the agents' goals and the rewards follow from the new goal rows.
- ``data/stage_goal_index`` (manipulation) lies inside its own episode, so it only moves.
- merged datasets keep every goal (each in its own parent's rows, shifted).

Every result is written through ``mango_data.format.writer`` (``write_arrays``), as the converters' datasets are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.reader import Dataset, open_dataset
from mango_data.format.writer import dataset_folder, write_arrays


def episode_rows(episode_ends: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the rows of ``episodes`` in order, their new cumulative episode ends)."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    lengths = (episode_ends - starts)[episodes]
    rows = np.concatenate([np.arange(starts[e], episode_ends[e]) for e in episodes]) if len(episodes) else np.zeros(0)
    return rows.astype(np.int64), np.cumsum(lengths).astype(np.int64)


def chosen_episodes(ds: Dataset, episodes: list[int] | None) -> list[int]:
    """The distinct episodes of ``episodes`` in order (None: all of ``ds``'s); one line for an index out of range or
    an empty choice. What every export's ``--episodes`` goes through."""
    n_all = ds.num_episodes
    chosen = list(range(n_all)) if episodes is None else sorted(set(episodes))
    bad = [e for e in chosen if not 0 <= e < n_all]
    if bad or not chosen:
        raise MangoError(f"--episodes: {ds.root} has episodes 0..{n_all - 1} (got {bad or 'none'})")
    return chosen


def select(ds: Dataset, episodes: np.ndarray, seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The arrays of ``episodes`` (in order) of ``ds``, goal rows remapped (see the module docstring)."""
    ends = ds.episode_ends
    rows, new_ends = episode_rows(ends, episodes)
    n = ds.num_rows
    remap = np.full(n, -1, dtype=np.int64)
    remap[rows] = np.arange(len(rows), dtype=np.int64)
    arrays = {name: ds.episodes_array(name, episodes) for name in ds.array_names if name != fmt.EPISODE_ENDS}
    gi = remap[arrays["data/goal_index"]]
    outside = gi < 0
    gi[outside] = np.random.default_rng(seed).integers(0, len(rows), int(outside.sum()))
    arrays["data/goal_index"] = gi
    if "data/stage_goal_index" in arrays:
        arrays["data/stage_goal_index"] = remap[arrays["data/stage_goal_index"]]
    return arrays, new_ends


def lineage_of(operation: str, parents: list[Dataset], **args) -> dict:
    """What a curated dataset was made by: the operation, its arguments, and each parent's name, content_sha256,
    task (its ``dataset``: OGBench name, split, env) and recipe (hashed with the params)."""
    return {"operation": operation, **args,
            "parents": [{"name": p.manifest["name"], "content_sha256": p.content_sha256,
                         "dataset": p.manifest.get("dataset"), "recipe": p.manifest.get("recipe")}
                        for p in parents]}  # fmt: skip


def subset(ds: Dataset, episodes: np.ndarray, out: Path | str, lineage: dict, seed: int, force: bool) -> dict:
    if len(episodes) == 0:
        raise MangoError(f"{out}: the selection holds no episode; nothing to write")
    arrays, ends = select(ds, np.sort(np.asarray(episodes, dtype=np.int64)), seed)
    return write_arrays(out, arrays, ends, ds.manifest, force=force, derived_from=lineage)


def split(path: str, fractions: list[float], out: str | Path, seed: int = 0, names: list[str] | None = None,
          force: bool = False) -> list[dict]:  # fmt: skip
    """Split the episodes of ``path`` at random (``seed``) into parts of the given ``fractions``, written as
    ``out/<name>`` (default ``part-0``, ``part-1``, …). Every part holds at least one episode."""
    ds = open_dataset(path)
    fractions = [numbers.real(f, "--fractions entry", 0.0, 1.0, lo_open=True) for f in fractions]
    if len(fractions) < 2 or abs(sum(fractions) - 1.0) > 1e-6:
        raise MangoError(f"--fractions {','.join(map(str, fractions))}: give two or more positive fractions "
                         "summing to 1")  # fmt: skip
    names = names or [f"part-{i}" for i in range(len(fractions))]
    if len(names) != len(fractions) or len(set(names)) != len(names):
        raise MangoError(f"--names {','.join(names)}: give one distinct name per fraction")
    for name in names:
        files.component(name, "--names entry")
    e = ds.num_episodes
    if e < len(fractions):
        raise MangoError(f"{path}: {e} episode(s) cannot make {len(fractions)} non-empty parts")
    order = np.random.default_rng(seed).permutation(e)
    cuts = np.rint(np.cumsum(fractions)[:-1] * e).astype(int)
    cuts = np.clip(cuts, np.arange(1, len(fractions)), e - np.arange(len(fractions) - 1, 0, -1))
    parts = np.split(order, cuts)
    out_path = Path(out)
    if "://" in str(out):
        return [subset(ds, part, f"{str(out).rstrip('/')}/{name}",
                       lineage_of("split", [ds], fractions=fractions, seed=seed, part=name), seed + i, force)
                for i, (name, part) in enumerate(zip(names, parts, strict=True))]  # fmt: skip
    with dataset_folder(out_path, force) as staging:  # a part that fails is named under --out, not in staging
        return [subset(ds, part, staging / name,
                       lineage_of("split", [ds], fractions=fractions, seed=seed, part=name), seed + i, False)
                for i, (name, part) in enumerate(zip(names, parts, strict=True))]  # fmt: skip


def subsample(path: str, out: str | Path, episodes: int | None = None, fraction: float | None = None,
              seed: int = 0, force: bool = False) -> dict:  # fmt: skip
    """``episodes`` (or a ``fraction`` of the) episodes of ``path``, chosen at random (``seed``), in their order."""
    ds = open_dataset(path)
    if (episodes is None) == (fraction is None):
        raise MangoError("give exactly one of --episodes N and --fraction F")
    e = ds.num_episodes
    count = episodes if episodes is not None else round((fraction or 0.0) * e)
    if fraction is not None and not 0 < fraction <= 1:
        raise MangoError(f"--fraction {fraction}: must lie in (0, 1]")
    if not 1 <= count <= e:
        raise MangoError(f"{path}: cannot keep {count} of its {e} episodes")
    chosen = np.random.default_rng(seed).choice(e, size=count, replace=False)
    return subset(ds, chosen, out, lineage_of("subsample", [ds], episodes=int(count), seed=seed), seed, force)


def filter_episodes(path: str, out: str | Path, success_only: bool = False, min_length: int | None = None,
                    seed: int = 0, force: bool = False) -> dict:  # fmt: skip
    """The episodes of ``path`` that succeed at some row (``success_only``: needs ``data/success``) and/or have at
    least ``min_length`` rows."""
    ds = open_dataset(path)
    if not success_only and min_length is None:
        raise MangoError("give --success-only and/or --min-length L")
    ends = ds.episode_ends
    keep = np.ones(len(ends), dtype=bool)
    if min_length is not None:
        keep &= np.diff(ends, prepend=0) >= min_length
    if success_only:
        if "data/success" not in ds.array_names:
            raise MangoError(f"{path}: has no data/success (only manipulation datasets record success)")
        success = ds.array("data/success")
        keep &= np.logical_or.reduceat(success, np.concatenate([[0], ends[:-1]]))
    args = {"success_only": success_only, "min_length": min_length}
    return subset(ds, np.flatnonzero(keep), out, lineage_of("filter", [ds], **args), seed, force)


def merge(paths: list[str], out: str | Path, force: bool = False, allow_mixed: bool = False) -> dict:
    """The episodes of every dataset of ``paths``, in order. They must have the same kind, agents (the same
    factorization and layout), reward and array layout, and the same task (``dataset``: name, env; and recipe)
    unless ``allow_mixed``: then the result's task is what the parents share (a name or env they do not share is
    left empty, so ``eval`` asks for ``--env``), its sources are all of theirs, and its lineage records every
    parent's task."""
    if len(paths) < 2:
        raise MangoError("give two or more datasets to merge")
    dss = [open_dataset(p) for p in paths]
    first = dss[0].manifest
    for ds in dss[1:]:
        m = ds.manifest
        for what, a, b in (("kind", first.get("kind"), m.get("kind")), ("agents", first["agents"], m["agents"]),
                           ("factorization", first["params"]["factorization"], m["params"]["factorization"]),
                           ("reward", first["params"]["reward"], m["params"]["reward"]),
                           ("arrays", list(first["arrays"]), list(m["arrays"])),
                           ("array shapes (image size, columns) or dtypes",
                            [(a["shape"][1:], a["dtype"]) for a in first["arrays"].values()],
                            [(a["shape"][1:], a["dtype"]) for a in m["arrays"].values()])):  # fmt: skip
            if a != b:
                raise MangoError(f"{ds.root}: its {what} differ from {dss[0].root}'s; only datasets of the same "
                                 "factorization, layout and reward merge")  # fmt: skip
    base = _merged_description(dss, allow_mixed)
    arrays: dict[str, list[np.ndarray]] = {n: [] for n in dss[0].array_names if n != fmt.EPISODE_ENDS}
    ends, offset = [], 0
    for ds in dss:
        for name in arrays:
            a = ds.array(name)
            arrays[name].append(a + offset if name in ("data/goal_index", "data/stage_goal_index") else a)
        ends.append(ds.episode_ends + offset)
        offset += ds.num_rows
    merged = {name: np.concatenate(parts) for name, parts in arrays.items()}
    return write_arrays(out, merged, np.concatenate(ends), base, force=force, derived_from=lineage_of("merge", dss))


def _merged_description(dss: list[Dataset], allow_mixed: bool) -> dict:
    """The first parent's manifest, with the task the parents share (refusing different tasks unless
    ``allow_mixed``) and every parent's sources."""
    first = dss[0].manifest
    task = [(ds.manifest.get("dataset") or {}, ds.manifest.get("recipe")) for ds in dss]
    for ds, (described, recipe) in zip(dss[1:], task[1:], strict=True):
        if (described, recipe) != task[0] and not allow_mixed:
            theirs, ours = described.get("name") or recipe, task[0][0].get("name") or task[0][1]
            raise MangoError(f"{ds.root}: its task ({theirs}, env {described.get('env')}) differs from "
                             f"{dss[0].root}'s ({ours}, env {task[0][0].get('env')}); pass --allow-mixed to merge "
                             "different tasks (every parent's task is then recorded in the lineage)")  # fmt: skip
    shared = {k: v if all(d.get(k) == v for d, _ in task) else None for k, v in task[0][0].items()}
    sources, seen = [], set()
    for ds in dss:
        for f in ds.manifest.get("source", []):
            if (f.get("name"), f.get("sha256")) not in seen:
                seen.add((f.get("name"), f.get("sha256")))
                sources.append(f)
    recipe = task[0][1] if all(r == task[0][1] for _, r in task) else None
    return {**first, "dataset": shared or first.get("dataset"), "recipe": recipe, "source": sources}

