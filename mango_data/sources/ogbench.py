"""OGBench's raw dataset files (``<dataset>.npz`` and ``<dataset>-val.npz``).

Written by OGBench's generators with ``np.savez_compressed``: ``observations`` float32 [T, D], ``actions`` float32
[T, A], ``terminals`` bool [T] (true on the last row of each episode), optionally ``qpos`` and ``qvel``. Row t holds the
observation *before* action t; the last row of an episode has an action but no successor. This module reads the raw
file (the "compact" view of ``ogbench.utils.load_dataset``), so episodes keep all their rows.
"""

from __future__ import annotations

import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.lib import format as npy

from mango_data import sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.sources.base import JointControlSource, SourceFile, check_finite, file_identity, open_regular

try:  # ISA-L's inflate, about 1.5x zlib's on simulator floats; the same bytes out
    from isal import isal_zlib as inflate_lib
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the fallback where no wheel exists
    inflate_lib = zlib

REQUIRED_KEYS = ("observations", "actions", "terminals")
ROW_KEYS = ("observations", "actions", "terminals", "qpos", "qvel")  # every array with one entry per row
FORMAT = "ogbench-npz"
MEMBER_SLACK = 1024  # bytes a tiny member may exceed the ratio by (headers, the last block)
BLOCK_BYTES = 16 << 20  # how much of a member is decompressed at a time
RAW_BYTES = 1 << 20  # how much compressed input is read at a time
LOCAL_HEADER = struct.Struct("<4s22xHH")  # a zip local file header: signature, ..., name length, extra length
NPZ_ERRORS = (zipfile.BadZipFile, zlib.error, inflate_lib.error, EOFError, OSError, ValueError, KeyError,
              NotImplementedError)  # fmt: skip


@dataclass(frozen=True)
class Member:
    """One ``.npy`` member of the archive as its headers declare it, checked before any of its data is read."""

    key: str
    info: zipfile.ZipInfo
    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool

    @property
    def rows(self) -> int:
        return self.shape[0] if self.shape else 1


def _member(zf: zipfile.ZipFile, key: str, archive_bytes: int, where: str) -> Member:
    """The header of member ``key``.npy, checked against the zip's sizes and the archive's before anything is
    allocated: the declared shape times the item size must be exactly the member's uncompressed size, and that size
    must be one deflate (or storing) can give from the member's compressed bytes, which lie within the archive."""
    info = zf.getinfo(f"{key}.npy")
    here = f"{where}: '{key}'"
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise MangoError(f"{here} is compressed with zip method {info.compress_type}; np.savez writes stored or "
                         "deflated members")  # fmt: skip
    if info.compress_size > archive_bytes:
        raise MangoError(f"{here} declares {info.compress_size:,} compressed bytes, more than the file's "
                         f"{archive_bytes:,}")  # fmt: skip
    stored = info.compress_type == zipfile.ZIP_STORED
    if not sizes.fits(info.file_size, info.compress_size, compressed=not stored, slack=0 if stored else MEMBER_SLACK):
        raise MangoError(f"{here} declares {info.file_size:,} bytes uncompressed, more than its "
                         f"{info.compress_size:,} compressed bytes can hold (a zip bomb or a damaged "
                         "archive)")  # fmt: skip
    with zf.open(info) as fp:
        version = npy.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npy.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, fortran, dtype = npy.read_array_header_2_0(fp)
        else:
            raise MangoError(f"{here} is an .npy of version {version}, expected 1.0 or 2.0")
        header = fp.tell()
    if dtype.hasobject:
        raise MangoError(f"{here} holds Python objects (dtype {dtype}); refusing to unpickle them")
    declared = dtype.itemsize
    for d in shape:
        declared *= int(d)  # Python ints: no overflow
    if header + declared != info.file_size:
        raise MangoError(f"{here} declares shape {tuple(shape)} {dtype} ({declared:,} bytes), but the member holds "
                         f"{info.file_size - header:,} bytes of data")  # fmt: skip
    return Member(key, info, tuple(int(d) for d in shape), dtype, bool(fortran))


