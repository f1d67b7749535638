"""What both command lines share: the group that turns errors into one line, the ``--quiet`` option and progress.

Library modules never import this (nor either CLI): they raise ``MangoError`` and report progress through plain
callables; the CLIs pass the reporters below as those callables.

Progress goes to stderr, and where it goes decides how: on a terminal, a tqdm bar; anywhere else (a pipe, a file,
nohup, SLURM, CI), one compact line every ``MANGO_PROGRESS_INTERVAL`` seconds (default 10; 0: at every update), so a
log shows the command advancing without a bar's carriage returns. ``--quiet`` turns both off.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import TextIO

import click

from mango_data.errors import MangoError

INTERVAL_ENV = "MANGO_PROGRESS_INTERVAL"
DEFAULT_INTERVAL_S = 10.0

# The top-level module of each optional dependency -> (what it is, the extra that installs it)
OPTIONAL_MODULES = {
    "torch": ("PyTorch", "learn"),
    "mujoco": ("MuJoCo", "sim"),
    "ogbench": ("OGBench", "sim"),
    "gymnasium": ("Gymnasium", "sim"),
    "dm_control": ("dm_control", "sim"),
    "mani_skill": ("ManiSkill", "maniskill"),
    "sapien": ("SAPIEN", "maniskill"),
    "pyarrow": ("pyarrow", "lerobot"),
    "av": ("PyAV", "lerobot"),
    "ray": ("Ray", "ray"),
    "s3fs": ("s3fs", "s3"),
    "gcsfs": ("gcsfs", "gcs"),
}


TRANSITIVE = {"dm_control", "sapien"}  # installed by ogbench / mani-skill themselves: not checked up front
REQUIRED_BY_EXTRA = set(OPTIONAL_MODULES) - TRANSITIVE


def _first_step(extras) -> str:
    heavy = {"learn", "sim", "maniskill"} & set(extras)  # these pull torch: the CPU build first
    return "pip install torch==2.13.0 first (the CPU build), then " if heavy else ""


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The one-line message for an optional dependency that is not installed (``None`` for any other module)."""
    top = (exc.name or "").split(".")[0]
    if top not in OPTIONAL_MODULES:
        return None
    what, extra = OPTIONAL_MODULES[top]
    return (f"this command needs {what} ({top}), which is not installed: "
            f"{_first_step([extra])}pip install 'mango[{extra}]'")


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(*extras: str) -> None:
    """Before a command starts: every optional package it needs (by extra) is installed, else one MangoError that
    names all that are missing and the one pip command that installs them."""
    missing = {extra: [what for top, (what, e) in OPTIONAL_MODULES.items() if e == extra and top in REQUIRED_BY_EXTRA
                       and not _installed(top)] for extra in extras}  # fmt: skip
    missing = {extra: names for extra, names in missing.items() if names}
    if missing:
        needs = "; ".join(f"{', '.join(names)} ({extra})" for extra, names in missing.items())
        raise MangoError(f"this command needs {needs}, not installed: "
                         f"{_first_step(missing)}pip install 'mango[{','.join(missing)}]'")  # fmt: skip


quiet_option = click.option("--quiet", "-q", is_flag=True,
                            help="No progress output (bar or periodic lines); the result lines still print.")


class MangoGroup(click.Group):
    """A command group that turns MangoError into a one-line `Error: ...` and exit status 1 (no traceback)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except MangoError as exc:
            raise click.ClickException(str(exc)) from None
        except ModuleNotFoundError as exc:  # an optional dependency this command needs: name the extra
            if (message := missing_extra(exc)) is None:
                raise
            raise click.ClickException(message) from None
        except OSError as exc:  # the environment refused a read or a write (a full disk, a read-only directory)
            where = f"{exc.filename}: " if exc.filename else ""
            raise click.ClickException(f"{where}{exc.strerror or exc}") from None


def progress_interval() -> float:
    """Seconds between progress lines when stderr is not a terminal: ``MANGO_PROGRESS_INTERVAL``, else 10."""
    text = os.environ.get(INTERVAL_ENV, "").strip()
    if not text:
        return DEFAULT_INTERVAL_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value >= 0):
        raise MangoError(f"{INTERVAL_ENV}={text!r}: expected the seconds between progress lines, a number ≥ 0")
    return value


def duration(seconds: float) -> str:
    """``seconds`` the way a progress line says it: 42s, 3m05s, 2h07m."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def losses(metrics: dict[str, float]) -> str:
    """The ``*_loss`` metrics, by their last name where no other loss shown has it (``value/value_loss`` →
    ``value_loss=0.25``), else by their whole name (IHIQL's ``low_actor/actor_loss`` and ``high_actor/actor_loss``
    both stay, prefixed)."""
    shown = [k for k in metrics if k.endswith("_loss")]
    last = [k.rsplit("/", 1)[-1] for k in shown]
    return " ".join(f"{short if last.count(short) == 1 else k}={metrics[k]:.4g}"
                    for k, short in zip(shown, last, strict=True))  # fmt: skip


