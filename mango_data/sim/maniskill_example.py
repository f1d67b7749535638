"""A small genuine multi-agent ManiSkill3 trajectory file, recorded from the built-in ``TwoRobotStackCube-v1``.

The env is made with ``robot_uids=("panda", "panda")``, ``obs_mode="rgb"``, ``control_mode="pd_joint_pos"``,
``sensor_configs=dict(width=64, height=64)`` and ``sim_backend="cpu"``; its agents are ``panda-0`` and ``panda-1``
and its only sensor camera is ``base_camera`` (a fixed world camera, so Mango treats it as global). The file has the
layout RoboFactory's ``RecordEpisodeMA`` writes (:mod:`mango_data.sim.maniskill_record`). Episodes are T steps long
and the env's time limit is T, so ``truncated`` is true on the last step.

The actions do not solve the task (``mango-data collect TwoRobotStackCube-v1`` records a planner that does): each
arm's joint targets are its reset pose plus a smooth seeded offset (a sum of three sinusoids per joint, up to about
0.25 rad), clipped to the joint limits, and each gripper opens and closes along a seeded cosine. Episode n is reset
with seed ``seed + n`` and its actions come from the same seed, so a file is a function of (episodes, steps, seed).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mango_data.errors import MangoError
from mango_data.sim import maniskill_record as record

NAME = "maniskill-two-robot"
ENV_ID = "TwoRobotStackCube-v1"
ENV_KWARGS: dict[str, Any] = {
    "robot_uids": ("panda", "panda"),
    "obs_mode": "rgb",
    "control_mode": "pd_joint_pos",
    "sensor_configs": {"width": 64, "height": 64},
    "sim_backend": "cpu",
}
ARM_JOINTS = 7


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


def require_maniskill() -> None:
    """Raise MangoError (one line, saying what to install) unless ManiSkill imports and SAPIEN can render."""
    record.require_maniskill(f"the {NAME} example")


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
    record.check_outputs(out, force, f"the {NAME} example file")
    require_maniskill()
    env = record.make_env(ENV_ID, ENV_KWARGS, episode_rows, f"the {NAME} example")
    try:
        space = env.action_space
        uids = list(space.keys())
        control_mode = {uid: str(mode) for uid, mode in env.unwrapped.agent.control_mode.items()}
        total, done = episodes * episode_rows, 0
        records, entries = [], []
        for ep in range(episodes):
            episode_seed = seed + ep
            reset_kwargs = {"options": {}, "seed": episode_seed}
            obs, _ = env.reset(**reset_kwargs)
            rng = np.random.default_rng(episode_seed)
            policy = {uid: JointTargetNoise(record.to_numpy(obs["agent"][uid]["qpos"]), space[uid].low,
                                            space[uid].high, rng) for uid in uids}  # fmt: skip
            episode = record.EpisodeRecord(obs, ENV_ID)
            for t in range(episode_rows):
                action = {uid: policy[uid](t + 1) for uid in uids}
                obs, _, terminated, truncated, info = env.step(action)
                episode.add(action, obs, terminated, truncated, info)
                done += 1
                if progress is not None:
                    progress(done, total)
            records.append(episode)
            entries.append({"episode_id": ep, "episode_seed": episode_seed, "control_mode": control_mode,
                            "elapsed_steps": episode_rows, "reset_kwargs": reset_kwargs,
                            "success": episode.success})  # fmt: skip
    finally:
        env.close()
    import mani_skill

    env_info = {"env_id": ENV_ID, "env_kwargs": record.json_kwargs(ENV_KWARGS), "max_episode_steps": episode_rows}
    version = getattr(mani_skill, "__version__", "?")
    source = {"source_type": "mango-example",
              "source_desc": (f"mango-data example {NAME}: seeded smooth joint-target noise around each arm's reset "
                              f"pose (not a solver), mani_skill {version}")}  # fmt: skip
    record.publish(out, records, entries, env_info, source, uids)
    return out
