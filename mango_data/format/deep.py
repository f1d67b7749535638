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

import numpy as np

from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats, stats_match
from mango_data.format.manifest import join
from mango_data.format.reader import Dataset, is_image
from mango_data.format.relations import Deep, Finding, check_agents, check_relations
from mango_data.format.shard_files import ShardInfo, check_declared_size, metadata_problems


def check_deep(ds: Dataset, problems: list[str]) -> int:
    """Append to ``problems`` everything wrong with ``ds``, each located as well as the redundancy allows; returns
    how many shard arrays were read."""
    d = Deep(ds, problems)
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
    check_agents(d)
    check_relations(d)
    _report(d, names)
    if not d.problems:
        _check_manifest_hashes(d)
    return checked


def _where(d: Deep, shard: ShardInfo, name: str) -> str:
    return f"{join(d.ds.root, shard.path)}/{name}"


def _check_shards(d: Deep, names: list[str]) -> bool:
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
        metadata = metadata_problems(ds.root, shard)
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


def _read_array(d: Deep, name: str) -> int:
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


def _check_local_ends(d: Deep, shard: ShardInfo, ends: np.ndarray) -> None:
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
        found = Finding(first + bad[0], bad[1] + " (shard-local end)")
        if fmt.EPISODE_ENDS not in d.findings or found.row < d.findings[fmt.EPISODE_ENDS].row:
            d.findings[fmt.EPISODE_ENDS] = found


def _shard_of(d: Deep, name: str, row: int) -> tuple[ShardInfo, int]:
    """The shard holding ``row`` of ``name`` (an episode for ``meta/episode_ends``), and the row there."""
    first = 0
    for shard in d.ds.shards:
        size = shard.episodes if name == fmt.EPISODE_ENDS else shard.rows
        if row < first + size:
            return shard, row - first
        first += size
    return d.ds.shards[-1], row - first + d.ds.shards[-1].rows


def _report(d: Deep, names: list[str]) -> None:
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


def _check_manifest_hashes(d: Deep) -> None:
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
