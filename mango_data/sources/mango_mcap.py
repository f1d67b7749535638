"""Reading back an MCAP file that Mango exported (``mango_data.curation.export``): its embedded manifest and its
messages become the arrays of the dataset it was exported from, checked as ``validate`` would check the dataset they
make, so a tampered export is refused before anything is written. Writing them is the conversion layer's job
(``mango_data.convert``), through ``mango_data.format.writer``."""

from __future__ import annotations

import binascii
import os
from pathlib import Path

import numpy as np

from mango_data import files, numbers, sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.factorization import factorization_from_params
from mango_data.format import spec as fmt
from mango_data.format.derived import rebuild_derived
from mango_data.relabel import RewardSpec
from mango_data.sources.base import check_finite
from mango_data.sources.mcap import MIN_MESSAGE_BYTES, message_counts, messages, open_reader
from mango_data.sources.mcap_decode import frame_pixels, image_kind

METADATA = "mango"  # the MCAP metadata record holding the exported manifest


def mango_metadata(path: Path) -> dict | None:
    """The manifest a Mango export embedded, or None for another MCAP."""
    f, reader = open_reader(path)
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
            raise MangoError(f"{path}: not a readable MCAP file (truncated or corrupt?): {one_line(exc)}") from None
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
    if not sizes.fits(n * MIN_MESSAGE_BYTES * 3, size, slack=0):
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
    counts = message_counts(path)
    if counts is not None:  # the summary's counts, checked before a message is read
        short = next((t for t in rows if counts.get(t, 0) != n), None)
        if short is not None:
            raise MangoError(f"{path}: {short} has {counts.get(short, 0)} messages, the export has {n} rows "
                             "(truncated?)")  # fmt: skip
    for topic, t, payload, schema in messages(path, list(rows), images=image_topics):
        if len(rows[topic]) >= n:
            raise MangoError(f"{path}: {topic} has more messages than the export's {n} rows")
        if topic in image_topics:  # foxglove.RawImage rgb8 (protobuf; earlier exports: JSON, base64)
            where = f"{path}: the message on {topic} at log time {t} ns"
            if image_kind(schema, where) != "raw" or _field(payload, "encoding") != "rgb8":
                raise MangoError(f"{where} is not an rgb8 foxglove.RawImage")
            payload = frame_pixels(payload, "raw", where)
        rows[topic].append(payload)
    if any(len(v) != n for v in rows.values()):
        short = next(t for t, v in rows.items() if len(v) != n)
        raise MangoError(f"{path}: {short} has {len(rows[short])} messages, the export has {n} rows (truncated?)")
    markers = rows["/episode"]
    vectors = {}
    for key in ("/state", "/action"):
        try:
            x = np.asarray([m["data"] for m in rows[key]])  # its own dtype first: strings are not numbers
        except (ValueError, TypeError, OverflowError):
            x = None
        if x is None or x.ndim != 2:
            raise MangoError(f"{path}: {key} messages do not all hold a list of numbers of one length")
        check_dtype(x.dtype, key, str(path))
        x = x.astype(np.float64)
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
        frames = rows[topic]
        if len({f.shape for f in frames}) != 1:
            raise MangoError(f"{path}: {topic} frames change size")
        arrays[name] = np.stack(frames)
    episode = _integers([m["episode"] for m in markers], "episode", path)
    if episode.ndim != 1 or np.any(np.diff(episode) < 0):
        raise MangoError(f"{path}: /episode numbers go backwards")
    ends = [*(np.flatnonzero(np.diff(episode)) + 1).tolist(), n]
    return manifest, arrays, np.asarray(ends, dtype=np.int64)


def _field(payload: object, name: str) -> object:
    return payload.get(name) if isinstance(payload, dict) else getattr(payload, name, None)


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
        raise MangoError(f"{where}: params.reward: {one_line(exc)}") from None
    if any(c >= d for c in spec.columns):
        raise MangoError(f"{where}: params.reward.columns go past data/state's {d}")
    if kind == "multi-entity":
        obs = [c for agent in agents for c in agent["obs_columns"]]
        act = [c for agent in agents for c in agent["action_columns"]]
        if obs != list(range(d)) or act != list(range(a)):
            raise MangoError(f"{where}: the agents' columns do not tile data/state ({d}) and data/action ({a})")
    else:
        try:
            fact = factorization_from_params(params, where)
            layout = fact.layout_for_width(d, where)
        except MangoError as exc:
            raise MangoError(f"{where}: params: {str(exc).removeprefix(where + ': ')}") from None
        if [x.to_json() for x in fact.agent_columns(layout)] != agents:
            raise MangoError(f"{where}: agents differ from factorization {fact.name!r}")
    rebuild_derived(dict(arrays), kind, params, agents)  # what the import will compute must compute
