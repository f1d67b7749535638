"""Minari datasets for the tests, recorded by Minari's own ``DataCollector`` on real simulators (Gymnasium's MuJoCo
``Ant-v5``, Gymnasium-Robotics' ``AntMaze_UMaze-v5`` and ``PointMaze_UMaze-v3``, OGBench's ``antmaze-medium-v0``),
a few short episodes of seeded random actions each, nothing downloaded. Each recording also keeps the simulator's
qpos ‖ qvel at every observation, so a test can check the columns Mango rebuilds from what Minari stored."""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Recording:
    """A Minari dataset directory (``<root>/<id>``, holding ``data/``) and what the simulator was at each of its
    observations."""

    path: Path
    qpos_qvel: np.ndarray  # float64 [rows, nq + nv], one row per observation, episodes in order
    episode_ends: np.ndarray  # int64, cumulative rows (T + 1 per episode)
    actions: list[np.ndarray]  # per episode, float32 [T, A] as stepped


@contextmanager
def _datasets_path(root: Path):
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _xy_callback():
    """A StepDataCallback keeping only the torso's ``x_position`` and ``y_position`` of Ant-v5's infos (its reset
    and step infos hold different keys, which DataCollector's ``record_infos`` refuses)."""
    from minari import StepDataCallback

    class KeepXY(StepDataCallback):
        def __call__(self, env, **kwargs):
            data = super().__call__(env, **kwargs)
            data["info"] = {k: np.float64(data["info"][k]) for k in ("x_position", "y_position")}
            return data

    return KeepXY


def record(root: Path, dataset_id: str, env_id: str, episodes: int = 3, steps: int = 12, seed: int = 0,
           keep_xy: bool = False, **kwargs) -> Recording:  # fmt: skip
    """Record ``episodes`` episodes of at most ``steps`` seeded random actions of ``env_id`` (made with
    ``kwargs``) with Minari's DataCollector into ``root/dataset_id``. ``keep_xy``: record Ant-v5's x_position and
    y_position infos."""
    import gymnasium as gym
    from minari import DataCollector

    if env_id.startswith(("AntMaze", "PointMaze")):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    elif env_id.startswith("antmaze"):
        import ogbench  # noqa: F401  (registers OGBench's environments)
    extra = {"step_data_callback": _xy_callback(), "record_infos": True} if keep_xy else {}
    env = DataCollector(gym.make(env_id, max_episode_steps=steps, **kwargs), **extra)
    env.action_space.seed(seed)
    sim = env.unwrapped.data
    states, ends, actions = [], [], []
    for e in range(episodes):
        env.reset(seed=seed + e)
        states.append(np.concatenate([sim.qpos, sim.qvel]))
        taken = []
        while True:
            action = env.action_space.sample()
            _, _, terminated, truncated, _ = env.step(action)
            taken.append(action)
            states.append(np.concatenate([sim.qpos, sim.qvel]))
            if terminated or truncated:
                break
        actions.append(np.asarray(taken, np.float32))
        ends.append(len(states))
    with _datasets_path(root):
        env.create_dataset(dataset_id=dataset_id, algorithm_name="random", author="Mango tests",
                           author_email="tests@example.org", code_permalink="https://example.org/mango",
                           description="seeded random actions", eval_env=env_id)  # fmt: skip
    env.close()
    return Recording(root / dataset_id, np.asarray(states), np.asarray(ends, np.int64), actions)
