"""Validation (``mango-data validate``): structure, shapes and dtypes, episode bounds, goal indices, derived arrays
and every checksum; ``deep`` hands over to ``mango_data.format.deep``, which also locates what was changed."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params
from mango_data.format import spec as fmt
from mango_data.format.deep import check_deep
from mango_data.format.derived import derived_stats, stats_match
from mango_data.format.manifest import join
from mango_data.format.reader import Dataset, is_image, open_dataset
from mango_data.format.shard_files import check_declared_size, metadata_problems
from mango_data.relabel import RewardSpec, entity_rewards, goal_reward


@dataclass
class ValidationReport:
    path: str
    problems: list[str] = field(default_factory=list)
    arrays_checked: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def validate(path: str, deep: bool = False) -> ValidationReport:
    """Check structure, shapes and dtypes, episode bounds, goal indices, derived arrays and every checksum.

    ``deep`` (``mango_data.format.deep``) also finds what was changed: each array is re-hashed and recomputed from the
    arrays, goal draw and reward spec it derives from, and each problem names the array and its first bad row."""
    root = str(path)
    report = ValidationReport(root)
    try:
        ds = open_dataset(root)
    except MangoError as exc:
        report.problems.append(str(exc))
        return report
    if deep:
        report.arrays_checked += check_deep(ds, report.problems)
    else:
        _check(ds, report)
    try:
        ds.check_unchanged()
    except MangoError as exc:  # what was read may come from two versions: that is the only finding
        report.problems[:] = [str(exc)]
    return report


def _check(ds: Dataset, report: ValidationReport) -> None:
    root = ds.root
    m = ds.manifest
    problems = report.problems
    n = ds.num_rows
    multi = m.get("kind") == "multi-entity"
    try:
        names = fmt.expected_array_names(m)
    except (KeyError, TypeError) as exc:
        problems.append(f"{root}: manifest agents or params are unusable: {exc}")
        return
    if list(m["arrays"]) != names:
        problems.append(f"{root}: manifest arrays {list(m['arrays'])} differ from the format's {names}")
        return

    offset = 0
    for shard in ds.shards:
        if shard.row_offset != offset:
            problems.append(f"{shard.path}: row_offset {shard.row_offset}, expected {offset}")
        offset += shard.rows
    if offset != n:
        problems.append(f"{root}: shards hold {offset} rows, manifest says {n}")

    unreadable = []
    for shard in ds.shards:
        try:
            ds.group(shard)
        except MangoError as exc:
            unreadable.append(str(exc))
    if unreadable:
        problems.extend(unreadable)
        return
    for shard in ds.shards:
        problems.extend(metadata_problems(ds.root, shard))

    logical = {name: hashlib.sha256() for name in names}
    full: dict[str, np.ndarray] = {}
    keep = {"data/state", "data/action", "data/valid", "data/goal_index", "data/goal", "data/reward", fmt.EPISODE_ENDS,
            "data/success", "data/stage_goal_index"}  # fmt: skip
    for name in names:
        parts = []
        for shard in ds.shards:
            where = f"{join(root, shard.path)}/{name}"
            entry = shard.arrays.get(name)
            if entry is None:
                problems.append(f"{where}: missing from the manifest's shard entry")
                continue
            try:
                z = ds.group(shard)[name]
                check_declared_size(z, shard, name, where)
                data = z[...]
            except KeyError:
                problems.append(f"{where}: array missing")
                continue
            except MangoError as exc:
                problems.append(str(exc))
                continue
            except Exception as exc:  # a corrupt chunk surfaces as whatever the codec raises
                problems.append(f"{where}: cannot be decoded ({type(exc).__name__}: {exc})")
                continue
            report.arrays_checked += 1
            if list(data.shape) != entry["shape"] or data.dtype.name != entry["dtype"]:
                problems.append(
                    f"{where}: shape {list(data.shape)} {data.dtype.name}, manifest says {entry['shape']} "
                    f"{entry['dtype']}"
                )
                continue
            digest = hashlib.sha256(np.ascontiguousarray(data).data).hexdigest()
            if digest != entry["sha256"]:
                problems.append(f"{where}: checksum mismatch (sha256 {digest[:12]}…, manifest {entry['sha256'][:12]}…)")
            if name == fmt.EPISODE_ENDS:
                if (
                    len(data) != shard.episodes
                    or len(data) == 0
                    or data[-1] != shard.rows
                    or np.any(np.diff(data) <= 0)
                    or data[0] <= 0
                ):
                    problems.append(
                        f"{where}: episode ends {data[:3]}… do not cut {shard.rows} rows into "
                        f"{shard.episodes} increasing episodes"
                    )
                data = data + shard.row_offset
            elif data.shape[0] != shard.rows:
                problems.append(f"{where}: {data.shape[0]} rows, shard has {shard.rows}")
            logical[name].update(np.ascontiguousarray(data).data)
            if not is_image(name):  # images are only hashed, never held whole
                parts.append(data)
        if name in keep and len(parts) == len(ds.shards):
            full[name] = np.concatenate(parts)
        if name.startswith("data/agents/") and not is_image(name) and len(parts) == len(ds.shards) and not problems:
            _check_agent_array(root, name, np.concatenate(parts), ds, full, problems)

    if problems:
        return
    arrays_meta = {}
    for name in names:
        entry = m["arrays"][name]
        if logical[name].hexdigest() != entry.get("sha256"):
            problems.append(f"{root}: logical array {name} does not match its manifest checksum")
        arrays_meta[name] = entry
    if problems:
        return

    ends = full[fmt.EPISODE_ENDS]
    valid = full["data/valid"]
    expected_valid = np.ones(n, dtype=bool)
    expected_valid[ends - 1] = False
    if not np.array_equal(valid, expected_valid):
        problems.append(f"{root}: data/valid is not false exactly on each episode's last row")
    gi = full["data/goal_index"]
    if gi.min() < 0 or gi.max() >= n:
        problems.append(f"{root}: data/goal_index outside 0..{n - 1}")
        return
    if not np.array_equal(full["data/goal"], full["data/state"][gi]):
        problems.append(f"{root}: data/goal is not data/state[goal_index]")
    params = m["params"]
    try:
        spec = RewardSpec(**{**params["reward"], "columns": tuple(params["reward"]["columns"])})
        if multi:
            reward = entity_rewards(full["data/state"], gi, spec, m["agents"])
            _check_entity_layout(root, m, full, ends, problems)
        else:
            reward = goal_reward(np.arange(n), gi, spec, full["data/state"])
            fact = factorization_from_params(params, root)
            layout = fact.layout_for_width(full["data/state"].shape[1], root)
            expected_agents = [a.to_json() for a in fact.agent_columns(layout)]
            if expected_agents != m["agents"]:
                problems.append(f"{root}: manifest agents differ from factorization {fact.name!r}")
        if not np.array_equal(reward, full["data/reward"]):
            problems.append(f"{root}: data/reward does not match the {spec.kind} reward of goal_index")
    except (KeyError, TypeError, ValueError, MangoError) as exc:
        problems.append(f"{root}: manifest params are unusable: {exc}")
        return
    if fmt.manifest_content_sha256(m) != ds.content_sha256:
        problems.append(f"{root}: content_sha256 does not match the arrays and params")
    stats = derived_stats(full["data/state"], full["data/action"], gi, full["data/reward"], ds.agents)
    if not stats_match(stats, m.get("stats")):
        problems.append(f"{root}: stats in the manifest do not match the arrays")



def _check_entity_layout(root: str, m: dict, full: dict, ends: np.ndarray, problems: list[str]) -> None:
    """Multi-entity: the agents' columns tile data/state and data/action in order; stage goals stay in their
    episode, in order."""
    d, a = full["data/state"].shape[1], full["data/action"].shape[1]
    obs = [c for agent in m["agents"] for c in agent["obs_columns"]]
    act = [c for agent in m["agents"] for c in agent["action_columns"]]
    if obs != list(range(d)) or act != list(range(a)):
        problems.append(f"{root}: the agents' columns do not tile data/state ({d}) and data/action ({a}) in order")
    stages = full.get("data/stage_goal_index")
    if stages is not None:
        starts = np.repeat(np.concatenate([[0], ends[:-1]]), np.diff(ends, prepend=0))
        last = np.repeat(ends - 1, np.diff(ends, prepend=0))
        inside = (stages >= starts[:, None]) & (stages <= last[:, None])
        if not inside.all() or np.any(np.diff(stages, axis=1) < 0):
            problems.append(f"{root}: data/stage_goal_index leaves its episode or goes backwards")


def _check_agent_array(root: str, name: str, data: np.ndarray, ds: Dataset, full: dict, problems: list[str]) -> None:
    k = int(name.split("/")[2])
    agent = ds.agents[k]
    kind = name.rsplit("/", 1)[1]
    source, cols = {
        "obs": ("data/state", agent.obs_columns),
        "action": ("data/action", agent.action_columns),
        "goal": ("data/goal", agent.obs_columns),
    }[kind]
    if source not in full:
        return
    if max(cols, default=-1) >= full[source].shape[1]:
        problems.append(f"{root}: agent {agent.name}'s columns go past {source}'s {full[source].shape[1]}")
    elif not np.array_equal(data, full[source][:, list(cols)]):
        problems.append(f"{root}: {name} is not {source}[:, {agent.name}'s columns]")
