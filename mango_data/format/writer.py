"""The writer: the one module through which every dataset's shards are written (converters, curation, imports).

A writer client describes each logical array as an ``ArraySpec`` (its dtype, its shape past the row axis and how to
cut its rows out of a block of global rows), packs whole episodes into shards (``plan_shards``), writes them
(``write_shards``: the arrays advance together block by block, hashed in row order) and records the manifest
(``make_manifest``); ``staged`` and ``conversion_record`` make a conversion resumable (``mango_data.format.staging``),
``mango_data.format.publish`` puts the finished dataset in place. ``write_arrays`` does all of it for arrays already
in memory (curation, the import of a Mango export). See docs/format.md.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats, rebuild_derived
from mango_data.format.publish import RemoteTarget, finish, prepare_output
from mango_data.format.staging import ShardEvent, Staging
from mango_data.version import __version__

Progress = Callable[[int, int], None]  # (rows done, rows in all)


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



def check_resume(out: str | Path, resume: bool) -> None:
    """``--resume`` needs a local output: a URL's dataset is built in a temporary directory no later run finds."""
    if resume and "://" in str(out):
        raise MangoError(f"{out}: --resume needs a local --out (output to a URL is built in a temporary directory)")


@contextmanager
def staged(out: Path, target: RemoteTarget | None, resume: bool, on_shard: ShardEvent | None) -> Iterator[Staging]:
    """The staging directory of a conversion to ``out``, removed when the conversion is published or fails
    (a failed ``resume`` keeps it, to be resumed again); an interrupted conversion leaves it for ``--resume``."""
    staging = Staging.temporary(out.parent, out.name) if target is not None else Staging.for_output(out, resume)
    staging.on_shard = on_shard
    try:
        yield staging
    except OSError as exc:  # the filesystem refused a write: a full disk, a read-only directory, a quota
        staging.release() if resume else staging.remove()
        raise write_error(out, exc, resume) from None
    except Exception:
        staging.release() if resume else staging.remove()
        raise
    except BaseException:  # KeyboardInterrupt, SystemExit: interrupted, not failed
        staging.release() if staging.resumable else staging.remove()
        raise
    staging.remove()


def writer_workers(shard_rows: int, workers: int | None) -> int:
    """The threads a conversion writes with (None: one per CPU, at most 8), once ``shard_rows`` and ``workers``
    are checked."""
    if shard_rows < 1:
        raise MangoError(f"--shard-rows must be >= 1, got {shard_rows}")
    if workers is not None and workers < 1:
        raise MangoError(f"--workers must be >= 1, got {workers}")
    return workers or min(8, os.cpu_count() or 1)


@contextmanager
def staged_output(out: str | Path, force: bool, resume: bool,
                  on_shard: ShardEvent | None) -> Iterator[tuple[Path, RemoteTarget | None, Staging]]:  # fmt: skip
    """A conversion's output, checked (``prepare_output``), and its staging directory (``staged``): yields (where to
    build it, the remote target of a URL or None, the staging); a URL's local build directory is removed at the
    end."""
    check_resume(out, resume)
    local, target = prepare_output(out, force)
    try:
        with staged(local, target, resume, on_shard) as staging:
            yield local, target, staging
    finally:
        if target is not None:
            files.remove_tree(local.parent)  # the upload build directory prepare_output made


def write_error(out: Path | str, exc: OSError, kept: bool = False) -> MangoError:
    """A write that the filesystem refused, as one line naming the output (and the file, when the OS says)."""
    what = f" ({exc.filename})" if exc.filename else ""
    left = "what was finished is kept for --resume" if kept else "nothing was left behind"
    return MangoError(f"{out}: cannot be written{what}: {exc.strerror or exc}; {left}")


@contextmanager
def removed_on_failure(tmp: Path, out: Path | str) -> Iterator[None]:
    """Build in ``tmp`` for ``out``: if the block fails, ``tmp`` is removed; a write the filesystem refused becomes
    ``write_error``, and a message naming a path inside ``tmp`` names it under ``out`` instead."""
    try:
        yield
    except MangoError as exc:
        files.remove_tree(tmp)
        raise MangoError(str(exc).replace(str(tmp), str(out))) from None
    except OSError as exc:
        files.remove_tree(tmp)
        raise write_error(out, exc) from None
    except BaseException:
        files.remove_tree(tmp)
        raise


def conversion_record(
    kind: str,
    sources: list[dict],
    params: dict,
    agents: list[dict],
    arrays: dict[str, ArraySpec],
    block_rows: int,
    shards: list[Shard],
) -> dict:
    """What a conversion is, for ``--resume`` to check that it continues the same one: everything its shards'
    bytes depend on."""
    return {
        "kind": kind,
        "tool": {"name": "mango-data", "version": __version__},
        "source": [recorded_source(s) for s in sources],  # the same bytes moved: the same
        "params": params,
        "agents": agents,
        "arrays": {name: [spec.dtype.name, list(spec.tail)] for name, spec in arrays.items()},
        "block_rows": block_rows,
        "shards": [[s.row_offset, s.rows, len(s.episode_ends)] for s in shards],
    }


def recorded_source(source: dict) -> dict:
    """A source file as a manifest records it: by name, size, sha256 and format, never by where it was read (a path
    would make the same conversion of the same bytes differ between folders and machines). A source inherited from
    a manifest written before paths were dropped (curation, imports of Mango exports) loses its ``path`` too."""
    return {k: v for k, v in source.items() if k != "path"}


