"""Mango shard format v1: names, chunking, codecs, hashing. See docs/format.md.

A dataset is a directory (or fsspec URL) holding ``manifest.json`` and ``shards/shard-00000.zarr``, ... Every shard is
a zarr v3 group of whole episodes. Arrays are time-first and chunked along time only; each zarr shard file holds
``BLOCK_ROWS`` rows in inner chunks of about ``TARGET_CHUNK_BYTES``, compressed with zstd (fast level -1, with its
frame checksum).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import re
from collections.abc import Iterable

import numpy as np
from zarr.codecs import Crc32cCodec, ZstdCodec

from mango_data.errors import MangoError

FORMAT = "mango-shards"
FORMAT_VERSION = 2  # 2: content_sha256 also covers what the dataset is (see ``description``)
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
DEFAULT_SHARD_ROWS = 1_000_000
TARGET_CHUNK_BYTES = 2 << 20
BLOCK_ROWS = 1 << 16  # rows per zarr shard file (and per write) in every array
ZSTD_LEVEL = -1  # zstd's fast mode: float states barely compress at any level; see docs/format.md

IMAGE_FITS = ("crop", "pad", "stretch")  # how a non-square camera frame becomes S×S (mango_data.images)
EPISODE_ENDS = "meta/episode_ends"
SHARD_PATH_RE = re.compile(r"^shards/shard-\d{5,}\.zarr$")


LATEST_EPOCH = 253402300799  # 9999-12-31T23:59:59Z, the last second an ISO 8601 date can write


def created() -> str | None:
    """The manifest's ``created`` time: none by default, so the same command on the same input writes the same bytes
    whenever it runs; where ``SOURCE_DATE_EPOCH`` (the Reproducible Builds convention: whole seconds since
    1970-01-01 UTC) is set, that time in ISO 8601, UTC. An empty value counts as unset; any other value that is not a
    whole number of seconds is refused (checked before a dataset is written, ``mango_data.format.publish``)."""
    text = os.environ.get("SOURCE_DATE_EPOCH", "")
    if not text:
        return None
    if not (text.isascii() and text.isdigit()) or len(text) > 12 or int(text) > LATEST_EPOCH:
        shown = text if len(text) <= 40 else text[:40] + "…"
        raise MangoError(f"SOURCE_DATE_EPOCH={shown!r} is not a whole number of seconds since 1970-01-01 UTC "
                         f"(0 to {LATEST_EPOCH})")  # fmt: skip
    return dt.datetime.fromtimestamp(int(text), dt.UTC).isoformat(timespec="seconds")


def shard_path(index: int) -> str:
    return f"{SHARD_DIR}/shard-{index:05d}.zarr"


def compressors() -> list:
    return [ZstdCodec(level=ZSTD_LEVEL, checksum=True)]


def array_compressors(name: str, dtype: np.dtype) -> list:
    """The codecs an array's chunks are written with: zstd (``compressors()``) for integer, boolean and image arrays
    and rewards, which shrink many times over; only a CRC-32C checksum for the other floating-point arrays (states,
    observations, goals, actions, proprioception), which zstd does not shrink (antmaze states: 100.0 % of their bytes
    at level -1, 93.8 % at level 1; actions 94 % at level -1) but would cost a compression and a decompression pass
    each time (zstd -1 encodes about 1 GB/s, CRC-32C 11 GB/s here). Either way a damaged chunk fails to decode.
    Codecs do not enter any hash; readers take any of them."""
    if np.dtype(dtype).kind == "f" and not name.endswith("reward"):
        return [Crc32cCodec()]
    return compressors()


def chunk_rows(row_bytes: int) -> int:
    """Rows per chunk: the power of two that brings a chunk nearest ``TARGET_CHUNK_BYTES``."""
    rows = TARGET_CHUNK_BYTES / max(1, row_bytes)
    return int(2 ** max(0, round(math.log2(rows))))


def joint_control_array_names(num_agents: int) -> list[str]:
    """Every array of a joint-control shard, in the fixed order used by hashes."""
    names = [EPISODE_ENDS, "data/state", "data/action", "data/valid", "data/goal_index", "data/goal", "data/reward"]
    for k in range(num_agents):
        names += [f"data/agents/{k}/obs", f"data/agents/{k}/action", f"data/agents/{k}/goal"]
    return names


IMAGE_BLOCK_ROWS = 1 << 12  # rows per zarr shard file (and per write) in datasets with images: ~48 MiB at 64x64


def multi_entity_array_names(agents: list[dict], global_cameras: list[str], stages: bool) -> list[str]:
    """Every array of a multi-entity (manipulation) shard, in the fixed order used by hashes. ``agents`` are the
    manifest's agent entries (``camera`` set for those with an image)."""
    names = [EPISODE_ENDS, "data/state", "data/action", "data/valid", "data/success", "data/goal_index", "data/goal",
             "data/reward"]  # fmt: skip
    if stages:
        names.append("data/stage_goal_index")
    for k, agent in enumerate(agents):
        names += [f"data/agents/{k}/obs", f"data/agents/{k}/action", f"data/agents/{k}/goal"]
        if agent.get("camera"):
            names.append(f"data/agents/{k}/image")
    names += [f"data/images/{c}" for c in global_cameras]
    return names


def expected_array_names(manifest: dict) -> list[str]:
    """The arrays a manifest's kind and agents call for."""
    if manifest.get("kind") == "multi-entity":
        params = manifest.get("params", {})
        return multi_entity_array_names(
            manifest["agents"], list(params.get("global_cameras", [])), bool(params.get("goal_stages"))
        )
    return joint_control_array_names(len(manifest["agents"]))


def array_digest(blocks: Iterable[np.ndarray]) -> str:
    """sha256 over the C-order bytes of consecutive blocks of one array."""
    h = hashlib.sha256()
    for block in blocks:
        h.update(np.ascontiguousarray(block).data)
    return h.hexdigest()


def canonical_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def description(manifest: dict) -> dict:
    """What a dataset *is*, beyond its arrays: the fields that change how it is used (``fit`` picks OGBench's
    hyperparameters by the dataset's name, ``eval`` the simulator by its env). Format v2 hashes them into
    ``content_sha256``, so editing any of them breaks the pin."""
    return {
        "kind": manifest.get("kind", "joint-control"),
        "dataset": manifest.get("dataset"),
        "recipe": manifest.get("recipe"),
        "rows": manifest.get("rows"),
        "episodes": manifest.get("episodes"),
    }


def content_sha256(params: dict, agents: list[dict], arrays: dict[str, dict], described: dict | None = None) -> str:
    """The dataset's identity: a hash over each logical array's decoded bytes (in the fixed order), their shapes and
    dtypes, the agents' columns, the conversion parameters and (format v2, ``described``) what the dataset is.
    Compression, chunking, shard size, worker count, the output's name and creation time do not enter it.
    ``arrays`` maps name -> {shape, dtype, sha256} of the logical (all-shard) array, with ``meta/episode_ends``
    taken dataset-global."""
    body = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION if described is not None else 1,
        "params": params,
        "agents": agents,
        "arrays": [[name, a["dtype"], a["shape"], a["sha256"]] for name, a in arrays.items()],
    }
    if described is not None:
        body["description"] = described
    return hashlib.sha256(canonical_json(body)).hexdigest()


def manifest_content_sha256(manifest: dict) -> str:
    """The ``content_sha256`` a manifest's own fields give (format v1 manifests did not hash their description)."""
    described = description(manifest) if manifest.get("format_version", 1) >= 2 else None
    return content_sha256(manifest["params"], manifest["agents"], manifest["arrays"], described)
