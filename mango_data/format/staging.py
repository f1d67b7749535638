"""Where a conversion builds its dataset before publishing it, and how an interrupted one is resumed.

A local conversion to ``--out DIR/NAME`` builds in ``DIR/.NAME.partial``, a name derived from ``--out`` so that a
later run finds it, and holds an exclusive lock (``flock``) on it while it runs:

    .NAME.partial/
      conversion.json         what is being converted: the sources' identities, the parameters, the agents, the
                              arrays and the shard plan; written (atomically) before any shard
      dataset/                what becomes --out: shards/shard-00000.zarr, ..., then manifest.json last
      done/shard-00000.json   a shard's completion record, written atomically once the shard is complete: its
                              manifest entry (rows, episodes and each array's shape, dtype and sha256 of the
                              decoded values) and the size of each of its files

A second conversion to the same ``--out`` while one runs fails at once. Without ``--resume``, whatever an earlier,
interrupted conversion left there is removed and the conversion starts over (``mango-data convert`` first says how
many finished shards ``--resume`` would have reused: ``finished_shards``). With ``--resume`` it must be the same
conversion (``conversion.json`` equal, else a MangoError naming what differs); each finished shard whose files are
all there with their recorded sizes and whose arrays decode to their recorded checksums is reused, any other is
written again. The result is what an uninterrupted run gives: the same arrays and ``content_sha256``.

A conversion that fails with an error removes the directory; one interrupted (SIGKILL, power loss, Ctrl-C) leaves it
for ``--resume``. Output to an fsspec URL is built in a temporary directory and cannot be resumed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format import spec as fmt

try:
    import fcntl
except ImportError:  # not POSIX: no locking
    fcntl = None  # type: ignore[assignment]

ShardEvent = Callable[[int, str], None]  # (shard index, "reused" | "written")
CONVERSION = "conversion.json"
RECORD_FORMAT = "mango-conversion"
RECORD_VERSION = 1


def staging_dir(out: Path) -> Path:
    """The staging directory of a local conversion to ``out``."""
    return out.parent / f".{out.name}.partial"


STAGING_ENTRIES = {CONVERSION, "dataset", "done"}  # all a staging directory ever holds (and temporary files)


def finished_shards(out: str | os.PathLike) -> int:
    """How many shards an interrupted conversion to ``out`` finished (completion records in its staging directory):
    what ``--resume`` could reuse and a run without it discards. 0 for a URL, for no (or a foreign) staging
    directory, and while another conversion holds it (it is not interrupted). Never raises, never changes it."""
    if "://" in str(out):
        return 0
    root = staging_dir(Path(out))
    try:
        if not (files.is_real_dir(root) and (root / CONVERSION).is_file()):
            return 0
        if fcntl is not None:
            fd = os.open(root, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0))
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return 0
            finally:
                os.close(fd)  # drops the shared lock at once
        return sum(1 for _ in (root / "done").glob("shard-*.json"))
    except OSError:
        return 0


def _shard_files(shard_dir: Path) -> dict[str, int] | None:
    """Every file of a shard directory, by path relative to it, with its size (None if it holds a symbolic link:
    not something Mango wrote, so never reused)."""
    out = {}
    for p in sorted(shard_dir.rglob("*")):
        if p.is_symlink():
            return None
        if p.is_file():
            out[p.relative_to(shard_dir).as_posix()] = p.stat().st_size
    return out


class Staging:
    """A conversion's build directory: ``dataset`` is what gets published; for a resumable one, ``root`` also holds
    the conversion record and the shards' completion records."""

    def __init__(self, root: Path, resumable: bool, lock_fd: int | None = None) -> None:
        self.root = root
        self.dataset = root / "dataset"
        self.resumable = resumable
        self._lock_fd = lock_fd
        self.reused: list[int] = []  # shards taken from an interrupted run
        self.written: list[int] = []
        self.on_shard: ShardEvent | None = None

    @classmethod
    def temporary(cls, parent: Path, name: str) -> Staging:
        """A fresh, randomly named directory in ``parent`` (output to a URL, curation): nothing to resume."""
        return cls(files.temporary_dir(parent, f".{name}.tmp-"), resumable=False)

    @classmethod
    def for_output(cls, out: Path, resume: bool) -> Staging:
        """Lock the staging directory of ``out`` (creating it); without ``resume``, empty it."""
        root = staging_dir(out)
        files.make_dirs(root.parent)
        for _ in range(10):
            _check_staging_path(root)
            root.mkdir(exist_ok=True)
            try:  # O_NOFOLLOW: a symbolic link put there since the check is refused, not followed
                fd = os.open(root, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0))
            except FileNotFoundError:  # removed by a conversion finishing just now
                continue
            except OSError:
                _check_staging_path(root)
                raise
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    raise MangoError(f"{out}: another conversion to it is running (it holds {root}); it was left "
                                     "alone") from None  # fmt: skip
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(root))
            except FileNotFoundError:
                same = False
            if same:  # not a directory its last holder removed after we opened it
                staging = cls(root, resumable=True, lock_fd=fd)
                staging._check_own()
                if not resume:
                    staging._clear()
                return staging
            os.close(fd)
        raise MangoError(f"{root}: keeps being replaced by other conversions to {out}; try again later")

    def _check_own(self) -> None:
        """Staging holds only its own entries; anything else there was not made by Mango, and since staging is
        removed when the conversion ends, it is refused rather than deleted with it."""
        for p in sorted(self.root.iterdir()):
            if p.name not in STAGING_ENTRIES and not (p.name.startswith(f".{CONVERSION}.") and p.name.endswith(".tmp")):
                self.release()
                raise MangoError(f"{p}: is not something a conversion's staging directory holds; refusing to use "
                                 f"{self.root} (move it away, or choose another --out)")  # fmt: skip

    def _clear(self) -> None:
        """Remove what an interrupted conversion left (``_check_own`` passed: only staging's own entries)."""
        for p in sorted(self.root.iterdir()):
            files.remove_tree(p)

    @property
    def _done(self) -> Path:
        return self.root / "done"

    def _record_path(self, index: int) -> Path:
        return self._done / f"shard-{index:05d}.json"

    def begin(self, conversion: dict) -> None:
        """Start (or, if this directory holds the same conversion, continue) ``conversion``: keep only the shards
        with a completion record; refuse a different conversion."""
        (self.dataset / fmt.SHARD_DIR).mkdir(parents=True, exist_ok=True)
        if not self.resumable:
            return
        conversion = {"format": RECORD_FORMAT, "format_version": RECORD_VERSION, **conversion}
        path = self.root / CONVERSION
        if path.exists():
            try:  # bounded in size and depth like any JSON Mango reads, its own records included
                previous = files.read_json(path, "conversion record")
            except MangoError as exc:
                raise MangoError(f"{exc}; the interrupted conversion's record is unusable: run without --resume to "
                                 "start over") from None  # fmt: skip
            if previous != _as_json(conversion, path):
                differs = _differences(previous, conversion)
                raise MangoError(f"{path}: the interrupted conversion there had other {differs}; run without "
                                 "--resume to start over")  # fmt: skip
        else:
            for p in (self.dataset / fmt.SHARD_DIR, self._done):  # anything here predates the record: not ours
                files.remove_tree(p)
            (self.dataset / fmt.SHARD_DIR).mkdir(parents=True)
            files.write_json_atomic(path, conversion)
        self._done.mkdir(exist_ok=True)
        (self.dataset / fmt.MANIFEST).unlink(missing_ok=True)
        recorded = {p.name.removesuffix(".json") for p in self._done.glob("shard-*.json")}
        for p in (self.dataset / fmt.SHARD_DIR).iterdir():
            if p.name.removesuffix(".zarr") not in recorded:  # a shard being written when it was interrupted
                files.remove_tree(p)

    def finished(self, index: int) -> dict | None:
        """The completion record of shard ``index``, if it has one and all its files are there with their sizes
        (the caller still checks the decoded arrays against the record's checksums)."""
        if not self.resumable:
            return None
        try:
            record = files.read_json(self._record_path(index), "shard completion record")
            shard_dir = self.dataset / record["entry"]["path"]
            if record["entry"]["path"] == fmt.shard_path(index) and _shard_files(shard_dir) == record["files"]:
                return record
        except (MangoError, OSError, ValueError, KeyError, TypeError):  # unusable: the shard is written again
            pass
        return None

    def forget(self, index: int) -> None:
        """Drop shard ``index`` (record first, then its files), before it is written again."""
        if self.resumable:
            self._record_path(index).unlink(missing_ok=True)
        files.remove_tree(self.dataset / fmt.shard_path(index))

    def done(self, index: int, entry: dict) -> None:
        """Shard ``index`` is complete, as ``entry`` (its manifest entry) describes."""
        if self.resumable:
            shard_files = _shard_files(self.dataset / entry["path"])
            files.write_json_atomic(self._record_path(index), {"entry": entry, "files": shard_files})
        self.written.append(index)
        if self.on_shard is not None:
            self.on_shard(index, "written")

    def record_reused(self, index: int) -> None:
        """Shard ``index`` was taken, verified, from the interrupted run."""
        self.reused.append(index)
        if self.on_shard is not None:
            self.on_shard(index, "reused")

    def remove(self) -> None:
        """Delete the directory (after publishing, or after a failure) and release it."""
        files.remove_tree(self.root)
        self.release()

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None


