"""LeRobotDataset v3 directories (``codebase_version`` "v3.0"), read with pyarrow and PyAV (the ``lerobot`` extra),
never with LeRobot itself. The layout, as LeRobot's ``datasets/utils.py`` and ``lerobot-dataset-v3.mdx`` define it:
``meta/info.json`` (``codebase_version``, ``fps``, ``features`` ``{key: {dtype, shape, names}}``, the path templates
``data_path``/``video_path``, ``chunks_size``, ``total_episodes``, ``total_frames``); ``meta/episodes/chunk-XXX/
file-XXX.parquet`` (a row per episode: ``length``, ``dataset_from_index``/``dataset_to_index``, the data file, per
video key its file and ``from_timestamp``/``to_timestamp``, per-episode stats); ``data/chunk-XXX/file-XXX.parquet``
(a row per frame, many episodes a file: the non-video features and ``timestamp``, ``frame_index``, ``episode_index``,
``index``, ``task_index``); ``videos/<key>/chunk-XXX/file-XXX.mp4`` (a camera's frames, episodes one after another,
frame i of an episode at ``from_timestamp + i / fps``); ``meta/stats.json`` and ``meta/tasks.parquet``.

Every file is opened as a regular file inside the directory (a path template or a link leading out is refused),
parquet footers are checked against what info.json declares before a column is read (``lerobot_parquet``), NaN and
inf are refused, shapes must agree with info.json, and a truncated parquet or mp4 file is one line naming it.
``load_lerobot`` reads a dataset LeRobot made as one robot; ``mango_lerobot`` reads back Mango's own exports. See
docs/lerobot.md.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import string
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from mango_data import files
from mango_data.errors import MangoError, one_line
from mango_data.sources.base import Camera, MultiEntitySource, SourceFile, open_regular
from mango_data.sources.lerobot_parquet import column_values, read_parquet
from mango_data.sources.lerobot_video import LeRobotFrames

FORMAT = "lerobot-v3"
CODEBASE_VERSION = "v3.0"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = f"{EPISODES_DIR}/{CHUNK_FILE}.parquet"
DATA_PATH = f"data/{CHUNK_FILE}.parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
CHUNKS_SIZE = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: files per chunk directory
IMAGES = "observation.images."
MANGO_META = "meta/mango.json"  # a Mango export's own metadata (its mark, its manifest)
MARK = "mango"  # the mark's name; earlier exports kept it as info.json's top-level key (LeRobot 0.6+ warns)
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}  # fmt: skip
DTYPES = {"float32": np.float32, "float64": np.float64, "int64": np.int64, "int32": np.int32, "int16": np.int16,
          "int8": np.int8, "uint8": np.uint8, "bool": np.bool_}  # fmt: skip
INFO_BYTES = 64 << 20
MAX_FEATURES = 4096
MAX_VALUES = 1 << 20  # values per frame of one non-video feature
MAX_SIDE = 8192  # video frames' height and width
MAX_FILES = 1_000_000
EPISODE_COLUMNS = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                   "data/file_index")  # fmt: skip
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
TEMPLATE_FIELDS = {"data_path": {"chunk_index", "file_index"}, "video_path": {"chunk_index", "file_index", "video_key"}}
SPEC = re.compile(r"^0?\d{0,2}d?$")


def is_lerobot_dir(path: str | os.PathLike) -> bool:
    """A directory holding ``meta/info.json`` or ``meta/episodes/``: what ``convert`` reads as a LeRobot dataset (so
    one that lost its info.json is told so)."""
    p = Path(path)
    return p.is_dir() and (files.exists(p / INFO) or (p / EPISODES_DIR).is_dir())


def feature_name(key: object, where: str) -> str:
    """A feature key usable as a file-name component (LeRobot refuses '/' in keys; video keys name directories)."""
    if not isinstance(key, str) or len(key) > 256:
        raise MangoError(f"{where}: feature {key!r} is not a name")
    return files.component(key, "feature key", where)


def member(root: Path, rel: str, what: str) -> Path:
    """The resolved regular file ``root/rel``: ``rel`` relative without ``..``, and no link leading out of ``root``
    (already resolved)."""
    p = PurePosixPath(rel)
    if not rel or p.is_absolute() or ".." in p.parts or "\\" in rel or "\0" in rel:
        raise MangoError(f"{root}: {what} path {rel!r} leaves the dataset directory; refusing to read it")
    resolved = files.regular_file(root / rel, what)
    if not resolved.is_relative_to(root):
        raise MangoError(f"{root / rel}: leads out of the dataset directory (to {resolved}); refusing to read it")
    return resolved


def _template(info: dict, key: str, where: str) -> str:
    """A path template of info.json: only the fields LeRobot fills, formatted as integers (``{file_index:03d}``),
    so formatting cannot reach attributes or build a path outside the directory."""
    t = info.get(key)
    if not isinstance(t, str) or len(t) > 1024:
        raise MangoError(f"{where}: '{key}' is {t!r}, not a path template")
    try:
        parts = list(string.Formatter().parse(t))
    except ValueError as exc:
        raise MangoError(f"{where}: '{key}' {t!r} is not a path template ({one_line(exc)})") from None
    for _, field, spec, conversion in parts:
        if field is None:
            continue
        if field not in TEMPLATE_FIELDS[key] or conversion or not SPEC.match(spec or ""):
            raise MangoError(f"{where}: '{key}' {t!r} has field {{{field}}}; LeRobot's templates use only "
                             f"{', '.join(sorted(TEMPLATE_FIELDS[key]))}")  # fmt: skip
    if ".." in PurePosixPath(t).parts or t.startswith("/"):
        raise MangoError(f"{where}: '{key}' {t!r} leaves the dataset directory; refusing to read it")
    return t


def _count(value: object, what: str, where: str, lo: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value < 1 << 40:
        raise MangoError(f"{where}: {what} is {value!r}, not a count")
    return value


def video_shape(key: str, ft: dict, where: str) -> tuple[int, int]:
    """(height, width) of a video feature: shape (H, W, 3), or (3, H, W) where its names start with channels."""
    shape, names = ft["shape"], ft.get("names")
    channels_first = isinstance(names, list) and bool(names) and names[0] in ("channel", "channels")
    h, w, c = (shape[1], shape[2], shape[0]) if channels_first else shape
    if c != 3 or not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE):
        raise MangoError(f"{where}: video feature {key!r} has shape {shape}; expected (height, width, 3) RGB frames "
                         f"of at most {MAX_SIDE} pixels a side")  # fmt: skip
    return h, w


def check_info(info: object, where: str) -> dict:
    """info.json with the fields a reader relies on checked (a v2.x dataset is told to convert)."""
    if not isinstance(info, dict):
        raise MangoError(f"{where}: not a LeRobot info.json (not an object)")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        hint = (" (v2.x: convert it with LeRobot's convert_dataset_v21_to_v30 first)"
                if isinstance(version, str) and version.startswith("v2") else "")  # fmt: skip
        raise MangoError(f"{where}: codebase_version is {version!r}; Mango reads LeRobot {CODEBASE_VERSION} "
                         f"datasets{hint}")  # fmt: skip
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps <= 100_000:
        raise MangoError(f"{where}: fps is {fps!r}, not a frame rate")
    for key in ("total_episodes", "total_frames"):
        _count(info.get(key), key, where, lo=1)
    _count(info.get("chunks_size"), "chunks_size", where, lo=1)
    features = info.get("features")
    if not isinstance(features, dict) or not 0 < len(features) <= MAX_FEATURES:
        raise MangoError(f"{where}: features is not an object of at most {MAX_FEATURES} features")
    for key, ft in features.items():
        feature_name(key, where)
        if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
            raise MangoError(f"{where}: feature {key!r} has no dtype")
        shape = ft.get("shape")
        if (not isinstance(shape, list | tuple) or not 1 <= len(shape) <= 4
                or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in shape)):  # fmt: skip
            raise MangoError(f"{where}: feature {key!r} has shape {shape!r}, not a list of positive sizes")
        ft["shape"] = list(shape)
        if ft["dtype"] == "video":
            video_shape(key, ft, where)
        elif ft["dtype"] in DTYPES and math.prod(shape) > MAX_VALUES:
            raise MangoError(f"{where}: feature {key!r} has {math.prod(shape):,} values a frame, more than the "
                             f"{MAX_VALUES:,} Mango reads")  # fmt: skip
    for key in ("index", "episode_index", "frame_index"):
        if features.get(key, {}).get("dtype") != "int64":
            raise MangoError(f"{where}: has no int64 feature {key!r}, which every LeRobot dataset has")
    _template(info, "data_path", where)
    if any(ft["dtype"] == "video" for ft in features.values()):
        _template(info, "video_path", where)
    return info


@dataclass(frozen=True)
class LeRobotDir:
    """What was read of a LeRobot v3 directory: its info.json, its episodes and the chosen frame columns."""

    root: Path
    info: dict
    ends: np.ndarray  # int64 [E], cumulative
    columns: dict[str, np.ndarray]  # feature key -> [N] or [N, *shape]
    videos: dict[str, tuple[tuple[str, ...], tuple[float, ...]]]  # key -> per episode (mp4 path, from_timestamp)
    read: tuple[str, ...]  # the files read (relative paths), for the identity

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    def identity(self, fmt: str = FORMAT) -> SourceFile:
        """sha256 over the files read (and each video file), by relative path, size and bytes, in sorted order."""
        digest, size = hashlib.sha256(), 0
        rels = sorted({*self.read, *(str(Path(p).relative_to(self.root)) for v in self.videos.values() for p in v[0])})
        for rel in rels:
            with open_regular(self.root / rel, f"part of LeRobot dataset {self.root}") as f:
                length = os.fstat(f.fileno()).st_size
                digest.update(rel.encode() + b"\0" + length.to_bytes(8, "little"))
                while block := f.read(8 << 20):
                    digest.update(block)
            size += length
        return SourceFile(name=self.root.name, sha256=digest.hexdigest(), bytes=size, format=fmt, path=str(self.root))


def _episodes(root: Path, info: dict, video_keys: list[str]) -> tuple[dict[str, np.ndarray], list[str]]:
    where = str(root / EPISODES_DIR)
    found = sorted(p for p in (root / EPISODES_DIR).glob("*/*.parquet"))
    if not found or len(found) > MAX_FILES:
        raise MangoError(f"{root}: has no episode metadata ({EPISODES_DIR}/chunk-XXX/file-XXX.parquet)")
    wanted = dict.fromkeys(EPISODE_COLUMNS, 8) | {f"videos/{k}/{c}": 8 for k in video_keys for c in VIDEO_COLUMNS}
    parts: dict[str, list[np.ndarray]] = {c: [] for c in wanted}
    rels = []
    for p in found:
        rel = p.relative_to(root).as_posix()
        cols = read_parquet(member(root, rel, "LeRobot episode metadata"), wanted, None, "episode metadata")
        for c, col in cols.items():
            timestamp = c.endswith("timestamp")
            parts[c].append(column_values(col, None, np.float64 if timestamp else np.int64, str(p), c,
                                          "numbers" if timestamp else "integers"))  # fmt: skip
        rels.append(rel)
    ep = {c: np.concatenate(v) for c, v in parts.items()}
    n_ep, n = info["total_episodes"], info["total_frames"]
    lengths, lo, hi = ep["length"], ep["dataset_from_index"], ep["dataset_to_index"]
    if len(lengths) == 0:  # an empty file among others is fine (it adds no episode); no episode at all is not
        named = found[0] if len(found) == 1 else f"{where} ({len(found)} files)"
        raise MangoError(f"{named}: holds no episodes (its columns but no rows); info.json's total_episodes says "
                         f"{n_ep}")  # fmt: skip
    if len(lengths) != n_ep or hi[-1] != n:
        raise MangoError(f"{where}: the episodes hold {len(lengths)} episodes of {int(hi[-1]):,} frames; info.json's "
                         f"total_episodes and total_frames say {n_ep} and {n:,}")  # fmt: skip
    ok = (np.array_equal(ep["episode_index"], np.arange(n_ep)) and (lengths > 0).all()
          and np.array_equal(hi - lo, lengths) and lo[0] == 0 and np.array_equal(lo[1:], hi[:-1]))  # fmt: skip
    if not ok:
        raise MangoError(f"{where}: the episodes are not 0..{n_ep - 1} in order, each a non-empty run of frames "
                         "right after the last")  # fmt: skip
    return ep, rels


def _runs(chunk: np.ndarray, file: np.ndarray, where: str) -> list[tuple[int, int, int, int]]:
    """(chunk, file, first episode, end episode) of each file, in order; every file's episodes consecutive."""
    runs: list[tuple[int, int, int, int]] = []
    for e, (c, f) in enumerate(zip(chunk.tolist(), file.tolist(), strict=True)):
        if runs and runs[-1][:2] == (c, f):
            runs[-1] = (c, f, runs[-1][2], e + 1)
        elif any(r[:2] == (c, f) for r in runs) or c < 0 or f < 0:
            raise MangoError(f"{where}: episode {e} is in file (chunk {c}, file {f}) after other files' episodes")
        else:
            runs.append((c, f, e, e + 1))
    return runs


