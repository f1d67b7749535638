"""The wall-clock instant an MCAP export starts at (``mango-data export --start-time``): an ISO-8601 time
(``2026-01-02T03:04:05Z``, ``2026-01-02T04:04:05+01:00``; without an offset, UTC) or unix seconds
(``1767323045.25``), as integer nanoseconds since 1970-01-01T00:00:00Z. Both forms keep every digit up to the
nanosecond: unix seconds are read as a decimal, and an ISO time's fraction of a second is read here (``datetime``
keeps only microseconds and drops the rest silently). A fraction finer than the nanosecond, NaN, infinities, times
before 1970 and from 2100 on are refused."""

from __future__ import annotations

import datetime as dt
import decimal
import re

import click

from mango_data.errors import MangoError

NS = 1_000_000_000
EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
LATEST = dt.datetime(2100, 1, 1, tzinfo=dt.UTC)  # a log starting later is a typo (log times are uint64 ns)
MAX_NS = (LATEST - EPOCH).days * 86400 * NS
FRACTION = re.compile(r"(?<=\d\d[:]\d\d[:]\d\d)[.,](\d+)|(?<=[T ]\d{6})[.,](\d+)")  # after hh:mm:ss or hhmmss


def parse_start_time(text: str, what: str = "--start-time") -> int:
    """Nanoseconds since the unix epoch of ``text`` (ISO-8601, or unix seconds); a one-line MangoError otherwise."""
    text = str(text).strip()
    bad = f"{what}: {text!r} is not an ISO-8601 time (2026-01-02T03:04:05Z) or unix seconds"
    if not text or len(text) > 64:
        raise MangoError(bad)
    try:
        seconds = decimal.Decimal(text)
    except decimal.InvalidOperation:
        seconds = None
    if seconds is not None:
        if not seconds.is_finite():
            raise MangoError(f"{what}: must be a finite time, got {text!r}")
        if not 0 <= seconds < MAX_NS // NS:  # compared before any arithmetic: 1e999999999 is a valid Decimal
            raise MangoError(f"{what}: {text!r} lies outside 1970-01-01T00:00:00Z .. 2100-01-01T00:00:00Z")
        ns = int((seconds * NS).to_integral_value(decimal.ROUND_HALF_EVEN))
    else:
        found = FRACTION.search(text)
        digits = (found.group(1) or found.group(2)) if found else ""
        if len(digits.rstrip("0")) > 9:
            raise MangoError(f"{what}: {text!r} gives the time to {len(digits)} decimal places; MCAP log times keep "
                             "nanoseconds (9 places)")  # fmt: skip
        try:
            when = dt.datetime.fromisoformat(text[: found.start()] + text[found.end() :] if found else text)
        except ValueError:
            raise MangoError(bad) from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=dt.UTC)
        delta = when - EPOCH
        ns = (delta.days * 86400 + delta.seconds) * NS + int(digits[:9].ljust(9, "0") or 0)
    if not 0 <= ns < MAX_NS:
        raise MangoError(f"{what}: {text!r} lies outside 1970-01-01T00:00:00Z .. 2100-01-01T00:00:00Z")
    return ns


def iso(ns: int) -> str:
    """``ns`` as an ISO-8601 UTC time: to the microsecond where that is exact (as ``datetime`` writes it), else to
    the nanosecond."""
    whole, fraction = divmod(ns, NS)
    text = (EPOCH + dt.timedelta(seconds=whole)).isoformat().removesuffix("+00:00")
    if fraction % 1000:
        text += f".{fraction:09d}"
    elif fraction:
        text += f".{fraction // 1000:06d}"
    return text + "Z"


class StartTime(click.ParamType):
    """``--start-time``: ISO-8601 or unix seconds, converted to nanoseconds since the unix epoch."""

    name = "time"

    def convert(self, value, param, ctx):
        what = f"--{param.name.replace('_', '-')}" if param is not None and param.name else "value"
        try:
            return parse_start_time(value, what)
        except MangoError as exc:
            self.fail(str(exc).removeprefix(f"{what}: "), param, ctx)


START_TIME = StartTime()
