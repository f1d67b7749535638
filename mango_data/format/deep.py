"""Deep validation (``mango-data validate --deep``): not only that a dataset was changed, but which array and row.

Every stored array of every shard is decoded (a chunk that does not decode is located) and re-hashed against the
manifest, and every array derived from others is recomputed from them:

- ``data/goal`` is ``data/state[goal_index]``; ``data/agents/<k>/obs | action | goal`` are agent k's columns of
  ``data/state | data/action | data/goal``; the agents' columns are the factorization's (joint control) or tile the
  state and the action in order (multi-entity);
- ``data/goal_index`` lies in the dataset and is the recorded draw (``params.seed``, ``params.goals``; not checked for
  curated datasets, whose goals were remapped or redrawn);
- ``data/reward`` is ``params.reward``'s reward of each row for its goal (one per agent in multi-entity datasets);
- ``meta/episode_ends`` cuts each shard into increasing episodes that add up to the manifest's counts, and
  ``data/valid`` is false exactly on each episode's last row; ``data/stage_goal_index`` follows from the episodes and
  ``data/success``; the manifest's stats are those of the arrays.

A disagreement is laid on the array whose checksum no longer matches the manifest (the one that was edited), or on
the derived array when every checksum holds, and each finding is one line naming the array, the shard and its first
bad row: ``…/shards/shard-00000.zarr/data/goal: edited: first bad row 17: …``. An array no other array repeats
(camera images, ``data/success`` after the first success) is found by its checksum alone, without a row.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats, stats_match
from mango_data.format.manifest import join
from mango_data.format.reader import Dataset, ShardInfo, check_declared_size, is_image, metadata_problems
from mango_data.relabel import GoalSampling, GoalStages, RewardSpec, entity_rewards, goal_reward, relabel_rows

Culprit = Callable[[np.ndarray], tuple[int, str] | None]  # bad rows t of a relation -> (this array's row, why)


@dataclass
class _Finding:
    row: int
    reason: str


@dataclass
class _Deep:
    ds: Dataset
    problems: list[str]
    full: dict[str, np.ndarray] = field(default_factory=dict)  # decoded logical arrays (no images)
    edited: dict[str, str] = field(default_factory=dict)  # array -> first shard whose values fail its checksum
    unreadable: set[str] = field(default_factory=set)  # arrays that could not be read whole
    findings: dict[str, _Finding] = field(default_factory=dict)  # array -> its first bad row, and why

    def blame(self, bad: np.ndarray, culprits: dict[str, Culprit], inputs: tuple[str, ...] = ()) -> None:
        """A relation fails on rows ``bad``: lay it on the culprits whose checksum failed, else on those already found
        wrong, else on the first (the derived array). Skipped when another input of the relation was edited: its
        failure says nothing then."""
        if bad.size == 0 or any(name in self.edited for name in inputs):
            return
        suspects = ([name for name in culprits if name in self.edited]
                    or [name for name in culprits if name in self.findings]  # one fault explaining several relations
                    or [next(iter(culprits))])  # fmt: skip
        for name in suspects:
            found = culprits[name](bad)
            if found is not None and (name not in self.findings or found[0] < self.findings[name].row):
                self.findings[name] = _Finding(*found)

    def has(self, *names: str) -> bool:
        return all(name in self.full for name in names)


def check_deep(ds: Dataset, problems: list[str]) -> int:
    """Append to ``problems`` everything wrong with ``ds``, each located as well as the redundancy allows; returns
    how many shard arrays were read."""
    d = _Deep(ds, problems)
    m = ds.manifest
    try:
        names = fmt.expected_array_names(m)
    except (KeyError, TypeError) as exc:
        d.problems.append(f"{ds.root}: manifest agents or params are unusable: {exc}")
        return 0
    if list(m["arrays"]) != names:
        d.problems.append(f"{ds.root}: manifest arrays {list(m['arrays'])} differ from the format's {names}")
        return 0
    if not _check_shards(d, names):
        return 0
    checked = sum(_read_array(d, name) for name in names)
    _check_agents(d)
    _relations(d)
    _report(d, names)
    if not d.problems:
        _check_manifest_hashes(d)
    return checked


def _where(d: _Deep, shard: ShardInfo, name: str) -> str:
    return f"{join(d.ds.root, shard.path)}/{name}"


def _check_shards(d: _Deep, names: list[str]) -> bool:
    """Shard entries: contiguous rows adding up to the manifest's, every array listed, readable groups whose
    attributes agree."""
    ds, m, ok = d.ds, d.ds.manifest, True
    offset = 0
    for shard in ds.shards:
        if shard.row_offset != offset:
            d.problems.append(f"{join(ds.root, shard.path)}: row_offset {shard.row_offset}, expected {offset}")
            ok = False
        offset += shard.rows
        missing = [name for name in names if name not in shard.arrays]
        if missing:
            d.problems.append(f"{join(ds.root, shard.path)}: the manifest's shard entry lacks {', '.join(missing)}")
            ok = False
        try:
            attrs = dict(ds.group(shard).attrs)
        except MangoError as exc:
            d.problems.append(str(exc))
            ok = False
            continue
        metadata = metadata_problems(ds, shard)
        if metadata:
            d.problems.extend(metadata)
            ok = False
        if attrs.get("format") != fmt.FORMAT or attrs.get("row_offset") != shard.row_offset:
            d.problems.append(f"{join(ds.root, shard.path)}: group attributes say format {attrs.get('format')!r}, "
                              f"row_offset {attrs.get('row_offset')!r}; the manifest {shard.row_offset}")  # fmt: skip
            ok = False
    if offset != ds.num_rows:
        d.problems.append(f"{ds.root}: shards hold {offset} rows, manifest says {ds.num_rows}")
        ok = False
    episodes = sum(s.episodes for s in ds.shards)
    if episodes != ds.num_episodes:
        d.problems.append(f"{ds.root}: shards hold {episodes} episodes, manifest says {ds.num_episodes}")
        ok = False
    for name in names:
        shape = m["arrays"][name]["shape"]
        expected = ds.num_episodes if name == fmt.EPISODE_ENDS else ds.num_rows
        if not shape or shape[0] != expected:
            d.problems.append(f"{ds.root}: manifest arrays[{name!r}].shape {shape} does not start with {expected}")
            ok = False
    return ok


def _decode(z, lo: int, hi: int, where: str) -> np.ndarray:
    """Rows ``lo .. hi`` of a stored array; a MangoError naming the first inner chunk that does not decode."""
    try:
        return z[lo:hi]
    except Exception:  # find the chunk: whatever the codec raised is in the message
        step = z.chunks[0]
        for a in range(lo - lo % step, hi, step):
            try:
                z[a : a + step]
            except Exception as exc:
                first = str(exc).splitlines()[0] if str(exc) else ""
                raise MangoError(f"{where}: rows {a}..{min(a + step, z.shape[0]) - 1} of the shard cannot be "
                                 f"decoded ({type(exc).__name__}: {first})") from None  # fmt: skip
        raise


def _read_array(d: _Deep, name: str) -> int:
    """Decode ``name`` in every shard and compare each with its checksum; keep it whole unless it is an image.
    Returns how many shard arrays were read."""
    ds = d.ds
    logical, parts, read = hashlib.sha256(), [], 0
    for shard in ds.shards:
        where = _where(d, shard, name)
        entry = shard.arrays[name]
        try:
            z = ds.group(shard)[name]
            check_declared_size(z, shard, name, where)
            if z.dtype.name != entry["dtype"]:
                raise MangoError(f"{where}: stored dtype {z.dtype.name}, the manifest says {entry['dtype']}")
            digest = hashlib.sha256()
            rows = z.shape[0]
            step = (z.shards or z.chunks)[0] if is_image(name) else max(rows, 1)
            blocks = []
            for lo in range(0, rows, step):
                block = np.ascontiguousarray(_decode(z, lo, min(lo + step, rows), where))
                digest.update(block.data)
                if name == fmt.EPISODE_ENDS:
                    block = block + shard.row_offset
                logical.update(np.ascontiguousarray(block).data)
                if not is_image(name):
                    blocks.append(block)
        except KeyError:
            d.problems.append(f"{where}: array missing")
            d.unreadable.add(name)
            continue
        except MangoError as exc:
            d.problems.append(str(exc))
            d.unreadable.add(name)
            continue
        read += 1
        if digest.hexdigest() != entry["sha256"] and name not in d.edited:
            d.edited[name] = shard.path
        if name == fmt.EPISODE_ENDS:
            _check_local_ends(d, shard, blocks[0] - shard.row_offset if blocks else np.zeros(0, np.int64))
        parts.extend(blocks)
    if name not in d.unreadable:
        if not is_image(name):
            d.full[name] = np.concatenate(parts) if parts else np.zeros(0)
        if logical.hexdigest() != ds.manifest["arrays"][name]["sha256"] and name not in d.edited:
            d.problems.append(f"{ds.root}: manifest arrays[{name!r}].sha256 is not the hash of its shards' values")
    return read


def _check_local_ends(d: _Deep, shard: ShardInfo, ends: np.ndarray) -> None:
    """A shard's episode ends: ``episodes`` of them, increasing from above 0 to the shard's rows."""
    first = sum(s.episodes for s in d.ds.shards[: d.ds.shards.index(shard)])
    bad = None
    if len(ends) and ends[0] <= 0:
        bad = (0, f"is {int(ends[0])}: episodes have at least one row")
    elif np.any(np.diff(ends) <= 0):
        e = int(np.flatnonzero(np.diff(ends) <= 0)[0]) + 1
        bad = (e, f"is {int(ends[e])}, not after the previous end {int(ends[e - 1])}")
    elif len(ends) and ends[-1] != shard.rows:
        bad = (len(ends) - 1, f"is {int(ends[-1])}: the last episode must end at the shard's {shard.rows} rows")
    elif len(ends) != shard.episodes:
        bad = (min(len(ends), shard.episodes), f"{len(ends)} episodes, the manifest says {shard.episodes}")
    if bad is not None:
        d.unreadable.add(fmt.EPISODE_ENDS)  # the episodes are unusable for the other checks
        found = _Finding(first + bad[0], bad[1] + " (shard-local end)")
        if fmt.EPISODE_ENDS not in d.findings or found.row < d.findings[fmt.EPISODE_ENDS].row:
            d.findings[fmt.EPISODE_ENDS] = found


def _check_agents(d: _Deep) -> None:
    """The agents' columns: the factorization's (joint control), or tiling the state and action (multi-entity)."""
    m, root = d.ds.manifest, d.ds.root
    if not d.has("data/state", "data/action"):
        return
    width, actions = d.full["data/state"].shape[1], d.full["data/action"].shape[1]
    if m.get("kind") == "multi-entity":
        obs = [c for agent in m["agents"] for c in agent["obs_columns"]]
        act = [c for agent in m["agents"] for c in agent["action_columns"]]
        if obs != list(range(width)) or act != list(range(actions)):
            d.problems.append(f"{root}: manifest agents' columns do not tile data/state ({width}) and data/action "
                              f"({actions}) in order")  # fmt: skip
        return
    params = m["params"]
    try:
        fact = factorization_from_params(params, root)
        layout = fact.layout_for_width(width, root)
    except (KeyError, TypeError, MangoError) as exc:
        d.problems.append(f"{root}: manifest params name no usable factorization: {exc}")
        return
    for k, (want, have) in enumerate(zip([a.to_json() for a in fact.agent_columns(layout)], m["agents"],
                                         strict=False)):  # fmt: skip
        differs = [key for key in want if want[key] != have.get(key)]
        if differs:
            d.problems.append(f"{root}: manifest agents[{k}].{differs[0]} is not factorization {fact.name!r}'s")
            return
    if len(m["agents"]) != len(fact.agents):
        d.problems.append(f"{root}: manifest has {len(m['agents'])} agents, factorization {fact.name!r} "
                          f"{len(fact.agents)}")  # fmt: skip


def _rows_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rows where two time-first arrays of one shape differ (NaN differs from everything)."""
    ne = a != b
    return np.flatnonzero(ne.reshape(ne.shape[0], -1).any(axis=1)) if ne.ndim > 1 else np.flatnonzero(ne)


