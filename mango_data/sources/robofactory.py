"""RoboFactory's per-agent Diffusion Policy zarr files (``<task>_Agent<i>_<n>.zarr``, written with zarr 2.18).

``script/parse_pkl_to_zarr_dp.py`` writes one zarr per agent: ``data/head_camera`` (N, 3, H, W) uint8 (NCHW, that
agent's ``head_camera_agent<i>``), ``data/state``, ``data/action`` and ``data/tcp_action`` (N, 8) float32 (all three the
commanded joint action at t: RoboFactory's "state" is the action, not the measured qpos) and ``meta/episode_ends``
(M,) int64, cumulative. The final observation of each demo is dropped by RoboFactory's pipeline, so an episode of T
rows has T actions; its last row has no successor (``valid`` false). The agents' files are given together and must
cut the same rows into the same episodes.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from mango_data.errors import MangoError
from mango_data.sources import Camera, FrameReader, MultiEntitySource, SourceFile, check_finite

FORMAT = "robofactory-dp-zarr"
AGENT_FILE = re.compile(r"^(?P<task>.+)_Agent(?P<agent>\d+)_(?P<num>\d+)\.zarr$")


def dir_identity(path: Path, fmt: str) -> SourceFile:
    """sha256 over a directory store: every file's relative path and bytes, in sorted order."""
    digest, size = hashlib.sha256(), 0
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        data = f.read_bytes()
        digest.update(f.relative_to(path).as_posix().encode() + b"\0" + len(data).to_bytes(8, "little"))
        digest.update(data)
        size += len(data)
    return SourceFile(name=path.name, sha256=digest.hexdigest(), bytes=size, format=fmt)


def _open(path: Path) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises assorted errors for a damaged store's metadata
        raise MangoError(f"{path}: not a readable zarr store: {type(exc).__name__}: {exc}") from None


def _array(group: zarr.Group, key: str, where: str) -> zarr.Array:
    try:
        item = group[key]
    except KeyError:
        raise MangoError(f"{where}: missing '{key}'") from None
    except Exception as exc:  # zarr surfaces broken metadata as assorted errors
        raise MangoError(f"{where}: '{key}' cannot be opened ({type(exc).__name__}: {exc})") from None
    if not isinstance(item, zarr.Array):
        raise MangoError(f"{where}: '{key}' is a group, expected an array")
    return item


def _read(group: zarr.Group, key: str, where: str) -> np.ndarray:
    try:
        return _array(group, key, where)[...]
    except MangoError:
        raise
    except Exception as exc:  # a corrupt chunk surfaces as whatever the codec raises
        raise MangoError(f"{where}: '{key}' cannot be decoded ({type(exc).__name__}: {exc})") from None


@dataclass(frozen=True)
class DPZarrFrames(FrameReader):
    """Frames of agent i's ``data/head_camera`` (camera ``head_camera_agent<i>``), NCHW turned NHWC."""

    paths: tuple[str, ...]  # per agent
    episode_ends: tuple[int, ...]

    def read(self, camera: str, episode: int) -> np.ndarray:
        agent = int(camera.removeprefix("head_camera_agent"))
        lo = self.episode_ends[episode - 1] if episode else 0
        hi = self.episode_ends[episode]
        z = _array(_open(Path(self.paths[agent])), "data/head_camera", self.paths[agent])
        try:
            frames = z[lo:hi]
        except Exception as exc:
            raise MangoError(f"{self.paths[agent]}: 'data/head_camera' cannot be decoded "
                             f"({type(exc).__name__}: {exc})") from None  # fmt: skip
        return np.ascontiguousarray(frames.transpose(0, 2, 3, 1))


def load_dp_zarr(paths: list[Path]) -> MultiEntitySource:
    named = []
    for p in paths:
        m = AGENT_FILE.match(p.name)
        if not m:
            raise MangoError(f"{p}: not named like RoboFactory's per-agent zarr (<task>_Agent<i>_<n>.zarr)")
        named.append((int(m.group("agent")), m.group("task"), m.group("num"), p))
    named.sort()
    where = ", ".join(str(p) for *_, p in named)
    if [i for i, *_ in named] != list(range(len(named))) or len({(t, n) for _, t, n, _ in named}) != 1:
        raise MangoError(f"{where}: give every agent's file of one task once (Agent0, Agent1, … of the same "
                         "<task> and <n>)")  # fmt: skip
    task = named[0][1]
    obs, actions, cameras, files = [], [], [], []
    ends = None
    for i, _, _, p in named:
        if not p.is_dir():
            raise MangoError(f"{p}: not a zarr directory store")
        g = _open(p)
        e = _read(g, "meta/episode_ends", str(p)).astype(np.int64)
        state = _read(g, "data/state", str(p))
        action = _read(g, "data/action", str(p))
        camera = _array(g, "data/head_camera", str(p))
        if e.ndim != 1 or len(e) == 0 or np.any(np.diff(e) <= 0) or e[0] <= 0:
            raise MangoError(f"{p}: 'meta/episode_ends' {e[:4]}… is not increasing cumulative episode ends")
        n = int(e[-1])
        for key, x in (("data/state", state), ("data/action", action)):
            if x.ndim != 2 or x.shape[0] != n:
                raise MangoError(f"{p}: '{key}' has shape {x.shape}; expected ({n}, D) (episode_ends end at {n})")
        if camera.dtype != np.uint8 or camera.ndim != 4 or camera.shape[0] != n or camera.shape[1] != 3:
            raise MangoError(f"{p}: 'data/head_camera' is {camera.dtype} {camera.shape}; expected uint8 ({n}, 3, H, W)")
        if ends is None:
            ends = e
        elif not np.array_equal(ends, e):
            raise MangoError(f"{p}: 'meta/episode_ends' differ from {named[0][3].name}'s; the agents' files must "
                             "hold the same episodes")  # fmt: skip
        s32, a32 = state.astype(np.float32), action.astype(np.float32)
        check_finite(s32, "data/state", str(p))
        check_finite(a32, "data/action", str(p))
        obs.append(s32)
        actions.append(a32)
        cameras.append(Camera(f"head_camera_agent{i}", i, int(camera.shape[2]), int(camera.shape[3])))
        files.append(dir_identity(p, FORMAT))
    assert ends is not None
    valid = np.ones(int(ends[-1]), dtype=bool)
    valid[ends - 1] = False
    names = tuple(f"Agent{i}" for i in range(len(named)))
    return MultiEntitySource(
        files=tuple(files),
        agent_names=names,
        obs=tuple(obs),
        obs_names=tuple(tuple(f"{n}/state_{j}" for j in range(o.shape[1])) for n, o in zip(names, obs, strict=True)),
        actions=tuple(actions),
        valid=valid,
        success=np.zeros(int(ends[-1]), dtype=bool),
        episode_ends=ends,
        cameras=tuple(cameras),
        frames=DPZarrFrames(tuple(str(p) for *_, p in named), tuple(int(x) for x in ends)),
        env_id=task if task.endswith("-rf") else None,
        name=task,
        format=FORMAT,
        where=where,
    )
