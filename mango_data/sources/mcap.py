"""MCAP: reading robot logs (and the container checks every MCAP read passes).

Every file is first walked record by record (``scan_records``) so that no read or decompression is larger than the
input allows. An MCAP that Mango exported is read back by ``mango_data.sources.mango_mcap``.

An import of other logs takes a mapping (TOML, parsed as data; every key checked, an unknown one refused, by
``mango_data.sources.mcap_mapping``; the reference is docs/curation.md): which topic and field make each agent's
observation and action, which image topic is an agent's camera (``camera``) or a global one (``[[cameras]]``), the
resampling rate (every stream, cameras too, held at its latest message on a common clock of ``rate`` Hz, from the
moment every stream has spoken to the moment the first one stops) and the episode boundaries (``by = "file"``: one
file per episode; ``"topic"``: a message on ``topic`` starts an episode; ``"gap"``: a silence of ``gap`` seconds on
every topic ends one). Messages are decoded by their channel's encoding, JSON, ROS 2 CDR or protobuf
(``mango_data.sources.mcap_decode``, which also reads the dotted field paths and the images); times are the
messages' MCAP log times.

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
camera = { name = "left_wrist", topic = "/left/wrist/image_raw" }
[[cameras]]
name = "overhead"
topic = "/overhead/image/compressed"
```

Memory: the file is streamed a chunk at a time, in the file's order (then sorted by log time, stably), and only
the numbers of every mapped field are kept (one decoded message at a time); camera frames are not: only their log
times and sizes are, and each episode's frames are read again from the file when the conversion writes them
(``McapFrames``, through the file's index).
"""

from __future__ import annotations

import inspect
import itertools
import os
import struct
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.format.codecs import ChunkTooLarge, zstd_header
from mango_data.images import check_fit, fit_frame
from mango_data.sources.base import Camera, FrameReader, MultiEntitySource, check_finite, file_identity, open_regular
from mango_data.sources.mcap_decode import (
    MAX_IMAGE_MESSAGE_BYTES,
    MAX_MESSAGE_BYTES,
    Decoders,
    field_values,
    frame_pixels,
    frame_size,
    image_kind,
)
from mango_data.sources.mcap_mapping import MappedCamera, load_mapping, mapped_cameras

FORMAT = "mcap"
NS = 1_000_000_000
MAGIC = b"\x89MCAP0\r\n"
CHUNK, FOOTER = 0x06, 0x02
MIN_MESSAGE_BYTES = 31  # a message record's fixed part: opcode, length, channel, sequence, two times
MAX_UPSAMPLE = 1000  # rows a mapped import may make per message read (a fast clock over slow streams)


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
            # zstd and lz4 on real logs stay far below deflate's ratio
            ok = uncompressed == compressed if compression == "" else sizes.fits(uncompressed, compressed)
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
        raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {one_line(exc)}") from None
    try:
        return f, make_reader(f, validate_crcs=True)
    except Exception as exc:
        f.close()
        raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {one_line(exc)}") from None


def records(path: Path, topics: list[str] | None = None, between: tuple[int, int] | None = None,
            in_time_order: bool = True):  # fmt: skip
    """(schema, channel, message) of every message on ``topics`` (logged ``between`` lo and hi ns, inclusive), in
    log-time order (ties in the file's order), or in the file's order, streamed a chunk at a time (the mcap library
    holds a file's messages in memory to order them without an index, or to give an indexed file's in file order);
    a damaged file → MangoError."""
    f, reader = open_reader(path)
    with f:
        try:
            if not in_time_order:
                from mcap.reader import NonSeekingReader

                f.seek(0)
                reader = NonSeekingReader(f, validate_crcs=True)
            bounds = {}
            if between is not None:  # mcap >= 1.6 names inclusive bounds; before, an exclusive end_time
                new = "ending_at" in inspect.signature(reader.iter_messages).parameters
                lo, hi = between
                bounds = {"starting_at": lo, "ending_at": hi} if new else {"start_time": lo, "end_time": hi + 1}
            yield from reader.iter_messages(topics=topics, log_time_order=in_time_order, **bounds)
        except MangoError:
            raise
        except Exception as exc:  # mcap's own errors: truncated records, bad CRCs, bad magic
            raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): "
                             f"{type(exc).__name__}: {one_line(exc)}") from None  # fmt: skip


