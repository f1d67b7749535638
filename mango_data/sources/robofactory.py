"""RoboFactory's per-agent Diffusion Policy zarr files (``<task>_Agent<i>_<n>.zarr``, written with zarr 2.18).

``script/parse_pkl_to_zarr_dp.py`` writes one zarr per agent: ``data/head_camera`` (N, 3, H, W) uint8 (NCHW, that
agent's ``head_camera_agent<i>``), ``data/state``, ``data/action`` and ``data/tcp_action`` (N, 8) float32 (all three the
commanded joint action at t: RoboFactory's "state" is the action, not the measured qpos) and ``meta/episode_ends``
(M,) int64, cumulative. The final observation of each demo is dropped by RoboFactory's pipeline, so an episode of T
rows has T actions; its last row has no successor (``valid`` false). The agents' files are given together and must
cut the same rows into the same episodes.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from mango_data import files, sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.format.codecs import ChunkTooLarge, check_zstd
from mango_data.sources.base import Camera, FrameReader, MultiEntitySource, SourceFile, check_finite, open_regular

FORMAT = "robofactory-dp-zarr"
AGENT_FILE = re.compile(r"^(?P<task>.+)_Agent(?P<agent>\d+)_(?P<num>\d+)\.zarr$")
MAX_ENTRIES = 1_000_000  # files and directories a store may hold
METADATA_BYTES = 16 << 20  # .zarray, .zgroup, .zattrs, .zmetadata
ARRAYS = {"meta/episode_ends": "integers", "data/state": "numbers", "data/action": "numbers",
          "data/head_camera": "image"}  # what a conversion reads, and the dtypes each may have (mango_data.dtypes)


def check_store(path: Path) -> Path:
    """The resolved directory of a DP zarr store whose every entry is a regular file or a directory inside it: a
    FIFO, a device or a socket is refused without being opened (zarr would block on a FIFO), and so is a symbolic
    link that leads out of the store or to anything but a regular file. Metadata files are bounded in size."""
    try:
        st = os.stat(path)
    except OSError:
        raise MangoError(f"{path}: no such zarr directory store") from None
    if not stat.S_ISDIR(st.st_mode):
        raise MangoError(f"{path}: not a zarr directory store")
    root = path.resolve()
    count = 0
    for here, dirs, names in os.walk(root):
        for name in dirs + names:
            count += 1
            if count > MAX_ENTRIES:
                raise MangoError(f"{path}: holds more than {MAX_ENTRIES:,} entries; not a DP zarr store")
            entry = Path(here) / name
            rel = entry.relative_to(root)
            st = os.lstat(entry)
            if stat.S_ISLNK(st.st_mode):
                target = entry.resolve()
                if not target.is_relative_to(root):
                    raise MangoError(f"{path}: '{rel}' is a symbolic link out of the store (to {target}); refusing "
                                     "to read other files")  # fmt: skip
                files.regular_file(entry, f"part of zarr store {path}")
            elif stat.S_ISDIR(st.st_mode):
                continue
            elif not stat.S_ISREG(st.st_mode):
                files.regular_file(entry, f"part of zarr store {path}")  # names the kind and refuses
            elif name.startswith(".z") and st.st_size > METADATA_BYTES:
                raise MangoError(f"{path}: '{rel}' is {st.st_size:,} bytes, more than the {METADATA_BYTES:,} zarr "
                                 "metadata may have")  # fmt: skip
    return root


def dir_identity(path: Path, fmt: str) -> SourceFile:
    """sha256 over a directory store (checked by ``check_store``): every file's relative path and bytes, in sorted
    order, read a block at a time; the resolved path is recorded."""
    root = check_store(path)
    digest, size = hashlib.sha256(), 0
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        with open_regular(f, f"part of zarr store {path}") as fh:
            length = os.fstat(fh.fileno()).st_size
            digest.update(f.relative_to(root).as_posix().encode() + b"\0" + length.to_bytes(8, "little"))
            read = 0
            while block := fh.read(8 << 20):
                digest.update(block)
                read += len(block)
        if read != length:
            raise MangoError(f"{f}: changed while it was read")
        size += length
    return SourceFile(name=path.name, sha256=digest.hexdigest(), bytes=size, format=fmt, path=str(root))


def _chunk_files(array_dir: Path, grid: tuple[int, ...], separator: str) -> dict[tuple[int, ...], Path]:
    """The chunk files present in an array's directory, by their grid index (names outside the grid are ignored,
    as zarr ignores them)."""
    found = {}
    ndim = len(grid)
    for here, _, names in os.walk(array_dir):
        for name in names:
            if name.startswith("."):
                continue
            rel = (Path(here) / name).relative_to(array_dir).as_posix()
            parts = rel.split(separator) if separator == "." else rel.split("/")
            if len(parts) != ndim or not all(x.isdigit() for x in parts):
                continue
            index = tuple(int(x) for x in parts)
            if all(i < n for i, n in zip(index, grid, strict=True)):
                found[index] = Path(here) / name
    return found


def check_array(root: Path, z: zarr.Array, key: str, where: str) -> None:
    """Refuse, before any chunk is decoded, an array that declares more than its files can hold: each chunk file's
    own header (Blosc's ``nbytes``, zstd's frame content size, lz4's length) must say exactly one chunk's bytes,
    an uncompressed chunk must be one chunk long, and every chunk of the declared shape must exist (zarr reads a
    missing one as fill values, so a tiny store could otherwise declare terabytes). Filters are refused."""
    meta = z.metadata
    if getattr(meta, "zarr_format", 2) != 2:
        raise MangoError(f"{where}: '{key}' is a zarr format {meta.zarr_format} array; RoboFactory writes format 2")
    shape, chunks = tuple(int(x) for x in meta.shape), tuple(int(x) for x in meta.chunks)
    itemsize = np.dtype(meta.dtype.to_native_dtype()).itemsize
    if len(chunks) != len(shape) or any(c <= 0 for c in chunks) or itemsize == 0:
        raise MangoError(f"{where}: '{key}' has chunks {chunks} for shape {shape}")
    if getattr(meta, "filters", None):
        raise MangoError(f"{where}: '{key}' has filters {[f.codec_id for f in meta.filters]}; RoboFactory's zarr "
                         "files have none")  # fmt: skip
    chunk_bytes = itemsize * math.prod(chunks)
    grid = tuple(-(-n // c) for n, c in zip(shape, chunks, strict=True))
    present = _chunk_files(root / key, grid, getattr(meta, "dimension_separator", None) or ".")
    compressor = getattr(meta, "compressor", None)
    codec = getattr(compressor, "codec_id", None) if compressor is not None else None
    if codec not in (None, "blosc", "zstd", "zlib", "gzip", "lz4"):
        raise MangoError(f"{where}: '{key}' is compressed with {codec!r}, which Mango cannot bound before decoding "
                         "(RoboFactory uses blosc)")  # fmt: skip
    stored = 0
    for index, chunk in sorted(present.items()):
        size = chunk.stat().st_size
        stored += size
        label = f"{where}: '{key}' chunk {'.'.join(map(str, index))}"
        if codec is None:
            ok = size == chunk_bytes
        elif codec in ("zlib", "gzip"):
            ok = sizes.fits(chunk_bytes, size, slack=1024)
        else:
            with open_regular(chunk, f"part of zarr store {root}") as fh:
                head = fh.read(16 if codec == "blosc" else 4) if codec != "zstd" else fh.read()
            if codec == "blosc":
                ok = len(head) == 16 and int.from_bytes(head[4:8], "little") == chunk_bytes and int.from_bytes(
                    head[12:16], "little") == size  # fmt: skip
            elif codec == "lz4":
                ok = len(head) == 4 and int.from_bytes(head, "little") == chunk_bytes
            else:
                try:
                    check_zstd(head, chunk_bytes, label)
                    ok = True
                except ChunkTooLarge as exc:
                    raise MangoError(str(exc)) from None
        if not ok:
            raise MangoError(f"{label}: its {size:,} bytes do not declare one chunk of {chunk_bytes:,} bytes "
                             f"({codec or 'uncompressed'}); a size bomb or a damaged chunk")  # fmt: skip
    total = math.prod(grid)
    if len(present) != total:  # zarr would read a missing chunk as fill values: damage (or a bomb), not data
        first = next(".".join(map(str, i)) for i in _grid(grid) if i not in present)
        raise MangoError(f"{where}: '{key}' declares shape {shape} ({itemsize * math.prod(shape):,} bytes) but only "
                         f"{len(present):,} of its {total:,} chunks exist (chunk {first} is missing); RoboFactory "
                         "writes every chunk, so the store is damaged")  # fmt: skip
    # each chunk's header may be honest and the whole still more than the chunks' bytes can give (blosc's zstd)
    sizes.check(itemsize * math.prod(shape), stored, where, f"'{key}' of shape {shape}", compressed=codec is not None)


def _grid(grid: tuple[int, ...]):
    """The chunk indices of a grid in C order, one at a time (``itertools.product`` would hold every range: a
    declared grid can be huge)."""
    if any(n <= 0 for n in grid):
        return
    index = [0] * len(grid)
    while True:
        yield tuple(index)
        for d in reversed(range(len(grid))):
            index[d] += 1
            if index[d] < grid[d]:
                break
            index[d] = 0
        else:
            return


def _open(path: Path) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises assorted errors for a damaged store's metadata
        raise MangoError(f"{path}: not a readable zarr store: {type(exc).__name__}: {one_line(exc)}") from None


def _array(group: zarr.Group, key: str, where: str) -> zarr.Array:
    try:
        item = group[key]
    except KeyError:
        raise MangoError(f"{where}: missing '{key}'") from None
    except Exception as exc:  # zarr surfaces broken metadata as assorted errors
        raise MangoError(f"{where}: '{key}' cannot be opened ({type(exc).__name__}: {one_line(exc)})") from None
    if not isinstance(item, zarr.Array):
        raise MangoError(f"{where}: '{key}' is a group, expected an array")
    return item


def _read(group: zarr.Group, key: str, where: str) -> np.ndarray:
    try:
        return _array(group, key, where)[...]
    except MangoError:
        raise
    except Exception as exc:  # a corrupt chunk surfaces as whatever the codec raises
        raise MangoError(f"{where}: '{key}' cannot be decoded ({type(exc).__name__}: {one_line(exc)})") from None


@dataclass(frozen=True)
class DPZarrFrames(FrameReader):
    """Frames of agent i's ``data/head_camera`` (camera ``head_camera_agent<i>``), NCHW turned NHWC."""

    paths: tuple[str, ...]  # per agent
    episode_ends: tuple[int, ...]

    def read(self, camera: str, episode: int) -> np.ndarray:
        agent = int(camera.removeprefix("head_camera_agent"))
        lo = self.episode_ends[episode - 1] if episode else 0
        hi = self.episode_ends[episode]
        z = _array(_open(Path(self.paths[agent])), "data/head_camera", self.paths[agent])
        try:
            frames = z[lo:hi]
        except Exception as exc:
            raise MangoError(f"{self.paths[agent]}: 'data/head_camera' cannot be decoded "
                             f"({type(exc).__name__}: {one_line(exc)})") from None  # fmt: skip
        return np.ascontiguousarray(frames.transpose(0, 2, 3, 1))


def load_dp_zarr(paths: list[Path]) -> MultiEntitySource:
    named = []
    for p in paths:
        m = AGENT_FILE.match(p.name)
        if not m:
            raise MangoError(f"{p}: not named like RoboFactory's per-agent zarr (<task>_Agent<i>_<n>.zarr)")
        named.append((int(m.group("agent")), m.group("task"), m.group("num"), p))
    named.sort()
    where = ", ".join(str(p) for *_, p in named)
    if [i for i, *_ in named] != list(range(len(named))) or len({(t, n) for _, t, n, _ in named}) != 1:
        raise MangoError(f"{where}: give every agent's file of one task once (Agent0, Agent1, … of the same "
                         "<task> and <n>)")  # fmt: skip
    task = named[0][1]
    obs, actions, cameras, files = [], [], [], []
    ends = None
    roots = []
    for i, _, _, p in named:
        root = check_store(p)
        roots.append(root)
        g = _open(root)
        declared = {key: _array(g, key, str(p)) for key in ARRAYS}
        for key, z in declared.items():
            check_dtype(z.dtype, key, str(p), ARRAYS[key])
            check_array(root, z, key, str(p))
        e_meta = declared["meta/episode_ends"]
        if e_meta.ndim != 1 or e_meta.dtype.kind not in "iu":
            raise MangoError(f"{p}: 'meta/episode_ends' is {e_meta.dtype} {e_meta.shape}; expected integers (M,)")
        n_declared = declared["data/state"].shape[0] if declared["data/state"].ndim else 0
        for key, z in declared.items():  # the declared shapes agree before anything is read
            if key != "meta/episode_ends" and (z.ndim < 1 or z.shape[0] != n_declared):
                raise MangoError(f"{p}: '{key}' has shape {z.shape}; 'data/state' has {n_declared} rows")
        if e_meta.shape[0] > n_declared:
            raise MangoError(f"{p}: 'meta/episode_ends' lists {e_meta.shape[0]} episodes in {n_declared} rows")
        e = _read(g, "meta/episode_ends", str(p)).astype(np.int64)
        if e.ndim != 1 or len(e) == 0 or np.any(np.diff(e) <= 0) or e[0] <= 0:
            raise MangoError(f"{p}: 'meta/episode_ends' {e[:4]}… is not increasing cumulative episode ends")
        n = int(e[-1])
        for key in ("data/state", "data/action"):
            z = declared[key]
            if z.ndim != 2 or z.shape[0] != n:
                raise MangoError(f"{p}: '{key}' has shape {z.shape}; expected ({n}, D) (episode_ends end at {n})")
        camera = declared["data/head_camera"]
        if camera.dtype != np.uint8 or camera.ndim != 4 or camera.shape[0] != n or camera.shape[1] != 3:
            raise MangoError(f"{p}: 'data/head_camera' is {camera.dtype} {camera.shape}; expected uint8 ({n}, 3, H, W)")
        if ends is None:
            ends = e
        elif not np.array_equal(ends, e):
            raise MangoError(f"{p}: 'meta/episode_ends' differ from {named[0][3].name}'s; the agents' files must "
                             "hold the same episodes")  # fmt: skip
        state = _read(g, "data/state", str(p))
        action = _read(g, "data/action", str(p))
        check_finite(state, "data/state", str(p))  # before the cast: float64 beyond float32's range is refused
        check_finite(action, "data/action", str(p))
        s32, a32 = state.astype(np.float32), action.astype(np.float32)
        obs.append(s32)
        actions.append(a32)
        cameras.append(Camera(f"head_camera_agent{i}", i, int(camera.shape[2]), int(camera.shape[3])))
        files.append(dir_identity(p, FORMAT))
    assert ends is not None
    valid = np.ones(int(ends[-1]), dtype=bool)
    valid[ends - 1] = False
    names = tuple(f"Agent{i}" for i in range(len(named)))
    return MultiEntitySource(
        files=tuple(files),
        agent_names=names,
        obs=tuple(obs),
        obs_names=tuple(tuple(f"{n}/state_{j}" for j in range(o.shape[1])) for n, o in zip(names, obs, strict=True)),
        actions=tuple(actions),
        valid=valid,
        success=np.zeros(int(ends[-1]), dtype=bool),
        episode_ends=ends,
        cameras=tuple(cameras),
        frames=DPZarrFrames(tuple(str(r) for r in roots), tuple(int(x) for x in ends)),
        env_id=task if task.endswith("-rf") else None,
        name=task,
        format=FORMAT,
        where=where,
    )
