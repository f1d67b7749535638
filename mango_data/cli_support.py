"""What both command lines share: the group that turns errors into one line, and the progress bars.

Library modules never import this (nor either CLI): they raise ``MangoError`` and report progress through plain
callables; the CLIs pass these bars as those callables.
"""

from __future__ import annotations

import sys
import time

import click

from mango_data.errors import MangoError


class MangoGroup(click.Group):
    """A command group that turns MangoError into a one-line `Error: ...` and exit status 1 (no traceback)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except MangoError as exc:
            raise click.ClickException(str(exc)) from None
        except OSError as exc:  # the environment refused a read or a write (a full disk, a read-only directory)
            where = f"{exc.filename}: " if exc.filename else ""
            raise click.ClickException(f"{where}{exc.strerror or exc}") from None


class ProgressBar:
    """A progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.bar = None
        self.shown = 0

    def __call__(self, done: int, total: int) -> None:
        if not sys.stderr.isatty():
            return
        if self.bar is None:
            self.bar = click.progressbar(length=total, label=self.label, file=sys.stderr, show_eta=True)
            self.bar.__enter__()
        self.bar.update(done - self.shown)
        self.shown = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)


class TrainingBar:
    """Steps/s and the main losses on stderr, only when stderr is a terminal."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.first_step: int | None = None
        self.enabled = sys.stderr.isatty()

    def __call__(self, step: int, total: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self.first_step is None:
            self.first_step, self.start = step, time.perf_counter()
            return
        rate = (step - self.first_step) / max(time.perf_counter() - self.start, 1e-9)
        losses = "  ".join(f"{k.split('/')[-1] if '/' in k else k}={v:.4g}" for k, v in metrics.items()
                           if k.endswith("_loss"))  # fmt: skip
        width = 30
        done = int(width * step / total)
        sys.stderr.write(f"\r[{'#' * done}{'-' * (width - done)}] {step}/{total}  {rate:.1f} steps/s  {losses}\x1b[K")
        if step == total:
            sys.stderr.write("\n")
        sys.stderr.flush()
