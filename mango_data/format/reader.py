"""Reading Mango datasets (local directories or fsspec URLs): ``open_dataset`` and ``Dataset``."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zarr

from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.manifest import is_url, join, load_manifest, safe_relative
from mango_data.format.shard_files import ShardInfo, check_declared_size, refuse_links_out


@dataclass(frozen=True)
class AgentInfo:
    name: str
    joints: tuple[str, ...]
    obs_columns: tuple[int, ...]  # columns of data/state that make this agent's observation
    obs_names: tuple[str, ...]
    action_columns: tuple[int, ...]  # columns of data/action this agent controls
    camera: str | None = None  # multi-entity: the camera whose frames are data/agents/<k>/image


Identity = tuple[int, ...]
READ_BLOCKS = 4  # zarr shard files per read in Dataset.array: zarr decodes their chunks in parallel


def _identity(root: str) -> Identity | None:
    """What a local dataset directory is right now: its inode and its manifest's inode, size and mtime (None for
    URLs, or when nothing is there). A ``--force`` replacement changes it, an in-place manifest edit too."""
    if is_url(root):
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
        self._index = {s.path: k for k, s in enumerate(self.shards)}
        # (shard index, array name) -> that shard's sha256 of the array, proven by ``pin`` against the logical
        # checksum that content_sha256 covers (the manifest's per-shard checksums are not covered)
        self.pinned: dict[tuple[int, str], str] = {}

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
            where = join(self.root, shard.path)
            if not is_url(self.root):
                refuse_links_out(self.root, where)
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

    def shard_array(self, shard: ShardInfo, name: str, verify: bool = True) -> np.ndarray:
        """The array ``name`` of one shard (``meta/episode_ends`` shard-local). ``verify``: refuse it unless it has
        the shard's checksum as ``pin`` proved it (the first call for ``name`` reads the whole array once, in
        order); ``verify=False`` only for a caller that hashes every shard in order against the logical
        checksum itself."""
        if not verify:
            return self._read(shard, name, slice(None))
        self.pin([name])
        data = self._read(shard, name, slice(None))
        if fmt.array_digest([data]) != self.pinned[(self._index[shard.path], name)]:
            raise MangoError(self._shard_mismatch(shard, name))
        return data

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
            where = f"{join(self.root, shard.path)}/{name}"
            try:
                array = group[name]
            except KeyError:
                raise MangoError(f"{join(self.root, shard.path)}: has no array {name!r}") from None
            except Exception as exc:  # zarr raises assorted errors for broken array metadata
                raise MangoError(f"{where}: cannot be opened ({type(exc).__name__}: {exc})") from None
            check_declared_size(array, shard, name, where)
            self._arrays[key] = array
        return self._arrays[key]

    def _read_unchecked(self, shard: ShardInfo, name: str, rows: slice) -> np.ndarray:
        array = self._zarr_array(shard, name)
        where = f"{join(self.root, shard.path)}/{name}"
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
            raise MangoError(f"{join(self.root, fmt.MANIFEST)}: content_sha256 does not match the manifest's "
                             "arrays, params and description (edited?); refusing to use it")  # fmt: skip

    def array(self, name: str, verify: bool = True) -> np.ndarray:
        """The whole logical array ``name`` (all shards; ``meta/episode_ends`` made dataset-global).

        ``verify``: refuse a manifest whose ``content_sha256`` is not its own (``check_identity``), hash the decoded
        bytes while reading (in a second thread, a block behind the decoder: one pass, since the logical checksum is
        over the shards' bytes in order) and refuse them unless they have the manifest's checksum, which
        ``content_sha256`` covers. Only on a mismatch are the shards' own checksums computed, from the values
        already read, to name the shard. A MangoError names it."""
        if name not in self.manifest["arrays"]:
            raise MangoError(f"{self.root}: no array {name!r}; arrays: {', '.join(self.array_names)}")
        if verify:
            self.check_identity()
        logical = hashlib.sha256()
        parts = []
        hash_blocks = verify and name != fmt.EPISODE_ENDS  # episode ends are hashed dataset-global, at the end
        with ThreadPoolExecutor(max_workers=1) as hasher:  # one thread: updates stay in row order
            pending = []
            for shard in self.shards:
                entry = shard.arrays.get(name)
                if entry is None:
                    raise MangoError(f"{join(self.root, shard.path)}: the manifest's shard entry lacks {name!r}")
                rows = int(entry["shape"][0]) if entry["shape"] else 0
                step = READ_BLOCKS * (fmt.IMAGE_BLOCK_ROWS if is_image(name) else fmt.BLOCK_ROWS)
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
                return self._shard_mismatch(shard, name)
        return self._whole_mismatch(name)

    def _shard_mismatch(self, shard: ShardInfo, name: str) -> str:
        return (f"{join(self.root, shard.path)}/{name}: checksum mismatch (the stored values are not the ones the "
                "manifest records); run mango-data validate --deep")  # fmt: skip

    def _whole_mismatch(self, name: str) -> str:
        return (f"{self.root}: array {name} does not match the manifest's checksum of the whole array (which "
                "content_sha256 covers); run mango-data validate --deep")  # fmt: skip

    def pin(self, names: Iterable[str]) -> None:
        """Prove each shard's own checksum of the arrays ``names`` by what ``content_sha256`` covers, once per
        array: ``check_identity``, then (for a dataset of several shards) one pass over the array in shard order
        that hashes each shard and the whole, refused unless the whole has the manifest's logical checksum and each
        shard its entry's. The proven checksums go into ``pinned``; ``shard_array`` checks each shard read against
        them. A one-shard dataset needs no pass: its shard checksum must equal the logical one."""
        self.check_identity()
        for name in names:
            if name not in self.manifest["arrays"]:
                raise MangoError(f"{self.root}: no array {name!r}; arrays: {', '.join(self.array_names)}")
            if all((k, name) in self.pinned for k in range(len(self.shards))):
                continue
            logical = self.manifest["arrays"][name]["sha256"]
            first = self.shards[0]
            if len(self.shards) == 1 and first.row_offset == 0 and self._entry(first, name)["sha256"] == logical:
                self.pinned[(0, name)] = logical
            else:
                self._scan(name, {})

    def _entry(self, shard: ShardInfo, name: str) -> dict:
        entry = shard.arrays.get(name)
        if entry is None:
            raise MangoError(f"{join(self.root, shard.path)}: the manifest's shard entry lacks {name!r}")
        return entry

    def _scan(self, name: str, wanted: dict[int, list[tuple[int, int]]]) -> dict[int, list[np.ndarray]]:
        """Read ``name`` whole, shard by shard in order, hashing (in a second thread) each shard and the whole;
        keep only the shard-local row ranges ``wanted[k]`` of shard k. A MangoError unless the whole has the
        manifest's logical checksum and each shard its entry's; then each shard's checksum is ``pinned``."""
        logical, ends = hashlib.sha256(), []
        digests: list = []
        kept: dict[int, list[np.ndarray]] = {k: [] for k in wanted}
        with ThreadPoolExecutor(max_workers=1) as hasher:  # one thread: updates stay in row order
            pending = []

            def update(own, block, whole):
                own.update(block.data)
                if whole:
                    logical.update(block.data)

            for k, shard in enumerate(self.shards):
                shape = self._entry(shard, name)["shape"]
                rows = int(shape[0]) if shape else 0
                step = READ_BLOCKS * (fmt.IMAGE_BLOCK_ROWS if is_image(name) else fmt.BLOCK_ROWS)
                own = hashlib.sha256()
                digests.append(own)
                pieces: dict[tuple[int, int], list[np.ndarray]] = {r: [] for r in wanted.get(k, [])}
                for lo in range(0, max(rows, 1), step):
                    block = np.ascontiguousarray(self._read(shard, name, slice(lo, lo + step)))
                    pending.append(hasher.submit(update, own, block, name != fmt.EPISODE_ENDS))
                    if name == fmt.EPISODE_ENDS:
                        ends.append(block + shard.row_offset)
                    for (a, b), out in pieces.items():
                        if a < lo + len(block) and b > lo:
                            out.append(block[max(a - lo, 0) : b - lo])
                for r, got in pieces.items():
                    if sum(len(x) for x in got) != r[1] - r[0]:
                        raise MangoError(f"{join(self.root, shard.path)}/{name}: holds {rows} rows, fewer than its "
                                         f"episode ends say ({r[1]})")  # fmt: skip
                    kept[k].append(got[0] if len(got) == 1 else np.concatenate(got))
            for f in pending:
                f.result()
        if name == fmt.EPISODE_ENDS:
            logical.update(np.ascontiguousarray(np.concatenate(ends)).data)
        if logical.hexdigest() != self.manifest["arrays"][name]["sha256"]:
            for shard, own in zip(self.shards, digests, strict=True):
                if own.hexdigest() != shard.arrays[name]["sha256"]:
                    raise MangoError(self._shard_mismatch(shard, name))
            raise MangoError(self._whole_mismatch(name))
        for k, (shard, own) in enumerate(zip(self.shards, digests, strict=True)):
            if own.hexdigest() != shard.arrays[name]["sha256"]:
                raise MangoError(f"{join(self.root, shard.path)}/{name}: the manifest's shard checksum is not the "
                                 "one of its stored values, though the whole array is intact; run mango-data "
                                 "validate --deep")  # fmt: skip
            self.pinned[(k, name)] = own.hexdigest()
        return kept

    def shard_episode_ends(self) -> list[np.ndarray]:
        """Each shard's dataset-global episode ends (reads only ``meta/episode_ends``, verified)."""
        return [self.shard_array(s, fmt.EPISODE_ENDS) + s.row_offset for s in self.shards]

    def episodes_array(self, name: str, episodes: np.ndarray, verify: bool = True) -> np.ndarray:
        """The rows of ``episodes`` (in the order given) of the logical array ``name``.

        ``verify``: the whole array is read once, in order, hashed and refused unless it has the manifest's
        checksum (as ``array``, but keeping only the rows wanted). ``verify=False`` reads only the shards that hold
        the episodes and, in each, only the chunks their row ranges touch, and checks nothing."""
        if name not in self.manifest["arrays"]:
            raise MangoError(f"{self.root}: no array {name!r}; arrays: {', '.join(self.array_names)}")
        if verify:
            self.check_identity()
        per_shard = self.shard_episode_ends() if verify else [
            self.shard_array(s, fmt.EPISODE_ENDS, verify=False) + s.row_offset for s in self.shards]  # fmt: skip
        counts = np.cumsum([0] + [len(e) for e in per_shard])
        where = []
        for e in np.asarray(episodes, dtype=np.int64):
            if not 0 <= e < counts[-1]:
                raise MangoError(f"{self.root}: episode {e} out of range (0..{counts[-1] - 1})")
            k = int(np.searchsorted(counts, e, side="right") - 1)
            shard, local = self.shards[k], int(e - counts[k])
            ends = per_shard[k] - shard.row_offset
            where.append((k, (int(ends[local - 1]) if local else 0, int(ends[local]))))
        if not verify:
            return np.concatenate([self._read(self.shards[k], name, slice(lo, hi)) for k, (lo, hi) in where])
        wanted: dict[int, list[tuple[int, int]]] = {}
        for k, r in where:
            if r not in wanted.setdefault(k, []):
                wanted[k].append(r)
        kept = self._scan(name, wanted)
        return np.concatenate([kept[k][wanted[k].index(r)] for k, r in where])

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Every per-row array of episode ``index``, as a dict of numpy arrays (each verified, ``episodes_array``)."""
        if not 0 <= index < self.num_episodes:
            raise MangoError(f"{self.root}: episode {index} out of range (0..{self.num_episodes - 1})")
        self.check_identity()
        return {name: self.episodes_array(name, np.array([index])) for name in self.array_names
                if name != fmt.EPISODE_ENDS}  # fmt: skip


def open_dataset(path: str) -> Dataset:
    """Open the Mango dataset at ``path`` (a directory or an fsspec URL such as ``s3://bucket/ds``)."""
    root = str(path)
    for _ in range(10):
        before = _identity(root)
        manifest = load_manifest(root)
        if _identity(root) == before:  # the manifest read is the one of the directory identified
            return Dataset(root, manifest, before)
    raise MangoError(f"{root}: is being replaced over and over while it is opened; try again later")


def is_image(name: str) -> bool:
    return name.startswith("data/images/") or name.endswith("/image")
