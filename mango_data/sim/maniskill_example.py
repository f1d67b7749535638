"""A small genuine multi-agent ManiSkill3 trajectory file, recorded from the built-in ``TwoRobotStackCube-v1``.

The env is made with ``robot_uids=("panda", "panda")``, ``obs_mode="rgb"``, ``control_mode="pd_joint_pos"``,
``sensor_configs=dict(width=64, height=64)`` and ``sim_backend="cpu"``; its agents are ``panda-0`` and ``panda-1``
and its only sensor camera is ``base_camera`` (a fixed world camera, so Mango treats it as global). ManiSkill's own
``RecordEpisode`` cannot record a dict action space, so this module has its own recorder. It writes the layout that
RoboFactory's ``RecordEpisodeMA`` writes and :mod:`mango_data.sources.maniskill` reads:

- ``traj_<n>`` (0-based, one group per episode) holding
  ``actions/<uid>`` (T, 8) float32: 7 absolute arm joint targets and the gripper command in [-1, 1];
  ``obs/agent/<uid>/qpos`` and ``qvel`` (T+1, 9) float32; ``obs/extra/<key>`` (T+1, ...) float32;
  ``obs/sensor_param/<camera>/{extrinsic_cv, cam2world_gl, intrinsic_cv}`` (T+1, ...) float32;
  ``obs/sensor_data/<camera>/rgb`` (T+1, 64, 64, 3) uint8 (gzip level 5); ``terminated``, ``truncated``,
  ``success`` (T,) bool (and ``fail`` if the task reports it).
- Observation 0 is the reset observation; ``actions[t]`` leads from observation t to observation t+1. Episodes are
  T steps long and the env's time limit is T, so ``truncated`` is true on the last step.
- A ``.json`` with the same basename: ``env_info: {env_id, env_kwargs, max_episode_steps}`` and one entry per
  episode, ``{episode_id, episode_seed, control_mode: {uid: mode}, elapsed_steps, reset_kwargs: {options, seed},
  success}`` (``success`` of the last step). To replay an episode, ``gym.make(env_id, **env_kwargs,
  max_episode_steps=...)`` with ``robot_uids`` turned back into a tuple (JSON has no tuples, and ManiSkill only
  treats a tuple as several robots), then ``env.reset(**reset_kwargs)`` and step the recorded actions.

The actions do not solve the task: each arm's joint targets are its reset pose plus a smooth seeded offset (a sum
of three sinusoids per joint, up to about 0.25 rad), clipped to the joint limits, and each gripper opens and closes
along a seeded cosine. Episode n is reset with seed ``seed + n`` and its actions come from the same seed, so a file
is a function of (episodes, steps, seed).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mango_data import files
from mango_data.errors import MangoError

NAME = "maniskill-two-robot"
ENV_ID = "TwoRobotStackCube-v1"
ENV_KWARGS: dict[str, Any] = {
    "robot_uids": ("panda", "panda"),
    "obs_mode": "rgb",
    "control_mode": "pd_joint_pos",
    "sensor_configs": {"width": 64, "height": 64},
    "sim_backend": "cpu",
}
NEEDS = ("needs the maniskill extra: pip install -e '.[maniskill]' and a Vulkan driver, e.g. Mesa 25 from "
         "bookworm-backports (apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)")  # fmt: skip
IMAGE_KEYS = ("rgb", "depth", "segmentation")  # sensor_data arrays written with gzip, as ManiSkill does
GZIP_LEVEL = 5
ARM_JOINTS = 7


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@contextmanager
def _quiet_maniskill() -> Iterator[None]:
    """Silence ManiSkill's expected warnings (("panda", "panda") is not in the task's list of robots; no CUDA render
    device on a CPU machine) while the env is made."""
    try:
        from mani_skill.utils.logging_utils import logger as log  # named "mani_skill " (with a space)
    except ImportError:
        log = logging.getLogger("mani_skill ")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def require_maniskill() -> None:
    """Raise MangoError (one line, saying what to install) unless ManiSkill imports and SAPIEN can render."""
    try:
        import gymnasium  # noqa: F401
        import mani_skill.envs  # noqa: F401  (registers the environments)
        import sapien
    except ImportError as exc:
        raise MangoError(f"the {NAME} example {NEEDS} ({_one_line(exc)})") from None
    try:
        sapien.render.RenderSystem()
    except RuntimeError as exc:
        raise MangoError(f"the {NAME} example cannot render ({_one_line(exc)}): it {NEEDS}") from None


def _numpy(x: Any) -> np.ndarray:
    """An env value (a batched torch tensor, num_envs=1) as a numpy array without the batch axis."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim >= 1 and x.shape[0] == 1 else x


