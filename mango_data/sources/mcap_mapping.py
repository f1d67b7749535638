"""The mapping of an MCAP import (TOML, parsed as data by ``files.read_toml``; the reference is docs/curation.md):
every key checked and an unknown one refused, topics and fields strings, agent and camera names single names
(camera names unique), ``rate`` and ``gap`` finite and in range. ``mango_data.sources.mcap`` reads the logs it
maps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mango_data import files, numbers
from mango_data.errors import MangoError

MAX_RATE = 1e6  # Hz: a common clock faster than a microsecond tick is never meant
MIN_RATE = 1e-6  # Hz: a tick of 11.6 days; slower is never meant (and its tick in ns would overflow int64 by 1e-9)
MAX_MAPPING_NAME = 256


@dataclass(frozen=True)
class MappedCamera:
    name: str
    topic: str
    agent: int | None  # None: a global camera


KEYS = {"": {"rate", "episodes", "agents", "cameras", "env"}, "episodes": {"by", "topic", "gap"},
        "agents": {"name", "observation", "action", "camera"}, "camera": {"name", "topic"}}  # fmt: skip


def _known(table: dict, kind: str, where: str) -> None:
    extra = sorted(set(table) - KEYS[kind])
    if extra:
        raise MangoError(f"{where}: unknown key {extra[0]!r} (known: {', '.join(sorted(KEYS[kind]))})")


def _camera(c: object, key: str, path: Path, agent: int | None) -> MappedCamera:
    if not isinstance(c, dict) or not isinstance(c.get("topic"), str) or "name" not in c:
        raise MangoError(f"{path}: {key} must be {{ name = ..., topic = ... }}")
    _known(c, "camera", f"{path}: {key}")
    files.component(c["name"], "camera name", f"{path}: {key}.name")
    files.label(c["topic"], "topic", f"{path}: {key}.topic")
    if len(c["name"]) > MAX_MAPPING_NAME:
        raise MangoError(f"{path}: {key}.name is longer than {MAX_MAPPING_NAME} characters")
    return MappedCamera(c["name"], c["topic"], agent)


def mapped_cameras(mapping: dict) -> list[MappedCamera]:
    """The mapping's cameras (``load_mapping`` checked them): each agent's, then the global ones."""
    return [*(MappedCamera(a["camera"]["name"], a["camera"]["topic"], k) for k, a in enumerate(mapping["agents"])
              if "camera" in a),
            *(MappedCamera(c["name"], c["topic"], None) for c in mapping.get("cameras", []))]  # fmt: skip


def load_mapping(path: str | Path) -> dict:
    """The mapping TOML (a regular file, bounded in size and depth), every field checked: topics and fields are
    strings, agent and camera names single names (camera names unique), ``rate`` and ``gap`` finite and in range,
    no unknown key."""
    path = Path(path)
    if not files.exists(path):
        raise MangoError(f"{path}: no such mapping file")
    mapping = files.read_toml(path, "MCAP mapping")
    _known(mapping, "", str(path))
    agents = mapping.get("agents")
    if not isinstance(agents, list) or not agents:
        raise MangoError(f"{path}: the mapping needs [[agents]] with observation and action streams")
    cameras = []
    for i, a in enumerate(agents):
        if not isinstance(a, dict):
            raise MangoError(f"{path}: agents[{i}] is not a table")
        for key in ("observation", "action"):
            streams = a.get(key)
            if not isinstance(streams, list) or not streams or not all(
                    isinstance(s, dict) and isinstance(s.get("topic"), str) and isinstance(s.get("field"), str)
                    and s["field"] for s in streams):  # fmt: skip
                raise MangoError(f"{path}: agents[{i}].{key} must be a list of {{ topic = ..., field = ... }}")
            for j, s in enumerate(streams):  # printed in messages
                files.label(s["topic"], "topic", f"{path}: agents[{i}].{key}[{j}].topic")
                files.label(s["field"], "field", f"{path}: agents[{i}].{key}[{j}].field")
        _known(a, "agents", f"{path}: agents[{i}]")
        if "name" in a:
            files.component(a["name"], "agent name", f"{path}: agents[{i}].name")
            if len(a["name"]) > MAX_MAPPING_NAME:
                raise MangoError(f"{path}: agents[{i}].name is longer than {MAX_MAPPING_NAME} characters")
        if "camera" in a:
            cameras.append(_camera(a["camera"], f"agents[{i}].camera", path, i))
    if not isinstance(mapping.get("cameras", []), list):
        raise MangoError(f"{path}: [[cameras]] (the global cameras) must be a list of tables")
    cameras += [_camera(c, f"cameras[{j}]", path, None) for j, c in enumerate(mapping.get("cameras", []))]
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise MangoError(f"{path}: camera {next(n for n in names if names.count(n) > 1)!r} is named twice")
    rate = numbers.real(mapping.get("rate"), f"{path}: 'rate' (Hz of the common clock)", 0.0, MAX_RATE, lo_open=True)
    if rate < MIN_RATE:  # its tick in nanoseconds must fit the int64 clock
        raise MangoError(f"{path}: 'rate' (Hz of the common clock): {mapping['rate']!r} Hz is a tick of more than "
                         f"{1 / MIN_RATE / 86400:.1f} days; must be at least {MIN_RATE:g}")  # fmt: skip
    episodes = mapping.get("episodes") or {}
    if not isinstance(episodes, dict):
        raise MangoError(f"{path}: [episodes] must be a table")
    _known(episodes, "episodes", f"{path}: [episodes]")
    by = episodes.get("by", "file")
    if by not in ("file", "topic", "gap"):
        raise MangoError(f"{path}: episodes.by must be 'file', 'topic' or 'gap', got {by!r}")
    if by == "topic" and not isinstance(episodes.get("topic"), str):
        raise MangoError(f"{path}: episodes.by = 'topic' needs episodes.topic")
    if by == "topic":
        files.label(episodes["topic"], "topic", f"{path}: episodes.topic")
    if by == "gap":
        if "gap" not in episodes:
            raise MangoError(f"{path}: episodes.by = 'gap' needs episodes.gap (seconds)")
        numbers.real(episodes["gap"], f"{path}: episodes.gap (seconds)", 0.0, lo_open=True)
    if mapping.get("env") is not None and not isinstance(mapping["env"], str):
        raise MangoError(f"{path}: 'env' must be a simulator name")
    if mapping.get("env") is not None:
        files.component(mapping["env"], "env", str(path))
    return mapping
