"""Export to LeRobotDataset v3: ``mango-data export DIR --format lerobot --out OUT [--rate FPS]``.

``OUT`` becomes a LeRobot v3 directory, written with pyarrow and PyAV in exactly the layout LeRobot documents (see
``mango_data.sources.lerobot``): ``meta/info.json`` (``codebase_version`` "v3.0", ``fps`` = ``--rate``, features with
dtype, shape and names, path templates, ``chunks_size`` 1000, totals, ``splits``), ``meta/stats.json`` (per feature
min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99, computed exactly; images per channel in [0, 1]
as (3, 1, 1)), ``meta/tasks.parquet`` (one task: the dataset's env), ``meta/episodes/chunk-000/file-000.parquet``
(lengths, offsets, video timestamps and per-episode stats), ``data/chunk-XXX/file-XXX.parquet`` (about 100 MB of
frames each, LeRobot's ``data_files_size_in_mb``, whole episodes) and ``videos/observation.images.<camera>/...mp4``
(one per camera per data file).

Which feature holds which Mango array is ``mango_data.sources.mango_lerobot``'s table: the flat
``observation.state`` and ``action`` LeRobot's policies read, and beside them the goals, the goal rows, the rewards
and every agent's own ``observation.agent_<k>.state``, ``action.agent_<k>`` and ``observation.agent_<k>.goal``.
``meta/mango.json``, a file of Mango's own (``info.json`` holds only LeRobot's fields, so LeRobot loads the export
without a warning), says what was exported (the source's ``content_sha256``, the episodes, the feature of each
array) and holds its manifest (kind, params, agents, factorization, recipe, sources), so ``mango-data convert OUT``
rebuilds the dataset:
the same arrays bit for bit, except camera frames (lossy video), and for a whole dataset without cameras the same
``content_sha256``.

Videos: AV1, or H.264 where PyAV lacks SVT-AV1 or the frames are small (``mango_data.curation.lerobot_videos``
says why); frame i of an episode is at ``from_timestamp + i / fps`` exactly. Every row of the dataset is a frame; a
ManiSkill episode's final observation keeps its zero action.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.curation.curate import chosen_episodes, lineage_of, select
from mango_data.curation.lerobot_videos import AV1_MIN_SIDE, PIX_FMT, file_location, video_codec, write_video
from mango_data.errors import MangoError
from mango_data.format.derived import rebuild_derived
from mango_data.format.reader import Dataset, is_image
from mango_data.format.writer import REFUSE, ExportWriter, export_entries
from mango_data.sources import lerobot as layout
from mango_data.sources.lerobot_parquet import pyarrow_modules
from mango_data.sources.mango_lerobot import EXPORT, feature_keys, find_mark
from mango_data.version import __version__

DATA_FILE_BYTES = 100 << 20  # LeRobot's data_files_size_in_mb: a data file holds whole episodes up to about this
ROW_GROUP_ROWS = 1 << 16
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES
META = ("info.json", "mango.json", "stats.json", "tasks.parquet", "episodes")
CHUNK, FILE = re.compile(r"^chunk-\d{3,}$"), re.compile(r"^file-\d{3,}\.(parquet|mp4)$")


def check_is_export(root: Path) -> None:
    """A MangoError (naming the first foreign entry) unless ``root`` holds only what ``export_lerobot`` writes, with
    the export's mark (``meta/mango.json``, or an earlier export's ``mango`` entry in ``meta/info.json``): what
    ``--force`` requires before it replaces a directory."""
    if not files.is_real_dir(root):
        raise MangoError(f"{root}: is not a directory (a symbolic link?); {REFUSE}")
    for p, parts, is_dir in export_entries(root, "LeRobot"):
        top, depth = parts[0], len(parts)
        if top == "meta":
            ok = depth == 1 or (depth == 2 and (parts[1] == "episodes") == is_dir and parts[1] in META)
            ok = ok or (parts[1:2] == ("episodes",) and _chunked(parts[2:], is_dir, ".parquet"))
        elif top == "data":
            ok = depth == 1 or _chunked(parts[1:], is_dir, ".parquet")
        elif top == "videos":
            ok = (depth <= 2 and is_dir) or _chunked(parts[2:], is_dir, ".mp4")
        else:
            ok = False
        if not ok:
            raise MangoError(f"{p}: is not part of a Mango LeRobot export at {root}; {REFUSE}")
    try:
        found = find_mark(root)
    except MangoError as exc:
        raise MangoError(f"{exc}; so {root} is not a Mango LeRobot export, {REFUSE}") from None
    if found is None:
        raise MangoError(f"{root}: has no {layout.MANGO_META} (a Mango export's mark); {REFUSE}")


def _chunked(parts: tuple[str, ...], is_dir: bool, suffix: str) -> bool:
    """``chunk-XXX`` (a directory) or ``chunk-XXX/file-XXX<suffix>`` (a file)."""
    if len(parts) == 1:
        return is_dir and CHUNK.match(parts[0]) is not None
    return (len(parts) == 2 and not is_dir and CHUNK.match(parts[0]) is not None and FILE.match(parts[1]) is not None
            and parts[1].endswith(suffix))  # fmt: skip


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of [rows, d] values, exactly: integers keep their min and max as integers."""
    f = x.astype(np.float64).reshape(len(x), -1)
    keep = x.reshape(len(x), -1) if x.dtype.kind in "iu" else f
    out = {"min": keep.min(0), "max": keep.max(0), "mean": f.mean(0), "std": f.std(0),
           "count": np.array([len(x)], dtype=np.int64)}  # fmt: skip
    q = np.quantile(f, list(QUANTILES.values()), axis=0)
    return out | {k: q[i] for i, k in enumerate(QUANTILES)}


