"""The run directory: what a run writes, how its config and checkpoints are read and written, and the only code that
locks, replaces or deletes one. ``train``, ``policy``, ``evaluate``, ``expert``, ``report`` and ``sweep`` reach a run
directory only through this module.

A run directory (``mango-learn fit`` and ``mango-learn expert train``) holds exactly the files listed in
``RUN_FILES`` and ``RUN_DIRS`` below, and its ``config.json`` carries the marker ``"format": "mango-run"``. So:

- **Nothing but a run is replaced.** ``--force`` replaces a directory only when its ``config.json`` parses and carries
  the marker, and every entry in it is a file a run writes (a symbolic link never is): otherwise it refuses in one
  line naming the first foreign entry, and deletes nothing. The old run's evaluations go first, so ``report`` never
  shows a replaced run.
- **One writer per run.** ``RunLock`` takes an exclusive ``flock`` on the directory itself (no lock file to leave
  behind): a second ``fit`` into the same ``--out`` fails at once in one line.
- **Writes are whole or absent.** Every file is written through ``mango_data.files.write_atomic`` (a temporary file
  beside it with the umask's permissions, flushed, renamed): a full disk or a read-only directory is a one-line error
  that leaves the previous file, never a torn one or a stray temporary file.
- **Reads are bounded and named.** ``config.json`` and ``metrics.jsonl`` are read as regular files of bounded size,
  checkpoints with ``torch.load(weights_only=True)``; a damaged file is a one-line error naming it.

A fit run's ``config.json`` is read back into its algorithm, its checked ``RunConfig`` and the record of its dataset
by ``mango_learn.config.saved_config``: this module knows the files, not what the configs hold.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import json
import os
import re
import stat
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mango_data import files
from mango_data.errors import MangoError

RUN_FORMAT = "mango-run"
RUN_FORMAT_VERSION = 1
CONFIG = "config.json"
METRICS = "metrics.jsonl"
CHECKPOINT = "checkpoint.pt"
CHECKPOINTS = "checkpoints"  # checkpoints/step-<step, 8 digits>.pt: every checkpoint_every steps
EXPERT = "expert.pt"
RESULT = "RESULT.json"  # a sweep's final evaluation of the run
EVAL_PREFIX = "eval-step-"  # eval-step-<step>.json: what `mango-learn eval` writes and `report` aggregates
# (eval-step-<step>-<env>.json: an evaluation on another simulator than the dataset's, which report leaves out)
METRICS_MAX_BYTES = 1 << 30

_TMP = r"(\.{name}\.[A-Za-z0-9_]+\.tmp|{name}\.tmp)"  # write_atomic's temporaries (and those of mango-learn < 0.2)


def _names(*patterns: str) -> re.Pattern:
    return re.compile("|".join(f"(?:{_TMP.format(name=p)}|{p})" for p in patterns))


# Everything a run writes, in one place: the top-level files and, per subdirectory, the files inside it.
RUN_FILES = _names(re.escape(CONFIG), re.escape(METRICS), re.escape(CHECKPOINT), re.escape(EXPERT),
                   re.escape(RESULT), rf"{EVAL_PREFIX}[0-9]+(-[A-Za-z0-9._-]+)?\.json")  # fmt: skip
RUN_DIRS = {CHECKPOINTS: _names(r"step-[0-9]+\.pt")}


@dataclass(frozen=True)
class Terms:
    """How the caller spells what an error asks of it: the command line's flags (``--resume``, ``--out``) or ``fit``'s
    arguments (``resume=True``, ``out``). The code that raises an error words it with these, once."""

    cli: bool = True

    def name(self, arg: str) -> str:
        """A setting's name: ``--out`` or ``out``."""
        return f"--{arg.replace('_', '-')}" if self.cli else arg

    def flag(self, arg: str) -> str:
        """A switch to pass: ``--resume`` or ``resume=True``."""
        return f"--{arg.replace('_', '-')}" if self.cli else f"{arg}=True"

    def value(self, arg: str, value: object) -> str:
        """A setting and its value: ``--device cuda`` or ``device='cuda'``."""
        return f"--{arg.replace('_', '-')} {value}" if self.cli else f"{arg}={value!r}"


CLI_TERMS = Terms(cli=True)
PYTHON_TERMS = Terms(cli=False)


def periodic_checkpoint(out: Path, step: int) -> Path:
    """Where the checkpoint kept at ``step`` is written (``RUN_DIRS`` matches it)."""
    return out / CHECKPOINTS / f"step-{step:08d}.pt"


def marker(kind: str) -> dict[str, Any]:
    """What a run's ``config.json`` starts with (``kind``: fit or expert)."""
    return {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION, "kind": kind}


