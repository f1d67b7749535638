"""Recording ManiSkill3 multi-agent episodes in the trajectory layout RoboFactory's ``RecordEpisodeMA`` writes (and
:mod:`mango_data.sources.maniskill` reads). ManiSkill's own ``RecordEpisode`` cannot record a dict action space.

- ``traj_<n>`` (0-based, one group per episode) holding
  ``actions/<uid>`` (T, 8): 7 absolute arm joint targets and the gripper command in [-1, 1];
  ``obs/agent/<uid>/qpos`` and ``qvel`` (T+1, 9) float32; ``obs/extra/<key>`` (T+1, ...) float32;
  ``obs/sensor_param/<camera>/{extrinsic_cv, cam2world_gl, intrinsic_cv}`` (T+1, ...) float32;
  ``obs/sensor_data/<camera>/rgb`` (T+1, H, W, 3) uint8 (gzip level 5); ``terminated``, ``truncated``,
  ``success`` (T,) bool (and ``fail`` if the task reports it).
- Observation 0 is the reset observation; ``actions[t]`` leads from observation t to observation t+1.
- A ``.json`` with the same basename: ``env_info: {env_id, env_kwargs, max_episode_steps}`` and one entry per
  episode, ``{episode_id, episode_seed, control_mode: {uid: mode}, elapsed_steps, reset_kwargs: {options, seed},
  success}``. To replay an episode, ``gym.make(env_id, **env_kwargs, max_episode_steps=...)`` with ``robot_uids``
  turned back into a tuple (JSON has no tuples, and ManiSkill only treats a tuple as several robots), then
  ``env.reset(**reset_kwargs)`` and step the recorded actions.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mango_data import files
from mango_data.errors import MangoError, one_line

NEEDS = ("needs the maniskill extra: pip install -e '.[maniskill]' and a Vulkan driver, e.g. Mesa 25 from "
         "bookworm-backports (apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)")  # fmt: skip
IMAGE_KEYS = ("rgb", "depth", "segmentation")  # sensor_data arrays written with gzip, as ManiSkill does
GZIP_LEVEL = 5


@contextmanager
def quiet_maniskill() -> Iterator[None]:
    """Silence ManiSkill's expected warnings (("panda", "panda") is not in a task's list of robots; no CUDA render
    device on a CPU machine) while an env is made."""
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


def require_maniskill(what: str) -> None:
    """Raise MangoError (one line, saying what to install) unless ManiSkill imports and SAPIEN can render; ``what``
    names the thing that needs it ("the maniskill-two-robot example", "collecting MangoLiftBarrier-v1")."""
    try:
        import gymnasium  # noqa: F401
        import mani_skill.envs  # noqa: F401  (registers the environments)
        import sapien
    except ImportError as exc:
        raise MangoError(f"{what} {NEEDS} ({one_line(exc)})") from None
    try:
        sapien.render.RenderSystem()
    except RuntimeError as exc:
        raise MangoError(f"{what} cannot render ({one_line(exc)}): it {NEEDS}") from None


def make_env(env_id: str, env_kwargs: dict[str, Any], max_episode_steps: int, what: str) -> Any:
    """``gymnasium.make`` of a ManiSkill env (Mango's own tasks registered first), with its errors as one line."""
    import gymnasium

    from mango_data.sim import maniskill_tasks

    if env_id in maniskill_tasks.ENV_IDS:
        maniskill_tasks.register()

    try:
        with quiet_maniskill():
            return gymnasium.make(env_id, max_episode_steps=max_episode_steps, **env_kwargs)
    except RuntimeError as exc:
        text = one_line(exc)
        if any(w in text.lower() for w in ("vk::", "vulkan", "render")):
            raise MangoError(f"{what} cannot render ({text}): it {NEEDS}") from None
        raise MangoError(f"{env_id}: cannot be made ({text})") from None


def json_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` as the .json stores them (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in env_kwargs.items()}


def to_numpy(x: Any) -> np.ndarray:
    """An env value (a batched torch tensor, num_envs=1) as a numpy array without the batch axis."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim >= 1 and x.shape[0] == 1 else x


def flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = to_numpy(value)
    return out


class EpisodeRecord:
    """The buffers of one episode: observations (T+1), actions and flags (T). Plain arrays, so a worker process
    can send it to the one that writes the file."""

    def __init__(self, obs: dict, env_id: str, action_dtype: type = np.float32) -> None:
        self.env_id = env_id
        self.action_dtype = action_dtype
        self.obs: dict[str, list[np.ndarray]] = {k: [v] for k, v in flatten(obs).items()}
        self.actions: dict[str, list[np.ndarray]] = {}
        self.flags: dict[str, list[bool]] = {"terminated": [], "truncated": [], "success": []}

    @property
    def steps(self) -> int:
        return len(self.flags["success"])

    @property
    def success(self) -> bool:
        """The last step's success flag (ManiSkill's ``success`` in the episode's json entry)."""
        return bool(self.flags["success"] and self.flags["success"][-1])

    def add(self, action: dict[str, np.ndarray], obs: dict, terminated: Any, truncated: Any, info: dict) -> None:
        for uid, a in action.items():
            self.actions.setdefault(uid, []).append(np.asarray(a))
        flat = flatten(obs)
        if flat.keys() != self.obs.keys():
            raise MangoError(f"{self.env_id}: the observation keys changed during an episode")
        for k, v in flat.items():
            self.obs[k].append(v)
        self.flags["terminated"].append(bool(to_numpy(terminated)))
        self.flags["truncated"].append(bool(to_numpy(truncated)))
        self.flags["success"].append(bool(to_numpy(info.get("success", False))))
        if "fail" in info:
            self.flags.setdefault("fail", []).append(bool(to_numpy(info["fail"])))

    def write(self, group: Any, uids: list[str]) -> None:
        if not self.steps:
            raise MangoError(f"{self.env_id}: an episode without a single step cannot be written")
        for uid in uids:
            group.create_dataset(f"actions/{uid}", data=np.stack(self.actions[uid]).astype(self.action_dtype))
            for key in ("qpos", "qvel"):
                if f"agent/{uid}/{key}" not in self.obs:
                    raise MangoError(f"{self.env_id}: the observation has no agent/{uid}/{key}")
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


def check_outputs(out: Path, force: bool, what: str) -> Path:
    """The .json beside ``out`` (.h5), after refusing a wrong suffix, a directory, or an existing file without
    ``force``."""
    if out.suffix != ".h5":
        raise MangoError(f"{out}: {what} must be an .h5 file (ManiSkill's trajectory format)")
    meta_path = out.with_suffix(".json")
    for p in (out, meta_path):
        if p.is_dir():
            raise MangoError(f"{p}: is a directory")
        if (p.exists() or p.is_symlink()) and not force:
            raise MangoError(f"{p}: already exists; pass --force to overwrite it")
    return meta_path


def temp_beside(path: Path) -> Path:
    """An empty temporary file beside ``path``, with the permissions a new file would get (mkstemp makes it 0600)."""
    fd, tmp = files.temporary_file(path)
    os.close(fd)
    return tmp


def publish(out: Path, records: list[EpisodeRecord], entries: list[dict], env_info: dict, source: dict,
            uids: list[str]) -> None:  # fmt: skip
    """Write the .h5 (one ``traj_<n>`` per record) and its .json to temporary names beside ``out``, then rename
    both into place: neither file is ever partial, and nothing else is touched."""
    import h5py

    meta_path = out.with_suffix(".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_h5, tmp_json = temp_beside(out), temp_beside(meta_path)
    try:
        with h5py.File(tmp_h5, "w") as f:
            for n, record in enumerate(records):
                record.write(f.create_group(f"traj_{n}"), uids)
        meta = {"env_info": env_info, "commit_info": None, "episodes": entries, **source}
        tmp_json.write_text(json.dumps(meta, indent=2))
        os.replace(tmp_json, meta_path)
        os.replace(tmp_h5, out)
    except OSError as exc:
        raise MangoError(f"{out}: cannot be written ({one_line(exc)})") from None
    finally:
        tmp_h5.unlink(missing_ok=True)
        tmp_json.unlink(missing_ok=True)
