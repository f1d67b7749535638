"""MCAP: export of Mango datasets (for Foxglove) and import of robot logs.

**Export** writes one channel per stream, JSON-encoded with JSON schemas (``jsonschema``) so Foxglove shows them:
``/state``, ``/action``, ``/goal`` (``{"data": [...]}``), ``/reward`` (``{"reward": x}`` or, multi-entity, one per
agent), ``/episode`` (``{"episode", "step", "row", "valid", "goal_index"[, "success", "stage_goal_index"]}``), per
agent ``/agent_<k>/obs|action|goal`` and ``/agent_<k>/image``, and ``/images/<camera>`` for global cameras, images as
``foxglove.RawImage`` (``rgb8``, base64 data). Row r of the exported rows is logged at ``r / rate`` seconds. The
dataset's manifest (of the exported episodes) is the MCAP metadata record ``mango``, so such a file imports back
without a mapping and gives the same arrays and ``content_sha256``.

**Import** of other logs takes a mapping (TOML, parsed as data): which topic and field make each agent's observation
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

import base64
import binascii
import itertools
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data import format as fmt
from mango_data.codecs import ChunkTooLarge, zstd_header
from mango_data.errors import MangoError
from mango_data.sources import FrameReader, MultiEntitySource, check_finite, file_identity, open_regular

FORMAT = "mcap"
METADATA = "mango"
NS = 1_000_000_000
MAGIC = b"\x89MCAP0\r\n"
CHUNK, FOOTER = 0x06, 0x02
CHUNK_RATIO = 1032  # a chunk may declare at most this many bytes per compressed byte (deflate's ceiling; zstd and
CHUNK_SLACK = 1 << 20  # lz4 on real logs stay far below it), plus this much for tiny chunks
MIN_MESSAGE_BYTES = 31  # a message record's fixed part: opcode, length, channel, sequence, two times
MAX_RATE = 1e6  # Hz: a common clock faster than a microsecond tick is never meant
MAX_UPSAMPLE = 1000  # rows a mapped import may make per message read (a fast clock over slow streams)
MAX_MAPPING_NAME = 256


def _vector_schema(title: str) -> dict:
    return {"title": title, "type": "object", "properties": {"data": {"type": "array", "items": {"type": "number"}}}}


RAW_IMAGE_SCHEMA = {
    "title": "foxglove.RawImage",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "width": {"type": "integer"},
        "height": {"type": "integer"},
        "encoding": {"type": "string"},
        "step": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
EPISODE_SCHEMA = {
    "title": "mango.Episode",
    "type": "object",
    "properties": {k: {"type": t} for k, t in (("episode", "integer"), ("step", "integer"), ("row", "integer"),
                                               ("valid", "boolean"), ("goal_index", "integer"),
                                               ("success", "boolean"))},
}  # fmt: skip
REWARD_SCHEMA = {"title": "mango.Reward", "type": "object",
                 "properties": {"reward": {"type": ["number", "array"], "items": {"type": "number"}}}}  # fmt: skip


def _floats(row: np.ndarray) -> list[float]:
    return [float(x) for x in row]  # float32 → float64 is exact, and back again


def export_mcap(ds, out: str | Path, episodes: list[int] | None = None, rate: float = 10.0,
                force: bool = False) -> dict:  # fmt: skip
    """Write the episodes ``episodes`` (default all) of the Mango dataset ``ds`` to the MCAP file ``out``."""
    from mcap.writer import CompressionType, Writer

    from mango_data.curate import _lineage, select

    out = Path(out)
    if rate <= 0:
        raise MangoError(f"--rate must be > 0, got {rate}")
    if out.exists() and not force:
        raise MangoError(f"{out}: already exists; pass --force to replace it")
    if out.suffix != ".mcap":
        raise MangoError(f"{out}: an MCAP file must end in .mcap")
    manifest = dict(ds.manifest)
    if episodes is None:
        arrays = {name: ds.array(name) for name in ds.array_names if name != fmt.EPISODE_ENDS}
        ends = ds.episode_ends
    else:
        bad = [e for e in episodes if not 0 <= e < ds.num_episodes]
        if bad or not episodes:
            raise MangoError(f"--episodes: {ds.root} has episodes 0..{ds.num_episodes - 1} (got {bad or 'none'})")
        arrays, ends = select(ds, np.asarray(sorted(set(episodes)), dtype=np.int64), seed=0)
        from mango_data.curate import _rebuild

        lineage = _lineage("export", [ds], episodes=sorted(set(episodes)))
        manifest["params"] = {**manifest["params"], "derived_from": lineage}
        _rebuild(arrays, manifest["kind"], manifest["params"], manifest["agents"])
    n = int(ends[-1])
    image_streams = [(f"/agent_{k}/image", f"data/agents/{k}/image") for k, a in enumerate(ds.agents) if a.camera]
    image_streams += [(f"/images/{n[len('data/images/'):]}", n) for n in ds.array_names if n.startswith("data/images/")]
    files.make_dirs(out.parent)
    fd, tmp_name = files.temporary_file(out)  # the umask's permissions, as any new file
    try:
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="mango-data")

            def channel(topic: str, schema: dict) -> int:
                sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
                return w.register_channel(topic, "json", sid)

            vec = {t: channel(t, _vector_schema(f"mango.{t.strip('/').replace('/', '.')}"))
                   for t in ("/state", "/action", "/goal")}  # fmt: skip
            agent_ch = {(k, kind): channel(f"/agent_{k}/{kind}", _vector_schema(f"mango.agent.{kind}"))
                        for k in range(len(ds.agents)) for kind in ("obs", "action", "goal")}  # fmt: skip
            reward_ch, episode_ch = channel("/reward", REWARD_SCHEMA), channel("/episode", EPISODE_SCHEMA)
            image_ch = {topic: channel(topic, RAW_IMAGE_SCHEMA) for topic, _ in image_streams}
            starts = np.concatenate([[0], ends[:-1]])
            episode_of = np.repeat(np.arange(len(ends)), ends - starts)
            extras = [k for k in ("data/success", "data/stage_goal_index") if k in arrays]
            seq = 0
            for r in range(n):
                t = round(r * NS / rate)

                def put(ch: int, payload: dict, t: int = t) -> None:
                    nonlocal seq
                    w.add_message(ch, log_time=t, data=json.dumps(payload).encode(), publish_time=t, sequence=seq)
                    seq += 1

                e = int(episode_of[r])
                marker = {"episode": e, "step": r - int(starts[e]), "row": r, "valid": bool(arrays["data/valid"][r]),
                          "goal_index": int(arrays["data/goal_index"][r])}  # fmt: skip
                if "data/success" in extras:
                    marker["success"] = bool(arrays["data/success"][r])
                if "data/stage_goal_index" in extras:
                    marker["stage_goal_index"] = [int(x) for x in arrays["data/stage_goal_index"][r]]
                put(episode_ch, marker)
                put(vec["/state"], {"data": _floats(arrays["data/state"][r])})
                put(vec["/action"], {"data": _floats(arrays["data/action"][r])})
                put(vec["/goal"], {"data": _floats(arrays["data/goal"][r])})
                rew = arrays["data/reward"][r]
                put(reward_ch, {"reward": _floats(rew) if np.ndim(rew) else float(rew)})
                for k in range(len(ds.agents)):
                    for kind in ("obs", "action", "goal"):
                        put(agent_ch[(k, kind)], {"data": _floats(arrays[f"data/agents/{k}/{kind}"][r])})
                for topic, name in image_streams:
                    img = arrays[name][r]
                    put(image_ch[topic], {"timestamp": {"sec": t // NS, "nsec": t % NS}, "frame_id": topic,
                                          "width": int(img.shape[1]), "height": int(img.shape[0]), "encoding": "rgb8",
                                          "step": int(img.shape[1] * 3),
                                          "data": base64.b64encode(img.tobytes()).decode()})  # fmt: skip
            exported = {k: manifest[k] for k in ("name", "kind", "params", "agents", "dataset", "recipe", "source")}
            exported["arrays"] = list(manifest["arrays"])
            exported["content_sha256"] = ds.content_sha256 if episodes is None else None
            w.add_metadata(METADATA, {"manifest": json.dumps(exported), "rate": repr(float(rate)),
                                      "rows": str(n), "episodes": str(len(ends))})  # fmt: skip
            w.finish()
        os.replace(tmp_name, out)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return {"path": str(out), "rows": n, "episodes": len(ends), "messages": seq}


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


def _reader(path: Path):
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


def _messages(path: Path, topics: list[str] | None = None):
    """(topic, log_time, decoded JSON) of every message, in log-time order; corrupt data → MangoError."""
    f, reader = _reader(path)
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


def mango_metadata(path: Path) -> dict | None:
    """The manifest a Mango export embedded, or None for another MCAP."""
    f, reader = _reader(path)
    with f:
        try:
            for record in reader.iter_metadata():
                if record.name == METADATA:
                    text = record.metadata.get("manifest")
                    if not isinstance(text, str):
                        raise MangoError(f"{path}: its '{METADATA}' metadata holds no manifest")
                    return {**record.metadata,
                            "manifest": files.parse_json(text, f"{path}: the embedded Mango manifest")}  # fmt: skip
        except MangoError:
            raise
        except Exception as exc:
            raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {exc}") from None
    return None


def read_mango_mcap(path: Path) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    """(base manifest, arrays, episode ends) of an MCAP that Mango exported, checked as ``validate`` would check the
    dataset they make (structure, columns, episode flags, goal rows, finite float32 values, reward spec), so that a
    tampered export is refused before anything is written."""
    meta = mango_metadata(path)
    if meta is None:
        raise MangoError(f"{path}: was not exported by Mango (no '{METADATA}' metadata); give --mapping MAP.toml")
    try:
        manifest, arrays, ends = _read_export(path, meta)
        _check_export(path, manifest, arrays, ends)
        return manifest, arrays, ends
    except MangoError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, binascii.Error) as exc:  # damaged input
        raise MangoError(f"{path}: its Mango metadata or messages are malformed ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip


def _message_counts(path: Path) -> dict[str, int] | None:
    """Messages per topic from the summary's statistics, without reading a message (None without a summary)."""
    f, reader = _reader(path)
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