def is_marked(config: object) -> bool:
    return (isinstance(config, dict) and config.get("format") == RUN_FORMAT
            and isinstance(config.get("format_version"), int) and not isinstance(config.get("format_version"), bool)
            and config["format_version"] <= RUN_FORMAT_VERSION)  # fmt: skip


def run_dir(out: str | os.PathLike, what: str = "--out") -> Path:
    """``out`` as a local run-directory path (a URL is refused: runs are written with local file operations)."""
    return files.local_path(out, what)


def read_config(out: Path) -> dict:
    """The run's ``config.json`` as an object (a one-line MangoError naming it when missing, not JSON, or too big)."""
    if not os.path.isdir(out):
        raise MangoError(f"{out}: no such run directory" if not files.exists(out)
                         else f"{out}: is not a run directory")  # fmt: skip
    path = out / CONFIG
    if not files.exists(path):
        raise MangoError(f"{out}: not a mango-learn run (no {CONFIG})")
    config = files.read_json(path, "run config", limit=16 << 20)
    if not isinstance(config, dict):
        raise MangoError(f"{path}: not a mango-learn run config (not a JSON object)")
    return config


def marked_run(out: Path) -> bool:
    """Whether ``out`` holds a ``config.json`` with the run marker (never raises)."""
    try:
        return is_marked(read_config(out))
    except MangoError:
        return False


def entries(out: Path) -> list[str]:
    try:
        return sorted(os.listdir(out))
    except OSError as exc:
        raise MangoError(f"{out}: cannot be listed ({exc.strerror})") from None


def run_entries(out: Path, terms: Terms = CLI_TERMS) -> list[Path]:
    """Every path in the run directory ``out``, checked to be one a run writes, deepest first and ``config.json``
    last (the order to delete them in: the marker goes last). A MangoError naming the first foreign entry, a
    symbolic link or a missing/unmarked ``config.json``."""
    another = f"choose another {terms.name('out')}"
    config = out / CONFIG
    if not files.exists(config):
        raise MangoError(f"{out}: holds no mango-learn run (no {CONFIG}); refusing to replace it")
    if not is_marked(read_config(out)):
        raise MangoError(f"{config}: not a mango-learn run config (no \"format\": \"{RUN_FORMAT}\" marker); refusing "
                         f"to replace {out}: move it away or {another}")  # fmt: skip
    found: list[Path] = []

    def foreign(path: Path, why: str) -> MangoError:
        return MangoError(f"{path}: {why}; refusing to replace the run in {out} (nothing was deleted): move it away "
                          f"or {another}")  # fmt: skip

    for name in entries(out):
        path = out / name
        mode = os.lstat(path).st_mode
        if stat.S_ISLNK(mode):
            raise foreign(path, "is a symbolic link, which a run never writes")
        if name in RUN_DIRS and stat.S_ISDIR(mode):
            for inner in entries(path):
                p = path / inner
                m = os.lstat(p).st_mode
                if stat.S_ISLNK(m):
                    raise foreign(p, "is a symbolic link, which a run never writes")
                if not (stat.S_ISREG(m) and RUN_DIRS[name].fullmatch(inner)):
                    raise foreign(p, "is not a file a mango-learn run writes")
                found.append(p)
            found.append(path)
        elif stat.S_ISREG(mode) and RUN_FILES.fullmatch(name):
            found.append(path)
        else:
            raise foreign(path, "is not a file a mango-learn run writes")

    def order(p: Path) -> int:  # evaluations first (report must never show a half-replaced run), the marker last
        name = p.name
        if name.startswith(EVAL_PREFIX) or name == RESULT:
            return 0
        return 3 if p == config else 2 if p.name in RUN_DIRS else 1

    return sorted(found, key=order)


def clear_run(paths: list[Path]) -> None:
    """Delete the run entries ``run_entries`` listed (files unlinked, never followed; directories emptied first)."""
    for p in paths:
        try:
            if files.is_real_dir(p):
                os.rmdir(p)
            else:
                os.unlink(p)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise MangoError(f"{p}: cannot be removed ({exc.strerror})") from None