class _Reporter:
    """The part every reporter shares: quiet, a terminal's tqdm bar, or a line every interval; and the rate
    (measured from the first update of a phase, so start-up time is not counted)."""

    unit = "it"

    def __init__(self, quiet: bool = False, clock: Callable[[], float] = time.monotonic) -> None:
        self.quiet = quiet
        self.clock = clock
        self.interval = progress_interval()  # a bad MANGO_PROGRESS_INTERVAL fails before any work
        self.bar = None  # the tqdm bar (a terminal)
        self.lines = 0  # progress lines written (not a terminal)
        self.terminal: bool | None = None  # decided at the first update
        self.total: int | None = None
        self.done = 0
        self._since = clock()  # when the last line was written (or the reporter made)
        self._first: tuple[int, float] | None = None  # (done, time) at the phase's first update
        self._finished = False  # the phase's bar reached its total and was closed

    @staticmethod
    def _stream() -> TextIO:
        return sys.stderr  # looked up at each write: a test (or click's runner) may have replaced it

    def _is_terminal(self) -> bool:
        try:
            return bool(self._stream().isatty())
        except (AttributeError, ValueError):  # closed or not a file
            return False

    def _update(self, done: int, total: int, new_phase: bool) -> bool:
        """Advance the state; True when the caller should draw (a bar or a line)."""
        if self.quiet:
            return False
        if self.terminal is None:
            self.terminal = self._is_terminal()
        if new_phase or self.total is None:
            self.close()
            self._first, self._finished = None, False
        now = self.clock()
        if self._first is None:
            self._first = (done, now)
        self.total, self.done = total, done
        if self.terminal:
            return True
        if now - self._since >= self.interval:
            self._since = now
            return True
        return False

    def rate(self) -> float | None:
        """Units per second since the phase's first update (None until time has passed)."""
        if self._first is None:
            return None
        elapsed = self.clock() - self._first[1]
        return (self.done - self._first[0]) / elapsed if elapsed > 0 and self.done > self._first[0] else None

    def eta(self) -> str | None:
        rate = self.rate()
        return None if rate is None or self.total is None else duration((self.total - self.done) / rate)

    def _bar(self, desc: str, initial: int = 0):
        from tqdm import tqdm

        stream = self._stream()
        try:
            sized = os.get_terminal_size(stream.fileno()).columns > 0
        except (AttributeError, ValueError, OSError):  # not a real file: let tqdm decide
            sized = True
        # a terminal that reports a 0x0 size (a fresh pseudo-terminal, some containers') gets no bar from tqdm: 80x24
        return tqdm(total=self.total, initial=initial, desc=desc, unit=f" {self.unit}", file=stream, leave=True,
                    dynamic_ncols=sized, ncols=None if sized else 80, nrows=None if sized else 24)  # fmt: skip

    def _advance_bar(self, desc: str, postfix: str = "") -> None:
        if self._finished:
            return
        if self.bar is None:
            self.bar = self._bar(desc, initial=self._first[0] if self._first else 0)
        if postfix:
            self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.update(self.done - self.bar.n)
        if self.done >= (self.total or 0):
            self.close()
            self._finished = True

    def _line(self, text: str) -> None:
        stream = self._stream()
        stream.write(text + "\n")
        stream.flush()
        self.lines += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class ProgressBar(_Reporter):
    """``(done, total)`` progress of a count (rows, episodes) on stderr. An update after the total was reached, a
    ``total`` that changes or a ``done`` that goes back starts a new phase (the demo simulates, then converts),
    labelled by the next of ``label``'s names."""

    def __init__(self, label: str | Sequence[str], unit: str = "rows", quiet: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        super().__init__(quiet, clock)
        self.labels = [label] if isinstance(label, str) else list(label)
        self.phase = -1
        self.unit = unit

    @property
    def label(self) -> str:
        return self.labels[min(max(self.phase, 0), len(self.labels) - 1)]

    def __call__(self, done: int, total: int) -> None:
        new_phase = self.total is not None and (total != self.total or done < self.done or self.done >= self.total)
        if self.quiet:
            return
        if new_phase or self.total is None:
            self.phase += 1
        if not self._update(done, total, new_phase):
            return
        if self.terminal:
            self._advance_bar(self.label)
            return
        parts = [f"{self.label}: {done:,}/{total:,} {self.unit} ({100 * done / max(total, 1):.0f}%)"]
        rate, eta = self.rate(), self.eta()
        if rate is not None:
            parts.append(f"{rate:,.1f} {self.unit}/s")
        if eta is not None:
            parts.append(f"ETA {eta}")
        self._line(", ".join(parts))


class TrainingBar(_Reporter):
    """``(step, total, metrics)`` progress of training on stderr: steps/s, the ``*_loss`` metrics and the ETA."""

    unit = "steps"

    def __init__(self, label: str = "training", quiet: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        super().__init__(quiet, clock)
        self.label = label

    def __call__(self, step: int, total: int, metrics: dict[str, float]) -> None:
        if not self._update(step, total, self.total is not None and total != self.total):
            return
        shown = losses(metrics)
        if self.terminal:
            self._advance_bar(self.label, shown)
            return
        parts = [f"{self.label}: step {step:,}/{total:,} ({100 * step / max(total, 1):.0f}%)"]
        rate, eta = self.rate(), self.eta()
        if rate is not None:
            parts.append(f"{rate:,.1f} steps/s")
        if shown:
            parts.append(shown)
        if eta is not None:
            parts.append(f"ETA {eta}")
        self._line(", ".join(parts))