def _declared(zf: zipfile.ZipFile, archive_bytes: int, where: str) -> dict[str, Member]:
    """Every row array's header, cross-checked: the right dimensions and the same number of rows."""
    names = {n.removesuffix(".npy") for n in zf.namelist()}
    missing = [k for k in REQUIRED_KEYS if k not in names]
    if missing:
        raise MangoError(
            f"{where}: missing key(s) {', '.join(missing)}; an OGBench file has "
            f"{', '.join(REQUIRED_KEYS)} (found {', '.join(sorted(names)) or 'nothing'})"
        )
    members = {k: _member(zf, k, archive_bytes, where) for k in ROW_KEYS if k in names}
    if sum(m.info.compress_size for m in members.values()) > archive_bytes:
        raise MangoError(f"{where}: its members declare more compressed bytes than the file's {archive_bytes:,}")
    dims = {"terminals": 1, "observations": 2, "actions": 2, "qpos": 2, "qvel": 2}
    for key, m in members.items():
        if len(m.shape) != dims[key]:
            raise MangoError(f"{where}: '{key}' has shape {m.shape}; expected {dims[key]} dimension(s)")
    if members["observations"].dtype == np.uint8:
        raise MangoError(
            f"{where}: 'observations' are uint8 images (a visual dataset); only state datasets are supported"
        )
    for key, m in members.items():  # from the headers: nothing is read or cast before
        check_dtype(m.dtype, key, where)
    for key in ("observations", "actions"):
        if members[key].dtype.kind == "b":
            raise MangoError(f"{where}: '{key}' has dtype {members[key].dtype}; expected numbers")
    n = members["observations"].rows
    for key, m in members.items():
        if m.rows != n:
            raise MangoError(f"{where}: length mismatch: 'observations' has {n} rows but '{key}' has {m.rows}")
    if n == 0:
        raise MangoError(f"{where}: holds no rows")
    return members


class _MemberData:
    """The uncompressed bytes of one stored or deflated member, read front to back straight from the archive file
    and inflated with ``inflate_lib``; ``finish`` checks that nothing follows and that the CRC-32 is the zip's."""

    def __init__(self, raw, info: zipfile.ZipInfo, key: str, where: str) -> None:
        self.key, self.where, self.info = key, where, info
        raw.seek(info.header_offset)
        header = raw.read(LOCAL_HEADER.size)
        if len(header) != LOCAL_HEADER.size or header[:4] != b"PK\x03\x04":
            raise MangoError(f"{where}: '{key}' has no local zip header where the directory says (corrupt archive?)")
        name_bytes, extra_bytes = LOCAL_HEADER.unpack(header)[1:]
        raw.seek(info.header_offset + LOCAL_HEADER.size + name_bytes + extra_bytes)
        self._raw = raw
        self._compressed_left = info.compress_size
        self._inflate = inflate_lib.decompressobj(-15) if info.compress_type == zipfile.ZIP_DEFLATED else None
        self._input = b""  # compressed bytes read but not yet inflated
        self._crc = 0
        self._done = 0  # uncompressed bytes handed out

    def _more_input(self) -> bytes:
        data = self._raw.read(min(RAW_BYTES, self._compressed_left))
        self._compressed_left -= len(data)
        return data

    def read(self, size: int) -> bytes:
        """Exactly ``size`` more bytes (a MangoError if the member ends first)."""
        parts, need = [], size
        while need > 0:
            if not self._input and self._compressed_left:
                self._input = self._more_input()
            if self._inflate is None:
                out, self._input = self._input[:need], self._input[need:]
            elif self._inflate.eof:
                out = b""
            else:
                given = len(self._input)
                out = self._inflate.decompress(self._input, need)
                self._input = self._inflate.unconsumed_tail
                if not out and not self._input and not self._compressed_left:
                    out = self._inflate.flush()
                elif not out and len(self._input) < given:
                    continue  # input taken in (a block header, say) with no output yet: not the member's end
            if not out:
                break
            self._crc = inflate_lib.crc32(out, self._crc)
            parts.append(out)
            need -= len(out)
        data = parts[0] if len(parts) == 1 else b"".join(parts)
        if len(data) != size:
            raise MangoError(f"{self.where}: '{self.key}' ends early (truncated?)")
        self._done += size
        return data

    def skip_to(self, offset: int) -> None:
        """Read and discard up to uncompressed offset ``offset`` (the start of the array data)."""
        if offset > self._done:
            self.read(offset - self._done)

    def finish(self) -> None:
        """A MangoError if the member holds more bytes than were read, or its CRC-32 is not the directory's."""
        extra = False
        if self._inflate is None:
            extra = bool(self._input or self._compressed_left)
        else:
            while (self._input or self._compressed_left) and not self._inflate.eof and not extra:
                if not self._input:
                    self._input = self._more_input()
                extra = bool(self._inflate.decompress(self._input, 1))
                self._input = self._inflate.unconsumed_tail
        if extra or self._done != self.info.file_size:
            raise MangoError(f"{self.where}: '{self.key}' holds more bytes than its header declares")
        if self._inflate is not None and not self._inflate.eof:
            raise MangoError(f"{self.where}: '{self.key}' ends early (truncated?)")
        if self._crc != self.info.CRC:
            raise MangoError(f"{self.where}: '{self.key}' fails its CRC-32 check (corrupt archive)")