def make_manifest(
    kind: str,
    name: str,
    params: dict,
    agents: list[dict],
    logical: dict[str, dict],
    shard_entries: list[dict],
    stats: dict,
    episodes: int,
    dataset: dict,
    recipe: str | None,
    sources: list[dict],
) -> dict:
    """The manifest of a dataset whose shards are written (``logical``: the arrays' {shape, dtype, sha256})."""
    manifest = {
        "format": fmt.FORMAT,
        "format_version": fmt.FORMAT_VERSION,
        "name": name,
        "content_sha256": "",
        "kind": kind,
        "rows": sum(e["rows"] for e in shard_entries),
        "episodes": episodes,
        "dataset": dataset,
        "recipe": recipe,
        "source": [recorded_source(s) for s in sources],
        "tool": {"name": "mango-data", "version": __version__},
        "params": params,
        "agents": agents,
        "arrays": logical,
        "shards": shard_entries,
        "stats": stats,
    }
    if (created := fmt.created()) is not None:
        manifest["created"] = created  # only from SOURCE_DATE_EPOCH: no wall-clock time by default
    manifest["content_sha256"] = fmt.manifest_content_sha256(manifest)
    return manifest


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
    staging: Staging | None = None,
) -> tuple[list[dict], dict[str, dict]]:
    """Write every shard; return the manifest's shard entries and the logical arrays' {shape, dtype, sha256}.

    All arrays advance together in blocks of ``block_rows`` rows (one zarr shard file each): ``make_block(lo, hi)``
    builds what the arrays' ``rows`` read (e.g. the goal rows, gathered once per block). Two stages overlap: this
    thread builds block i+1 while ``workers`` threads hash block i's arrays and hand them to zarr, which
    compresses their chunks in its own threads. Block i+1's tasks start once block i's are done, so every array
    is hashed in row order and hashes do not depend on ``workers``. At most two blocks are in memory.

    With ``staging`` (``root`` is ``staging.dataset``), a shard an interrupted run finished is reused when it verifies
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
                reused = _reuse(staging, shard, local_ends, arrays, block_rows, logical)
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
    staging: Staging,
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
        group = zarr.open_group(str(staging.dataset / entry["path"]), mode="r", zarr_format=3)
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
    """A time-chunked array: chunks of about ``TARGET_CHUNK_BYTES``, one zarr shard file per ``block_rows`` rows."""
    chunk = min(fmt.chunk_rows(spec.row_bytes()), block_rows)
    return group.create_array(
        name,
        shape=(rows, *spec.tail),
        dtype=spec.dtype,
        chunks=(chunk, *spec.tail),
        shards=(block_rows, *spec.tail),
        compressors=fmt.array_compressors(name, spec.dtype),
        fill_value=0,
    )


@dataclass(frozen=True)
class RowRange:
    """The block ``write_arrays`` hands its arrays: global rows ``lo .. hi``."""

    lo: int
    hi: int


def write_arrays(
    out: Path | str,
    arrays: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    base: dict,
    name: str | None = None,
    force: bool = False,
    derived_from: dict | None = None,
    shard_rows: int = fmt.DEFAULT_SHARD_ROWS,
) -> dict:
    """Write a dataset whose arrays are all in memory, with ``base``'s kind, agents and params (plus ``derived_from``,
    the lineage of a curated dataset, unless None: then the params are ``base``'s exactly, as for the import of a
    dataset exported by Mango, whose same arrays and params give the same ``content_sha256``). The arrays derived
    from ``data/state``, ``data/action`` and ``data/goal_index`` are recomputed (in ``arrays``, in place)."""
    if len(episode_ends) == 0:
        raise MangoError(f"{out}: the selection holds no episode; nothing to write")
    kind, agents = base["kind"], base["agents"]
    params = {**base["params"], "derived_from": derived_from} if derived_from is not None else dict(base["params"])
    rebuild_derived(arrays, kind, params, agents)
    names = fmt.expected_array_names(base)[1:]
    specs = {n: ArraySpec(arrays[n].dtype, arrays[n].shape[1:], lambda b, n=n: arrays[n][b.lo : b.hi]) for n in names}
    local, target = prepare_output(out, force)
    tmp = files.temporary_dir(local.parent, f".{local.name}.tmp-")
    try:
        with removed_on_failure(tmp, out):
            images = any(n.endswith("/image") or n.startswith("data/images/") for n in names)
            block_rows = fmt.IMAGE_BLOCK_ROWS if images else fmt.BLOCK_ROWS
            shards = plan_shards(episode_ends, shard_rows, str(out))
            entries, logical = write_shards(tmp, shards, episode_ends, specs, RowRange, block_rows,
                                            min(8, os.cpu_count() or 1), None)  # fmt: skip
            stats = derived_stats(arrays["data/state"], arrays["data/action"], arrays["data/goal_index"],
                                  arrays["data/reward"], agents)  # fmt: skip
            manifest = make_manifest(kind, name or local.name, params, agents, logical, entries, stats,
                                     len(episode_ends), base.get("dataset"), base.get("recipe"),
                                     base.get("source", []))  # fmt: skip
            finish(tmp, local, manifest, target, force)
    finally:
        if target is not None:
            files.remove_tree(local.parent)  # the upload build directory prepare_output made
    return manifest