def _check_staging_path(root: Path) -> None:
    """The staging path must be absent or a real directory: a symbolic link or a plain file there is refused
    (following a link would clear its target)."""
    if files.exists(root) and not files.is_real_dir(root):
        raise MangoError(f"{root}: is a symbolic link or a file, not a staging directory Mango made; refusing to use "
                         "it (remove it yourself, or choose another --out)")  # fmt: skip


def _as_json(obj: object, where: object) -> object:
    """``obj`` as JSON reads it back (tuples become lists), through the one bounded JSON reader."""
    return files.parse_json(json.dumps(obj), str(where))


def _differences(previous: object, current: dict) -> str:
    """What differs between two conversion records, in words."""
    if not isinstance(previous, dict):
        return "contents (its record is unreadable)"
    words = {"source": "source files", "shards": "shard plan (--shard-rows)", "tool": "mango-data version",
             "agents": "agents", "arrays": "arrays", "kind": "kind of dataset"}  # fmt: skip
    current = _as_json(current, "the conversion")
    out = []
    for key in current.keys() | previous.keys():
        if previous.get(key) == current.get(key):
            continue
        if key == "params" and isinstance(previous.get(key), dict):
            p, c = previous["params"], current["params"]
            changed = sorted(k for k in p.keys() | c.keys() if p.get(k) != c.get(k))
            out.append(f"parameters ({', '.join(changed)})")
        else:
            out.append(words.get(key, key))
    return ", ".join(sorted(out)) or "contents"