def messages(path: Path, topics: list[str] | None = None, images: Collection[str] = (),
             undecoded: Collection[str] = (), in_time_order: bool = True):  # fmt: skip
    """(topic, log_time, decoded message, schema name) of every message on ``topics`` (in order as ``records``),
    decoded by its channel's encoding (``mcap_decode``; ``images``: camera topics, allowed larger messages;
    ``undecoded``: topics whose times alone are wanted, given as None); undecodable or corrupt data → MangoError."""
    decoders = Decoders(path)
    for schema, channel, message in records(path, topics, in_time_order=in_time_order):
        topic = channel.topic
        payload = None
        if topic not in undecoded:
            limit = MAX_IMAGE_MESSAGE_BYTES if topic in images else MAX_MESSAGE_BYTES
            payload = decoders.decode(schema, channel, message, limit)
        yield topic, message.log_time, payload, schema.name if schema is not None else ""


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
class Stream:
    topic: str
    field: str  # "": a camera topic's frames (their log times)




def _resample(times: np.ndarray, values: np.ndarray, clock: np.ndarray) -> np.ndarray:
    """Each clock tick's latest value at or before it (zero-order hold; of equal times, the last)."""
    idx = np.searchsorted(times, clock, side="right") - 1
    assert (idx >= 0).all()
    return values[idx]


@dataclass(frozen=True)
class McapFrames(FrameReader):
    """A mapped import's camera frames, read again from the log an episode at a time (decoded, checked as when the
    log was first read): per episode, its file and each camera's log time at each row."""

    topics: dict[str, str]  # camera -> topic
    episodes: tuple[tuple[Path, dict[str, np.ndarray]], ...]

    def read(self, camera: str, episode: int) -> np.ndarray:
        return self._held(camera, episode, None)

    def read_fitted(self, camera: str, episode: int, size: int, fit: str) -> np.ndarray:
        check_fit(fit, "image fit")
        return self._held(camera, episode, (size, fit))

    def _held(self, camera: str, episode: int, fitted: tuple[int, str] | None) -> np.ndarray:
        """The episode's frames, each distinct frame decoded once (and fitted to ``fitted``'s size as it is
        decoded, so only one is held at the log's resolution), then held on every tick that shows it."""
        path, ticks = self.episodes[episode]
        times, topic = ticks[camera], self.topics[camera]
        wanted = np.unique(times)
        keep, frames, shapes = set(wanted.tolist()), {}, set()
        decoders = Decoders(path)
        for schema, channel, message in records(path, [topic], (int(wanted[0]), int(wanted[-1]))):
            if message.log_time in keep:  # of equal times the file's last, as the clock's hold took
                where = f"{path}: the message on {topic} at log time {message.log_time} ns"
                payload = decoders.decode(schema, channel, message, MAX_IMAGE_MESSAGE_BYTES)
                frame = frame_pixels(payload, image_kind(schema.name if schema else "", where), where)
                shapes.add(frame.shape)
                frames[message.log_time] = frame if fitted is None else fit_frame(frame, *fitted)
        missing = keep - set(frames)
        if missing or len(shapes) != 1:
            raise MangoError(f"{path}: {topic} changed since it was read (a frame at log time "
                             f"{min(missing) if missing else wanted[0]} ns is gone or resized)")  # fmt: skip
        first = next(iter(frames.values()))  # each distinct frame is decoded once, then held on every tick
        sizes.check_memory(len(times) * first.nbytes, str(path), f"{topic}: {len(times):,} ticks of {first.shape} "
                           "frames")  # fmt: skip
        return np.stack([frames[t] for t in wanted.tolist()])[np.searchsorted(wanted, times)]


