"""Fixture builders for the tests: OGBench-format files made by the real simulator, and files written exactly to
OGBench's layout with deliberate defects. Everything is written under the directory the caller passes (tmp_path)."""

from __future__ import annotations

import shutil
from functools import cache
from pathlib import Path

import numpy as np

from mango_data.sim.examples import make_example


@cache
def _simulated(name: str, episodes: int, episode_rows: int, seed: int, root: str) -> Path:
    out = Path(root) / f"{name}.{episodes}x{episode_rows}.s{seed}" / f"{name}.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    return make_example(name, out, episodes=episodes, episode_rows=episode_rows, seed=seed, force=True)


def simulated_npz(
    tmp_root: Path,
    name: str = "antmaze-medium-navigate-v0",
    episodes: int = 6,
    episode_rows: int = 61,
    seed: int = 0,
    dest: Path | None = None,
) -> Path:
    """A small OGBench-format file from the real simulator (simulated once per session into ``tmp_root``); copied to
    ``dest`` when given."""
    path = _simulated(name, episodes, episode_rows, seed, str(tmp_root))
    if dest is None:
        return path
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, dest)
    return dest


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    """Write arrays the way OGBench's generators do (``np.savez_compressed``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def uneven_episodes(path: Path, lengths: list[int], width: int = 29, seed: int = 0) -> Path:
    """An OGBench-layout file with the given episode lengths (values drawn at random; layout exact)."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    terminals = np.zeros(n, dtype=bool)
    terminals[np.cumsum(lengths) - 1] = True
    nq = 15 if width == 29 else 22
    obs = rng.normal(size=(n, width)).astype(np.float32)
    return write_npz(
        path,
        observations=obs,
        actions=rng.uniform(-1, 1, size=(n, 8)).astype(np.float32),
        terminals=terminals,
        qpos=obs[:, :nq],
        qvel=obs[:, nq:],
    )


