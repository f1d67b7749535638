"""Lock files: pin dataset versions for pipelines.

``mango-data lock DIR >> mango.lock`` appends one TOML table per dataset (an array of tables, so appending keeps the
file valid): its name, where it was, its ``content_sha256`` and its sources' sha256. ``mango-data verify --lock
mango.lock DIR`` fails unless DIR's manifest carries the pinned hash *and* its arrays still hash to it
(``validate``), so neither a different dataset nor one edited in place passes.
"""

from __future__ import annotations

import os
import tomllib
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


def _where(path: str) -> str:
    """How a lock records a dataset's location: a URL as given, a local path absolute."""
    return printable(path if files.is_url(path) else os.path.abspath(path))


def lock_entry(path: str) -> str:
    """The TOML table pinning the dataset at ``path`` (checked to parse back to the same values)."""
    ds = open_dataset(path)
    m = ds.manifest
    sources = m.get("source") or []
    pin = {
        "name": printable(str(m.get("name"))),
        "path": _where(str(path)),
        "content_sha256": ds.content_sha256,
        "format_version": int(m["format_version"]),
        "rows": int(m["rows"]),
        "episodes": int(m["episodes"]),
        "sources": [{"name": printable(str(s.get("name"))), "sha256": str(s.get("sha256"))}
                    for s in sources if isinstance(s, dict)],
    }  # fmt: skip
    entry = tomli_w.dumps({"dataset": [pin]})
    parsed = tomllib.loads(entry)["dataset"][0]  # never append what would make the lock file unreadable
    assert parsed["content_sha256"] == ds.content_sha256 and parsed["name"] == printable(str(m.get("name")))
    return entry


@dataclass(frozen=True)
class Verdict:
    ok: bool
    message: str


def _pin_for(pins: list, wanted: str, path: str, lock_file: Path) -> dict:
    """The pin of the dataset named ``wanted`` at ``path``: among the pins of that name, those recorded at this
    path if any (two datasets may share a name); the last one appended wins."""
    named = [p for p in pins if isinstance(p, dict) and p.get("name") == wanted]
    if not named:
        known = ", ".join(str(p.get("name")) for p in pins if isinstance(p, dict)) or "none"
        raise MangoError(f"{lock_file}: pins no dataset named {wanted!r} (pinned: {known})")
    here = [p for p in named if p.get("path") == _where(path)]
    if here:
        return here[-1]
    places = sorted({str(p.get("path")) for p in named})
    if len(places) > 1:
        raise MangoError(f"{lock_file}: pins {len(places)} datasets named {wanted!r} ({', '.join(places)}), none at "
                         f"{_where(path)}; verify the dataset at one of those paths")  # fmt: skip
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
