"""One shard of a Mango dataset as a reader meets it: what the manifest records of it (``ShardInfo``) and the checks
its stored files must pass before Mango reads them (``check_declared_size``: each array's stored shape is the
manifest's and fits in memory; ``refuse_links_out``: no link leads outside the dataset; ``metadata_problems``: each
array's ``zarr.json`` says what the shard's consolidated metadata says)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import zarr

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format.manifest import is_url, join


@dataclass(frozen=True)
class ShardInfo:
    path: str
    rows: int
    episodes: int
    row_offset: int  # dataset-global row of the shard's first row
    arrays: dict  # name -> {shape, dtype, sha256}


def _memory_bytes() -> int:
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def check_declared_size(array: zarr.Array, shard: ShardInfo, name: str, where: str) -> None:
    """Refuse, before allocating, an array whose stored shape is not the one the manifest records for it, or whose
    size would not fit in this machine's memory (hostile or damaged metadata)."""
    entry = shard.arrays.get(name)
    if entry is not None and list(array.shape) != list(entry["shape"]):
        raise MangoError(f"{where}: stored shape {list(array.shape)} differs from the manifest's {entry['shape']}")
    size = int(np.prod(array.shape, dtype=np.float64) * array.dtype.itemsize)
    if size > _memory_bytes():
        raise MangoError(f"{where}: declares {size / 2**30:.1f} GiB, more than this machine's memory; refusing "
                         "to read it")  # fmt: skip


def _read_metadata(root: str, rel: str) -> object:
    where = join(root, rel)
    if is_url(root):
        return files.parse_json(files.read_url_bytes(where, "zarr metadata", files.MAX_JSON_BYTES), where)
    return files.read_json(where, "zarr metadata")


def metadata_problems(root: str, shard: ShardInfo) -> list[str]:
    """Where a shard's per-array ``zarr.json`` disagrees with its consolidated metadata (Mango reads the latter,
    plain zarr readers the former, so both must say the same), or cannot be read."""
    base = join(root, shard.path)
    try:
        top = _read_metadata(root, f"{shard.path}/zarr.json")
        consolidated = top["consolidated_metadata"]["metadata"]
        if not isinstance(consolidated, dict):
            raise TypeError("not an object")
    except MangoError as exc:
        return [str(exc)]
    except (OSError, KeyError, TypeError) as exc:
        return [f"{base}/zarr.json: has no usable consolidated metadata ({type(exc).__name__}: {exc})"]
    problems = []
    for name, entry in consolidated.items():
        if not isinstance(entry, dict):
            problems.append(f"{base}/zarr.json: consolidated metadata of {name!r} is not an object")
            continue
        try:
            files.component(name.replace("/", "_"), "consolidated metadata name", base)
            own = _read_metadata(root, f"{shard.path}/{name}/zarr.json")
        except MangoError as exc:
            problems.append(str(exc))
            continue
        except OSError as exc:
            problems.append(f"{base}/{name}/zarr.json: cannot be read ({exc})")
            continue
        expected = {k: v for k, v in entry.items() if k != "consolidated_metadata"}
        if isinstance(own, dict):
            own = {k: v for k, v in own.items() if k != "consolidated_metadata"}
        if own != expected:
            problems.append(f"{base}/{name}/zarr.json: differs from the shard's consolidated metadata (which Mango "
                            "reads); plain zarr readers would see other shapes or codecs")  # fmt: skip
    return problems


def refuse_links_out(root: str, shard_dir: str) -> None:
    """A shard (or any file in it) that is a symbolic link leading outside the dataset directory is refused."""
    base = os.path.realpath(root)
    for where in [shard_dir, *(os.path.join(d, f) for d, dirs, names in os.walk(shard_dir) for f in names + dirs)]:
        if os.path.islink(where) or where == shard_dir:
            real = os.path.realpath(where)
            if real != base and not real.startswith(base + os.sep):
                raise MangoError(f"{where}: leads outside the dataset ({real}); refusing to read it")