class RunLock:
    """An exclusive ``flock`` on a run directory, held until ``release`` (or until this object is collected)."""

    def __init__(self, out: Path, terms: Terms = CLI_TERMS) -> None:
        self.path = out
        try:
            self.fd: int | None = os.open(out, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError as exc:
            raise MangoError(f"{out}: cannot be opened as a run directory ({exc.strerror})") from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(self.fd)
            self.fd = None
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise MangoError(f"{out}: another mango-learn process is writing this run; wait for it to finish "
                                 f"or choose another {terms.name('out')}") from None  # fmt: skip
            raise MangoError(f"{out}: cannot be locked ({exc.strerror})") from None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = None

    def __del__(self) -> None:
        self.release()


@dataclass
class NewRun:
    """A run directory claimed for a new run (``new_run``): locked, and empty or holding the run it replaces."""

    path: Path
    lock: RunLock
    terms: Terms
    replaces: bool = False  # it holds a run (checked by ``run_entries``) that ``clear`` deletes

    def clear(self) -> None:
        """Delete the run being replaced, listed and checked again (what is there now), just before the new run
        writes its first file."""
        if self.replaces:
            clear_run(run_entries(self.path, self.terms))
            self.replaces = False


@contextlib.contextmanager
def new_run(out: Path, force: bool, terms: Terms = CLI_TERMS) -> Iterator[NewRun]:
    """``out`` claimed for a new run (``mango-learn fit`` and ``expert train`` alike): made if missing and locked. A
    run already there is refused, or with ``force`` replaced once the caller calls ``clear`` (only a marked run that
    holds nothing but run files: ``run_entries``); anything else that is not an empty directory is refused and left
    untouched. If the block fails, the lock is released and a directory made here is removed; otherwise the lock
    stays held for the caller (``NewRun.lock``) to release when the run is written."""
    if files.exists(out) and not os.path.isdir(out):
        raise MangoError(f"{out}: exists and is not a directory; choose another {terms.name('out')}")
    created = not files.exists(out)
    files.make_dirs(out)
    claim = NewRun(out, RunLock(out, terms), terms)
    try:
        if entries(out):
            if not force:
                if marked_run(out):
                    raise MangoError(f"{out}: already holds a run; pass {terms.flag('resume')} to continue it, "
                                     f"{terms.flag('force')} to replace it, or choose another {terms.name('out')}")
                raise MangoError(f"{out}: is not empty and holds no mango-learn run; choose another "
                                 f"{terms.name('out')}")  # fmt: skip
            run_entries(out, terms)  # refuses anything that is not a run's own file, before any work
            claim.replaces = True
        yield claim
    except BaseException:
        claim.lock.release()
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(out)  # only ever the empty directory made above
        raise


def write_json(path: Path, obj: dict) -> None:
    """``obj`` as JSON at ``path``, whole or not at all (a one-line MangoError naming ``path`` on failure)."""
    files.write_json_atomic(path, obj)


def atomic_save(state: dict, path: Path) -> None:
    """``torch.save`` to ``path``, whole or not at all: serialized in memory, then ``write_atomic`` (loads with
    ``torch.load(weights_only=True)``)."""
    import torch

    buffer = io.BytesIO()
    torch.save(state, buffer)
    files.write_atomic(path, buffer.getbuffer())


def load_checkpoint(path: Path, device: Any = "cpu", keys: tuple[str, ...] = ()) -> dict:
    """A checkpoint read with ``torch.load(weights_only=True)``: a one-line MangoError naming ``path`` when it is
    missing, not a regular file, truncated or damaged, or lacks one of ``keys``."""
    import torch

    if not files.exists(path):
        raise MangoError(f"{path}: no checkpoint")
    files.regular_file(path, "checkpoint")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # a truncated or foreign file: torch raises many kinds
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise MangoError(f"{path}: not a readable checkpoint (truncated or damaged? {type(exc).__name__}: "
                         f"{first[:200]})") from None  # fmt: skip
    if not isinstance(state, dict) or any(k not in state for k in keys):
        missing = [k for k in keys if not isinstance(state, dict) or k not in state]
        raise MangoError(f"{path}: not a mango-learn checkpoint (no {missing[0]!r})")
    return state


class MetricsLog:
    """``metrics.jsonl`` opened for appending; a failed write is a one-line MangoError naming the file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.file = open(path, "a")  # noqa: SIM115 (closed in __exit__)
        except OSError as exc:
            raise MangoError(f"{path}: cannot be written ({exc.strerror})") from None

    def write(self, record: dict) -> None:
        try:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()
        except OSError as exc:
            raise MangoError(f"{self.path}: cannot be written ({exc.strerror}); resume the run once there is room "
                             "(its last checkpoint is intact)") from None  # fmt: skip

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(OSError):
            self.file.close()


def truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after ``step`` (by a run that stopped before its next checkpoint) and a torn last line (a
    crash or a full disk mid-write); a damaged line before it is a MangoError naming the line."""
    if not files.exists(path):
        return
    text = files.read_bytes(path, "metrics log", METRICS_MAX_BYTES).decode("utf-8", errors="replace")
    lines = text.splitlines()
    keep = []
    for n, line in enumerate(lines, 1):
        if not line:
            continue
        try:
            record = files.parse_json(line, f"{path}:{n}")
            logged = record["step"]
        except (MangoError, ValueError, TypeError, KeyError):
            if n == len(lines):  # torn tail
                break
            raise MangoError(f"{path}:{n}: not a metrics record") from None
        if isinstance(logged, int) and logged <= step:
            keep.append(line)
    new = "".join(line + "\n" for line in keep)
    if new != text:
        files.write_atomic(path, new.encode())
