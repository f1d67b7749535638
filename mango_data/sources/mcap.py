"""MCAP: reading robot logs (and the container checks every MCAP read passes).

Every file is first walked record by record (``scan_records``) so that no read or decompression is larger than the
input allows. An MCAP that Mango exported is read back by ``mango_data.sources.mango_mcap``.

An import of other logs takes a mapping (TOML, parsed as data): which topic and field make each agent's observation
and action, the resampling rate (every stream held at its latest message on a common clock of ``rate`` Hz, from the
moment every stream has spoken to the moment the first one stops) and the episode boundaries (``by = "file"``: one
file per episode; ``"topic"``: a message on ``topic`` starts an episode; ``"gap"``: a silence of ``gap`` seconds on
every topic ends one). Messages must be JSON-encoded (``message_encoding = "json"``); a field is a dotted path to a
number or a list of numbers.

```toml
rate = 10.0
[episodes]
by = "topic"
topic = "/episode_start"
[[agents]]
name = "left"
observation = [{ topic = "/left/joint_states", field = "position" },
               { topic = "/left/joint_states", field = "velocity" }]
action = [{ topic = "/left/command", field = "data" }]
```
"""

from __future__ import annotations

import itertools
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_data.format.codecs import ChunkTooLarge, zstd_header
from mango_data.sources.base import FrameReader, MultiEntitySource, check_finite, file_identity, open_regular

FORMAT = "mcap"
NS = 1_000_000_000
MAGIC = b"\x89MCAP0\r\n"
CHUNK, FOOTER = 0x06, 0x02
CHUNK_RATIO = 1032  # a chunk may declare at most this many bytes per compressed byte (deflate's ceiling; zstd and
CHUNK_SLACK = 1 << 20  # lz4 on real logs stay far below it), plus this much for tiny chunks
MIN_MESSAGE_BYTES = 31  # a message record's fixed part: opcode, length, channel, sequence, two times
MAX_RATE = 1e6  # Hz: a common clock faster than a microsecond tick is never meant
MAX_UPSAMPLE = 1000  # rows a mapped import may make per message read (a fast clock over slow streams)
MAX_MAPPING_NAME = 256


def scan_records(f, path: Path) -> None:
    """Walk the file's top-level records without decompressing anything (constant memory): every record must fit
    in the file, and every chunk must declare an uncompressed size its compressed bytes can give (a zstd frame
    may not declare more than the chunk says), so that no read or decompression is larger than the input allows."""
    bad = f"{path}: not a readable MCAP file (truncated or corrupt?):"
    size = f.seek(0, os.SEEK_END)
    f.seek(0)
    if f.read(8) != MAGIC:
        raise MangoError(f"{bad} bad magic")
    pos = 8
    while pos + 9 <= size:
        f.seek(pos)
        opcode, length = struct.unpack("<BQ", f.read(9))
        if pos + 9 + length > size:
            raise MangoError(f"{bad} a record at byte {pos:,} declares {length:,} bytes, past the end of the "
                             f"{size:,}-byte file")  # fmt: skip
        if opcode == CHUNK:
            head = f.read(min(length, 32))  # start and end times, uncompressed size, its CRC, compression's length
            if len(head) < 32:
                raise MangoError(f"{bad} the chunk at byte {pos:,} is cut short")
            (uncompressed,), (name_len,) = struct.unpack_from("<Q", head, 16), struct.unpack_from("<I", head, 28)
            if 32 + name_len + 8 > length:
                raise MangoError(f"{bad} the chunk at byte {pos:,} is malformed")
            compression = f.read(name_len).decode("utf-8", "replace")
            (compressed,) = struct.unpack("<Q", f.read(8))
            if compressed > length - 40 - name_len:
                raise MangoError(f"{bad} the chunk at byte {pos:,} declares {compressed:,} bytes, more than it "
                                 "holds")  # fmt: skip
            if compression == "":
                ok = uncompressed == compressed
            else:
                ok = uncompressed <= compressed * CHUNK_RATIO + CHUNK_SLACK
            if ok and compression == "zstd":
                try:
                    declared, _, _ = zstd_header(f.read(min(compressed, 18)), f"{path} chunk at byte {pos:,}")
                except ChunkTooLarge as exc:
                    raise MangoError(str(exc)) from None
                ok = declared is None or declared == uncompressed
            if not ok:
                raise MangoError(f"{path}: the chunk at byte {pos:,} declares {uncompressed:,} bytes uncompressed "
                                 f"from {compressed:,} {compression or 'stored'} bytes; refusing to inflate it (a "
                                 "size bomb or a damaged file)")  # fmt: skip
        pos += 9 + length
        if opcode == FOOTER:
            break


