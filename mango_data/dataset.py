"""Reading and validating Mango datasets (local directories or fsspec URLs)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import PurePosixPath

import numpy as np
import zarr

from mango_data import files
from mango_data import format as fmt
from mango_data.errors import MangoError


@dataclass(frozen=True)
class AgentInfo:
    name: str
    joints: tuple[str, ...]
    obs_columns: tuple[int, ...]  # columns of data/state that make this agent's observation
    obs_names: tuple[str, ...]
    action_columns: tuple[int, ...]  # columns of data/action this agent controls
    camera: str | None = None  # multi-entity: the camera whose frames are data/agents/<k>/image


@dataclass(frozen=True)
class ShardInfo:
    path: str
    rows: int
    episodes: int
    row_offset: int  # dataset-global row of the shard's first row
    arrays: dict  # name -> {shape, dtype, sha256}


def _join(root: str, rel: str) -> str:
    return root.rstrip("/") + "/" + rel


def _is_url(path: str) -> bool:
    return "://" in path


def _read_manifest_bytes(root: str, where: str) -> bytes:
    """The manifest's bytes: a regular file (never a FIFO or device), at most ``files.MAX_JSON_BYTES``."""
    if _is_url(root):
        import fsspec

        try:
            with fsspec.open(where, "rb") as f:
                data = f.read(files.MAX_JSON_BYTES + 1)
        except FileNotFoundError:
            raise MangoError(f"{root}: not a Mango dataset (no {fmt.MANIFEST})") from None
        if len(data) > files.MAX_JSON_BYTES:
            raise MangoError(f"{where}: more than the {files.MAX_JSON_BYTES:,} bytes a manifest may have")
        return data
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
    where = _join(root, fmt.MANIFEST)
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
        need(isinstance(entry.get("shape"), list) and all(isinstance(x, int) for x in entry["shape"]),
             f"{what}.shape is not a list of integers")  # fmt: skip
        need(isinstance(entry.get("dtype"), str), f"{what}.dtype is not a string")
        need(isinstance(entry.get("sha256"), str), f"{what}.sha256 is not a string")

    for key in ("rows", "episodes"):
        need(isinstance(m[key], int) and not isinstance(m[key], bool) and m[key] >= 0, f"{key} is not a count")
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
    _check_description(m, need)
    need(isinstance(m["shards"], list) and bool(m["shards"]), "shards is not a non-empty list")
    for i, shard in enumerate(m["shards"]):
        need(isinstance(shard, dict), f"shards[{i}] is not an object")
        for key in ("rows", "episodes", "row_offset"):
            need(isinstance(shard.get(key), int) and shard[key] >= 0, f"shards[{i}].{key} is not a count")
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
    from mango_data.relabel import GoalSampling, RewardSpec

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
    for key in ("neighbour_depth", "seed"):
        need(key not in params or (isinstance(params[key], int) and not isinstance(params[key], bool)
                                   and params[key] >= 0), f"params.{key} is not a count")  # fmt: skip
    cameras = params.get("global_cameras", [])
    need(isinstance(cameras, list) and all(text(c) for c in cameras), "params.global_cameras is not a list of names")
    for c in cameras:
        try:
            files.component(c, "params.global_cameras entry")
        except MangoError as exc:
            need(False, str(exc))
    for key, spec in (("goals", GoalSampling), ("reward", RewardSpec)):
        value = params.get(key)
        need(isinstance(value, dict), f"params.{key} is not an object")
        assert isinstance(value, dict)
        try:
            spec(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        except (TypeError, MangoError) as exc:
            need(False, f"params.{key} is unusable ({exc})")


Identity = tuple[int, ...]
READ_BLOCKS = 4  # zarr shard files per read in Dataset.array: zarr decodes their chunks in parallel


def _identity(root: str) -> Identity | None:
    """What a local dataset directory is right now: its inode and its manifest's inode, size and mtime (None for
    URLs, or when nothing is there). A ``--force`` replacement changes it, an in-place manifest edit too."""
    if _is_url(root):
        return None
    try:
        d, m = os.stat(root), os.stat(os.path.join(root, fmt.MANIFEST))
    except OSError:
        return ()
    return (d.st_dev, d.st_ino, m.st_ino, m.st_size, m.st_mtime_ns)


class Dataset:
    """A Mango dataset: episodes, agents and arrays, read lazily from its shards.

    A local dataset remembers what its directory was when the manifest was read; every read checks it afterwards,
    so a dataset replaced meanwhile (``convert --force``) is a MangoError, never arrays of one version mixed with
    another's, or with the zeros zarr would return for chunks already deleted."""

    def __init__(self, root: str, manifest: dict, identity: Identity | None = None) -> None:
        self.root = root
        self.manifest = manifest
        self.identity = identity
        self.agents = tuple(
            AgentInfo(
                a["name"],
                tuple(a["joints"]),
                tuple(a["obs_columns"]),
                tuple(a["obs_names"]),
                tuple(a["action_columns"]),
                a.get("camera"),
            )
            for a in manifest["agents"]
        )
        self.shards = tuple(
            ShardInfo(safe_relative(root, s["path"]), s["rows"], s["episodes"], s["row_offset"], s["arrays"])
            for s in manifest["shards"]
        )
        self._groups: dict[str, zarr.Group] = {}
        self._arrays: dict[tuple[str, str], zarr.Array] = {}

    def __repr__(self) -> str:
        return (
            f"Dataset({self.root!r}, rows={self.num_rows}, episodes={self.num_episodes}, "
            f"agents={[a.name for a in self.agents]}, content_sha256={self.content_sha256[:12]}…)"
        )

    @property
    def content_sha256(self) -> str:
        return self.manifest["content_sha256"]

    @property
    def num_rows(self) -> int:
        return int(self.manifest["rows"])

    @property
    def num_episodes(self) -> int:
        return int(self.manifest["episodes"])

    @property
    def array_names(self) -> list[str]:
        return list(self.manifest["arrays"])

    def group(self, shard: ShardInfo) -> zarr.Group:
        if shard.path not in self._groups:
            where = _join(self.root, shard.path)
            if not _is_url(self.root):
                _refuse_links_out(self.root, where)
            try:
                self._groups[shard.path] = zarr.open_group(where, mode="r", zarr_format=3)
            except FileNotFoundError:
                raise MangoError(f"{where}: shard is missing") from None
            except Exception as exc:  # zarr raises assorted errors for damaged group metadata
                raise MangoError(f"{where}: cannot open shard: {type(exc).__name__}: {exc}") from None
        return self._groups[shard.path]

    def check_unchanged(self) -> None:
        """A MangoError if the dataset directory is no longer the one this was opened from."""
        if self.identity is not None and _identity(self.root) != self.identity:
            raise MangoError(f"{self.root}: was replaced while being read (by a --force conversion?); open it again")

    def shard_array(self, shard: ShardInfo, name: str) -> np.ndarray:
        return self._read(shard, name, slice(None))

    def _read(self, shard: ShardInfo, name: str, rows: slice) -> np.ndarray:
        """Rows ``rows`` of ``name`` in ``shard``; a missing array or a chunk that fails to decode (bad checksum,
        truncated file, broken metadata) is a MangoError naming the shard and the array; so is a dataset replaced
        while this read it."""
        try:
            data = self._read_unchecked(shard, name, rows)
        except MangoError:
            self.check_unchanged()  # files gone because the dataset was replaced are not damage
            raise
        self.check_unchanged()
        return data

    def _zarr_array(self, shard: ShardInfo, name: str) -> zarr.Array:
        """The zarr array ``name`` of ``shard``, opened (and its declared size checked) once."""
        key = (shard.path, name)
        if key not in self._arrays:
            group = self.group(shard)
            where = f"{_join(self.root, shard.path)}/{name}"
            try:
                array = group[name]
            except KeyError:
                raise MangoError(f"{_join(self.root, shard.path)}: has no array {name!r}") from None
            except Exception as exc:  # zarr raises assorted errors for broken array metadata
                raise MangoError(f"{where}: cannot be opened ({type(exc).__name__}: {exc})") from None
            check_declared_size(array, shard, name, where)
            self._arrays[key] = array
        return self._arrays[key]

    def _read_unchecked(self, shard: ShardInfo, name: str, rows: slice) -> np.ndarray:
        array = self._zarr_array(shard, name)
        where = f"{_join(self.root, shard.path)}/{name}"
        try:
            return array[rows]
        except Exception as exc:  # a corrupt chunk surfaces as whatever the codec raises
            first = str(exc).splitlines()[0] if str(exc) else ""
            raise MangoError(f"{where}: cannot be decoded (truncated or corrupt? {type(exc).__name__}: "
                             f"{first})") from None  # fmt: skip

    @property
    def episode_ends(self) -> np.ndarray:
        """Dataset-global cumulative episode ends (int64 [E])."""
        return self.array(fmt.EPISODE_ENDS)

    def check_identity(self) -> None:
        """A MangoError unless ``content_sha256`` is the hash of what the manifest says: the arrays' checksums, the
        params, the agents and (format v2) what the dataset is (kind, dataset, env, recipe, counts). Cheap: no array
        is read. With ``array``'s checks, everything a reader uses is then pinned by ``content_sha256``."""
        if fmt.manifest_content_sha256(self.manifest) != self.content_sha256:
            raise MangoError(f"{_join(self.root, fmt.MANIFEST)}: content_sha256 does not match the manifest's "
                             "arrays, params and description (edited?); refusing to use it")  # fmt: skip

    def array(self, name: str, verify: bool = True) -> np.ndarray:
        """The whole logical array ``name`` (all shards; ``meta/episode_ends`` made dataset-global).

        ``verify``: hash the decoded bytes while reading (in a second thread, a block behind the decoder: one pass,
        since the logical checksum is over the shards' bytes in order) and refuse them unless they have the
        manifest's checksum, which ``content_sha256`` covers (``check_identity``). Only on a mismatch are the
        shards' own checksums computed, from the values already read, to name the shard. A MangoError names it."""
        if name not in self.manifest["arrays"]:
            raise MangoError(f"{self.root}: no array {name!r}; arrays: {', '.join(self.array_names)}")
        logical = hashlib.sha256()
        parts = []
        hash_blocks = verify and name != fmt.EPISODE_ENDS  # episode ends are hashed dataset-global, at the end
        with ThreadPoolExecutor(max_workers=1) as hasher:  # one thread: updates stay in row order
            pending = []
            for shard in self.shards:
                entry = shard.arrays.get(name)
                if entry is None:
                    raise MangoError(f"{_join(self.root, shard.path)}: the manifest's shard entry lacks {name!r}")
                rows = int(entry["shape"][0]) if entry["shape"] else 0
                step = READ_BLOCKS * (fmt.IMAGE_BLOCK_ROWS if _is_image(name) else fmt.BLOCK_ROWS)
                blocks = []
                for lo in range(0, max(rows, 1), step):
                    block = np.ascontiguousarray(self._read(shard, name, slice(lo, lo + step)))
                    blocks.append(block)
                    if hash_blocks:
                        pending.append(hasher.submit(logical.update, block.data))
                part = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
                parts.append(part + shard.row_offset if name == fmt.EPISODE_ENDS else part)
            for f in pending:
                f.result()
        whole = parts[0] if len(parts) == 1 else np.concatenate(parts)
        if verify:
            if name == fmt.EPISODE_ENDS:
                logical.update(np.ascontiguousarray(whole).data)
            if logical.hexdigest() != self.manifest["arrays"][name]["sha256"]:
                raise MangoError(self._mismatch(name, parts))
        return whole

    def _mismatch(self, name: str, parts: list[np.ndarray]) -> str:
        """The message for an array that does not hash to the manifest's checksum: the first shard whose values
        differ from its entry's, or the whole array."""
        for shard, part in zip(self.shards, parts, strict=True):
            local = part - shard.row_offset if name == fmt.EPISODE_ENDS else part
            if hashlib.sha256(np.ascontiguousarray(local).data).hexdigest() != shard.arrays[name]["sha256"]:
                return (f"{_join(self.root, shard.path)}/{name}: checksum mismatch (the stored values are not the "
                        "ones the manifest records); run mango-data validate --deep")  # fmt: skip
        return (f"{self.root}: array {name} does not match the manifest's checksum of the whole array; run "
                "mango-data validate --deep")  # fmt: skip

    def shard_episode_ends(self) -> list[np.ndarray]:
        """Each shard's dataset-global episode ends (reads only ``meta/episode_ends``)."""
        return [self.shard_array(s, fmt.EPISODE_ENDS) + s.row_offset for s in self.shards]

    def episodes_array(self, name: str, episodes: np.ndarray) -> np.ndarray:
        """The rows of ``episodes`` (in the order given) of the logical array ``name``, reading only the shards that
        hold them and, in each, only the chunks their row ranges touch."""
        if name not in self.manifest["arrays"]:
            raise MangoError(f"{self.root}: no array {name!r}; arrays: {', '.join(self.array_names)}")
        per_shard = self.shard_episode_ends()
        counts = np.cumsum([0] + [len(e) for e in per_shard])
        parts = []
        for e in np.asarray(episodes, dtype=np.int64):
            if not 0 <= e < counts[-1]:
                raise MangoError(f"{self.root}: episode {e} out of range (0..{counts[-1] - 1})")
            k = int(np.searchsorted(counts, e, side="right") - 1)
            shard, local = self.shards[k], int(e - counts[k])
            ends = per_shard[k] - shard.row_offset
            lo, hi = (int(ends[local - 1]) if local else 0), int(ends[local])
            parts.append(self._read(shard, name, slice(lo, hi)))
        return np.concatenate(parts)

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Every per-row array of episode ``index``, as a dict of numpy arrays."""
        if not 0 <= index < self.num_episodes:
            raise MangoError(f"{self.root}: episode {index} out of range (0..{self.num_episodes - 1})")
        first = 0
        for shard in self.shards:
            if index < first + shard.episodes:
                ends = self.shard_array(shard, fmt.EPISODE_ENDS)
                e = index - first
                lo, hi = (int(ends[e - 1]) if e else 0), int(ends[e])
                return {name: self._read(shard, name, slice(lo, hi)) for name in self.array_names
                        if name != fmt.EPISODE_ENDS}  # fmt: skip
            first += shard.episodes
        raise AssertionError("episode counts in the manifest do not add up")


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
    where = _join(root, rel)
    if _is_url(root):
        import fsspec

        with fsspec.open(where, "rb") as f:
            return files.parse_json(f.read(files.MAX_JSON_BYTES + 1), where)
    return files.read_json(where, "zarr metadata")


def metadata_problems(ds: Dataset, shard: ShardInfo) -> list[str]:
    """Where a shard's per-array ``zarr.json`` disagrees with its consolidated metadata (Mango reads the latter,
    plain zarr readers the former, so both must say the same), or cannot be read."""
    base = _join(ds.root, shard.path)
    try:
        root = _read_metadata(ds.root, f"{shard.path}/zarr.json")
        consolidated = root["consolidated_metadata"]["metadata"]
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
            own = _read_metadata(ds.root, f"{shard.path}/{name}/zarr.json")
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


def _refuse_links_out(root: str, shard_dir: str) -> None:
    """A shard (or any file in it) that is a symbolic link leading outside the dataset directory is refused."""
    base = os.path.realpath(root)
    for where in [shard_dir, *(os.path.join(d, f) for d, dirs, names in os.walk(shard_dir) for f in names + dirs)]:
        if os.path.islink(where) or where == shard_dir:
            real = os.path.realpath(where)
            if real != base and not real.startswith(base + os.sep):
                raise MangoError(f"{where}: leads outside the dataset ({real}); refusing to read it")


def open_dataset(path: str) -> Dataset:
    """Open the Mango dataset at ``path`` (a directory or an fsspec URL such as ``s3://bucket/ds``)."""
    root = str(path)
    for _ in range(10):
        before = _identity(root)
        manifest = load_manifest(root)
        if _identity(root) == before:  # the manifest read is the one of the directory identified
            return Dataset(root, manifest, before)
    raise MangoError(f"{root}: is being replaced over and over while it is opened; try again later")


@dataclass
class ValidationReport:
    path: str
    problems: list[str] = field(default_factory=list)
    arrays_checked: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def validate(path: str, deep: bool = False) -> ValidationReport:
    """Check structure, shapes and dtypes, episode bounds, goal indices, derived arrays and every checksum.

    ``deep`` (``mango_data.deep``) also finds what was changed: each array is re-hashed and recomputed from the
    arrays, goal draw and reward spec it derives from, and each problem names the array and its first bad row."""
    root = str(path)
    report = ValidationReport(root)
    try:
        ds = open_dataset(root)
    except MangoError as exc:
        report.problems.append(str(exc))
        return report
    if deep:
        from mango_data.deep import check_deep

        check_deep(ds, report)
    else:
        _check(ds, report)
    try:
        ds.check_unchanged()
    except MangoError as exc:  # what was read may come from two versions: that is the only finding
        report.problems[:] = [str(exc)]
    return report


def _check(ds: Dataset, report: ValidationReport) -> None:
    from mango_data.convert import derived_stats
    from mango_data.factorization import load_factorization
    from mango_data.relabel import RewardSpec, goal_reward

    root = ds.root
    m = ds.manifest
    problems = report.problems
    n = ds.num_rows
    multi = m.get("kind") == "multi-entity"
    try:
        names = fmt.expected_array_names(m)
    except (KeyError, TypeError) as exc:
        problems.append(f"{root}: manifest agents or params are unusable: {exc}")
        return
    if list(m["arrays"]) != names:
        problems.append(f"{root}: manifest arrays {list(m['arrays'])} differ from the format's {names}")
        return

    offset = 0
    for shard in ds.shards:
        if shard.row_offset != offset:
            problems.append(f"{shard.path}: row_offset {shard.row_offset}, expected {offset}")
        offset += shard.rows
    if offset != n:
        problems.append(f"{root}: shards hold {offset} rows, manifest says {n}")

    unreadable = []
    for shard in ds.shards:
        try:
            ds.group(shard)
        except MangoError as exc:
            unreadable.append(str(exc))
    if unreadable:
        problems.extend(unreadable)
        return
    for shard in ds.shards:
        problems.extend(metadata_problems(ds, shard))

    logical = {name: hashlib.sha256() for name in names}
    full: dict[str, np.ndarray] = {}
    keep = {"data/state", "data/action", "data/valid", "data/goal_index", "data/goal", "data/reward", fmt.EPISODE_ENDS,
            "data/success", "data/stage_goal_index"}  # fmt: skip
    for name in names:
        parts = []
        for shard in ds.shards:
            where = f"{_join(root, shard.path)}/{name}"
            entry = shard.arrays.get(name)
            if entry is None:
                problems.append(f"{where}: missing from the manifest's shard entry")
                continue
            try:
                z = ds.group(shard)[name]
                check_declared_size(z, shard, name, where)
                data = z[...]
            except KeyError:
                problems.append(f"{where}: array missing")
                continue
            except MangoError as exc:
                problems.append(str(exc))
                continue
            except Exception as exc:  # a corrupt chunk surfaces as whatever the codec raises
                problems.append(f"{where}: cannot be decoded ({type(exc).__name__}: {exc})")
                continue
            report.arrays_checked += 1
            if list(data.shape) != entry["shape"] or data.dtype.name != entry["dtype"]:
                problems.append(
                    f"{where}: shape {list(data.shape)} {data.dtype.name}, manifest says {entry['shape']} "
                    f"{entry['dtype']}"
                )
                continue
            digest = hashlib.sha256(np.ascontiguousarray(data).data).hexdigest()
            if digest != entry["sha256"]:
                problems.append(f"{where}: checksum mismatch (sha256 {digest[:12]}…, manifest {entry['sha256'][:12]}…)")
            if name == fmt.EPISODE_ENDS:
                if (
                    len(data) != shard.episodes
                    or len(data) == 0
                    or data[-1] != shard.rows
                    or np.any(np.diff(data) <= 0)
                    or data[0] <= 0
                ):
                    problems.append(
                        f"{where}: episode ends {data[:3]}… do not cut {shard.rows} rows into "
                        f"{shard.episodes} increasing episodes"
                    )
                data = data + shard.row_offset
            elif data.shape[0] != shard.rows:
                problems.append(f"{where}: {data.shape[0]} rows, shard has {shard.rows}")
            logical[name].update(np.ascontiguousarray(data).data)
            if not _is_image(name):  # images are only hashed, never held whole
                parts.append(data)
        if name in keep and len(parts) == len(ds.shards):
            full[name] = np.concatenate(parts)
        if name.startswith("data/agents/") and not _is_image(name) and len(parts) == len(ds.shards) and not problems:
            _check_agent_array(root, name, np.concatenate(parts), ds, full, problems)

    if problems:
        return
    arrays_meta = {}
    for name in names:
        entry = m["arrays"][name]
        if logical[name].hexdigest() != entry.get("sha256"):
            problems.append(f"{root}: logical array {name} does not match its manifest checksum")
        arrays_meta[name] = entry
    if problems:
        return

    ends = full[fmt.EPISODE_ENDS]
    valid = full["data/valid"]
    expected_valid = np.ones(n, dtype=bool)
    expected_valid[ends - 1] = False
    if not np.array_equal(valid, expected_valid):
        problems.append(f"{root}: data/valid is not false exactly on each episode's last row")
    gi = full["data/goal_index"]
    if gi.min() < 0 or gi.max() >= n:
        problems.append(f"{root}: data/goal_index outside 0..{n - 1}")
        return
    if not np.array_equal(full["data/goal"], full["data/state"][gi]):
        problems.append(f"{root}: data/goal is not data/state[goal_index]")
    params = m["params"]
    try:
        spec = RewardSpec(**{**params["reward"], "columns": tuple(params["reward"]["columns"])})
        if multi:
            from mango_data.entities import entity_rewards

            reward = entity_rewards(full["data/state"], gi, spec, m["agents"])
            _check_entity_layout(root, m, full, ends, problems)
        else:
            reward = goal_reward(np.arange(n), gi, spec, full["data/state"])
            fact = load_factorization(params["factorization"], params["neighbour_depth"])
            layout = fact.layout_for_width(full["data/state"].shape[1], root)
            expected_agents = [a.to_json() for a in fact.agent_columns(layout)]
            if expected_agents != m["agents"]:
                problems.append(f"{root}: manifest agents differ from factorization {fact.name!r}")
        if not np.array_equal(reward, full["data/reward"]):
            problems.append(f"{root}: data/reward does not match the {spec.kind} reward of goal_index")
    except (KeyError, TypeError, ValueError, MangoError) as exc:
        problems.append(f"{root}: manifest params are unusable: {exc}")
        return
    if fmt.manifest_content_sha256(m) != ds.content_sha256:
        problems.append(f"{root}: content_sha256 does not match the arrays and params")
    stats = derived_stats(full["data/state"], full["data/action"], gi, full["data/reward"], ds.agents)
    if not _stats_match(stats, m.get("stats")):
        problems.append(f"{root}: stats in the manifest do not match the arrays")


def _is_image(name: str) -> bool:
    return name.startswith("data/images/") or name.endswith("/image")


def _check_entity_layout(root: str, m: dict, full: dict, ends: np.ndarray, problems: list[str]) -> None:
    """Multi-entity: the agents' columns tile data/state and data/action in order; stage goals stay in their
    episode, in order."""
    d, a = full["data/state"].shape[1], full["data/action"].shape[1]
    obs = [c for agent in m["agents"] for c in agent["obs_columns"]]
    act = [c for agent in m["agents"] for c in agent["action_columns"]]
    if obs != list(range(d)) or act != list(range(a)):
        problems.append(f"{root}: the agents' columns do not tile data/state ({d}) and data/action ({a}) in order")
    stages = full.get("data/stage_goal_index")
    if stages is not None:
        starts = np.repeat(np.concatenate([[0], ends[:-1]]), np.diff(ends, prepend=0))
        last = np.repeat(ends - 1, np.diff(ends, prepend=0))
        inside = (stages >= starts[:, None]) & (stages <= last[:, None])
        if not inside.all() or np.any(np.diff(stages, axis=1) < 0):
            problems.append(f"{root}: data/stage_goal_index leaves its episode or goes backwards")


def _check_agent_array(root: str, name: str, data: np.ndarray, ds: Dataset, full: dict, problems: list[str]) -> None:
    k = int(name.split("/")[2])
    agent = ds.agents[k]
    kind = name.rsplit("/", 1)[1]
    source, cols = {
        "obs": ("data/state", agent.obs_columns),
        "action": ("data/action", agent.action_columns),
        "goal": ("data/goal", agent.obs_columns),
    }[kind]
    if source not in full:
        return
    if max(cols, default=-1) >= full[source].shape[1]:
        problems.append(f"{root}: agent {agent.name}'s columns go past {source}'s {full[source].shape[1]}")
    elif not np.array_equal(data, full[source][:, list(cols)]):
        problems.append(f"{root}: {name} is not {source}[:, {agent.name}'s columns]")


def _stats_match(computed: dict, stored: object) -> bool:
    """Equal up to float64 rounding (summation order can differ between CPUs' SIMD paths)."""
    if not isinstance(stored, dict) or stored.keys() != computed.keys():
        return False
    for name, st in computed.items():
        other = stored[name]
        if not isinstance(other, dict) or other.keys() != st.keys():
            return False
        for k, v in st.items():
            a, b = np.asarray(v, dtype=np.float64), np.asarray(other[k], dtype=np.float64)
            if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=1e-12):
                return False
    return True
