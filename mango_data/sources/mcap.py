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
import itertools
import json
import os
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import format as fmt
from mango_data.errors import MangoError
from mango_data.sources import FrameReader, MultiEntitySource, check_finite, file_identity

FORMAT = "mcap"
METADATA = "mango"
NS = 1_000_000_000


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
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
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


def _reader(path: Path):
    from mcap.reader import make_reader

    try:
        f = open(path, "rb")  # noqa: SIM115  (closed by the caller, with the reader)
    except OSError as exc:
        raise MangoError(f"{path}: cannot be opened: {exc}") from None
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
                try:
                    yield channel.topic, message.log_time, json.loads(message.data)
                except ValueError:
                    raise MangoError(f"{path}: a message on {channel.topic} at {message.log_time} ns is not "
                                     "valid JSON") from None  # fmt: skip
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
                    return {**record.metadata, "manifest": json.loads(record.metadata["manifest"])}
        except Exception as exc:
            raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {exc}") from None
    return None


def read_mango_mcap(path: Path) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    """(base manifest, arrays, episode ends) of an MCAP that Mango exported."""
    meta = mango_metadata(path)
    if meta is None:
        raise MangoError(f"{path}: was not exported by Mango (no '{METADATA}' metadata); give --mapping MAP.toml")
    try:
        return _read_export(path, meta)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:  # a damaged manifest or message
        raise MangoError(f"{path}: its Mango metadata or messages are malformed ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip


def _read_export(path: Path, meta: dict) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    manifest = meta["manifest"]
    n = int(meta["rows"])
    names = manifest["arrays"]
    image_topics = {f"/agent_{k}/image": f"data/agents/{k}/image" for k, a in enumerate(manifest["agents"])
                    if a.get("camera")}  # fmt: skip
    image_topics.update({f"/images/{c}": f"data/images/{c}" for c in manifest["params"].get("global_cameras", [])})
    rows: dict[str, list] = {t: [] for t in ("/state", "/action", "/episode", *image_topics)}
    for topic, _, payload in _messages(path, list(rows)):
        rows[topic].append(payload)
    if any(len(v) != n for v in rows.values()):
        short = next(t for t, v in rows.items() if len(v) != n)
        raise MangoError(f"{path}: {short} has {len(rows[short])} messages, the export has {n} rows (truncated?)")
    markers = rows["/episode"]
    arrays: dict[str, np.ndarray] = {
        "data/state": np.asarray([m["data"] for m in rows["/state"]], dtype=np.float32),
        "data/action": np.asarray([m["data"] for m in rows["/action"]], dtype=np.float32),
        "data/valid": np.asarray([m["valid"] for m in markers], dtype=bool),
        "data/goal_index": np.asarray([m["goal_index"] for m in markers], dtype=np.int64),
    }
    if "data/success" in names:
        arrays["data/success"] = np.asarray([m["success"] for m in markers], dtype=bool)
    if "data/stage_goal_index" in names:
        arrays["data/stage_goal_index"] = np.asarray([m["stage_goal_index"] for m in markers], dtype=np.int64)
    for topic, name in image_topics.items():
        frames = [np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(m["height"], m["width"], 3)
                  for m in rows[topic]]  # fmt: skip
        arrays[name] = np.stack(frames)
    episode = np.asarray([m["episode"] for m in markers])
    ends = [*(np.flatnonzero(np.diff(episode)) + 1).tolist(), n]
    return manifest, arrays, np.asarray(ends, dtype=np.int64)


@dataclass(frozen=True)
class _NoFrames(FrameReader):
    def read(self, camera: str, episode: int) -> np.ndarray:
        raise AssertionError("a mapped MCAP import has no cameras")


@dataclass(frozen=True)
class Stream:
    topic: str
    field: str


def load_mapping(path: str | Path) -> dict:
    path = Path(path)
    try:
        mapping = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MangoError(f"{path}: no such mapping file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MangoError(f"{path}: not a valid TOML mapping ({exc})") from None
    agents = mapping.get("agents")
    if not isinstance(agents, list) or not agents:
        raise MangoError(f"{path}: the mapping needs [[agents]] with observation and action streams")
    for i, a in enumerate(agents):
        for key in ("observation", "action"):
            streams = a.get(key)
            if not isinstance(streams, list) or not streams or not all(
                    isinstance(s, dict) and isinstance(s.get("topic"), str) and isinstance(s.get("field"), str)
                    for s in streams):  # fmt: skip
                raise MangoError(f"{path}: agents[{i}].{key} must be a list of {{ topic = ..., field = ... }}")
    rate = mapping.get("rate")
    if not isinstance(rate, (int, float)) or rate <= 0:
        raise MangoError(f"{path}: 'rate' (Hz of the common clock) must be a positive number")
    by = (mapping.get("episodes") or {}).get("by", "file")
    if by not in ("file", "topic", "gap"):
        raise MangoError(f"{path}: episodes.by must be 'file', 'topic' or 'gap', got {by!r}")
    if by == "topic" and not isinstance(mapping["episodes"].get("topic"), str):
        raise MangoError(f"{path}: episodes.by = 'topic' needs episodes.topic")
    if by == "gap" and not isinstance(mapping["episodes"].get("gap"), (int, float)):
        raise MangoError(f"{path}: episodes.by = 'gap' needs episodes.gap (seconds)")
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
    return [float(v) for v in values]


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
                    series[s] = (np.asarray([t for t, _ in seen[s.topic]], np.int64), np.asarray(vals, np.float64))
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
            clock = start + np.arange(int((stop - start) * rate // NS) + 1, dtype=np.int64) * round(NS / rate)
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
    names = tuple(str(a.get("name", f"agent_{k}")) for k, a in enumerate(agents))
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