def _pixel_stats(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """The per-channel statistics of a 256-bin histogram per channel [3, 256], scaled to [0, 1] as (3, 1, 1); the
    quantiles interpolate linearly between the sorted pixel values (numpy's default)."""
    v = np.arange(256, dtype=np.float64)
    n = hist.sum(1).astype(np.float64)
    mean = hist @ v / n
    std = np.sqrt(np.maximum(hist @ (v * v) / n - mean * mean, 0.0))
    present = hist > 0
    cum = np.cumsum(hist, axis=1)
    out = {"min": np.argmax(present, 1).astype(np.float64), "max": 255.0 - np.argmax(present[:, ::-1], 1),
           "mean": mean, "std": std}  # fmt: skip
    for key, q in QUANTILES.items():
        p = q * (n - 1)
        lo, hi = np.floor(p), np.ceil(p)
        v_lo = np.array([np.searchsorted(cum[c], lo[c], side="right") for c in range(3)], dtype=np.float64)
        v_hi = np.array([np.searchsorted(cum[c], hi[c], side="right") for c in range(3)], dtype=np.float64)
        out[key] = v_lo + (p - lo) * (v_hi - v_lo)
    out = {k: (x / 255.0).reshape(3, 1, 1) for k, x in out.items()}
    return out | {"count": np.array([frames], dtype=np.int64)}


def _state_names(agents, width: int, key: str) -> list[str]:
    """A name per column: the agents' obs names (or joints, for actions), else ``state[i]`` / ``action[i]``."""
    names = [f"{'state' if key == 'obs' else 'action'}[{i}]" for i in range(width)]
    for a in agents:
        if key == "obs":
            for c, name in zip(a.obs_columns, a.obs_names, strict=True):
                names[c] = name
        else:
            labels = a.joints if len(a.joints) == len(a.action_columns) else [
                f"{a.name}.action[{j}]" for j in range(len(a.action_columns))]  # fmt: skip
            for c, name in zip(a.action_columns, labels, strict=True):
                names[c] = name
    return names


def _features(ds: Dataset, keys: dict[str, str], arrays: dict[str, np.ndarray], fps: int, codec: str) -> dict:
    """info.json's features: the Mango arrays' (in the format's order), then LeRobot's defaults."""
    agents, spec = ds.agents, ds.manifest["arrays"]
    state_names = _state_names(agents, spec["data/state"]["shape"][1], "obs")
    action_names = _state_names(agents, spec["data/action"]["shape"][1], "action")
    features = {}
    for name, key in keys.items():
        if is_image(name):
            h, w = spec[name]["shape"][1:3]
            features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                             "info": {"video.height": h, "video.width": w, "video.codec": codec,
                                      "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "video.fps": fps,
                                      "video.channels": 3, "has_audio": False}}  # fmt: skip
            continue
        a = arrays[name]
        width = int(np.prod(a.shape[1:], dtype=np.int64)) if a.ndim > 1 else 1
        names = None
        if name in ("data/state", "data/goal"):
            names = state_names
        elif name == "data/action":
            names = action_names
        elif name.startswith("data/agents/"):
            k, what = name.split("/")[2:]
            agent = agents[int(k)]
            names = ([state_names[c] for c in agent.obs_columns] if what != "action"
                     else [action_names[c] for c in agent.action_columns])  # fmt: skip
        elif name == "data/reward" and a.ndim > 1:
            names = [x.name for x in agents]
        elif name == "data/stage_goal_index":
            names = [f"stage_{i}" for i in range(width)]
        dtype = {"b": "bool", "i": "int64"}.get(a.dtype.kind, "float32")
        features[key] = {"dtype": dtype, "shape": [width], "names": names}
    for key, dtype in layout.DEFAULT_FEATURES.items():
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def _plan(ends: np.ndarray, row_bytes: int) -> list[tuple[int, int]]:
    """(first, end) episode of each data file: whole episodes, up to ``DATA_FILE_BYTES`` of rows each."""
    plan, first, lo = [], 0, 0
    for e, hi in enumerate(ends.tolist()):
        if e > first and (hi - lo) * row_bytes > DATA_FILE_BYTES:
            plan.append((first, e))
            first, lo = e, int(ends[e - 1])
    return [*plan, (first, len(ends))]