def _scan(path: Path, by_topic: dict[str, list[Stream]], cameras: dict[str, MappedCamera], marker: str | None):
    """One file's streams: (log times, values) of every numeric stream, (log times, log times) of every camera
    topic, each camera topic's frame size, and the log times of the marker topic."""
    topics = sorted({*by_topic, *cameras, *([marker] if marker else [])})
    times: dict[str, list[int]] = {t: [] for t in topics}
    values: dict[Stream, list[list[float]]] = {s: [] for group in by_topic.values() for s in group}
    kinds: dict[str, str] = {}
    sizes: dict[str, tuple[int, int]] = {}
    undecoded = {marker} - set(by_topic) - set(cameras)
    for topic, t, payload, schema in messages(path, topics, cameras, undecoded, in_time_order=False):
        where = f"{path}: the message on {topic} at log time {t} ns"
        times[topic].append(t)
        for s in by_topic.get(topic, ()):
            v = field_values(payload, s.field, where)
            if values[s] and len(v) != len(values[s][0]):
                raise MangoError(f"{where}: field {s.field!r} changes length between messages ({len(values[s][0])} "
                                 f"then {len(v)})")  # fmt: skip
            values[s].append(v)
        if topic in cameras:
            kind = kinds.setdefault(topic, image_kind(schema, where))
            size = frame_size(payload, kind, where)
            if sizes.setdefault(topic, size) != size:
                raise MangoError(f"{where}: its frame is {size[1]}x{size[0]}, the topic's first {sizes[topic][1]}x"
                                 f"{sizes[topic][0]}; a camera's frames keep one size")  # fmt: skip
    missing = [t for t in topics if not times[t]]
    if missing:
        return missing[0], None, None, None
    order = {t: np.argsort(np.asarray(v, np.int64), kind="stable") for t, v in times.items()}  # read in file order
    ts = {t: np.asarray(v, np.int64)[order[t]] for t, v in times.items()}
    series: dict[Stream, tuple[np.ndarray, np.ndarray]] = {}
    for s, vals in values.items():
        array = np.asarray(vals)
        check_dtype(array.dtype, f"{s.topic} {s.field}", str(path))
        array = array.astype(np.float64, copy=False)
        check_finite(array, f"{s.topic} {s.field}", str(path))  # row: the message's index in the file
        series[s] = (ts[s.topic], array[order[s.topic]])
    for topic in cameras:  # a row's frame is named by its message's log time
        series[Stream(topic, "")] = (ts[topic], ts[topic])
    return None, series, sizes, (ts[marker] if marker else None)


def read_mapped_mcap(paths: list[Path], mapping_path: str | Path) -> MultiEntitySource:
    """Robot logs → a multi-entity source on the mapping's common clock (cameras: their frames, held likewise)."""
    mapping = load_mapping(mapping_path)
    rate = float(mapping["rate"])
    by = (mapping.get("episodes") or {}).get("by", "file")
    agents = mapping["agents"]
    cams = mapped_cameras(mapping)
    by_topic: dict[str, list[Stream]] = {}
    for a in agents:
        for s in (*a["observation"], *a["action"]):
            if Stream(s["topic"], s["field"]) not in by_topic.setdefault(s["topic"], []):
                by_topic[s["topic"]].append(Stream(s["topic"], s["field"]))
    cam_topics = {c.topic: c for c in cams}
    marker = mapping["episodes"]["topic"] if by == "topic" else None
    if by != "file" and len(paths) > 1:
        raise MangoError(f"{mapping_path}: episodes.by = {by!r} reads one MCAP file; give one, or by = 'file'")
    obs_parts: list[list[np.ndarray]] = [[] for _ in agents]
    act_parts: list[list[np.ndarray]] = [[] for _ in agents]
    lengths: list[int] = []
    frames: list[tuple[Path, dict[str, np.ndarray]]] = []
    frame_sizes: dict[str, tuple[int, int]] = {}
    for path in paths:
        missing, series, sizes, marks = _scan(path, by_topic, cam_topics, marker)
        if missing is not None:
            raise MangoError(f"{path}: topic {missing} named in {mapping_path} has no messages in the file")
        for c in cams:
            if frame_sizes.setdefault(c.name, sizes[c.topic]) != sizes[c.topic]:
                raise MangoError(f"{path}: camera {c.name} ({c.topic}) frames are {sizes[c.topic][1]}x"
                                 f"{sizes[c.topic][0]}, in {paths[0]} {frame_sizes[c.name][1]}x"
                                 f"{frame_sizes[c.name][0]}; a camera's frames keep one size")  # fmt: skip
        if by == "gap":
            every = np.unique(np.concatenate([ts for ts, _ in series.values()]))
            gap = float(mapping["episodes"]["gap"]) * NS
            marks = np.concatenate([every[:1], every[1:][np.diff(every) > gap]])
        elif by == "file":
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
            frames.append((path, {c.name: _resample(*cut[Stream(c.topic, "")], clock) for c in cams}))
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
        cameras=tuple(Camera(c.name, c.agent, *frame_sizes[c.name]) for c in cams),
        frames=McapFrames({c.name: c.topic for c in cams}, tuple(frames)),
        env_id=mapping.get("env"),
        name=paths[0].stem,
        format=FORMAT,
        where=", ".join(map(str, paths)),
    )