def read_lerobot(path: str | os.PathLike, keys: list[str]) -> LeRobotDir:
    """Read the LeRobot v3 directory ``path``: info.json, the episodes, the frame columns ``keys`` (non-video
    features, checked against info.json's dtype and shape) and where each episode's video frames are."""
    given = Path(path)
    if not given.is_dir():
        raise MangoError(f"{given}: not a LeRobot dataset directory")
    root = given.resolve()
    info_path = member(root, INFO, "LeRobot meta/info.json")
    info = check_info(files.read_json(info_path, "LeRobot meta/info.json", INFO_BYTES), str(given / INFO))
    features = info["features"]
    for k in keys:
        if k not in features or features[k]["dtype"] not in DTYPES:
            raise MangoError(f"{given / INFO}: has no numeric feature {k!r}")
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    ep, read = _episodes(root, info, video_keys)
    ends = ep["dataset_to_index"].astype(np.int64)
    lengths = ep["length"]
    data_tpl = _template(info, "data_path", str(given / INFO))
    wanted = {k: 8 for k in ("index", "episode_index", "frame_index")}
    wanted |= {k: np.dtype(DTYPES[features[k]["dtype"]]).itemsize * math.prod(features[k]["shape"]) + 8 for k in keys}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in wanted}
    for c, f, e0, e1 in _runs(ep["data/chunk_index"], ep["data/file_index"], str(given / EPISODES_DIR)):
        rel = data_tpl.format(chunk_index=c, file_index=f)
        p = member(root, rel, "LeRobot data file")
        cols = read_parquet(p, wanted, int(lengths[e0:e1].sum()), f"episodes {e0}..{e1 - 1}")
        for k, col in cols.items():
            shape = features[k]["shape"] if k in keys else [1]
            width = None if list(shape) == [1] else math.prod(shape)
            dtype = DTYPES[features[k]["dtype"]] if k in keys else np.int64
            values = column_values(col, width, dtype, str(p), k, "numbers" if k in keys else "integers")
            # a feature keeps its shape, [1] included (a one-joint robot's state: LeRobot's plain float column)
            parts[k].append(values.reshape(len(values), *shape) if k in keys else values)
        read.append(rel)
    columns = {k: np.concatenate(v) for k, v in parts.items()}
    n = int(ends[-1])
    starts = np.repeat(ends - lengths, lengths)
    if not (np.array_equal(columns["index"], np.arange(n)) and np.array_equal(
            columns["episode_index"], np.repeat(np.arange(len(ends)), lengths))
            and np.array_equal(columns["frame_index"], np.arange(n) - starts)):  # fmt: skip
        raise MangoError(f"{given}: the data files' index, episode_index and frame_index do not run through the "
                         "episodes in order, as the episode metadata lays them out")  # fmt: skip
    videos = {}
    if video_keys:
        video_tpl = _template(info, "video_path", str(given / INFO))
        for k in video_keys:
            chunk, file = ep[f"videos/{k}/chunk_index"], ep[f"videos/{k}/file_index"]
            paths = tuple(str(member(root, video_tpl.format(video_key=k, chunk_index=int(c), file_index=int(f)),
                                     "LeRobot video file")) for c, f in zip(chunk, file, strict=True))  # fmt: skip
            start, stop = ep[f"videos/{k}/from_timestamp"], ep[f"videos/{k}/to_timestamp"]
            if (start < 0).any() or (stop - start < lengths / info["fps"] - 1e-3).any():
                raise MangoError(f"{given / EPISODES_DIR}: video {k!r} gives episodes shorter than their frames")
            videos[k] = (paths, tuple(float(x) for x in start))
    return LeRobotDir(root, info, ends, {k: columns[k] for k in keys}, videos, tuple(read))


