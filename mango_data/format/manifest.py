"""The manifest: reading ``manifest.json`` (a regular file, bounded in size) and checking its structure, as every
reader relies on it. See docs/format.md."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import PurePosixPath

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_data.factorization import is_file_reference, unrecorded_factorization
from mango_data.format import spec as fmt
from mango_data.relabel import GoalSampling, RewardSpec


def join(root: str, rel: str) -> str:
    return root.rstrip("/") + "/" + rel


def is_url(path: str) -> bool:
    return "://" in path


def _read_manifest_bytes(root: str, where: str) -> bytes:
    """The manifest's bytes: a regular file (never a FIFO or device), at most ``files.MAX_JSON_BYTES``."""
    if is_url(root):
        try:
            return files.read_url_bytes(where, "manifest", files.MAX_JSON_BYTES, named=root)
        except FileNotFoundError:
            raise MangoError(f"{root}: not a Mango dataset (no {fmt.MANIFEST})") from None
    if not os.path.lexists(where):
        raise MangoError(f"{root}: not a Mango dataset (no {fmt.MANIFEST})")
    return files.read_bytes(where, "manifest", files.MAX_JSON_BYTES)


def safe_relative(root: str, rel: object) -> str:
    """A shard path from the manifest, refused if it could leave the dataset directory."""
    if not isinstance(rel, str) or not fmt.SHARD_PATH_RE.match(rel):
        raise MangoError(
            f"{root}: manifest names shard path {rel!r}; shard paths must look like shards/shard-00000.zarr"
        )
    p = PurePosixPath(rel)
    assert not p.is_absolute() and ".." not in p.parts
    return rel


def load_manifest(root: str) -> dict:
    where = join(root, fmt.MANIFEST)
    try:
        data = _read_manifest_bytes(root, where)
    except OSError as exc:
        raise MangoError(f"{where}: cannot be read: {exc}") from None
    manifest = files.parse_json(data, where)
    if not isinstance(manifest, dict) or manifest.get("format") != fmt.FORMAT:
        raise MangoError(f"{where}: not a Mango manifest (format is not {fmt.FORMAT!r})")
    version = manifest.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise MangoError(f"{where}: format_version {version!r} is not a format version")
    if version > fmt.FORMAT_VERSION:
        raise MangoError(
            f"{where}: format_version {version!r} is newer than this mango-data reads "
            f"({fmt.FORMAT_VERSION}); upgrade mango-data"
        )
    missing = [
        k for k in ("content_sha256", "rows", "episodes", "agents", "shards", "params", "arrays") if k not in manifest
    ]
    if missing:
        raise MangoError(f"{where}: missing key(s) {', '.join(missing)}")
    _check_structure(manifest, where)
    return manifest


def _is_column(c: object) -> bool:
    return isinstance(c, int) and not isinstance(c, bool) and 0 <= c < 1 << 31


def _check_structure(m: dict, where: str) -> None:
    """The manifest's shape, as readers rely on it: a MangoError naming the first entry that is off."""

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise MangoError(f"{where}: malformed manifest: {what}")

    def array_entry(entry: object, what: str) -> None:
        need(isinstance(entry, dict), f"{what} is not an object")
        assert isinstance(entry, dict)
        need(isinstance(entry.get("shape"), list) and all(numbers.is_count(x) for x in entry["shape"]),
             f"{what}.shape is not a list of sizes (integers in [0, 2**40])")  # fmt: skip
        need(isinstance(entry.get("dtype"), str), f"{what}.dtype is not a string")
        need(isinstance(entry.get("sha256"), str), f"{what}.sha256 is not a string")

    for key in ("rows", "episodes"):
        need(numbers.is_count(m[key]), f"{key} is not a count (an integer in [0, 2**40])")
    need(isinstance(m["content_sha256"], str), "content_sha256 is not a string")
    need(isinstance(m["params"], dict), "params is not an object")
    need(isinstance(m["arrays"], dict), "arrays is not an object")
    for name, entry in m["arrays"].items():
        array_entry(entry, f"arrays[{name!r}]")
    need(isinstance(m["agents"], list) and bool(m["agents"]), "agents is not a non-empty list")
    for k, a in enumerate(m["agents"]):
        need(isinstance(a, dict), f"agents[{k}] is not an object")
        need(isinstance(a.get("name"), str), f"agents[{k}].name is not a string")
        for key in ("joints", "obs_names"):
            need(isinstance(a.get(key), list), f"agents[{k}].{key} is not a list")
        for key in ("obs_columns", "action_columns"):
            cols = a.get(key)
            need(isinstance(cols, list) and all(_is_column(c) for c in cols),
                 f"agents[{k}].{key} is not a list of column indices")  # fmt: skip
        for key in ("joints", "obs_names"):
            need(all(isinstance(x, str) for x in a[key]), f"agents[{k}].{key} is not a list of strings")
        need(len(a["obs_names"]) == len(a["obs_columns"]), f"agents[{k}] has {len(a['obs_names'])} obs_names for "
             f"{len(a['obs_columns'])} obs_columns")  # fmt: skip
        need(a.get("camera") is None or isinstance(a["camera"], str), f"agents[{k}].camera is not a string")
        if a.get("camera"):  # exports name files by it (LeRobot's videos/observation.images.<camera>/)
            try:
                files.component(a["camera"], f"agents[{k}].camera")
            except MangoError as exc:
                need(False, str(exc))
    _check_description(m, need)
    need(isinstance(m["shards"], list) and bool(m["shards"]), "shards is not a non-empty list")
    for i, shard in enumerate(m["shards"]):
        need(isinstance(shard, dict), f"shards[{i}] is not an object")
        for key in ("rows", "episodes", "row_offset"):
            need(numbers.is_count(shard.get(key)), f"shards[{i}].{key} is not a count (an integer in [0, 2**40])")
        need(isinstance(shard.get("arrays"), dict), f"shards[{i}].arrays is not an object")
        for name, entry in shard["arrays"].items():
            array_entry(entry, f"shards[{i}].arrays[{name!r}]")