def _first(bad: np.ndarray, why: Callable[[int], str]) -> tuple[int, str]:
    t = int(bad[0])
    return t, why(t)


def _relations(d: _Deep) -> None:
    m, full = d.ds.manifest, d.full
    n, params = d.ds.num_rows, m["params"]
    multi = m.get("kind") == "multi-entity"
    gi = full.get("data/goal_index")
    in_range = None
    if gi is not None:
        outside = np.flatnonzero((gi < 0) | (gi >= n))
        d.blame(outside, {"data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, outside 0..{n - 1}")})
        in_range = np.flatnonzero((gi >= 0) & (gi < n))

    if d.has("data/goal", "data/state", "data/goal_index"):
        goal, state = full["data/goal"], full["data/state"]
        bad = in_range[_rows_differ(goal[in_range], state[gi[in_range]])]

        def state_row(b: np.ndarray) -> tuple[int, str]:
            t = int(b[np.argmin(gi[b])])
            return int(gi[t]), f"differs from data/goal row {t}, whose goal it is"

        d.blame(bad, {
            "data/goal": lambda b: _first(b, lambda t: f"is not data/state[goal_index] (row {int(gi[t])})"),
            "data/state": state_row,
            "data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, whose state is not data/goal row {t}"),
        })  # fmt: skip

    for k, agent in enumerate(m["agents"]):
        for kind, source, cols in (("obs", "data/state", agent["obs_columns"]),
                                   ("action", "data/action", agent["action_columns"]),
                                   ("goal", "data/goal", agent["obs_columns"])):  # fmt: skip
            name = f"data/agents/{k}/{kind}"
            if not d.has(name, source) or (full[source].ndim != 2 or max(cols, default=-1) >= full[source].shape[1]):
                continue
            picked = full[source][:, list(cols)]
            if picked.shape != full[name].shape:
                d.problems.append(f"{d.ds.root}: {name} has shape {list(full[name].shape)}, agent {agent['name']}'s "
                                  f"columns of {source} {list(picked.shape)}")  # fmt: skip
                continue
            bad = _rows_differ(full[name], picked)
            d.blame(bad, {
                name: lambda b, s=source, a=agent["name"]: _first(b, lambda t: f"is not {s}[{t}, agent {a}'s columns]"),
                source: lambda b, x=name: _first(b, lambda t: f"differs from {x} there"),
            })  # fmt: skip

    try:
        spec = RewardSpec(**{**params["reward"], "columns": tuple(params["reward"]["columns"])})
    except (KeyError, TypeError, MangoError) as exc:
        d.problems.append(f"{d.ds.root}: manifest params.reward is unusable: {exc}")
        spec = None
    if spec is not None and d.has("data/reward", "data/goal_index", "data/state") and len(in_range) == n:
        state, reward = full["data/state"], full["data/reward"]
        rows = np.arange(n)
        expected = entity_rewards(state, gi, spec, m["agents"]) if multi else goal_reward(rows, gi, spec, state)
        if expected.shape != reward.shape:
            d.problems.append(f"{d.ds.root}: data/reward has shape {list(reward.shape)}, the reward spec gives "
                              f"{list(expected.shape)}")  # fmt: skip
        else:
            bad = _rows_differ(reward, expected)

            def wrong_reward(t: int) -> str:
                return f"is {_show(reward[t])}, the {spec.kind} reward of its goal (row {int(gi[t])}) is " \
                       f"{_show(expected[t])}"  # fmt: skip

            d.blame(bad, {
                "data/reward": lambda b: _first(b, wrong_reward),
                "data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, which does not give data/reward "
                                                                 f"{_show(reward[t])} there"),
            }, inputs=("data/state",) if spec.kind == "distance" else ())  # fmt: skip

    ends = full.get(fmt.EPISODE_ENDS)
    if ends is not None and gi is not None and "derived_from" not in params:
        try:
            draw = relabel_rows(ends, GoalSampling(**params["goals"]), params["seed"])
        except (KeyError, TypeError, MangoError) as exc:
            d.problems.append(f"{d.ds.root}: manifest params.goals or seed are unusable: {exc}")
        else:
            bad = np.flatnonzero(draw != gi)
            d.blame(bad, {"data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, the recorded draw "
                                                              f"(seed {params['seed']}) gives {int(draw[t])}")},
                    inputs=(fmt.EPISODE_ENDS,))  # fmt: skip

    if ends is not None and "data/valid" in full:
        valid = full["data/valid"]
        expected_valid = np.ones(n, dtype=bool)
        expected_valid[ends - 1] = False
        bad = np.flatnonzero(valid != expected_valid)
        implied = np.flatnonzero(~valid) + 1

        def ends_row(b: np.ndarray) -> tuple[int, str] | None:
            k = min(len(implied), len(ends))
            differ = np.flatnonzero(implied[:k] != ends[:k])
            e = int(differ[0]) if differ.size else k
            if e >= len(ends):
                return None
            said = f"ends it at row {int(implied[e])}" if e < len(implied) else "has no such episode"
            return e, f"is {int(ends[e])} (dataset row), but data/valid {said}"

        def wrong_valid(t: int) -> str:
            last = "not the last" if expected_valid[t] else "the last"
            return f"is {str(bool(valid[t])).lower()}, but row {t} is {last} of its episode"

        d.blame(bad, {"data/valid": lambda b: _first(b, wrong_valid), fmt.EPISODE_ENDS: ends_row})

    stages = params.get("goal_stages")
    if stages and ends is not None and d.has("data/stage_goal_index", "data/success"):
        stage, success = full["data/stage_goal_index"], full["data/success"]
        try:
            goal_stages = GoalStages(stages["anchor"], tuple(stages["fractions"]))
            expected_stages = goal_stages.rows(ends, success)
        except (KeyError, TypeError, ValueError, MangoError) as exc:
            d.problems.append(f"{d.ds.root}: manifest params.goal_stages is unusable: {exc}")
            return
        if expected_stages.shape != stage.shape:
            d.problems.append(f"{d.ds.root}: data/stage_goal_index has shape {list(stage.shape)}, the goal stages "
                              f"give {list(expected_stages.shape)}")  # fmt: skip
            return

        def success_row(b: np.ndarray) -> tuple[int, str] | None:
            """The first success frame the stored stage goals were made from, against today's."""
            if goal_stages.anchor != "success" or goal_stages.fractions[-1] != 1.0:
                return None
            e = int(np.searchsorted(ends, b[0], side="right"))
            lo, hi = (int(ends[e - 1]) if e else 0), int(ends[e])
            hits = np.flatnonzero(success[lo:hi])
            now, then = (lo + int(hits[0]) if hits.size else hi - 1), int(stage[lo, -1])
            if now == then:
                return None
            return min(now, then), f"makes row {now} the first success of episode {e}; its goal stages say {then}"

        d.blame(_rows_differ(stage, expected_stages), {
            "data/stage_goal_index": lambda b: _first(b, lambda t: f"is {stage[t].tolist()}, the goal stages of its "
                                                                   f"episode are {expected_stages[t].tolist()}"),
            "data/success": success_row,
        }, inputs=(fmt.EPISODE_ENDS,))  # fmt: skip