def _flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = _numpy(value)
    return out


class JointTargetNoise:
    """Deterministic smooth actions for one agent: reset joint targets plus seeded sinusoids, gripper cosine."""

    def __init__(self, home: np.ndarray, low: np.ndarray, high: np.ndarray, rng: np.random.Generator) -> None:
        self.home = home[:ARM_JOINTS].astype(np.float64)
        self.low, self.high = low.astype(np.float64), high.astype(np.float64)
        self.amplitude = rng.uniform(0.0, 0.25 / 3, size=(3, ARM_JOINTS))  # three sinusoids: at most 0.25 rad
        self.frequency = rng.uniform(0.01, 0.08, size=(3, ARM_JOINTS))  # cycles per control step
        self.phase = rng.uniform(0.0, 2 * np.pi, size=(3, ARM_JOINTS))
        self.grip_frequency = rng.uniform(0.02, 0.06)
        self.grip_phase = rng.uniform(0.0, 2 * np.pi)

    def __call__(self, t: int) -> np.ndarray:
        wave = self.amplitude * (np.sin(2 * np.pi * self.frequency * t + self.phase) - np.sin(self.phase))
        arm = self.home + wave.sum(axis=0)  # starts at the reset pose (offset 0 at t=0)
        grip = np.cos(2 * np.pi * self.grip_frequency * t + self.grip_phase)
        return np.clip(np.append(arm, grip), self.low, self.high).astype(np.float32)


def _make_env(max_episode_steps: int) -> Any:
    import gymnasium

    try:
        with _quiet_maniskill():
            return gymnasium.make(ENV_ID, max_episode_steps=max_episode_steps, **ENV_KWARGS)
    except RuntimeError as exc:
        text = _one_line(exc)
        if any(w in text.lower() for w in ("vk::", "vulkan", "render")):
            raise MangoError(f"the {NAME} example cannot render ({text}): it {NEEDS}") from None
        raise MangoError(f"{ENV_ID}: cannot be made ({text})") from None


class _Episode:
    """The buffers of one episode: observations (T+1), actions and flags (T)."""

    def __init__(self, obs: dict) -> None:
        self.obs: dict[str, list[np.ndarray]] = {k: [v] for k, v in _flatten(obs).items()}
        self.actions: dict[str, list[np.ndarray]] = {}
        self.flags: dict[str, list[bool]] = {"terminated": [], "truncated": [], "success": []}

    def add(self, action: dict[str, np.ndarray], obs: dict, terminated: Any, truncated: Any, info: dict) -> None:
        for uid, a in action.items():
            self.actions.setdefault(uid, []).append(a)
        flat = _flatten(obs)
        if flat.keys() != self.obs.keys():
            raise MangoError(f"{ENV_ID}: the observation keys changed during an episode")
        for k, v in flat.items():
            self.obs[k].append(v)
        self.flags["terminated"].append(bool(_numpy(terminated)))
        self.flags["truncated"].append(bool(_numpy(truncated)))
        self.flags["success"].append(bool(_numpy(info.get("success", False))))
        if "fail" in info:
            self.flags.setdefault("fail", []).append(bool(_numpy(info["fail"])))

    def write(self, group: Any, uids: list[str]) -> None:
        for uid in uids:
            group.create_dataset(f"actions/{uid}", data=np.stack(self.actions[uid]).astype(np.float32))
            for key in ("qpos", "qvel"):
                if f"agent/{uid}/{key}" not in self.obs:
                    raise MangoError(f"{ENV_ID}: the observation has no agent/{uid}/{key}")
        group.create_group("obs/extra")
        for key, frames in self.obs.items():
            x = np.stack(frames)
            name = key.rsplit("/", 1)[-1]
            if key.startswith("sensor_data/") and name in IMAGE_KEYS:
                group.create_dataset(f"obs/{key}", data=x, compression="gzip", compression_opts=GZIP_LEVEL)
            else:
                group.create_dataset(f"obs/{key}", data=x.astype(np.float32) if x.dtype.kind == "f" else x)
        for key, values in self.flags.items():
            group.create_dataset(key, data=np.asarray(values, dtype=bool))


