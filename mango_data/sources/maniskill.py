"""ManiSkill3 trajectory files (``.h5`` with its ``.json``), as ManiSkill's ``RecordEpisode`` and RoboFactory's
``RecordEpisodeMA`` write them.

One group per episode, ``traj_<n>``. Multi-agent files (RoboFactory): ``actions/<uid>`` (T, A) per agent (often
float64), ``obs/agent/<uid>/qpos|qvel`` (T+1, D), ``obs/sensor_data/<camera>/rgb`` (T+1, H, W, 3) uint8 (gzip),
``success``/``terminated``/``truncated`` (T,) bool. Single-agent files (ManiSkill) have a flat ``actions`` (T, A) and
``obs/agent/qpos|qvel``. Observation t is before action t; the T+1-th is the final state. The ``.json`` beside the
file holds ``env_info.env_id`` and one entry per episode. Agents are the keys of ``actions`` (any uids, any count);
camera ``head_camera_agent<i>`` belongs to agent i (the i-th uid in order), every other camera is global.
"""

from __future__ import annotations

import itertools
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from mango_data import files
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.sources.base import Camera, FrameReader, MultiEntitySource, check_finite, file_identity
from mango_data.sources.hdf5 import H5_ERRORS, check_declared, opened_h5

FORMAT = "maniskill-h5"
TRAJECTORY = re.compile(r"^traj_(\d+)$")
AGENT_CAMERA = re.compile(r"^head_camera_agent(\d+)$")
SINGLE_AGENT = "agent"  # the name of the one agent of a single-agent (flat ``actions``) file


