"""Lock files: pin dataset versions for pipelines.

``mango-data lock DIR >> mango.lock`` appends one TOML table per dataset (an array of tables, so appending keeps the
file valid): its name, where it was, its ``content_sha256`` and its sources' sha256. ``mango-data verify --lock
mango.lock DIR`` fails unless DIR's manifest carries the pinned hash *and* its arrays still hash to it
(``validate``), so neither a different dataset nor one edited in place passes.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mango_data.dataset import open_dataset, validate
from mango_data.errors import MangoError


def lock_entry(path: str) -> str:
    """The TOML table pinning the dataset at ``path``."""
    ds = open_dataset(path)
    m = ds.manifest
    lines = [
        "[[dataset]]",
        f"name = {json.dumps(m['name'])}",
        f"path = {json.dumps(str(path))}",
        f"content_sha256 = {json.dumps(ds.content_sha256)}",
        f"format_version = {int(m['format_version'])}",
        f"rows = {int(m['rows'])}",
        f"episodes = {int(m['episodes'])}",
        "sources = [" + ", ".join(
            f"{{ name = {json.dumps(s['name'])}, sha256 = {json.dumps(s['sha256'])} }}" for s in m.get("source", [])
        ) + "]",
    ]  # fmt: skip
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Verdict:
    ok: bool
    message: str


def verify(path: str, lock_file: str | Path, name: str | None = None) -> Verdict:
    """Whether the dataset at ``path`` is the version ``lock_file`` pins for its name (or for ``name``)."""
    lock_file = Path(lock_file)
    try:
        pins = tomllib.loads(lock_file.read_text()).get("dataset", [])
    except FileNotFoundError:
        raise MangoError(f"{lock_file}: no such lock file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MangoError(f"{lock_file}: not a valid lock file ({exc})") from None
    ds = open_dataset(path)
    wanted = name or ds.manifest["name"]
    matches = [p for p in pins if isinstance(p, dict) and p.get("name") == wanted]
    if not matches:
        raise MangoError(f"{lock_file}: pins no dataset named {wanted!r} (pinned: "
                         f"{', '.join(str(p.get('name')) for p in pins) or 'none'})")  # fmt: skip
    pinned = matches[-1]["content_sha256"]  # the last pin of a name wins, as appended
    if ds.content_sha256 != pinned:
        return Verdict(False, f"{path}: content_sha256 {ds.content_sha256[:16]}… differs from the {pinned[:16]}… "
                              f"{lock_file} pins for {wanted!r}")  # fmt: skip
    report = validate(path)
    if not report.ok:
        return Verdict(False, f"{path}: carries the pinned content_sha256 but does not validate: {report.problems[0]}")
    return Verdict(True, f"{path}: {wanted} {pinned[:16]}… as pinned by {lock_file} ({report.arrays_checked} "
                         "arrays re-hashed)")  # fmt: skip
