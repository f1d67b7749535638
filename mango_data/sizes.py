"""The one check of a declared size against the bytes present, called by every source reader before it allocates.

A file declares how much it holds (an npy header's shape, a zip entry's size, an HDF5 dataset's shape, a zarr
array's shape and chunk headers, an MCAP chunk's uncompressed size or row count, a parquet footer's row count), and
an array of that size is allocated when it is read. A 52 KB file can declare 134 million rows. So before anything
is allocated, every reader compares what the file declares with what its bytes can give:

- stored bytes give at most themselves;
- compressed bytes give at most ``MAX_RATIO`` times themselves: deflate's ceiling (a 258-byte match per ~2 bits of
  code); zstd, lz4, blosc and parquet's encodings can go further on constant data, but real sensor logs, states and
  frames stay far below it, so a file claiming more is refused as a size bomb rather than inflated;
- plus ``SLACK`` bytes, so that tiny arrays (headers, fill values, one last block) are never refused.

Where it is called: ``sources/ogbench.py`` (each npz member's zip sizes), ``sources/hdf5.py``
(``check_declared``: every HDF5 dataset of ManiSkill, RoboFactory and Minari files against ``get_storage_size()``),
``sources/robofactory.py`` (each DP zarr chunk, and each array's declared bytes against its chunk files),
``sources/mcap.py`` (each chunk record) and ``sources/mango_mcap.py`` (an export's row count against the file),
``sources/lerobot_parquet.py`` (``read_parquet``: a parquet file's rows times the bytes a row of the read columns
takes, against the file's bytes).

Camera frames are decoded an episode at a time into an array of the episode's declared frames, which a video codec
or a held image can fill far beyond any ratio of its bytes; ``check_memory`` refuses in one line, before it is
allocated, an episode that could not fit in this machine's memory (``sources/lerobot_video.py``, ``sources/mcap.py``).
"""

from __future__ import annotations

import os

from mango_data.errors import MangoError

MAX_RATIO = 1032  # bytes out per byte in: deflate's ceiling
SLACK = 1 << 20  # bytes any declaration may exceed the ratio by (headers, fill values of a tiny array)


def most(stored: int, compressed: bool = True, slack: int = SLACK) -> int:
    """The most bytes ``stored`` bytes can give: themselves if stored plainly, ``MAX_RATIO`` times themselves if
    compressed; plus ``slack``."""
    return stored * (MAX_RATIO if compressed else 1) + slack


def fits(declared: int, stored: int, compressed: bool = True, slack: int = SLACK) -> bool:
    """Whether ``declared`` bytes can come from ``stored`` bytes (see ``most``)."""
    return declared <= most(stored, compressed, slack)


def check(declared: int, stored: int, where: str, what: str, compressed: bool = True, slack: int = SLACK) -> None:
    """A one-line MangoError naming ``where`` unless ``declared`` bytes (``what`` says what declares them) can come
    from ``stored`` bytes; nothing is allocated either way."""
    if not fits(declared, stored, compressed, slack):
        how = f"{MAX_RATIO}:1, deflate's ceiling" if compressed else "stored plainly"
        raise MangoError(f"{where}: {what} declares {declared:,} bytes, more than its {stored:,} bytes can hold "
                         f"({how}); refusing to allocate them (a size bomb or a damaged file)")  # fmt: skip


def memory_bytes() -> int:
    """This machine's physical memory (1 TiB where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def check_memory(declared: int, where: str, what: str) -> None:
    """A one-line MangoError naming ``where`` if ``declared`` bytes (``what`` says what they are) would not fit in this
    machine's memory, raised before they are allocated (numpy's MemoryError, or the OOM killer, otherwise)."""
    if declared > memory_bytes():
        raise MangoError(f"{where}: {what} would take {declared:,} bytes, more than this machine's "
                         f"{memory_bytes():,}; refusing to allocate them")  # fmt: skip