def _natural(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _read_json(path: Path) -> dict | None:
    if not files.exists(path):  # lstat: a dangling link is not "absent", read_json names it
        return None
    meta = files.read_json(path, "ManiSkill episode .json")
    if not isinstance(meta, dict):
        raise MangoError(f"{path}: not a ManiSkill episode .json (expected an object)")
    return meta


def _dataset(group: h5py.Group, key: str, where: str) -> h5py.Dataset:
    try:
        item = group[key]
    except KeyError:
        raise MangoError(f"{where}: missing '{key}'") from None
    except (OSError, RuntimeError) as exc:
        raise MangoError(f"{where}: '{key}' cannot be read (truncated or corrupt?): {one_line(exc)}") from None
    if not isinstance(item, h5py.Dataset):
        raise MangoError(f"{where}: '{key}' is a group, expected an array")
    return item


def _read(group: h5py.Group, key: str, where: str) -> np.ndarray:
    ds = _dataset(group, key, where)
    try:
        return ds[...]
    except (OSError, RuntimeError, ValueError) as exc:
        raise MangoError(f"{where}: '{key}' cannot be read (truncated or corrupt?): {one_line(exc)}") from None


def _agents(traj: h5py.Group, where: str) -> tuple[tuple[str, ...], bool]:
    """(agent uids, multi-agent?) from the keys of ``actions``."""
    if "actions" not in traj:
        raise MangoError(f"{where}: missing 'actions'")
    actions = traj["actions"]
    if isinstance(actions, h5py.Dataset):
        return (SINGLE_AGENT,), False
    uids = tuple(sorted(actions.keys(), key=_natural))
    if not uids:
        raise MangoError(f"{where}: 'actions' holds no agent")
    return uids, True


def _camera_names(traj: h5py.Group) -> list[str]:
    data = traj.get("obs/sensor_data")
    if not isinstance(data, h5py.Group):
        return []
    return sorted((k for k in data if isinstance(data[k], h5py.Group) and "rgb" in data[k]), key=_natural)


def decode_gzip_chunks(ds: h5py.Dataset) -> np.ndarray | None:
    """The whole of a gzip-only chunked dataset, inflating its chunks with ``zlib`` outside HDF5: h5py runs every
    HDF5 call under one lock, so HDF5's own decoding never overlaps between threads, while ``zlib.decompress``
    releases the GIL and does. Only the raw chunk reads hold the lock. None when the dataset is not plain
    gzip-chunked (other filters, a chunk stored unfiltered), for the caller to read it through HDF5."""
    if ds.chunks is None or ds.compression != "gzip" or ds.shuffle or ds.fletcher32 or ds.scaleoffset is not None:
        return None
    out = np.empty(ds.shape, dtype=ds.dtype)
    chunk = ds.chunks
    chunk_bytes = ds.dtype.itemsize * int(np.prod(chunk))
    for start in itertools.product(*(range(0, n, c) for n, c in zip(ds.shape, chunk, strict=True))):
        mask, raw = ds.id.read_direct_chunk(start)
        if mask:
            return None
        inflate = zlib.decompressobj()
        data = inflate.decompress(raw, chunk_bytes + 1)  # at most a byte past one chunk, whatever the stream holds
        if len(data) != chunk_bytes or inflate.unconsumed_tail or not inflate.eof:
            raise zlib.error(f"chunk at {start} does not inflate to exactly {chunk_bytes:,} bytes")
        block = np.frombuffer(data, dtype=ds.dtype).reshape(chunk)
        region = tuple(slice(i, min(i + c, n)) for i, c, n in zip(start, chunk, ds.shape, strict=True))
        out[region] = block[tuple(slice(0, r.stop - r.start) for r in region)]
    return out


@dataclass(frozen=True)
class H5Frames(FrameReader):
    """Frames of ``obs/sensor_data/<camera>/rgb`` of trajectory group ``groups[episode]``."""

    path: str
    groups: tuple[str, ...]

    def read(self, camera: str, episode: int) -> np.ndarray:
        where = f"{self.path} {self.groups[episode]}"
        key = f"obs/sensor_data/{camera}/rgb"
        try:
            with h5py.File(self.path, "r") as f:
                ds = _dataset(f[self.groups[episode]], key, where)
                frames = decode_gzip_chunks(ds)
                return frames if frames is not None else _read(f[self.groups[episode]], key, where)
        except MangoError:
            raise
        except (*H5_ERRORS, zlib.error) as exc:
            raise MangoError(f"{where}: '{key}' cannot be read (truncated or corrupt?): {one_line(exc)}") from None


def load_h5(path: Path) -> MultiEntitySource:
    where = str(path)
    resolved = files.regular_file(path, "a ManiSkill trajectory .h5")
    meta = _read_json(path.with_suffix(".json"))
    with opened_h5(resolved, where) as f:
        return _load(path, resolved, f, meta)


def _plan(f: h5py.File, groups: list[str], uids: tuple[str, ...], multi: bool, camera_names: list[str], where: str,
          file_bytes: int) -> list[int]:  # fmt: skip
    """Every trajectory's step count, from the datasets' declared shapes alone: each one checked against the others
    (T actions per agent, T + 1 observations and frames, T success flags) and against its stored bytes before any
    is read."""
    steps = []
    widths: dict[str, tuple[int, ...]] = {}
    for g in groups:
        traj, here = f[g], f"{where} {g}"
        found, _ = _agents(traj, here)
        if found != uids:
            missing = [u for u in uids if u not in found]
            if missing and multi:
                raise MangoError(f"{here}: missing 'actions/{missing[0]}' (the first trajectory's agents are "
                                 f"{', '.join(uids)})")  # fmt: skip
            raise MangoError(f"{here}: agents {', '.join(found)} differ from the first trajectory's "
                             f"({', '.join(uids)})")  # fmt: skip
        t = None
        for uid in uids:
            akey = f"actions/{uid}" if multi else "actions"
            a = _dataset(traj, akey, here)
            if a.ndim != 2:
                raise MangoError(f"{here}: '{akey}' has shape {a.shape}; expected (T, action dims)")
            t = a.shape[0] if t is None else t
            if a.shape[0] != t:
                raise MangoError(f"{here}: '{akey}' has {a.shape[0]} steps but 'actions/{uids[0]}' has {t}")
            if widths.setdefault(akey, a.shape[1:]) != a.shape[1:]:
                raise MangoError(f"{here}: '{akey}' has {a.shape[1]} action dims, the first trajectory "
                                 f"{widths[akey][0]}")  # fmt: skip
            check_declared(a, akey, here, file_bytes)
            prefix = f"obs/agent/{uid}" if multi else "obs/agent"
            for name in ("qpos", "qvel"):
                key = f"{prefix}/{name}"
                x = _dataset(traj, key, here)
                if x.ndim != 2 or x.shape[0] != t + 1:
                    raise MangoError(f"{here}: '{key}' has shape {x.shape}; expected ({t + 1}, D): one "
                                     f"more observation than the {t} actions")  # fmt: skip
                if widths.setdefault(key, x.shape[1:]) != x.shape[1:]:
                    raise MangoError(f"{here}: '{prefix}/qpos|qvel' widths differ from the first trajectory's")
                check_declared(x, key, here, file_bytes)
        assert t is not None
        if t < 1:
            raise MangoError(f"{here}: has no steps")
        for cam in camera_names:
            key = f"obs/sensor_data/{cam}/rgb"
            if key not in traj:
                raise MangoError(f"{here}: missing '{key}'")
            rgb = _dataset(traj, key, here)
            check_dtype(rgb.dtype, key, here, "image")
            if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[0] != t + 1 or rgb.shape[3] != 3:
                raise MangoError(f"{here}: '{key}' is {rgb.dtype} {rgb.shape}; expected uint8 ({t + 1}, H, W, 3)")
            if widths.setdefault(key, rgb.shape[1:3]) != rgb.shape[1:3]:
                raise MangoError(f"{here}: '{key}' frames are {rgb.shape[1:3]}, earlier ones {widths[key]}")
            check_declared(rgb, key, here, file_bytes, "image")
        if "success" in traj:
            s = _dataset(traj, "success", here)
            if s.shape != (t,):
                raise MangoError(f"{here}: 'success' has shape {s.shape}; expected ({t},)")
            check_declared(s, "success", here, file_bytes)
        steps.append(t)
    return steps


def _load(path: Path, resolved: Path, f: h5py.File, meta: dict | None) -> MultiEntitySource:
    where = str(path)
    numbered = [(TRAJECTORY.match(k), k) for k in f]
    groups = [k for _, k in sorted((int(m.group(1)), k) for m, k in numbered if m)]
    if not groups:
        raise MangoError(f"{where}: holds no traj_<n> groups; not a ManiSkill trajectory file")
    if meta is not None and isinstance(meta.get("episodes"), list) and len(meta["episodes"]) != len(groups):
        raise MangoError(f"{path.with_suffix('.json')}: lists {len(meta['episodes'])} episodes but {where} holds "
                         f"{len(groups)} trajectories")  # fmt: skip
    uids, multi = _agents(f[groups[0]], f"{where} {groups[0]}")
    for uid in uids:
        files.component(uid, "agent uid", f"{where} {groups[0]}")
    camera_names = _camera_names(f[groups[0]])
    for cam in camera_names:  # they name arrays (data/images/<camera>), so directories
        files.component(cam, "camera name", f"{where} {groups[0]} obs/sensor_data")
    owner = {}
    for cam in camera_names:
        m = AGENT_CAMERA.match(cam)
        if m:
            i = int(m.group(1))
            if i >= len(uids):
                raise MangoError(f"{where} {groups[0]}: camera '{cam}' names agent {i}, but the file has "
                                 f"{len(uids)} agent(s): {', '.join(uids)}")  # fmt: skip
            owner[cam] = i
    if owner and len(owner) != len(uids):
        missing = [f"head_camera_agent{i}" for i in range(len(uids)) if f"head_camera_agent{i}" not in owner]
        raise MangoError(f"{where} {groups[0]}: no camera for agent(s) {', '.join(missing)} "
                         "(obs/sensor_data/<camera>/rgb)")  # fmt: skip
    steps = _plan(f, groups, uids, multi, camera_names, where, resolved.stat().st_size)
    obs: list[list[np.ndarray]] = [[] for _ in uids]
    actions: list[list[np.ndarray]] = [[] for _ in uids]
    valid, success, lengths = [], [], []
    widths: dict[int, tuple[int, int]] = {}
    shapes: dict[str, tuple[int, int]] = {}
    for g, t in zip(groups, steps, strict=True):
        traj, here = f[g], f"{where} {g}"
        for k, uid in enumerate(uids):
            akey = f"actions/{uid}" if multi else "actions"
            a = _read(traj, akey, here)
            check_finite(a, akey, here)  # before the cast: float64 beyond float32's range is refused, not inf
            prefix = f"obs/agent/{uid}" if multi else "obs/agent"
            parts = []
            for name in ("qpos", "qvel"):
                x = _read(traj, f"{prefix}/{name}", here)
                check_finite(x, f"{prefix}/{name}", here)
                parts.append(x.astype(np.float32))
            widths.setdefault(k, (parts[0].shape[1], parts[1].shape[1]))
            obs[k].append(np.concatenate(parts, axis=1))
            actions[k].append(np.concatenate([a.astype(np.float32), np.zeros((1, a.shape[1]), np.float32)]))
        for cam in camera_names:
            shapes.setdefault(cam, _dataset(traj, f"obs/sensor_data/{cam}/rgb", here).shape[1:3])
        row_success = np.zeros(t + 1, dtype=bool)
        if "success" in traj:
            row_success[1:] = _read(traj, "success", here).astype(bool)
        v = np.ones(t + 1, dtype=bool)
        v[-1] = False
        valid.append(v)
        success.append(row_success)
        lengths.append(t + 1)
    env_id = None
    if meta is not None and isinstance(meta.get("env_info"), dict):
        env_id = meta["env_info"].get("env_id")
        if env_id is not None and not isinstance(env_id, str):
            raise MangoError(f"{path.with_suffix('.json')}: env_info.env_id is {env_id!r}, not a name")
        if env_id is not None:  # the dataset's env: printed, recorded, and the name of eval's output
            files.component(env_id, "env_info.env_id", str(path.with_suffix(".json")))
    obs_names = tuple(
        tuple(f"{uid}/qpos_{i}" for i in range(widths[k][0])) + tuple(f"{uid}/qvel_{i}" for i in range(widths[k][1]))
        for k, uid in enumerate(uids)
    )
    identities = (file_identity(path, FORMAT),)
    json_path = path.with_suffix(".json")
    if meta is not None:
        identities += (file_identity(json_path, "maniskill-json"),)
    return MultiEntitySource(
        files=identities,
        agent_names=uids,
        obs=tuple(np.concatenate(o) for o in obs),
        obs_names=obs_names,
        actions=tuple(np.concatenate(a) for a in actions),
        valid=np.concatenate(valid),
        success=np.concatenate(success),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        cameras=tuple(Camera(c, owner.get(c), *shapes[c]) for c in camera_names),
        frames=H5Frames(str(resolved), tuple(groups)),
        env_id=env_id,
        name=path.stem,
        format=FORMAT,
        where=where,
    )


@dataclass(frozen=True)
class EpisodeResets:
    """How a trajectory file's episodes were started: what a replay or a closed-loop evaluation resets with."""

    env_id: str
    env_kwargs: dict  # as the .json stores them (robot_uids a list)
    max_episode_steps: int | None
    resets: tuple[dict, ...]  # per episode: reset_kwargs {seed, options}


def read_resets(path: str | Path) -> EpisodeResets:
    """The env and every episode's ``reset_kwargs`` from the ``.json`` beside the trajectory file ``path``."""
    json_path = Path(path).with_suffix(".json")
    meta = _read_json(json_path)
    if meta is None:
        raise MangoError(f"{json_path}: missing; the episodes' seeds are in the .json beside {Path(path).name}")
    info = meta.get("env_info")
    if not isinstance(info, dict) or not isinstance(info.get("env_id"), str):
        raise MangoError(f"{json_path}: no env_info.env_id")
    kwargs = info.get("env_kwargs", {})
    if not isinstance(kwargs, dict):
        raise MangoError(f"{json_path}: env_info.env_kwargs is not an object")
    steps = info.get("max_episode_steps")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise MangoError(f"{json_path}: env_info.max_episode_steps is {steps!r}, not a positive integer")
    episodes = meta.get("episodes")
    if not isinstance(episodes, list):
        raise MangoError(f"{json_path}: 'episodes' is not a list")
    resets = []
    for n, e in enumerate(episodes):
        reset = e.get("reset_kwargs") if isinstance(e, dict) else None
        seed = reset.get("seed") if isinstance(reset, dict) else None
        if isinstance(seed, list) and len(seed) == 1:  # ManiSkill's RecordEpisode stores [seed]
            seed = seed[0]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise MangoError(f"{json_path}: episodes[{n}].reset_kwargs.seed is {seed!r}, not a seed")
        options = reset.get("options")
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise MangoError(f"{json_path}: episodes[{n}].reset_kwargs.options is not an object")
        resets.append({"seed": seed, "options": options})
    return EpisodeResets(info["env_id"], kwargs, steps, tuple(resets))
