"""A dataset's shards: how its rows are cut into shards of whole episodes and how those are written.

Every logical (all-shard) array is an ``ArraySpec``: its dtype, its shape past the row axis and how to cut its rows
out of a block of global rows (a ``RowBlock``, or a ``RowRange`` for arrays already in memory). ``plan_shards`` packs
whole episodes into shards; ``write_shards`` writes them, all arrays advancing together block by block, hashed in
row order, reusing the verified shards of an interrupted run. Only ``mango_data.format.writer`` drives this module.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import zarr

from mango_data.errors import MangoError
from mango_data.format import spec as fmt

Progress = Callable[[int, int], None]  # (rows done, rows in all)


class ShardRecords(Protocol):
    """What ``write_shards`` asks of a staging directory (``mango_data.format.staging.Staging``)."""

    def finished(self, index: int) -> dict | None: ...
    def forget(self, index: int) -> None: ...
    def done(self, index: int, entry: dict) -> None: ...
    def record_reused(self, index: int) -> None: ...


@dataclass(frozen=True)
class ArraySpec:
    """A logical (all-shard) array, produced block by block from global row ranges."""

    dtype: np.dtype
    tail: tuple[int, ...]
    rows: Callable[[object], np.ndarray]  # this array's rows of a block

    def row_bytes(self) -> int:
        return int(np.dtype(self.dtype).itemsize * int(np.prod(self.tail, dtype=np.int64)))


@dataclass(frozen=True)
class Shard:
    index: int
    row_offset: int
    rows: int
    episode_ends: np.ndarray  # global, exclusive


def plan_shards(episode_ends: np.ndarray, shard_rows: int, where: str) -> list[Shard]:
    """Pack whole episodes, in order, into as few shards of at most ``shard_rows`` rows as greedy packing needs,
    balanced so that no shard is a small tail (1,001,000 rows at 1,000,000 become two shards of about 500,000)."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    lengths = episode_ends - starts
    too_long = np.flatnonzero(lengths > shard_rows)
    if too_long.size:
        e = int(too_long[0])
        raise MangoError(
            f"{where}: episode {e} has {int(lengths[e])} rows, more than --shard-rows {shard_rows}; "
            "shards hold whole episodes, so raise --shard-rows"
        )

    def pack(limit: int) -> list[tuple[int, int]]:
        out, first = [], 0
        while first < len(episode_ends):
            offset = int(starts[first])
            last = max(first + 1, int(np.searchsorted(episode_ends, offset + limit, side="right")))
            out.append((first, last))
            first = last
        return out

    groups = pack(shard_rows)
    total = int(episode_ends[-1])
    target = -(-total // len(groups))  # try to balance at the same shard count
    while target < shard_rows:
        balanced = pack(target)
        if len(balanced) == len(groups):
            groups = balanced
            break
        target += max(1, int(lengths.max()) // 2)
    shards = []
    for i, (first, last) in enumerate(groups):
        offset = int(starts[first])
        shards.append(Shard(i, offset, int(episode_ends[last - 1]) - offset, episode_ends[first:last]))
    return shards


def write_shards(
    root: Path,
    shards: list[Shard],
    episode_ends: np.ndarray,
    arrays: dict[str, ArraySpec],
    make_block: Callable[[int, int], object],
    block_rows: int,
    workers: int,
    progress: Progress | None,
    staging: ShardRecords | None = None,
) -> tuple[list[dict], dict[str, dict]]:
    """Write every shard; return the manifest's shard entries and the logical arrays' {shape, dtype, sha256}.

    All arrays advance together in blocks of ``block_rows`` rows (one zarr shard file each): ``make_block(lo, hi)``
    builds what the arrays' ``rows`` read (e.g. the goal rows, gathered once per block). Two stages overlap: this
    thread builds block i+1 while ``workers`` threads hash block i's arrays and hand them to zarr, which
    compresses their chunks in its own threads. Block i+1's tasks start once block i's are done, so every array
    is hashed in row order and hashes do not depend on ``workers``. At most two blocks are in memory.

    With ``staging`` (whose dataset ``root`` is), a shard an interrupted run finished is reused when it verifies
    (``_reuse``), and each shard written gets its completion record."""
    n = int(episode_ends[-1])
    done = 0  # rows written or reused, for ``progress``
    logical = {name: hashlib.sha256() for name in arrays}
    ends_hash = hashlib.sha256(np.ascontiguousarray(episode_ends, dtype=np.int64).data)

    def store(hashes: tuple, z: zarr.Array, local_lo: int, data: np.ndarray) -> None:
        for h in hashes:  # hashlib lets go of the GIL: the arrays hash in parallel, each in row order
            h.update(data.data)
        z[local_lo : local_lo + data.shape[0]] = data

    entries = []
    with (
        warnings.catch_warnings(),
        zarr.config.set({"array.write_empty_chunks": True}),
        ThreadPoolExecutor(max_workers=workers) as pool,
    ):
        warnings.simplefilter("ignore", category=UserWarning)  # zarr: consolidated metadata is not in the v3 spec
        for shard in shards:
            path = fmt.shard_path(shard.index)
            local_ends = (shard.episode_ends - shard.row_offset).astype(np.int64)
            if staging is not None:
                reused = _reuse(root, staging, shard, local_ends, arrays, block_rows, logical)
                if reused is not None:
                    entries.append(reused)
                    staging.record_reused(shard.index)
                    done += shard.rows
                    if progress is not None:
                        progress(done, n)
                    continue
                staging.forget(shard.index)
            group = zarr.open_group(str(root / path), mode="w-", zarr_format=3)
            group.attrs.update(
                {"format": fmt.FORMAT, "format_version": fmt.FORMAT_VERSION, "row_offset": shard.row_offset}
            )
            group.create_array(fmt.EPISODE_ENDS, data=local_ends, compressors=fmt.compressors())
            zs = {name: _create(group, name, spec, shard.rows, block_rows) for name, spec in arrays.items()}
            # The first shard's checksum and the whole array's hash are one stream of the same bytes until that shard
            # ends, so they are hashed once (the shard's digest is the running hash's at its end); a later shard's
            # checksum starts afresh and its bytes are hashed twice.
            first = shard.row_offset == 0
            streams = {name: (logical[name],) if first else (hashlib.sha256(), logical[name]) for name in arrays}
            in_flight: list = []
            for local_lo in range(0, shard.rows, block_rows):
                lo = shard.row_offset + local_lo
                hi = min(lo + block_rows, shard.row_offset + shard.rows)
                block = make_block(lo, hi)
                datas = {
                    name: np.ascontiguousarray(spec.rows(block), dtype=spec.dtype) for name, spec in arrays.items()
                }
                for f in in_flight:  # block i-1 is hashed and stored before block i's tasks start: row order
                    f.result()
                in_flight = [
                    pool.submit(store, streams[name], zs[name], local_lo, data) for name, data in datas.items()
                ]
                done += hi - lo
                if progress is not None:
                    progress(done, n)
            for f in in_flight:
                f.result()
            zarr.consolidate_metadata(str(root / path))
            shard_arrays = {
                fmt.EPISODE_ENDS: {
                    "shape": [len(local_ends)],
                    "dtype": "int64",
                    "sha256": hashlib.sha256(local_ends.data).hexdigest(),
                }
            }
            for name, spec in arrays.items():
                shard_arrays[name] = {
                    "shape": [shard.rows, *spec.tail],
                    "dtype": spec.dtype.name,
                    "sha256": streams[name][0].hexdigest(),  # read before the next shard moves it on
                }
            entries.append(
                {
                    "path": path,
                    "rows": shard.rows,
                    "episodes": len(shard.episode_ends),
                    "row_offset": shard.row_offset,
                    "arrays": shard_arrays,
                }
            )
            if staging is not None:
                staging.done(shard.index, entries[-1])
    out = {fmt.EPISODE_ENDS: {"shape": [len(episode_ends)], "dtype": "int64", "sha256": ends_hash.hexdigest()}}
    for name, spec in arrays.items():
        out[name] = {"shape": [n, *spec.tail], "dtype": spec.dtype.name, "sha256": logical[name].hexdigest()}
    return entries, out


def _reuse(
    root: Path,
    staging: ShardRecords,
    shard: Shard,
    local_ends: np.ndarray,
    arrays: dict[str, ArraySpec],
    block_rows: int,
    logical: dict,  # name -> the running sha256 of the logical array
) -> dict | None:
    """The manifest entry of ``shard`` as an interrupted run finished it, if it is the shard this run would write
    and every array decodes to the checksum its completion record holds; the logical hashes then advance over its
    stored values. None (nothing advanced) otherwise."""
    record = staging.finished(shard.index)
    if record is None:
        return None
    entry = record["entry"]
    expected = {fmt.EPISODE_ENDS: ([len(local_ends)], "int64")}
    expected |= {name: ([shard.rows, *spec.tail], spec.dtype.name) for name, spec in arrays.items()}
    try:
        if (entry["rows"], entry["episodes"], entry["row_offset"]) != (shard.rows, len(local_ends), shard.row_offset):
            return None
        if list(entry["arrays"]) != list(expected) or any(
            (a["shape"], a["dtype"]) != expected[name] for name, a in entry["arrays"].items()
        ):
            return None
        if entry["arrays"][fmt.EPISODE_ENDS]["sha256"] != hashlib.sha256(local_ends.data).hexdigest():
            return None
        group = zarr.open_group(str(root / entry["path"]), mode="r", zarr_format=3)
        if group.attrs.get("row_offset") != shard.row_offset:
            return None
        advanced = {}
        for name, (shape, dtype) in expected.items():
            z = group[name]
            if list(z.shape) != shape or z.dtype != np.dtype(dtype):
                return None
            digest = hashlib.sha256()
            running = logical[name].copy() if name in logical else None
            for lo in range(0, shape[0], block_rows):
                data = np.ascontiguousarray(z[lo : lo + block_rows])
                digest.update(data.data)
                if running is not None:
                    running.update(data.data)
            if digest.hexdigest() != entry["arrays"][name]["sha256"]:
                return None
            if running is not None:
                advanced[name] = running
    except Exception:  # a damaged or partial shard fails to open or decode in assorted ways: write it again
        return None
    logical.update(advanced)
    return entry


def _create(group: zarr.Group, name: str, spec: ArraySpec, rows: int, block_rows: int) -> zarr.Array:
    """A time-chunked array: chunks of about ``TARGET_CHUNK_BYTES``, one zarr shard file per ``block_rows`` rows.

    A shard of fewer rows than a chunk would hold is one chunk of exactly its rows: a chunk is stored whole, and the
    floating-point arrays are not compressed, so a narrow array of a few rows padded to a full chunk would take up
    to ``TARGET_CHUNK_BYTES`` on disk for a few bytes of data (2,000 agents of 60 rows: gigabytes). Otherwise the
    last chunk's padding is less than the rows before it: the files never exceed about twice the data."""
    chunk = min(fmt.chunk_rows(spec.row_bytes()), block_rows)
    shard = block_rows
    if rows < chunk:
        chunk = shard = max(rows, 1)
    return group.create_array(
        name,
        shape=(rows, *spec.tail),
        dtype=spec.dtype,
        chunks=(chunk, *spec.tail),
        shards=(shard, *spec.tail),
        compressors=fmt.array_compressors(name, spec.dtype),
        fill_value=0,
    )


@dataclass(frozen=True)
class RowRange:
    """A block of global rows ``lo .. hi`` of arrays already in memory."""

    lo: int
    hi: int


@dataclass(frozen=True)
class RowBlock:
    """Global rows ``lo .. hi`` of a conversion: the state and action rows, the goal rows (gathered once for every
    array that reads them) and the frames of each camera."""

    state: np.ndarray
    action: np.ndarray
    goal: np.ndarray
    lo: int
    hi: int
    images: dict[str, np.ndarray] = field(default_factory=dict)


def agent_views(k: int, obs_columns, action_columns) -> dict[str, ArraySpec]:
    """Agent ``k``'s own arrays: its columns of the state, the action and the goal."""
    f32, oc, ac = np.dtype(np.float32), np.array(obs_columns), np.array(action_columns)
    return {
        f"data/agents/{k}/obs": ArraySpec(f32, (len(oc),), lambda b: np.take(b.state, oc, axis=1)),
        f"data/agents/{k}/action": ArraySpec(f32, (len(ac),), lambda b: np.take(b.action, ac, axis=1)),
        f"data/agents/{k}/goal": ArraySpec(f32, (len(oc),), lambda b: np.take(b.goal, oc, axis=1)),
    }