def maniskill_h5(
    path: Path,
    steps: list[int],
    uids: tuple[str, ...] = ("panda-0", "panda-1"),
    cameras: tuple[str, ...] = ("head_camera_agent0", "head_camera_agent1", "head_camera_global"),
    height: int = 24,
    width: int = 32,
    seed: int = 0,
    env_id: str = "LiftBarrier-rf",
    single_agent: bool = False,
    joint_targets: bool = False,
) -> Path:
    """A trajectory file written exactly as RoboFactory's ``RecordEpisodeMA`` (or, ``single_agent``, ManiSkill's
    ``RecordEpisode``) lays it out, with its ``.json``: ``traj_<n>`` groups, ``actions/<uid>`` (T, 8) float64,
    ``obs/agent/<uid>/qpos|qvel`` (T+1, 9) float32, ``obs/sensor_param`` and ``obs/sensor_data/<cam>/rgb``
    (T+1, H, W, 3) uint8 gzip 5, ``terminated``/``truncated``/``success`` (T,) bool. Values drawn at random; the
    frames are smooth gradients so resizing has something to average. ``joint_targets``: the arm actions are
    ``pd_joint_pos`` targets within the Panda's joint limits (±2.9 rad), the gripper's in [-1, 1]."""
    import json

    import h5py

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    episodes = []
    with h5py.File(path, "w") as f:
        for n, t in enumerate(steps):
            g = f.create_group(f"traj_{n}")
            if single_agent:
                g.create_dataset("actions", data=rng.uniform(-1, 1, (t, 8)).astype(np.float32))
                g.create_dataset("obs/agent/qpos", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
                g.create_dataset("obs/agent/qvel", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
            else:
                for uid in uids:
                    actions = rng.uniform(-1, 1, (t, 8))
                    if joint_targets:
                        actions[:, :7] *= 2.9
                    g.create_dataset(f"actions/{uid}", data=actions)  # float64, as the planner
                    g.create_dataset(f"obs/agent/{uid}/qpos", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
                    g.create_dataset(f"obs/agent/{uid}/qvel", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
            g.create_group("obs/extra")
            yy, xx = np.mgrid[0:height, 0:width]
            for c, cam in enumerate(cameras):
                base = (xx * 255 // max(width - 1, 1) + yy * 3 + 40 * c) % 256
                frames = np.stack([np.stack([base, (base + i) % 256, (255 - base)], -1) for i in range(t + 1)])
                g.create_dataset(f"obs/sensor_data/{cam}/rgb", data=frames.astype(np.uint8), compression="gzip",
                                 compression_opts=5)  # fmt: skip
                for key, shape in (("extrinsic_cv", (3, 4)), ("cam2world_gl", (4, 4)), ("intrinsic_cv", (3, 3))):
                    g.create_dataset(f"obs/sensor_param/{cam}/{key}", data=np.zeros((t + 1, *shape), np.float32))
            success = np.zeros(t, dtype=bool)
            success[max(0, t - 3) :] = True  # the demo succeeds 3 steps before its end
            g.create_dataset("success", data=success)
            g.create_dataset("terminated", data=success.copy())
            truncated = np.zeros(t, dtype=bool)
            g.create_dataset("truncated", data=truncated)
            control = "pd_joint_pos" if single_agent else {uid: "pd_joint_pos" for uid in uids}
            episodes.append({"episode_id": n, "episode_seed": n, "control_mode": control, "elapsed_steps": t,
                             "reset_kwargs": {"options": {}, "seed": n}, "success": True})  # fmt: skip
    meta = {"env_info": {"env_id": env_id, "env_kwargs": {"obs_mode": "rgb", "control_mode": "pd_joint_pos"},
                         "max_episode_steps": 500},
            "commit_info": None, "episodes": episodes, "source_type": "motionplanning"}  # fmt: skip
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def robofactory_zarr(
    directory: Path, episode_lengths: list[int], agents: int = 2, task: str = "LiftBarrier-rf", height: int = 24,
    width: int = 32, seed: int = 0,
) -> list[Path]:  # fmt: skip
    """RoboFactory's per-agent Diffusion Policy zarr files, written as ``parse_pkl_to_zarr_dp.py`` does (zarr format
    2, Blosc zstd level 3 with shuffle): ``data/head_camera`` (N, 3, H, W) uint8, ``data/state``, ``data/action``,
    ``data/tcp_action`` (N, 8) float32 (the same commanded action) and ``meta/episode_ends`` (M,) int64."""
    import zarr
    from numcodecs import Blosc

    rng = np.random.default_rng(seed)
    n = sum(episode_lengths)
    ends = np.cumsum(episode_lengths).astype(np.int64)
    paths = []
    for i in range(agents):
        path = directory / f"{task}_Agent{i}_{len(episode_lengths)}.zarr"
        g = zarr.open_group(str(path), mode="w", zarr_format=2)
        blosc = Blosc(cname="zstd", clevel=3, shuffle=1)
        action = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
        camera = rng.integers(0, 256, (n, 3, height, width), dtype=np.uint8)
        g.create_array("data/head_camera", data=camera, chunks=(100, 3, height, width), compressors=blosc)
        for key in ("state", "action", "tcp_action"):
            g.create_array(f"data/{key}", data=action, chunks=(100, 8), compressors=blosc)
        g.create_array("meta/episode_ends", data=ends, chunks=(100,), compressors=blosc)
        paths.append(path)
    return paths


def robot_log_mcap(
    path: Path,
    episodes: int = 2,
    seconds: float = 3.0,
    markers: bool = True,
    gap: float = 0.0,
    seed: int = 0,
    skip_topic: str | None = None,
) -> Path:
    """A robot log in MCAP as a JSON-encoding logger writes it (``mcap`` Writer, JSON schemas): two arms publishing
    ``/left|right/joint_states`` ({position[3], velocity[3]}) at 50 and 30 Hz and ``/left|right/command``
    ({data[2]}) at 20 Hz, and an ``/episode_start`` message at each episode's start (``markers``); episodes follow
    each other after ``gap`` seconds of silence. Values are smooth functions of time, so resampling can be checked."""
    import json

    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 1, 4)
    streams = [("/left/joint_states", 50.0), ("/right/joint_states", 30.0), ("/left/command", 20.0),
               ("/right/command", 20.0)]  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    messages = []
    t0 = 1.0
    for e in range(episodes):
        start = t0 + e * (seconds + gap)
        if markers:
            messages.append((start, "/episode_start", {"episode": e}))
        for i, (topic, hz) in enumerate(streams):
            if topic == skip_topic:
                continue
            for j in range(int(seconds * hz)):
                t = start + j / hz + 0.001 * (i + 1)
                if topic.endswith("joint_states"):
                    payload = {"position": [float(np.sin(t + phase[i] + d)) for d in range(3)],
                               "velocity": [float(np.cos(t + phase[i] + d)) for d in range(3)]}  # fmt: skip
                else:
                    payload = {"data": [float(np.tanh(t - phase[i])), float(e)]}
                messages.append((t, topic, payload))
    messages.sort(key=lambda m: m[0])
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("json", "jsonschema", json.dumps({"type": "object"}).encode())
        channels = {}
        for _, topic, _ in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", sid)
        for t, topic, payload in messages:
            ns = round(t * 1e9)
            w.add_message(channels[topic], log_time=ns, data=json.dumps(payload).encode(), publish_time=ns)
        w.finish()
    return path


ROBOT_MAPPING = """rate = 10.0
[episodes]
by = "{by}"
topic = "/episode_start"
gap = 0.5
[[agents]]
name = "left"
observation = [{{ topic = "/left/joint_states", field = "position" }},
               {{ topic = "/left/joint_states", field = "velocity" }}]
action = [{{ topic = "/left/command", field = "data" }}]
[[agents]]
name = "right"
observation = [{{ topic = "/right/joint_states", field = "position" }}]
action = [{{ topic = "/right/command", field = "data" }}]
"""


def untrained_expert(path: Path, seed: int = 0) -> Path:
    """An expert file (``mango-learn expert train``'s ``expert.pt`` layout) holding a freshly initialized actor."""
    import torch

    from mango_learn.agents.sac import SAC, SACConfig
    from mango_learn.expert.training import expert_state

    torch.manual_seed(seed)
    sac = SAC(SACConfig(hidden=(32, 32)), 29, 8)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(expert_state(sac, "online-ant-xy-v0", 0, seed, float("nan")), path)
    return path


def require_maniskill_simulator() -> None:
    """Call it at a test module's top level, after its imports: skip the module unless ManiSkill imports and SAPIEN
    can render; where ``MANGO_MANISKILL`` is set (``.ci/run`` sets it once it has checked that SAPIEN renders) fail
    instead, so CI never counts a skipped simulator test as passed."""
    import os

    import pytest

    from mango_data.errors import MangoError
    from mango_data.sim.maniskill_record import require_maniskill

    try:
        require_maniskill("the ManiSkill tests")
    except MangoError as exc:
        if os.environ.get("MANGO_MANISKILL"):
            pytest.fail(f"MANGO_MANISKILL is set but ManiSkill cannot run: {exc}")
        pytest.skip(f"ManiSkill cannot run here: {exc}", allow_module_level=True)


def lerobot_dir(
    root: Path, lengths: list[int], state_dim: int = 1, action_dim: int = 1, fps: int = 10, seed: int = 0,
    robot_type: str = "one_joint", episodes_files: int = 1,
) -> dict[str, np.ndarray]:  # fmt: skip
    """A LeRobotDataset v3 directory without videos, written to the layout LeRobot's ``datasets/utils.py`` and
    ``lerobot-dataset-v3.mdx`` define: ``meta/info.json``, ``meta/stats.json``, ``meta/tasks.parquet``, the
    episodes in ``meta/episodes/chunk-000/file-000.parquet`` (``episodes_files`` > 1: split over that many files,
    the last ones possibly empty but for their columns) and the frames in ``data/chunk-000/file-000.parquet``. A
    feature of shape ``[1]`` is a plain column (LeRobot's ``datasets.Value``), a wider one a fixed-size list
    (``datasets.Sequence(length=n)``). Returns the values written (state, action, episode ends)."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    n, ends = sum(lengths), np.cumsum(lengths)
    starts = ends - np.asarray(lengths)
    state = rng.normal(size=(n, state_dim)).astype(np.float32)
    action = rng.uniform(-1, 1, (n, action_dim)).astype(np.float32)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.arange(n) - np.repeat(starts, lengths)

    def column(values: np.ndarray):
        if values.shape[1] == 1:
            return pa.array(values[:, 0])
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])

    def feature(dtype: str, shape: list[int], names=None) -> dict:
        return {"dtype": dtype, "shape": shape, "names": names}

    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({
        "observation.state": column(state), "action": column(action),
        "timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame.astype(np.int64)),
        "episode_index": pa.array(episode.astype(np.int64)), "index": pa.array(np.arange(n, dtype=np.int64)),
        "task_index": pa.array(np.zeros(n, np.int64)),
    }), root / "data/chunk-000/file-000.parquet")  # fmt: skip
    e = len(lengths)
    episodes = pa.table({
        "episode_index": pa.array(np.arange(e, dtype=np.int64)), "tasks": pa.array([["move"]] * e),
        "length": pa.array(np.asarray(lengths, np.int64)), "data/chunk_index": pa.array(np.zeros(e, np.int64)),
        "data/file_index": pa.array(np.zeros(e, np.int64)),
        "dataset_from_index": pa.array(starts.astype(np.int64)), "dataset_to_index": pa.array(ends.astype(np.int64)),
        "meta/episodes/chunk_index": pa.array(np.zeros(e, np.int64)),
        "meta/episodes/file_index": pa.array(np.zeros(e, np.int64)),
    })  # fmt: skip
    cuts = np.array_split(np.arange(e), episodes_files) if episodes_files > 1 else [np.arange(e)]
    for i, rows in enumerate(cuts):
        path = root / f"meta/episodes/chunk-000/file-{i:03d}.parquet"
        pq.write_table(episodes.take(pa.array(rows, pa.int64())), path)
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array(["move"])}),
                   root / "meta/tasks.parquet")  # fmt: skip
    stats = {k: {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
                 "std": v.std(0).tolist(), "count": [n]} for k, v in (("observation.state", state), ("action", action))}
    (root / "meta/stats.json").write_text(json.dumps(stats))
    info = {
        "codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": e, "total_frames": n,
        "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "fps": fps, "splits": {"train": f"0:{e}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
        "features": {
            "observation.state": feature("float32", [state_dim], [f"joint_{i}" for i in range(state_dim)]),
            "action": feature("float32", [action_dim], [f"joint_{i}" for i in range(action_dim)]),
            "timestamp": feature("float32", [1]), "frame_index": feature("int64", [1]),
            "episode_index": feature("int64", [1]), "index": feature("int64", [1]),
            "task_index": feature("int64", [1]),
        },
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return {"state": state, "action": action, "ends": ends.astype(np.int64)}