def _show(x: np.ndarray | np.generic) -> str:
    return str(np.asarray(x).tolist())


def _shard_of(d: _Deep, name: str, row: int) -> tuple[ShardInfo, int]:
    """The shard holding ``row`` of ``name`` (an episode for ``meta/episode_ends``), and the row there."""
    first = 0
    for shard in d.ds.shards:
        size = shard.episodes if name == fmt.EPISODE_ENDS else shard.rows
        if row < first + size:
            return shard, row - first
        first += size
    return d.ds.shards[-1], row - first + d.ds.shards[-1].rows


def _report(d: _Deep, names: list[str]) -> None:
    """One line per array found wrong, in the format's order."""
    for name in names:
        found, edited = d.findings.get(name), d.edited.get(name)
        if found is not None:
            shard, local = _shard_of(d, name, found.row)
            at = f"first bad row {found.row}" + (f" (row {local} of the shard)" if local != found.row else "")
            if edited is not None:
                d.problems.append(f"{_where(d, shard, name)}: edited: {at}: {found.reason}; its checksum does not "
                                  "match the manifest")  # fmt: skip
            else:
                d.problems.append(f"{_where(d, shard, name)}: {at}: {found.reason}")
        elif edited is not None:
            shard = next(s for s in d.ds.shards if s.path == edited)
            d.problems.append(f"{_where(d, shard, name)}: edited: its checksum does not match the manifest; no other "
                              "array repeats these values, so the bad row is not known")  # fmt: skip


def _check_manifest_hashes(d: _Deep) -> None:
    """With the arrays right: the content hash and the stats in the manifest are theirs."""
    ds, m = d.ds, d.ds.manifest
    if fmt.manifest_content_sha256(m) != ds.content_sha256:
        d.problems.append(f"{ds.root}: content_sha256 is not the hash of the manifest's arrays, agents, params and "
                          "description (kind, dataset, env, recipe, counts)")
    if not d.has("data/state", "data/action", "data/goal_index", "data/reward"):
        return
    full = d.full
    stats = derived_stats(full["data/state"], full["data/action"], full["data/goal_index"], full["data/reward"],
                          ds.agents)  # fmt: skip
    stored = m.get("stats")
    for name in stats:
        if not isinstance(stored, dict) or not stats_match({name: stats[name]}, {name: stored.get(name)}):
            d.problems.append(f"{ds.root}: manifest stats of {name} are not those of the array")
            return
    if isinstance(stored, dict) and stored.keys() != stats.keys():
        d.problems.append(f"{ds.root}: manifest stats name arrays {sorted(stored.keys() - stats.keys())} "
                          "that have no stats")  # fmt: skip