def _numbers(x: object) -> bool:
    """A number or a (nested) list of numbers, as the manifest's stats hold."""
    if isinstance(x, list):
        return all(_numbers(v) for v in x)
    return isinstance(x, int | float) and not isinstance(x, bool)


def _check_description(m: dict, need: Callable[[bool, str], None]) -> None:
    """The fields that say what the dataset is and how it was made, with the types every reader relies on."""

    def text(x: object) -> bool:
        return isinstance(x, str)

    need(text(m.get("name")), "name is not a string")
    need(m.get("kind", "joint-control") in ("joint-control", "multi-entity"), "kind is not joint-control or "
         "multi-entity")  # fmt: skip
    described = m.get("dataset")
    need(described is None or (isinstance(described, dict) and all(
        described.get(k) is None or text(described[k]) for k in ("name", "split", "env"))),
        "dataset is not an object of name, split and env strings")  # fmt: skip
    need(m.get("recipe") is None or text(m["recipe"]), "recipe is not a string")
    sources = m.get("source", [])
    need(isinstance(sources, list) and all(isinstance(f, dict) and text(f.get("name")) and text(f.get("sha256"))
                                           for f in sources), "source is not a list of files with a name and a sha256")
    stats = m.get("stats", {})
    need(isinstance(stats, dict) and all(isinstance(v, dict) and all(_numbers(x) for x in v.values())
                                         for v in stats.values()), "stats is not an object of per-array numbers")
    params = m["params"]
    need(text(params.get("factorization")), "params.factorization is not a string")
    if params.get("factorization_definition") is None and is_file_reference(params["factorization"]):
        need(False, unrecorded_factorization(params["factorization"]))  # self-contained: never opened as a file
    env = (described or {}).get("env")
    need(env is None or ":" not in env, f"dataset.env {env!r} holds ':', which makes gymnasium import the module "
         "before it; a manifest never makes Mango load code or files it names")  # fmt: skip
    for key in ("neighbour_depth", "seed"):
        need(key not in params or numbers.is_count(params[key], numbers.SEED_MAX), f"params.{key} is not a count")
    cameras = params.get("global_cameras", [])
    need(isinstance(cameras, list) and all(text(c) for c in cameras), "params.global_cameras is not a list of names")
    for c in cameras:
        try:
            files.component(c, "params.global_cameras entry")
        except MangoError as exc:
            need(False, str(exc))
    fit = params.get("image_fit")
    need(fit is None or fit in fmt.IMAGE_FITS, f"params.image_fit is not one of {', '.join(fmt.IMAGE_FITS)}")
    for key, spec in (("goals", GoalSampling), ("reward", RewardSpec)):
        value = params.get(key)
        need(isinstance(value, dict), f"params.{key} is not an object")
        assert isinstance(value, dict)
        try:
            spec(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        except (TypeError, MangoError) as exc:
            need(False, f"params.{key} is unusable ({exc})")