def _temp_beside(path: Path) -> Path:
    """An empty temporary file beside ``path``, with the permissions a new file would get (mkstemp makes it 0600)."""
    fd, tmp = files.temporary_file(path)
    os.close(fd)
    return tmp


def make_maniskill_example(
    out: str | Path,
    episodes: int = 2,
    episode_rows: int = 20,
    seed: int = 0,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Record ``episodes`` episodes of ``episode_rows`` steps (T actions, T+1 observations) of
    ``TwoRobotStackCube-v1`` into ``out`` (.h5) and its .json. Written to temporary names and renamed, so neither file
    is ever partial. Returns the path of the .h5."""
    if episodes < 1 or episode_rows < 1:
        raise MangoError(f"the {NAME} example needs at least 1 episode of at least 1 step "
                         f"(got {episodes} x {episode_rows})")  # fmt: skip
    out = Path(out)
    if out.suffix != ".h5":
        raise MangoError(f"{out}: the {NAME} example file must end in .h5 (ManiSkill's trajectory format)")
    meta_path = out.with_suffix(".json")
    for p in (out, meta_path):
        if p.exists() and not force:
            raise MangoError(f"{p}: already exists; pass --force to overwrite it")
        if p.is_dir():
            raise MangoError(f"{p}: is a directory")
    require_maniskill()
    import h5py

    out.parent.mkdir(parents=True, exist_ok=True)
    env = _make_env(episode_rows)
    tmp_h5, tmp_json = _temp_beside(out), _temp_beside(meta_path)
    try:
        base = env.unwrapped
        space = env.action_space
        uids = list(space.keys())
        control_mode = {uid: str(mode) for uid, mode in base.agent.control_mode.items()}
        total, done = episodes * episode_rows, 0
        entries = []
        with h5py.File(tmp_h5, "w") as f:
            for ep in range(episodes):
                episode_seed = seed + ep
                reset_kwargs = {"options": {}, "seed": episode_seed}
                obs, _ = env.reset(**reset_kwargs)
                rng = np.random.default_rng(episode_seed)
                policy = {uid: JointTargetNoise(_numpy(obs["agent"][uid]["qpos"]), space[uid].low, space[uid].high,
                                                rng) for uid in uids}  # fmt: skip
                record = _Episode(obs)
                for t in range(episode_rows):
                    action = {uid: policy[uid](t + 1) for uid in uids}
                    obs, _, terminated, truncated, info = env.step(action)
                    record.add(action, obs, terminated, truncated, info)
                    done += 1
                    if progress is not None:
                        progress(done, total)
                record.write(f.create_group(f"traj_{ep}"), uids)
                entries.append({
                    "episode_id": ep,
                    "episode_seed": episode_seed,
                    "control_mode": control_mode,
                    "elapsed_steps": episode_rows,
                    "reset_kwargs": reset_kwargs,
                    "success": record.flags["success"][-1],
                })  # fmt: skip
        import mani_skill

        meta = {
            "env_info": {
                "env_id": ENV_ID,
                "env_kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in ENV_KWARGS.items()},
                "max_episode_steps": episode_rows,
            },
            "commit_info": None,
            "episodes": entries,
            "source_type": "mango-example",
            "source_desc": (f"mango-data example {NAME}: seeded smooth joint-target noise around each arm's reset "
                            f"pose (not a solver), mani_skill {getattr(mani_skill, '__version__', '?')}"),
        }  # fmt: skip
        tmp_json.write_text(json.dumps(meta, indent=2))
        os.replace(tmp_json, meta_path)
        os.replace(tmp_h5, out)
    except OSError as exc:
        raise MangoError(f"{out}: cannot be written ({_one_line(exc)})") from None
    finally:
        env.close()
        tmp_h5.unlink(missing_ok=True)
        tmp_json.unlink(missing_ok=True)
    return out