def frames_of(d: LeRobotDir, cameras: dict[str, str]) -> LeRobotFrames:
    """The frame reader of ``cameras`` (camera name -> video feature key) of ``d``."""
    sizes = {k: video_shape(k, d.features[k], str(d.root / INFO)) for k in cameras.values()}
    lengths = tuple(int(x) for x in np.diff(d.ends, prepend=0))
    return LeRobotFrames(dict(cameras), {k: d.videos[k] for k in cameras.values()}, lengths, float(d.info["fps"]),
                         sizes)  # fmt: skip


def _names(ft: dict, width: int, prefix: str, where: str) -> tuple[str, ...]:
    """A vector feature's value names (``names``, a list or LeRobot's older ``{"motors": [...]}``), each one that
    can be printed on one line (``files.label``); ``prefix[i]`` where it names none or not one per value."""
    names = ft.get("names")
    if isinstance(names, dict) and len(names) == 1:  # older ports: {"motors": [...]}
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == width and all(isinstance(x, str) for x in names):
        return tuple(files.label(x, f"{prefix} name", where) for x in names)
    return tuple(f"{prefix}[{i}]" for i in range(width))


def load_lerobot(path: str | os.PathLike) -> MultiEntitySource:
    """A LeRobot v3 dataset (not one Mango exported) as one robot: ``observation.state`` its proprioception,
    ``action`` its action, every video feature a global camera (``observation.images.<name>`` -> ``<name>``), and
    ``next.success`` (where present, bool) the success of the next frame. Every frame has a real action; an
    episode's last frame has no successor (``valid`` false)."""
    given = Path(path)
    where = str(given / INFO)
    peek = check_info(files.read_json(member(given.resolve(), INFO, "LeRobot meta/info.json"),
                                      "LeRobot meta/info.json", INFO_BYTES), where)  # fmt: skip
    features = peek["features"]
    for key in ("observation.state", "action"):
        ft = features.get(key)
        if ft is None or ft["dtype"] not in ("float32", "float64") or len(ft["shape"]) != 1:
            raise MangoError(f"{where}: has no float vector feature {key!r}; Mango needs a state and an action per "
                             "frame")  # fmt: skip
    images = [k for k, ft in features.items() if ft["dtype"] == "image"]
    if images:
        raise MangoError(f"{where}: feature(s) {', '.join(images)} store frames as images in the parquet files; "
                         "Mango reads video features (LeRobot's lerobot-edit-dataset convert_image_to_video makes "
                         "them)")  # fmt: skip
    success = features.get("next.success", {})
    keys = ["observation.state", "action"] + (["next.success"] if success.get("dtype") == "bool" else [])
    d = read_lerobot(given, keys)
    cameras = {}
    for k, ft in d.features.items():
        if ft["dtype"] == "video":
            name = files.component(k.removeprefix(IMAGES), "camera name", where)
            if name in cameras:
                raise MangoError(f"{where}: two video features make camera {name!r}")
            cameras[name] = k
    state = d.columns["observation.state"].astype(np.float32)
    action = d.columns["action"].astype(np.float32)
    n, ends = len(state), d.ends
    valid = np.ones(n, dtype=bool)
    valid[ends - 1] = False
    done = np.zeros(n, dtype=bool)
    if "next.success" in d.columns:  # the frame after t succeeds: the success flag of observation t + 1
        done[1:] = d.columns["next.success"].reshape(n)[:-1]
        done[np.concatenate([[0], ends[:-1]])] = False
    robot = peek.get("robot_type")  # null or "" in many datasets; else the agent's name, so one name
    agent = files.component(robot, "robot_type", where) if isinstance(robot, str) and robot.strip() else "robot"
    frames = frames_of(d, cameras)
    return MultiEntitySource(
        files=(d.identity(),), agent_names=(agent,), obs=(state,),
        obs_names=(_names(features["observation.state"], state.shape[1], "state", where),), actions=(action,),
        valid=valid, success=done, episode_ends=ends,
        cameras=tuple(Camera(name, None, *frames.sizes[k]) for name, k in cameras.items()), frames=frames,
        env_id=None, name=d.root.name, format=FORMAT, where=str(given),
    )  # fmt: skip