def _read_export(path: Path, meta: dict) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    manifest = meta["manifest"]
    if not isinstance(manifest, dict) or not isinstance(manifest.get("agents"), list) or not isinstance(
            manifest.get("params"), dict) or not isinstance(manifest.get("arrays"), list):  # fmt: skip
        raise MangoError(f"{path}: the embedded Mango manifest lacks agents, params or arrays")
    rows_text = meta.get("rows")
    if not isinstance(rows_text, str) or not rows_text.isdigit() or len(rows_text) > 15:
        raise MangoError(f"{path}: the export's 'rows' is {rows_text!r}, not a count")
    n = numbers.count(int(rows_text), f"{path}: the export's 'rows'")
    size = os.stat(path).st_size
    if n * MIN_MESSAGE_BYTES * 3 > size * CHUNK_RATIO:
        raise MangoError(f"{path}: declares {n:,} rows, more than its {size:,} bytes can hold")
    names = manifest["arrays"]
    cameras = manifest["params"].get("global_cameras", [])
    if not isinstance(cameras, list):
        raise MangoError(f"{path}: the embedded manifest's params.global_cameras is not a list")
    for c in cameras:  # they name arrays, so directories
        files.component(c, "camera name", f"{path}: the embedded manifest's params.global_cameras")
    image_topics = {f"/agent_{k}/image": f"data/agents/{k}/image" for k, a in enumerate(manifest["agents"])
                    if isinstance(a, dict) and a.get("camera")}  # fmt: skip
    image_topics.update({f"/images/{c}": f"data/images/{c}" for c in cameras})
    rows: dict[str, list] = {t: [] for t in ("/state", "/action", "/episode", *image_topics)}
    counts = _message_counts(path)
    if counts is not None:  # the summary's counts, checked before a message is read
        short = next((t for t in rows if counts.get(t, 0) != n), None)
        if short is not None:
            raise MangoError(f"{path}: {short} has {counts.get(short, 0)} messages, the export has {n} rows "
                             "(truncated?)")  # fmt: skip
    for topic, _, payload in _messages(path, list(rows)):
        if len(rows[topic]) >= n:
            raise MangoError(f"{path}: {topic} has more messages than the export's {n} rows")
        rows[topic].append(payload)
    if any(len(v) != n for v in rows.values()):
        short = next(t for t, v in rows.items() if len(v) != n)
        raise MangoError(f"{path}: {short} has {len(rows[short])} messages, the export has {n} rows (truncated?)")
    markers = rows["/episode"]
    vectors = {}
    for key in ("/state", "/action"):
        try:
            x = np.asarray([m["data"] for m in rows[key]], dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            x = None
        if x is None or x.ndim != 2:
            raise MangoError(f"{path}: {key} messages do not all hold a list of numbers of one length")
        check_finite(x, key, str(path))  # float64 first: beyond float32's range is refused, not written as inf
        vectors[key] = x
    state, action = vectors["/state"], vectors["/action"]
    arrays: dict[str, np.ndarray] = {
        "data/state": state.astype(np.float32),
        "data/action": action.astype(np.float32),
        "data/valid": _flags([m["valid"] for m in markers], "valid", path),
        "data/goal_index": _integers([m["goal_index"] for m in markers], "goal_index", path),
    }
    if "data/success" in names:
        arrays["data/success"] = _flags([m["success"] for m in markers], "success", path)
    if "data/stage_goal_index" in names:
        arrays["data/stage_goal_index"] = _integers([m["stage_goal_index"] for m in markers], "stage_goal_index",
                                                    path)  # fmt: skip
    for topic, name in image_topics.items():
        frames = [np.frombuffer(base64.b64decode(m["data"], validate=True), np.uint8).reshape(m["height"],
                                                                                             m["width"], 3)
                  for m in rows[topic]]  # fmt: skip
        if len({f.shape for f in frames}) != 1:
            raise MangoError(f"{path}: {topic} frames change size")
        arrays[name] = np.stack(frames)
    episode = _integers([m["episode"] for m in markers], "episode", path)
    if episode.ndim != 1 or np.any(np.diff(episode) < 0):
        raise MangoError(f"{path}: /episode numbers go backwards")
    ends = [*(np.flatnonzero(np.diff(episode)) + 1).tolist(), n]
    return manifest, arrays, np.asarray(ends, dtype=np.int64)


def _flags(values: list, key: str, path: Path) -> np.ndarray:
    if not all(isinstance(v, bool) for v in values):
        raise MangoError(f"{path}: /episode '{key}' is not true/false in every message")
    return np.asarray(values, dtype=bool)


def _integers(values: list, key: str, path: Path) -> np.ndarray:
    flat = [v for x in values for v in (x if isinstance(x, list) else [x])]
    if not all(isinstance(v, int) and not isinstance(v, bool) and -(2**62) < v < 2**62 for v in flat):
        raise MangoError(f"{path}: /episode '{key}' is not an integer in every message")
    return np.asarray(values, dtype=np.int64)


def _check_export(path: Path, manifest: dict, arrays: dict[str, np.ndarray], ends: np.ndarray) -> None:
    """What ``validate`` would refuse in the dataset these arrays make, refused now, before anything is written."""
    from mango_data.curate import _rebuild
    from mango_data.relabel import RewardSpec

    where = f"{path}: the embedded Mango manifest"
    kind, agents, params = manifest.get("kind"), manifest["agents"], manifest["params"]
    if kind not in ("joint-control", "multi-entity"):
        raise MangoError(f"{where}: kind {kind!r} is not 'joint-control' or 'multi-entity'")
    n, d, a = len(arrays["data/state"]), arrays["data/state"].shape[1], arrays["data/action"].shape[1]
    if not agents:
        raise MangoError(f"{where}: has no agents")
    for k, agent in enumerate(agents):
        if not isinstance(agent, dict) or not isinstance(agent.get("name"), str):
            raise MangoError(f"{where}: agents[{k}] is not an agent with a name")
        for key, width in (("obs_columns", d), ("action_columns", a)):
            cols = agent.get(key)
            if not isinstance(cols, list) or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < width
                                                     for c in cols):  # fmt: skip
                raise MangoError(f"{where}: agents[{k}].{key} are not columns of the {width}-wide data")
        for key in ("joints", "obs_names"):
            if not isinstance(agent.get(key), list):
                raise MangoError(f"{where}: agents[{k}].{key} is not a list")
    expected = fmt.expected_array_names(manifest)
    if list(manifest["arrays"]) != expected:
        raise MangoError(f"{where}: arrays {list(manifest['arrays'])} differ from the format's {expected}")
    for key in ("dataset", "recipe", "name"):
        value = manifest.get(key)
        if key == "dataset" and value is not None and not (isinstance(value, dict) and all(
                isinstance(v, str | None) for v in value.values())):  # fmt: skip
            raise MangoError(f"{where}: dataset is not an object of names")
        if key != "dataset" and value is not None and not isinstance(value, str):
            raise MangoError(f"{where}: {key} is not a name")
    if not isinstance(manifest.get("source", []), list):
        raise MangoError(f"{where}: source is not a list")
    valid = np.ones(n, dtype=bool)
    valid[ends - 1] = False
    if not np.array_equal(arrays["data/valid"], valid):
        raise MangoError(f"{path}: /episode 'valid' is not false exactly on each episode's last row")
    gi = arrays["data/goal_index"]
    if gi.shape != (n,) or gi.min() < 0 or gi.max() >= n:
        raise MangoError(f"{path}: /episode 'goal_index' leaves rows 0..{n - 1}")
    stages = arrays.get("data/stage_goal_index")
    if stages is not None:
        starts = np.repeat(np.concatenate([[0], ends[:-1]]), np.diff(ends, prepend=0))
        last = np.repeat(ends - 1, np.diff(ends, prepend=0))
        if (stages.ndim != 2 or len(stages) != n or not ((stages >= starts[:, None]) & (stages <= last[:, None])).all()
                or np.any(np.diff(stages, axis=1) < 0)):  # fmt: skip
            raise MangoError(f"{path}: /episode 'stage_goal_index' leaves its episode or goes backwards")
    reward = params.get("reward")
    if not isinstance(reward, dict) or not isinstance(reward.get("columns", []), list):
        raise MangoError(f"{where}: params.reward is not a reward spec")
    try:
        spec = RewardSpec(**{**reward, "columns": tuple(reward.get("columns", []))})
    except MangoError as exc:
        raise MangoError(f"{where}: params.reward: {exc}") from None
    if any(c >= d for c in spec.columns):
        raise MangoError(f"{where}: params.reward.columns go past data/state's {d}")
    if kind == "multi-entity":
        obs = [c for agent in agents for c in agent["obs_columns"]]
        act = [c for agent in agents for c in agent["action_columns"]]
        if obs != list(range(d)) or act != list(range(a)):
            raise MangoError(f"{where}: the agents' columns do not tile data/state ({d}) and data/action ({a})")
    else:
        from mango_data.factorization import load_factorization

        try:
            fact = load_factorization(params.get("factorization"), params.get("neighbour_depth", 0))
            layout = fact.layout_for_width(d, where)
        except MangoError as exc:
            raise MangoError(f"{where}: params: {str(exc).removeprefix(where + ': ')}") from None
        if [x.to_json() for x in fact.agent_columns(layout)] != agents:
            raise MangoError(f"{where}: agents differ from factorization {fact.name!r}")
    _rebuild(dict(arrays), kind, params, agents)  # what the import will compute must compute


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
        for topic, t, payload in _messages(path, topics):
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
