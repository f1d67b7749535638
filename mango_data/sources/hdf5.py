"""Opening untrusted HDF5 files (ManiSkill and RoboFactory trajectories, Minari datasets) for reading.

Every HDF5 source opens its file with ``opened_h5``: the tree is checked before any data is read (``check_tree``: no
external link, external storage or virtual dataset, so nothing but the given file is read), and h5py's errors
(``H5_ERRORS``), at the open or anywhere while the file is read, become one line naming the file. Each dataset is then
checked with ``check_declared`` (its dtype, and its declared shape against its stored bytes) before it is read.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py

from mango_data import sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line

MAX_OBJECTS = 1_000_000  # links a file may hold before the tree check gives up
H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)  # what h5py raises for damaged structures


def check_tree(f: h5py.File, where: str) -> None:
    """Refuse, before any data is read, a file that would make HDF5 read other files: an external link anywhere in
    the tree, a dataset with external storage or a virtual dataset. Every link is visited once (hard-link cycles
    and soft links are not followed; a soft link's target is reached by its hard link)."""
    seen: set = set()
    stack: list[tuple[str, h5py.Group]] = [("", f)]
    count = 0
    while stack:
        prefix, group = stack.pop()
        for name in group:
            count += 1
            if count > MAX_OBJECTS:
                raise MangoError(f"{where}: holds more than {MAX_OBJECTS:,} links; not a ManiSkill trajectory file")
            here = f"{prefix}/{name}"
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise MangoError(f"{where}: '{here}' is an external link to {link.filename}:{link.path}; refusing "
                                 "to read other files")  # fmt: skip
            if not isinstance(link, h5py.HardLink):
                continue  # a soft link: its target lies in this file and is checked through its hard link
            obj = group.get(name)
            if obj is None or obj.id in seen:
                continue
            seen.add(obj.id)
            if isinstance(obj, h5py.Group):
                stack.append((here, obj))
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    raise MangoError(f"{where}: '{here}' is a virtual dataset (it maps other files); refusing to "
                                     "read other files")  # fmt: skip
                if obj.external:
                    raise MangoError(f"{where}: '{here}' keeps its data in external file {obj.external[0][0]!r}; "
                                     "refusing to read other files")  # fmt: skip


def check_declared(ds: h5py.Dataset, key: str, where: str, file_bytes: int, role: str = "numbers") -> None:
    """Refuse a dataset whose dtype its ``role`` does not allow (``mango_data.dtypes``), or whose declared shape is
    more than its stored bytes can hold, before it is read: unfiltered data must be stored (an unallocated dataset
    reads as fill values, so a tiny file could declare terabytes), and a compressed one cannot exceed deflate's
    ratio. Stored bytes cannot exceed the file."""
    check_dtype(ds.dtype, key, where, role)
    declared = ds.dtype.itemsize
    for d in ds.shape or ():
        declared *= int(d)
    stored = ds.id.get_storage_size()
    filtered = ds.chunks is not None and ds.id.get_create_plist().get_nfilters() > 0
    if stored > file_bytes:
        raise MangoError(f"{where}: '{key}' claims {stored:,} stored bytes, more than the file's {file_bytes:,}")
    if not sizes.fits(declared, stored, compressed=filtered):  # fill values of a tiny dataset: within the slack
        raise MangoError(f"{where}: '{key}' declares shape {ds.shape} {ds.dtype} ({declared:,} bytes) but stores "
                         f"{stored:,} bytes{' compressed' if filtered else ''}; refusing to allocate it (a size bomb "
                         "or a damaged file)")  # fmt: skip


@contextmanager
def opened_h5(resolved: str | Path, where: str) -> Iterator[h5py.File]:
    """The HDF5 file at ``resolved`` open for reading, its tree checked (``check_tree``); h5py's errors, at the open
    or anywhere in the ``with`` body, become one line naming ``where``."""
    try:
        f = h5py.File(resolved, "r")
    except OSError as exc:
        raise MangoError(f"{where}: not a readable HDF5 file (truncated or corrupt?): {one_line(exc)}") from None
    try:
        with f:
            check_tree(f, where)
            yield f
    except MangoError:
        raise
    except H5_ERRORS as exc:  # a damaged group, link or object header anywhere in the file
        raise MangoError(f"{where}: cannot be read (truncated or corrupt?): {type(exc).__name__}: "
                         f"{one_line(exc)}") from None  # fmt: skip