def open_reader(path: Path):
    from mcap.reader import make_reader

    f = open_regular(path, "an MCAP file")  # closed by the caller, with the reader
    try:
        scan_records(f, path)
        f.seek(0)
    except MangoError:
        f.close()
        raise
    except (OSError, struct.error) as exc:
        f.close()
        raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {exc}") from None
    try:
        return f, make_reader(f, validate_crcs=True)
    except Exception as exc:
        f.close()
        raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {exc}") from None


def messages(path: Path, topics: list[str] | None = None):
    """(topic, log_time, decoded JSON) of every message, in log-time order; corrupt data → MangoError."""
    f, reader = open_reader(path)
    with f:
        try:
            for _, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                if channel.message_encoding != "json":
                    raise MangoError(f"{path}: channel {channel.topic} is {channel.message_encoding!r}-encoded; "
                                     "only JSON-encoded MCAP messages are read")  # fmt: skip
                yield channel.topic, message.log_time, files.parse_json(
                    message.data, f"{path}: the message on {channel.topic} at {message.log_time} ns")
        except MangoError:
            raise
        except Exception as exc:  # mcap's own errors: truncated records, bad CRCs, bad magic
            raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): "
                             f"{type(exc).__name__}: {exc}") from None  # fmt: skip



def message_counts(path: Path) -> dict[str, int] | None:
    """Messages per topic from the summary's statistics, without reading a message (None without a summary)."""
    f, reader = open_reader(path)
    with f:
        try:
            summary = reader.get_summary()
        except Exception:  # a damaged summary: the messages are read (and checked) anyway
            return None
        if summary is None or summary.statistics is None:
            return None
        counts: dict[str, int] = {}
        for cid, count in summary.statistics.channel_message_counts.items():
            channel = summary.channels.get(cid)
            if channel is not None:
                counts[channel.topic] = counts.get(channel.topic, 0) + count
        return counts



@dataclass(frozen=True)
class _NoFrames(FrameReader):
    def read(self, camera: str, episode: int) -> np.ndarray:
        raise AssertionError("a mapped MCAP import has no cameras")


@dataclass(frozen=True)
class Stream:
    topic: str
    field: str