def _load(raw, m: Member, where: str, as_float32: bool) -> np.ndarray:
    """Member ``m``'s array, decompressed a block of rows at a time into its final array (float32 for
    observations and actions, cast block by block), each block checked for NaN, inf and (wider floats) values
    beyond float32 before it is kept: memory is the result, never the source's width or a second copy. ``raw``:
    the archive file."""
    out = np.empty(m.shape, dtype=np.float32 if as_float32 else m.dtype)
    row_bytes = m.dtype.itemsize
    for d in m.shape[1:]:
        row_bytes *= d
    fp = _MemberData(raw, m.info, m.key, where)
    fp.skip_to(m.info.file_size - row_bytes * m.rows)  # the data start (headers were checked to end there)
    if m.fortran and len(m.shape) > 1:
        data = np.frombuffer(fp.read(row_bytes * m.rows), m.dtype).reshape(m.shape[::-1]).T
        check_finite(data, m.key, where)
        out[...] = data
    else:
        step = max(1, BLOCK_BYTES // max(1, row_bytes))
        for lo in range(0, m.rows, step):
            hi = min(m.rows, lo + step)
            block = np.frombuffer(fp.read(row_bytes * (hi - lo)), m.dtype)
            block = block.reshape((hi - lo, *m.shape[1:]))
            if as_float32:
                check_finite(block, m.key, where, offset=lo)
            out[lo:hi] = block
    fp.finish()
    return out


def load_npz(path: Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> JointControlSource:
    """Read and check an OGBench file. Every member's header is read and cross-checked (dimensions, row counts,
    declared bytes against the zip's sizes and the file's) before any array is allocated. ``on_episodes
    (episode_ends)`` is called as soon as the (small) ``terminals`` array is read and checked, before the large
    arrays are decompressed, so callers can start work that needs only the episode structure."""
    where = str(path)
    with ThreadPoolExecutor(max_workers=2) as pool:
        identity = pool.submit(file_identity, path, FORMAT)  # hashes the file while the arrays are decompressed
        try:
            with open_regular(path, "an OGBench .npz file") as raw:
                archive_bytes = raw.seek(0, 2)
                raw.seek(0)
                with zipfile.ZipFile(raw) as zf:
                    members = _declared(zf, archive_bytes, where)
                    episode_ends = _episode_ends(_load(raw, members["terminals"], where, False), where)
                    if on_episodes is not None:
                        on_episodes(episode_ends)
                    # The actions inflate on the other core while the observations do, from the same open file
                    # (positional reads: neither moves the other's offset); in turn where there is no pread.
                    actions_f = pool.submit(_load, _PositionalReader(raw.fileno()), members["actions"], where, True) \
                        if hasattr(os, "pread") else None  # fmt: skip
                    observations = _load(raw, members["observations"], where, True)
                    actions = actions_f.result() if actions_f else _load(raw, members["actions"], where, True)
        except MangoError:
            identity.cancel()
            raise
        except NPZ_ERRORS as exc:
            raise MangoError(f"{where}: not a readable .npz file (truncated or corrupt?): {one_line(exc)}") from None
        files = (identity.result(),)
    return _checked(observations, actions, episode_ends, files, where)


class _PositionalReader:
    """``seek`` and ``read`` over an open file descriptor through ``os.pread``, with an offset of its own: a second
    reader of the same open file for ``_MemberData``, from another thread."""

    def __init__(self, fd: int) -> None:
        self.fd, self.offset = fd, 0

    def seek(self, offset: int) -> int:
        self.offset = offset
        return offset

    def read(self, size: int) -> bytes:
        data = os.pread(self.fd, size, self.offset)
        self.offset += len(data)
        return data


def _episode_ends(terminals: np.ndarray, where: str) -> np.ndarray:
    if terminals.ndim != 1:
        raise MangoError(f"{where}: 'terminals' has shape {terminals.shape}; expected 1 dimension(s)")
    if terminals.shape[0] == 0:
        raise MangoError(f"{where}: holds no rows")
    if terminals.dtype.kind not in "fbiu" or (terminals.dtype.kind != "b" and not np.isin(terminals, (0, 1)).all()):
        raise MangoError(f"{where}: 'terminals' must be 0/1 or bool, got dtype {terminals.dtype}")
    terminals = terminals.astype(bool)
    if not terminals[-1]:
        after = terminals.shape[0] - 1 - int(np.flatnonzero(terminals)[-1]) if terminals.any() else terminals.shape[0]
        raise MangoError(
            f"{where}: the last row is not terminal, so the last episode is incomplete ({after} rows after the last "
            "terminal)"
        )
    return (np.flatnonzero(terminals) + 1).astype(np.int64)


def _checked(
    observations: np.ndarray, actions: np.ndarray, episode_ends: np.ndarray, files: tuple[SourceFile, ...], where: str
) -> JointControlSource:
    """The source, once the arrays (float32, already checked block by block for NaN, inf and float32 overflow) agree
    with the episode structure."""
    n = observations.shape[0]
    for key, rows in (("actions", actions.shape[0]), ("terminals", int(episode_ends[-1]))):
        if rows != n:
            raise MangoError(f"{where}: length mismatch: 'observations' has {n} rows but '{key}' has {rows}")
    return JointControlSource(
        files=files,
        observations=np.ascontiguousarray(observations, dtype=np.float32),
        actions=np.ascontiguousarray(actions, dtype=np.float32),
        episode_ends=episode_ends,
        where=where,
    )


def dataset_name_of(path: Path) -> tuple[str, str]:
    """OGBench dataset name and split of a file.

    ``antmaze-large-navigate-v0-val.npz`` -> (``antmaze-large-navigate-v0``, ``val``)."""
    stem = path.name.removesuffix(".npz")
    if stem.endswith("-val"):
        return stem.removesuffix("-val"), "val"
    return stem, "train"


def env_id_of(dataset: str) -> str | None:
    """The simulator id OGBench pairs with a dataset: drop the dataset-type token (``antmaze-large-navigate-v0`` ->
    ``antmaze-large-v0``), as ``ogbench.make_env_and_datasets`` does. None if the name is not of that shape."""
    parts = dataset.split("-")
    if len(parts) < 3 or not parts[-1].startswith("v"):
        return None
    return "-".join(parts[:-2] + parts[-1:])