def _columns(pa, keys: dict[str, str], features: dict, arrays: dict, lo: int, hi: int, defaults: dict):
    types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
    cols = {}
    for name, key in keys.items():
        ft = features[key]
        if ft["dtype"] == "video":
            continue
        t, v = types[ft["dtype"]], arrays[name][lo:hi]
        flat = pa.array(np.ascontiguousarray(v).reshape(-1), type=t)
        cols[key] = flat if ft["shape"] == [1] else pa.FixedSizeListArray.from_arrays(
            flat, type=pa.list_(pa.field("element", t), ft["shape"][0]))  # fmt: skip
    for key, values in defaults.items():
        cols[key] = pa.array(values[lo:hi], type=types[layout.DEFAULT_FEATURES[key]])
    return cols


def _hf_metadata(features: dict) -> bytes:
    """The ``huggingface`` schema metadata the ``datasets`` library writes with LeRobot's frames."""
    out = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        out[key] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}
    return json.dumps({"info": {"features": out}}).encode()


def _tasks_table(pa, task: str):
    """meta/tasks.parquet as pandas writes LeRobot's tasks frame: task_index, indexed by the task's text."""
    pandas = {"index_columns": ["__index_level_0__"], "column_indexes": [{"name": None, "field_name": None,
              "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                           "numpy_type": "int64", "metadata": None},
                          {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                           "numpy_type": "object", "metadata": None}],
              "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
              "pandas_version": "2.2.3"}  # fmt: skip
    table = pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([task], pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})


def _jsonable(stats: dict) -> dict:
    return {key: {k: np.asarray(v).tolist() for k, v in s.items()} for key, s in stats.items()}