def load_mapping(path: str | Path) -> dict:
    """The mapping TOML (a regular file, bounded in size and depth), every field checked: topics and fields are
    strings, agent names single names, ``rate`` and ``gap`` finite and in range."""
    path = Path(path)
    if not files.exists(path):
        raise MangoError(f"{path}: no such mapping file")
    mapping = files.read_toml(path, "MCAP mapping")
    agents = mapping.get("agents")
    if not isinstance(agents, list) or not agents:
        raise MangoError(f"{path}: the mapping needs [[agents]] with observation and action streams")
    for i, a in enumerate(agents):
        if not isinstance(a, dict):
            raise MangoError(f"{path}: agents[{i}] is not a table")
        for key in ("observation", "action"):
            streams = a.get(key)
            if not isinstance(streams, list) or not streams or not all(
                    isinstance(s, dict) and isinstance(s.get("topic"), str) and isinstance(s.get("field"), str)
                    for s in streams):  # fmt: skip
                raise MangoError(f"{path}: agents[{i}].{key} must be a list of {{ topic = ..., field = ... }}")
        if "name" in a:
            files.component(a["name"], "agent name", f"{path}: agents[{i}].name")
            if len(a["name"]) > MAX_MAPPING_NAME:
                raise MangoError(f"{path}: agents[{i}].name is longer than {MAX_MAPPING_NAME} characters")
    numbers.real(mapping.get("rate"), f"{path}: 'rate' (Hz of the common clock)", 0.0, MAX_RATE, lo_open=True)
    episodes = mapping.get("episodes") or {}
    if not isinstance(episodes, dict):
        raise MangoError(f"{path}: [episodes] must be a table")
    by = episodes.get("by", "file")
    if by not in ("file", "topic", "gap"):
        raise MangoError(f"{path}: episodes.by must be 'file', 'topic' or 'gap', got {by!r}")
    if by == "topic" and not isinstance(episodes.get("topic"), str):
        raise MangoError(f"{path}: episodes.by = 'topic' needs episodes.topic")
    if by == "gap":
        if "gap" not in episodes:
            raise MangoError(f"{path}: episodes.by = 'gap' needs episodes.gap (seconds)")
        numbers.real(episodes["gap"], f"{path}: episodes.gap (seconds)", 0.0, lo_open=True)
    if mapping.get("env") is not None and not isinstance(mapping["env"], str):
        raise MangoError(f"{path}: 'env' must be a simulator name")
    return mapping


def _field(payload: dict, path: str, where: str) -> list[float]:
    x = payload
    for part in path.split("."):
        if not isinstance(x, dict) or part not in x:
            raise MangoError(f"{where}: no field {path!r} in a message ({', '.join(payload)})")
        x = x[part]
    values = x if isinstance(x, list) else [x]
    if not values or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise MangoError(f"{where}: field {path!r} is not a number or a list of numbers")
    try:
        return [float(v) for v in values]
    except OverflowError:
        raise MangoError(f"{where}: field {path!r} holds an integer too large for a float") from None


def _resample(times: np.ndarray, values: np.ndarray, clock: np.ndarray) -> np.ndarray:
    """Each clock tick's latest value at or before it (zero-order hold)."""
    idx = np.searchsorted(times, clock, side="right") - 1
    assert (idx >= 0).all()
    return values[idx]


