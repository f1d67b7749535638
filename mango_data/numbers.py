"""The one place that checks numbers at Mango's boundaries: CLI options, ``--set`` values, TOML fields.

Every number a user or a file gives is checked here before it is used: the right type (an integer is not a float, a
bool is not a number), finite (no NaN, no inf) and in range. The click types wrap the same checks, so a command line
and a TOML file are held to one rule, and the message names the option or key.
"""

from __future__ import annotations

import math

import click
import numpy as np

from mango_data.errors import MangoError

SEED_MAX = 2**63 - 1  # numpy's and torch's generators take any seed in 0..2**63-1 here
FLOAT32_MAX = float(np.finfo(np.float32).max)
COUNT_MAX = 2**40  # rows, episodes, steps: larger is never meant (and would not fit in memory)
BATCH_MAX = 1_000_000  # rows a batch: OGBench's are 256 to 1024; a batch of 1e8 rows would take ~100 GB


def _describe(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return "finite"


def real(value: object, what: str, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
         hi_open: bool = False, float32: bool = False) -> float:  # fmt: skip
    """``value`` as a finite float in range; ``float32``: also representable as a finite float32 (values written
    into a dataset). A MangoError naming ``what`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise MangoError(f"{what}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise MangoError(f"{what}: must be a finite number, got {value!r}")
    if float32 and abs(x) > FLOAT32_MAX:
        raise MangoError(f"{what}: {value!r} does not fit in float32 (|x| <= {FLOAT32_MAX:.4g})")
    if (lo is not None and (x <= lo if lo_open else x < lo)) or (hi is not None and (x >= hi if hi_open else x > hi)):
        raise MangoError(f"{what}: must be {_describe(lo, hi, lo_open, hi_open)}, got {value!r}")
    return x


def integer(value: object, what: str, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int in range (a float with an integral value is refused too: it is a typo for something)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise MangoError(f"{what}: expected an integer, got {value!r}")
    x = int(value)
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise MangoError(f"{what}: must be {_describe(lo, hi, False, False)}, got {value!r}")
    return x


def is_count(value: object, hi: int = COUNT_MAX) -> bool:
    """Whether ``value`` is an int (not a bool) in [0, ``hi``]: a count, size or offset read from a file, which must
    fit numpy's int64 (and memory) before any array is made from it."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and 0 <= value <= hi


def seed(value: object, what: str = "seed") -> int:
    return integer(value, what, 0, SEED_MAX)


def count(value: object, what: str, lo: int = 1) -> int:
    return integer(value, what, lo, COUNT_MAX)


def probability(value: object, what: str) -> float:
    return real(value, what, 0.0, 1.0)


def parse_real(text: str, what: str, **bounds) -> float:
    try:
        x = float(text)
    except ValueError:
        raise MangoError(f"{what}: {text!r} is not a number") from None
    return real(x, what, **bounds)


def parse_int(text: str, what: str, lo: int | None = None, hi: int | None = None) -> int:
    try:
        x = int(text.strip().replace("_", ""), 10)
    except ValueError:
        raise MangoError(f"{what}: {text!r} is not an integer") from None
    return integer(x, what, lo, hi)


class Real(click.ParamType):
    """A finite float option, optionally bounded (click's FLOAT accepts nan and inf, and FloatRange lets nan pass)."""

    name = "number"

    def __init__(self, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                 hi_open: bool = False, float32: bool = False) -> None:  # fmt: skip
        self.bounds = {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "float32": float32}

    def convert(self, value, param, ctx):
        what = f"--{param.name.replace('_', '-')}" if param is not None and param.name else "value"
        try:
            if isinstance(value, float | int) and not isinstance(value, bool):
                return real(value, what, **self.bounds)
            return parse_real(str(value), what, **self.bounds)
        except MangoError as exc:
            self.fail(str(exc).removeprefix(f"{what}: "), param, ctx)


class Integer(click.ParamType):
    """An integer option in range."""

    name = "integer"

    def __init__(self, lo: int | None = None, hi: int | None = COUNT_MAX) -> None:
        self.lo, self.hi = lo, hi

    def convert(self, value, param, ctx):
        what = f"--{param.name.replace('_', '-')}" if param is not None and param.name else "value"
        try:
            if isinstance(value, int) and not isinstance(value, bool):
                return integer(value, what, self.lo, self.hi)
            return parse_int(str(value), what, self.lo, self.hi)
        except MangoError as exc:
            self.fail(str(exc).removeprefix(f"{what}: "), param, ctx)


SEED = Integer(0, SEED_MAX)
COUNT = Integer(1)
BATCH = Integer(1, BATCH_MAX)
NON_NEGATIVE = Integer(0)
PROBABILITY = Real(0.0, 1.0)
FRACTION = Real(0.0, 1.0, lo_open=True)  # (0, 1]
DISCOUNT = Real(0.0, 1.0, lo_open=True, hi_open=True)
REWARD = Real(float32=True)  # written into data/reward as float32
POSITIVE = Real(0.0, lo_open=True)
