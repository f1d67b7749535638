"""Bounded decoding: a zarr chunk may not inflate beyond the size its array declares.

A zstd frame says in its header how many bytes it holds (``Frame_Content_Size``), and a Mango chunk's decoded size is
known from the array's metadata (the chunk's shape times its item size). ``BoundedZstdCodec`` reads the frame header
before decoding and refuses a frame that declares more than the chunk holds, one that declares nothing (zarr and
numcodecs always write the size, so only a crafted frame lacks it, and decoding it would grow without bound), a
skippable or unknown frame, and anything after the frame. The decoder itself then writes into a buffer of the
declared size, so a 33 KB chunk can no longer become gigabytes of memory.

``register()`` makes zarr decode every ``zstd`` codec through it. It changes nothing that is written: the codec's
name and configuration in ``zarr.json`` stay zarr's own ``{"name": "zstd", ...}``, so datasets and their hashes are
the same with or without it. :func:`zstd_frame` is shared with the sources that read zstd-compressed inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from zarr.codecs import ZstdCodec

ZSTD_MAGIC = 0xFD2FB528
SKIPPABLE = range(0x184D2A50, 0x184D2A60)


class ChunkTooLarge(ValueError):
    """A compressed chunk that would inflate beyond its declared size (or cannot say how far it inflates)."""


@dataclass(frozen=True)
class Frame:
    content_size: int | None  # Frame_Content_Size, None when the header leaves it out
    end: int  # offset just past the frame (its last block and checksum)


def zstd_header(data: bytes | memoryview, what: str = "zstd frame") -> tuple[int | None, int, bool]:
    """(declared content size or None, offset of the first block, content checksum present?) of the zstd frame at
    the start of ``data``; only the frame header (at most 18 bytes) is needed. A ChunkTooLarge for what is not a
    zstd frame."""
    view = memoryview(data).cast("B")
    n = len(view)
    if n < 6:
        raise ChunkTooLarge(f"{what}: {n} bytes, too short for a zstd frame")
    magic = int.from_bytes(view[:4], "little")
    if magic in SKIPPABLE:
        raise ChunkTooLarge(f"{what}: starts with a skippable frame, not data")
    if magic != ZSTD_MAGIC:
        raise ChunkTooLarge(f"{what}: not a zstd frame (magic {magic:#010x})")
    fhd = view[4]
    fcs_flag, single, checksum, dict_flag = fhd >> 6, (fhd >> 5) & 1, (fhd >> 2) & 1, fhd & 3
    if fhd & 0x08:
        raise ChunkTooLarge(f"{what}: reserved bit set in the frame header")
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    fcs_bytes = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if pos + fcs_bytes > n:
        raise ChunkTooLarge(f"{what}: frame header cut short")
    size = None
    if fcs_bytes:
        size = int.from_bytes(view[pos : pos + fcs_bytes], "little") + (256 if fcs_bytes == 2 else 0)
    return size, pos + fcs_bytes, bool(checksum)


def zstd_frame(data: bytes | memoryview, what: str = "zstd frame") -> Frame:
    """Parse the zstd frame at the start of ``data`` without decompressing it: the header's declared content size
    and where the frame ends (walking the block headers). A ChunkTooLarge for what is not one zstd frame."""
    view = memoryview(data).cast("B")
    n = len(view)
    size, pos, checksum = zstd_header(view, what)
    while True:
        if pos + 3 > n:
            raise ChunkTooLarge(f"{what}: ends inside a block header (truncated?)")
        header = int.from_bytes(view[pos : pos + 3], "little")
        last, kind, block = header & 1, (header >> 1) & 3, header >> 3
        if kind == 3:
            raise ChunkTooLarge(f"{what}: reserved block type")
        pos += 3 + (1 if kind == 1 else block)  # RLE blocks hold one byte, repeated ``block`` times
        if pos > n:
            raise ChunkTooLarge(f"{what}: a block runs past the end (truncated?)")
        if last:
            break
    pos += 4 * checksum
    if pos > n:
        raise ChunkTooLarge(f"{what}: its checksum is cut off (truncated?)")
    return Frame(size, pos)


def check_zstd(data: bytes | memoryview, limit: int, what: str = "zstd chunk") -> None:
    """A ChunkTooLarge unless ``data`` is exactly one zstd frame declaring at most ``limit`` bytes."""
    frame = zstd_frame(data, what)
    if frame.content_size is None:
        raise ChunkTooLarge(f"{what}: the zstd frame does not declare its size; refusing to inflate it without a "
                            "bound")  # fmt: skip
    if frame.content_size > limit:
        raise ChunkTooLarge(f"{what}: the zstd frame declares {frame.content_size:,} bytes, more than the "
                            f"{limit:,} of a chunk")  # fmt: skip
    if frame.end != len(memoryview(data).cast("B")):
        raise ChunkTooLarge(f"{what}: {len(memoryview(data).cast('B')) - frame.end:,} bytes follow the zstd frame")


def chunk_nbytes(chunk_spec) -> int | None:
    """The decoded size of a chunk of a fixed-size dtype (None for variable-length data)."""
    try:
        itemsize = np.dtype(chunk_spec.dtype.to_native_dtype()).itemsize
    except (AttributeError, TypeError):
        return None
    if itemsize == 0:
        return None
    count = 1
    for d in chunk_spec.shape:
        count *= int(d)
    return count * itemsize


class BoundedZstdCodec(ZstdCodec):
    """zarr's ``zstd`` codec, decoding only a single frame no larger than its chunk (see the module docstring).
    Encoding and the stored configuration are zarr's own."""

    def _decode_sync(self, chunk_bytes, chunk_spec):
        limit = chunk_nbytes(chunk_spec)
        if limit is not None:
            check_zstd(chunk_bytes.as_numpy_array(), limit)
        return super()._decode_sync(chunk_bytes, chunk_spec)


_registered = False


def register() -> None:
    """Make zarr decode ``zstd`` through ``BoundedZstdCodec`` (idempotent; what is written does not change)."""
    global _registered
    if _registered:
        return
    import zarr
    from zarr.registry import register_codec

    register_codec("zstd", BoundedZstdCodec)
    zarr.config.set({"codecs.zstd": f"{BoundedZstdCodec.__module__}.{BoundedZstdCodec.__qualname__}"})
    _registered = True


register()  # importing mango_data (its __init__ imports this module) is enough for every reader