def read_mapped_mcap(paths: list[Path], mapping_path: str | Path) -> MultiEntitySource:
    """Robot logs → a multi-entity source on the mapping's common clock."""
    mapping = load_mapping(mapping_path)
    rate = float(mapping["rate"])
    by = (mapping.get("episodes") or {}).get("by", "file")
    agents = mapping["agents"]
    streams = [[Stream(s["topic"], s["field"]) for s in a[key]] for a in agents for key in ("observation", "action")]
    topics = sorted({s.topic for group in streams for s in group} | ({mapping["episodes"]["topic"]} if by == "topic"
                                                                     else set()))  # fmt: skip
    if by != "file" and len(paths) > 1:
        raise MangoError(f"{mapping_path}: episodes.by = {by!r} reads one MCAP file; give one, or by = 'file'")
    obs_parts: list[list[np.ndarray]] = [[] for _ in agents]
    act_parts: list[list[np.ndarray]] = [[] for _ in agents]
    lengths: list[int] = []
    for path in paths:
        seen: dict[str, list[tuple[int, dict]]] = {t: [] for t in topics}
        for topic, t, payload in messages(path, topics):
            seen[topic].append((t, payload))
        missing = [t for t in topics if not seen[t]]
        if missing:
            raise MangoError(f"{path}: topic {missing[0]} named in {mapping_path} has no messages in the file")
        series: dict[Stream, tuple[np.ndarray, np.ndarray]] = {}
        for group in streams:
            for s in group:
                if s not in series:
                    where = f"{path} {s.topic}"
                    vals = [_field(p, s.field, where) for _, p in seen[s.topic]]
                    if len({len(v) for v in vals}) != 1:
                        raise MangoError(f"{where}: field {s.field!r} changes length between messages")
                    values = np.asarray(vals, np.float64)
                    check_finite(values, f"{s.topic} {s.field}", str(path))  # row: the message's index
                    series[s] = (np.asarray([t for t, _ in seen[s.topic]], np.int64), values)
        if by == "topic":
            marks = np.asarray([t for t, _ in seen[mapping["episodes"]["topic"]]], np.int64)
        elif by == "gap":
            every = np.unique(np.concatenate([ts for ts, _ in series.values()]))
            gap = float(mapping["episodes"]["gap"]) * NS
            marks = np.concatenate([every[:1], every[1:][np.diff(every) > gap]])
        else:
            marks = np.asarray([min(ts[0] for ts, _ in series.values())], np.int64)
        bounds = [*marks.tolist(), None]
        for lo, hi in itertools.pairwise(bounds):
            cut = {}
            for s, (ts, v) in series.items():
                inside = (ts >= lo) & (ts < hi) if hi is not None else ts >= lo
                cut[s] = (ts[inside], v[inside])
            empty = [s.topic for s, (ts, _) in cut.items() if len(ts) == 0]
            if empty:
                raise MangoError(f"{path}: episode starting at {lo / NS:.3f} s has no message on {empty[0]}; the "
                                 "streams are not aligned")  # fmt: skip
            start = max(int(ts[0]) for ts, _ in cut.values())
            stop = min(int(ts[-1]) for ts, _ in cut.values())
            if stop < start:
                raise MangoError(f"{path}: the streams do not overlap in time in the episode starting at "
                                 f"{lo / NS:.3f} s (one ends before another begins); they are not aligned")  # fmt: skip
            ticks = int((stop - start) * rate // NS) + 1
            read = sum(len(ts) for ts, _ in cut.values())
            if ticks > MAX_UPSAMPLE * read:
                raise MangoError(f"{path}: the episode starting at {lo / NS:.3f} s would make {ticks:,} rows at "
                                 f"{rate} Hz from {read:,} messages; lower 'rate' in {mapping_path}")  # fmt: skip
            clock = start + np.arange(ticks, dtype=np.int64) * round(NS / rate)
            if len(clock) < 2:
                raise MangoError(f"{path}: the episode starting at {lo / NS:.3f} s spans less than two ticks of "
                                 f"{rate} Hz")  # fmt: skip
            for k, a in enumerate(agents):
                obs_parts[k].append(np.concatenate([_resample(*cut[Stream(s["topic"], s["field"])], clock)
                                                    for s in a["observation"]], axis=1).astype(np.float32))  # fmt: skip
                act_parts[k].append(np.concatenate([_resample(*cut[Stream(s["topic"], s["field"])], clock)
                                                    for s in a["action"]], axis=1).astype(np.float32))  # fmt: skip
            lengths.append(len(clock))
    ends = np.cumsum(lengths).astype(np.int64)
    valid = np.ones(int(ends[-1]), dtype=bool)
    valid[ends - 1] = False
    obs = tuple(np.concatenate(p) for p in obs_parts)
    actions = tuple(np.concatenate(p) for p in act_parts)
    for k in range(len(agents)):
        check_finite(obs[k], f"agents[{k}].observation", str(paths[0]))
        check_finite(actions[k], f"agents[{k}].action", str(paths[0]))
    names = tuple(a.get("name", f"agent_{k}") for k, a in enumerate(agents))
    return MultiEntitySource(
        files=(*tuple(file_identity(p, FORMAT) for p in paths), file_identity(Path(mapping_path), "mango-mapping")),
        agent_names=names,
        obs=obs,
        obs_names=tuple(tuple(f"{n}/obs_{i}" for i in range(o.shape[1])) for n, o in zip(names, obs, strict=True)),
        actions=actions,
        valid=valid,
        success=np.zeros(int(ends[-1]), dtype=bool),
        episode_ends=ends,
        cameras=(),
        frames=_NoFrames(),
        env_id=mapping.get("env"),
        name=paths[0].stem,
        format=FORMAT,
        where=", ".join(map(str, paths)),
    )

