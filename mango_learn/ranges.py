"""What each config field may hold, declared on the field itself, and the one check that enforces it.

A field's annotation carries its range: ``lr: Positive = 3e-4``, ``discount: Discount = 0.99``, ``hidden: Widths``.
``check_value`` parses a ``--set`` text or checks a value from a TOML file, a ``config.json`` or a Python call
against that annotation, and ``check_config`` checks every field of a config dataclass. The numbers themselves are
checked by ``mango_data.numbers`` (finite, in range, an int where an int is meant, never a bool), so a command line,
a sweep file and a run directory are held to one rule, and a message names the key.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from mango_data import numbers
from mango_data.errors import MangoError


@dataclass(frozen=True)
class Range:
    """Bounds of a number (for a tuple: of each of its numbers)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False


WIDTH_MAX = 1 << 16  # an MLP layer wider than this is a typo (and would not fit in memory)

Finite = Annotated[float, Range()]
Positive = Annotated[float, Range(0.0, lo_open=True)]  # learning rates, temperatures, radii, clip norms
NonNegative = Annotated[float, Range(0.0)]  # loss weights (0 turns the term off)
Probability = Annotated[float, Range(0.0, 1.0)]
Discount = Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)]  # γ in (0, 1)
Expectile = Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)]
Rate = Annotated[float, Range(0.0, 1.0, lo_open=True)]  # soft target update rate τ in (0, 1]
Count = Annotated[int, Range(1, numbers.COUNT_MAX)]
BatchSize = Annotated[int, Range(1, numbers.BATCH_MAX)]  # rows a batch
NonNegativeInt = Annotated[int, Range(0, numbers.COUNT_MAX)]
Width = Annotated[int, Range(1, WIDTH_MAX)]
Widths = Annotated[tuple[int, ...], Range(1, WIDTH_MAX)]  # MLP widths: at least one layer, each >= 1
Seed = Annotated[int, Range(0, numbers.SEED_MAX)]

_BOOLS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def hints(cls: type) -> dict[str, Any]:
    """The annotations of a dataclass's fields, their ranges included (class variables, such as an algorithm
    config's ``sampler`` and ``train`` settings, are not fields)."""
    every = typing.get_type_hints(cls, include_extras=True)
    return {f.name: every[f.name] for f in dataclasses.fields(cls)}


def _split(hint: Any) -> tuple[Any, Range | None]:
    if typing.get_origin(hint) is Annotated:
        base, *extra = typing.get_args(hint)
        return base, next((e for e in extra if isinstance(e, Range)), None)
    return hint, None


def expected(hint: Any) -> str:
    """What a value of this annotation looks like, for messages."""
    base, bounds = _split(hint)
    origin = typing.get_origin(base)
    if origin is Literal:
        return " or ".join(map(str, typing.get_args(base)))
    if origin is tuple:
        return "comma-separated integers, e.g. 512,512,512"
    what = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(base, str(base))
    if bounds is not None and base in (int, float):
        what += " " + _describe(bounds)
    return what


def _describe(r: Range) -> str:
    if r.lo is not None and r.hi is not None:
        return f"in {'(' if r.lo_open else '['}{r.lo:g}, {r.hi:g}{')' if r.hi_open else ']'}"
    if r.lo is not None:
        return f"{'>' if r.lo_open else '>='} {r.lo:g}"
    return "" if r.hi is None else f"{'<' if r.hi_open else '<='} {r.hi:g}"


def check_value(what: str, value: Any, hint: Any, text: bool = False) -> Any:
    """``value`` as a valid value of a field annotated ``hint``, else a one-line MangoError naming ``what``.

    ``text``: ``value`` is the text of a ``--set key=value`` and is parsed first (an integer field takes ``1_000``,
    a tuple field ``512,512``, a bool ``true``/``false``/``1``/``0``)."""
    base, bounds = _split(hint)
    origin = typing.get_origin(base)
    b = dataclasses.asdict(bounds) if bounds is not None else {}
    if base is bool:
        if text:
            if str(value).lower() not in _BOOLS:
                raise MangoError(f"{what}: expected true or false, got {value!r}")
            return _BOOLS[str(value).lower()]
        if not isinstance(value, bool):
            raise MangoError(f"{what}: expected true or false, got {value!r}")
        return value
    if base is int:
        lo, hi = b.get("lo"), b.get("hi")
        if text:
            return numbers.parse_int(str(value), what, lo, hi)
        return numbers.integer(value, what, lo, hi)
    if base is float:
        if text:
            return numbers.parse_real(str(value), what, **b)
        if isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # a JSON or TOML float written without a point
        return numbers.real(value, what, **b)
    if base is str:
        if not isinstance(value, str):
            raise MangoError(f"{what}: expected a string, got {value!r}")
        return value
    if origin is Literal:
        choices = typing.get_args(base)
        if "true" in choices and "false" in choices:  # a true/false/auto choice: a bool (as runs stored it) or 1/0
            if isinstance(value, bool):
                value = "true" if value else "false"
            elif text and str(value).lower() in _BOOLS:
                value = "true" if _BOOLS[str(value).lower()] else "false"
        if value not in choices:
            raise MangoError(f"{what}: expected {expected(hint)}, got {value!r}")
        return value
    if origin is tuple:
        if text:
            parts = [p.strip() for p in str(value).split(",")]
            if not all(parts) or not all(p.lstrip("+-").replace("_", "").isdigit() for p in parts):
                raise MangoError(f"{what}: expected {expected(hint)}, got {value!r}")
            items = [numbers.parse_int(p, what, b.get("lo"), b.get("hi")) for p in parts]
        elif isinstance(value, list | tuple) and value:
            items = [numbers.integer(x, what, b.get("lo"), b.get("hi")) for x in value]
        else:
            raise MangoError(f"{what}: expected a non-empty list of integers, got {value!r}")
        return tuple(items)
    raise AssertionError(f"{what}: no check for fields annotated {hint!r}")


def check_config(obj: Any, where: str) -> None:
    """Every field of the config dataclass ``obj`` against its annotation (a MangoError naming ``where.field``)."""
    types = hints(type(obj))
    for f in dataclasses.fields(obj):
        check_value(f"{where}.{f.name}", getattr(obj, f.name), types[f.name])


def build(cls: type, values: object, where: str) -> Any:
    """An instance of the config dataclass ``cls`` from a JSON/TOML object (lists become tuples), every field
    checked; an unknown or missing key is a MangoError naming ``where``."""
    if not isinstance(values, dict):
        raise MangoError(f"{where}: expected an object of {cls.__name__} fields, got {type(values).__name__}")
    types = hints(cls)
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise MangoError(f"{where}: unknown field {unknown[0]!r}; known: {', '.join(types)}")
    checked = {k: check_value(f"{where}.{k}", v, types[k]) for k, v in values.items()}
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]  # fmt: skip
    missing = [k for k in required if k not in checked]
    if missing:
        raise MangoError(f"{where}: missing field {missing[0]!r}")
    return cls(**checked)
