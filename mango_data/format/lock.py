"""Lock files: pin dataset versions for pipelines.

``mango-data lock DIR --lock mango.lock`` (or ``mango-data lock DIR >> mango.lock``) appends one TOML table per
dataset (an array of tables, so appending keeps the file valid): its name, where it is, its ``content_sha256`` and
its sources' sha256. Where it is: a URL as given, a local path relative to the lock file's directory, so a lock file
committed beside its datasets means the same in every clone of the repository. ``mango-data verify --lock
mango.lock DIR`` resolves the pinned paths relative to the lock file and fails unless DIR's manifest carries the
pinned hash *and* its arrays still hash to it (``validate``), so neither a different dataset nor one edited in place
passes. Locks written before paths were relative hold absolute ones, which resolve to themselves.
"""

from __future__ import annotations

import os
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format.reader import open_dataset
from mango_data.format.validate import validate


def printable(text: str) -> str:
    """``text`` as valid Unicode: a name or path that is not valid UTF-8 (lone surrogates, as Python decodes such
    bytes) keeps its bad bytes as ``\\xNN`` escapes, so it can be written to TOML and compared again."""
    return text.encode("utf-8", "surrogateescape" if _only_escapes(text) else "backslashreplace").decode(
        "utf-8", "backslashreplace")  # fmt: skip


def _only_escapes(text: str) -> bool:
    return all(not 0xD800 <= ord(c) <= 0xDFFF or 0xDC80 <= ord(c) <= 0xDCFF for c in text)


def _where(path: str, base: str | os.PathLike) -> str:
    """How a lock in the directory ``base`` records a dataset's location: a URL as given, a local path relative to
    ``base`` (absolute only where no relative path leads there, another drive on Windows)."""
    if files.is_url(path):
        return printable(path)
    try:
        return printable(os.path.relpath(os.path.abspath(path), os.path.abspath(base)))
    except ValueError:
        return printable(os.path.abspath(path))


def _at(pinned: object, path: str, base: str | os.PathLike) -> bool:
    """Whether the location a pin records (relative to the lock file's directory ``base``, or absolute) is ``path``:
    the same path once normalized, or the same place once symbolic links are followed."""
    if not isinstance(pinned, str):
        return False
    if files.is_url(path) or files.is_url(pinned):
        return pinned == printable(path)
    there = os.path.join(os.path.abspath(base), pinned)  # an absolute pin (an older lock) joins to itself
    here = os.path.abspath(path)
    return printable(os.path.normpath(there)) == printable(here) or os.path.realpath(there) == os.path.realpath(here)


def printed_lock_dir() -> str:
    """The directory a printed lock entry is relative to: that of the file standard output is redirected to
    (``mango-data lock DIR >> locks/mango.lock``) where the system says which it is (Linux's ``/proc``), else the
    current directory."""
    try:
        fd = sys.stdout.fileno()
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode):
            target = os.readlink(f"/proc/self/fd/{fd}")
            if os.path.isabs(target) and os.path.samestat(os.stat(target), st):
                return os.path.dirname(target)
    except (OSError, ValueError, AttributeError):
        pass  # a pipe, a terminal, a captured stream, no /proc: the current directory
    return os.curdir


def lock_entry(path: str, lock_dir: str | os.PathLike = os.curdir) -> str:
    """The TOML table pinning the dataset at ``path`` for a lock file in ``lock_dir`` (checked to parse back to the
    same values)."""
    ds = open_dataset(path)
    m = ds.manifest
    sources = m.get("source") or []
    pin = {
        "name": printable(str(m.get("name"))),
        "path": _where(str(path), lock_dir),
        "content_sha256": ds.content_sha256,
        "format_version": int(m["format_version"]),
        "rows": int(m["rows"]),
        "episodes": int(m["episodes"]),
        "sources": [{"name": printable(str(s.get("name"))), "sha256": str(s.get("sha256"))}
                    for s in sources if isinstance(s, dict)],
    }  # fmt: skip
    entry = tomli_w.dumps({"dataset": [pin]})
    # never append what would make the lock file unreadable
    parsed = files.parse_toml(entry, "the lock entry")["dataset"][0]
    assert parsed["content_sha256"] == ds.content_sha256 and parsed["name"] == printable(str(m.get("name")))
    return entry


def append_lock(path: str, lock_file: str | Path) -> str:
    """Append the entry pinning the dataset at ``path`` to ``lock_file`` (made if missing; an existing one must
    parse), its path relative to the lock file's directory; the file is replaced whole, never left half-written.
    Returns the entry."""
    lock_file = files.local_path(lock_file, "--lock")
    entry = lock_entry(path, lock_file.parent)
    old = b""
    if files.exists(lock_file):
        old = files.read_bytes(lock_file, "lock file", files.MAX_TOML_BYTES)
        files.read_toml(lock_file, "lock file")  # never append to a file that is not a lock already
    if old and not old.endswith(b"\n"):
        old += b"\n"
    files.write_atomic(lock_file, old + entry.encode())
    return entry


@dataclass(frozen=True)
class Verdict:
    ok: bool
    message: str


def _pin_for(pins: list, wanted: str, path: str, lock_file: Path) -> dict:
    """The pin of the dataset named ``wanted`` at ``path``: among the pins of that name, those recorded at this
    path (relative to the lock file's directory) if any (two datasets may share a name); the last one appended
    wins."""
    named = [p for p in pins if isinstance(p, dict) and p.get("name") == wanted]
    if not named:
        known = ", ".join(str(p.get("name")) for p in pins if isinstance(p, dict)) or "none"
        raise MangoError(f"{lock_file}: pins no dataset named {wanted!r} (pinned: {known})")
    here = [p for p in named if _at(p.get("path"), path, lock_file.parent)]
    if here:
        return here[-1]
    places = sorted({str(p.get("path")) for p in named})
    if len(places) > 1:
        raise MangoError(f"{lock_file}: pins {len(places)} datasets named {wanted!r} ({', '.join(places)}, relative "
                         f"to the lock file), none at {printable(str(path))}; verify the dataset at one of those "
                         "paths")  # fmt: skip
    return named[-1]


def verify(path: str, lock_file: str | Path, name: str | None = None) -> Verdict:
    """Whether the dataset at ``path`` is the version ``lock_file`` pins for its name (or for ``name``) and, where
    several datasets share the name, its path."""
    lock_file = Path(lock_file)
    if not files.exists(lock_file):
        raise MangoError(f"{lock_file}: no such lock file")
    pins = files.read_toml(lock_file, "lock file").get("dataset", [])
    if not isinstance(pins, list):
        raise MangoError(f"{lock_file}: 'dataset' must be an array of tables ([[dataset]])")
    ds = open_dataset(path)
    wanted = printable(name or str(ds.manifest.get("name")))
    pin = _pin_for(pins, wanted, str(path), lock_file)
    pinned = pin.get("content_sha256")
    if not isinstance(pinned, str):
        raise MangoError(f"{lock_file}: the pin of {wanted!r} has no content_sha256 string")
    if ds.content_sha256 != pinned:
        return Verdict(False, f"{path}: content_sha256 {ds.content_sha256[:16]}… differs from the {pinned[:16]}… "
                              f"{lock_file} pins for {wanted!r}")  # fmt: skip
    report = validate(path)
    if not report.ok:
        return Verdict(False, f"{path}: carries the pinned content_sha256 but does not validate: {report.problems[0]}")
    return Verdict(True, f"{path}: {wanted} {pinned[:16]}… as pinned by {lock_file} ({report.arrays_checked} "
                         "arrays re-hashed)")  # fmt: skip
