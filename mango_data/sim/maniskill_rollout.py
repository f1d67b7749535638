"""Closed-loop episodes of a multi-arm ManiSkill task, each env in its own worker process, stepped in lockstep.

A :class:`RolloutPool` holds ``workers`` envs. Each step the caller sends every active env its joint action (one dict
``{uid: action}``), all envs step at once, and each answers with what the agents see: every arm's proprioception
(``qpos ‖ qvel``, as :mod:`mango_data.sources.maniskill` reads it from a trajectory file) and, when the run sees
images, each arm's own camera frame resized exactly as the converter resizes them
(:func:`mango_data.images.resize_frames`), plus the task's ``success``. Actions are clipped to the env's
action space. Slot 0's env lives in this process, the others' in spawned workers
(:mod:`mango_data.sim.lockstep`); with one worker everything stays here.

The envs are made as the demonstrations' ``.json`` says (``env_kwargs``, checked by ``checked_env_kwargs``: ManiSkill's
mode and camera-size arguments only, ``robot_uids`` turned back into a tuple); ``maniskill_record.make_env`` registers
Mango's own tasks, and an id ending in ``-rf`` imports RoboFactory (its package registers those). RoboFactory's
``.json`` records ``config``, a path to a scene file on the generating machine; it is never passed on (nothing read
from a file may make the simulator read a file), only its scene's name (``table`` of ``…/table/lift_barrier.yaml``),
from which RoboFactory reads its own installed config. RoboFactory's scene builders draw from NumPy's global
generator, so its envs are made and reset inside ``numpy_seeded`` (one scene per seed, the caller's state restored).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.images import DEFAULT_FIT, resize_frames
from mango_data.sim import maniskill_record as record
from mango_data.sim.lockstep import Lockstep


@dataclass(frozen=True)
class RolloutSpec:
    env_id: str
    env_kwargs: dict  # what gym.make is given (``checked_env_kwargs`` of a trajectory .json's)
    max_episode_steps: int  # the time limit of one episode
    uids: tuple[str, ...]  # the agents, in the run's order
    cameras: tuple[str | None, ...]  # per agent: the camera whose frames it sees (None: none)
    image_size: int  # S: frames are resized to S×S (0: the agents see no frames)
    image_fit: str = DEFAULT_FIT  # how a non-square frame becomes square: the run's dataset's (params.image_fit)


@dataclass
class AgentView:
    """What the agents see after a reset or a step."""

    proprio: tuple[np.ndarray, ...]  # per agent float32 [D_k]: qpos ‖ qvel
    images: tuple[np.ndarray, ...] | None  # per agent uint8 [S, S, 3], or None
    success: bool  # the task's success flag
    done: bool  # terminated or truncated


# What a demonstrations' .json may pass to gym.make: ManiSkill's BaseEnv mode selectors and switches (a plain name, a
# number or a flag each), RoboFactory's ``scene`` name and robot noise, and the cameras' sizes. Paths (RoboFactory's
# ``config``, shader directories) and anything else are not: a file must not make the simulator read elsewhere.
NAME_KWARGS = ("obs_mode", "control_mode", "reward_mode", "render_mode", "sim_backend", "render_backend", "scene")
VALUE_KWARGS = ("robot_init_qpos_noise", "enable_shadow", "reconfiguration_freq", "parallel_in_single_scene",
                "num_envs")  # fmt: skip
CAMERA_KWARGS = ("sensor_configs", "human_render_camera_configs", "viewer_camera_configs")
CAMERA_KEYS = ("width", "height", "fov", "near", "far", "shader_pack")


def checked_env_kwargs(env_id: str, kwargs: dict, where: str) -> dict[str, Any]:
    """The ``env_kwargs`` a demonstrations' .json (``where``) records, as Mango passes them to ``gym.make``: every
    key checked against what may be passed (a one-line MangoError naming the key otherwise), ``robot_uids`` a
    tuple, and RoboFactory's ``config`` path replaced by its scene's name."""
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        what = f"env_info.env_kwargs.{key}"
        if key == "config":
            scene = Path(value).parent.name if isinstance(value, str) else ""
            if env_id.endswith("-rf") and scene and "$" not in scene and "{" not in scene:
                out.setdefault("scene", files.component(scene, f"{what}'s scene", where))
        elif key == "robot_uids":
            if not (isinstance(value, list | tuple) and value and all(isinstance(u, str) for u in value)):
                raise MangoError(f"{where}: {what} is not a list of robot names")
            out[key] = tuple(files.component(u, what, where) for u in value)  # ManiSkill: a tuple is several robots
        elif key in NAME_KWARGS:
            out[key] = files.component(value, what, where)
        elif key in VALUE_KWARGS:
            if isinstance(value, bool) or (isinstance(value, int | float) and math.isfinite(value)):
                out[key] = value
            else:
                raise MangoError(f"{where}: {what} is {value!r}, not a number or true/false")
            if key == "num_envs" and value != 1:
                raise MangoError(f"{where}: {what} is {value!r}; closed-loop evaluation runs one env per worker")
        elif key in CAMERA_KWARGS:
            out[key] = _camera_kwargs(value, what, where)
        else:
            allowed = ", ".join(("robot_uids", "config", *NAME_KWARGS, *VALUE_KWARGS, *CAMERA_KWARGS))
            raise MangoError(f"{where}: {what} is not an argument Mango passes to the env (it passes {allowed})")
    return out


def _camera_kwargs(value: object, what: str, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise MangoError(f"{where}: {what} is not an object")
    for k, v in value.items():
        if k not in CAMERA_KEYS:
            raise MangoError(f"{where}: {what}.{k} is not a camera setting Mango passes ({', '.join(CAMERA_KEYS)})")
        if k == "shader_pack":
            files.component(v, f"{what}.{k}", where)
        elif isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise MangoError(f"{where}: {what}.{k} is {v!r}, not a positive number")
    return dict(value)


@contextlib.contextmanager
def numpy_seeded(env_id: str, seed: int) -> Iterator[None]:
    """For RoboFactory's envs (``*-rf``), NumPy's global generator seeded with ``seed`` inside the block and restored
    after it: their scene builders draw the objects' placement from it, not from the env's seeded generator (its
    own evaluation script seeds it before it makes the env), so a reset is then one scene per seed, in any worker,
    whatever ran before. Other envs: nothing."""
    if not env_id.endswith("-rf"):
        yield
        return
    state = np.random.get_state()
    try:
        np.random.seed(seed % 2**32)
        yield
    finally:
        np.random.set_state(state)


class EnvSlot:
    """One env in this process."""

    def __init__(self, spec: RolloutSpec) -> None:
        import torch

        if mp.parent_process() is not None:
            torch.set_num_threads(1)  # a worker process: one core per simulator (the caller's threads are its own)
        what = f"evaluating on {spec.env_id}"
        record.require_maniskill(what)
        if spec.env_id.endswith("-rf"):
            try:
                import robofactory  # noqa: F401  (registers the *-rf envs)
            except ImportError:
                raise MangoError(f"--env {spec.env_id}: RoboFactory's envs need its package (robofactory, from "
                                 f"its git tree on PYTHONPATH, and its assets)") from None  # fmt: skip
        self.spec = spec
        with numpy_seeded(spec.env_id, 0):
            self.env = record.make_env(spec.env_id, dict(spec.env_kwargs), spec.max_episode_steps, what)
        space = self.env.action_space
        names = list(space.keys())
        missing = [u for u in spec.uids if u not in names]
        if missing:
            raise MangoError(f"{spec.env_id}: has no agent {missing[0]} (its agents: {', '.join(names)})")
        self.bounds = {u: (space[u].low, space[u].high) for u in spec.uids}

    def reset(self, reset_kwargs: dict) -> AgentView:
        """The episode ``reset_kwargs`` gives, in a rebuilt physics scene (``reconfigure``: no contact state carried
        over from the previous episode, so an episode does not depend on which worker ran what before)."""
        options = {**(reset_kwargs.get("options") or {}), "reconfigure": True}
        with numpy_seeded(self.spec.env_id, int(reset_kwargs["seed"])):
            obs, _ = self.env.reset(seed=reset_kwargs["seed"], options=options)
        return self._view(obs, {}, False, False)

    def step(self, action: dict[str, np.ndarray]) -> AgentView:
        clipped = {u: np.clip(np.asarray(a, np.float32), *self.bounds[u]).astype(np.float32)
                   for u, a in action.items()}  # fmt: skip
        obs, _, terminated, truncated, info = self.env.step(clipped)
        return self._view(obs, info, bool(record.to_numpy(terminated)), bool(record.to_numpy(truncated)))

    def _view(self, obs: dict, info: dict, terminated: bool, truncated: bool) -> AgentView:
        proprio = tuple(np.concatenate([record.to_numpy(obs["agent"][u]["qpos"]).astype(np.float32),
                                        record.to_numpy(obs["agent"][u]["qvel"]).astype(np.float32)])
                        for u in self.spec.uids)  # fmt: skip
        images = None
        if self.spec.image_size:
            images = []
            for cam in self.spec.cameras:
                try:
                    frame = record.to_numpy(obs["sensor_data"][cam]["rgb"])
                except KeyError:
                    raise MangoError(f"{self.spec.env_id}: the observation has no camera {cam!r}") from None
                images.append(resize_frames(np.ascontiguousarray(frame, np.uint8)[None], self.spec.image_size,
                                            self.spec.image_fit)[0])  # fmt: skip
            images = tuple(images)
        success = bool(record.to_numpy(info.get("success", False)))
        return AgentView(proprio, images, success, terminated or truncated)

    def close(self) -> None:
        self.env.close()


class RolloutPool:
    """``workers`` envs, one per worker of a :class:`~mango_data.sim.lockstep.Lockstep` (slot 0 in this process);
    ``run`` addresses them by slot number and steps them all at once."""

    def __init__(self, spec: RolloutSpec, workers: int) -> None:
        if workers < 1:
            raise MangoError(f"--workers {workers}: need at least 1")
        self.group = Lockstep(EnvSlot, [(spec,)] * workers, spec.env_id)

    @property
    def size(self) -> int:
        return self.group.size

    def run(self, commands: dict[int, tuple[str, Any]]) -> dict[int, AgentView]:
        """Send each slot its command (("reset", reset_kwargs) or ("step", action)) and gather the views."""
        return self.group.call({slot: (command, (arg,)) for slot, (command, arg) in commands.items()})

    def close(self) -> None:
        self.group.close()

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