def export_lerobot(ds: Dataset, out: str | Path, episodes: list[int] | None = None, force: bool = False,
                   fps: int = 10) -> dict:  # fmt: skip
    """Write the episodes ``episodes`` (default all) of the Mango dataset ``ds`` as the LeRobot v3 directory ``out``
    at ``fps`` frames a second (see the module's docstring). Built in a staging directory and renamed into place;
    every array read is checked against the manifest's checksum first."""
    pa, pq = pyarrow_modules()
    out = files.local_path(out, "--out")
    fps = int(fps) if isinstance(fps, float) and fps.is_integer() else fps
    fps = numbers.integer(fps, "--rate (LeRobot's fps, an integer)", 1, 10_000)
    sides = [min(ds.manifest["arrays"][n]["shape"][1:3]) for n in ds.array_names if is_image(n)]
    codec = video_codec(min(sides) if sides else None)
    if codec[0] == "libx264" and any(ds.manifest["arrays"][n]["shape"][a] % 2 for n in ds.array_names if is_image(n)
                                     for a in (1, 2)):  # fmt: skip
        raise MangoError(f"{ds.root}: its frames have an odd side, which H.264 in yuv420p cannot hold; convert with "
                         f"an even --image-size of at least {AV1_MIN_SIDE} (AV1)")  # fmt: skip
    ds.check_identity()
    chosen = chosen_episodes(ds, episodes)
    export = ExportWriter.checked(out, force, check_is_export)
    manifest = dict(ds.manifest)
    keys = feature_keys(manifest)
    plain = [n for n in keys if not is_image(n)]
    if episodes is None:
        arrays, ends = {n: ds.array(n) for n in plain}, ds.episode_ends
    else:
        arrays, ends = select(ds, np.asarray(chosen, dtype=np.int64), seed=0)
        manifest["params"] = {**manifest["params"], "derived_from": lineage_of("export", [ds], episodes=chosen)}
        rebuild_derived(arrays, manifest["kind"], manifest["params"], manifest["agents"])
        arrays = {n: arrays[n] for n in plain}
    keep = np.zeros(ds.num_rows, dtype=bool)
    all_ends = ds.episode_ends
    for e in chosen:
        keep[(int(all_ends[e - 1]) if e else 0) : int(all_ends[e])] = True
    features = _features(ds, keys, arrays, fps, codec[1])
    n, lengths = int(ends[-1]), np.diff(ends, prepend=0)
    starts = np.concatenate([[0], ends[:-1]])
    episode_of = np.repeat(np.arange(len(ends)), lengths)
    frame_index = np.arange(n) - starts[episode_of]
    defaults = {"timestamp": (frame_index / fps).astype(np.float32), "frame_index": frame_index,
                "episode_index": episode_of, "index": np.arange(n), "task_index": np.zeros(n, dtype=np.int64)}
    row_bytes = sum(arrays[nm][:1].nbytes for nm in plain) + 40
    plan = _plan(ends, row_bytes)
    d = manifest.get("dataset") or {}
    task = d.get("env") or d.get("name") or manifest.get("name") or "task"
    with export.build() as tmp:
        schema_md = {b"huggingface": _hf_metadata(features)}
        episode_rows: dict[str, list] = {"episode_index": list(range(len(ends))), "tasks": [[task]] * len(ends),
                                         "length": lengths.tolist()}  # fmt: skip
        file_of = [j for j, (a, b) in enumerate(plan) for _ in range(a, b)]
        episode_rows["data/chunk_index"] = [file_location(j)["chunk_index"] for j in file_of]
        episode_rows["data/file_index"] = [file_location(j)["file_index"] for j in file_of]
        episode_rows["dataset_from_index"], episode_rows["dataset_to_index"] = starts.tolist(), ends.tolist()
        for j, (a, b) in enumerate(plan):
            lo, hi = int(starts[a]), int(ends[b - 1])
            table = pa.table(_columns(pa, keys, features, arrays, lo, hi, defaults)).replace_schema_metadata(schema_md)
            path = tmp / layout.DATA_PATH.format(**file_location(j))
            files.make_dirs(path.parent)
            pq.write_table(table, path, compression="snappy", use_dictionary=True, row_group_size=ROW_GROUP_ROWS)
        per_episode: dict[str, list[dict]] = {}
        for name, key in keys.items():
            if is_image(name):
                hists = write_video(ds, name, key, keep, ends, plan, fps, tmp, codec)
                file_start = {j: int(starts[a]) for j, (a, _) in enumerate(plan)}
                for col, values in (("chunk_index", episode_rows["data/chunk_index"]),
                                    ("file_index", episode_rows["data/file_index"])):  # fmt: skip
                    episode_rows[f"videos/{key}/{col}"] = values
                episode_rows[f"videos/{key}/from_timestamp"] = [(int(starts[e]) - file_start[j]) / fps
                                                                for e, j in enumerate(file_of)]  # fmt: skip
                episode_rows[f"videos/{key}/to_timestamp"] = [(int(ends[e]) - file_start[j]) / fps
                                                              for e, j in enumerate(file_of)]  # fmt: skip
                per_episode[key] = [_pixel_stats(h, int(lengths[e])) for e, h in enumerate(hists)]
                total = np.sum(hists, axis=0)
                per_episode[key].append(_pixel_stats(total, n))
            else:
                values = arrays[name]
                per_episode[key] = [_stats(values[starts[e] : ends[e]]) for e in range(len(ends))] + [_stats(values)]
        for key, values in defaults.items():
            per_episode[key] = [_stats(values[starts[e] : ends[e]]) for e in range(len(ends))] + [_stats(values)]
        stats = {key: s[-1] for key, s in per_episode.items()}
        for key, s in per_episode.items():
            for stat in s[0]:
                episode_rows[f"stats/{key}/{stat}"] = [np.asarray(x[stat]).tolist() for x in s[:-1]]
        episode_rows["meta/episodes/chunk_index"] = [0] * len(ends)
        episode_rows["meta/episodes/file_index"] = [0] * len(ends)
        path = tmp / layout.EPISODES_PATH.format(chunk_index=0, file_index=0)
        files.make_dirs(path.parent)
        pq.write_table(pa.table(episode_rows), path, compression="snappy")
        pq.write_table(_tasks_table(pa, task), tmp / layout.TASKS)
        exported = {k: manifest.get(k) for k in ("name", "kind", "params", "agents", "dataset", "recipe", "source")}
        exported["arrays"] = list(manifest["arrays"])
        exported["content_sha256"] = ds.content_sha256 if episodes is None else None
        info = {"codebase_version": layout.CODEBASE_VERSION, "robot_type": None, "total_episodes": len(ends),
                "total_frames": n, "total_tasks": 1, "chunks_size": layout.CHUNKS_SIZE, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(ends)}"},
                "data_path": layout.DATA_PATH, "video_path": layout.VIDEO_PATH if any(map(is_image, keys)) else None,
                "features": features}  # fmt: skip
        mark = {"export": EXPORT, "tool": f"mango-data {__version__}", "dataset": ds.manifest.get("name"),
                "source_content_sha256": ds.content_sha256, "episodes": "all" if episodes is None else chosen,
                "features": keys, "manifest": exported}  # fmt: skip
        (tmp / layout.STATS).write_text(json.dumps(_jsonable(stats), indent=4) + "\n")
        (tmp / layout.INFO).write_text(json.dumps(info, indent=4) + "\n")
        (tmp / layout.MANGO_META).write_text(json.dumps(mark, indent=4) + "\n")
    videos = [k for n_, k in keys.items() if is_image(n_)]
    return {"path": str(out), "rows": n, "episodes": len(ends), "files": len(plan), "videos": videos,
            "codec": codec[1] if videos else None, "fps": fps}  # fmt: skip
