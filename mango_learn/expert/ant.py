"""The expert's world: ``online-ant-xy-v0`` (``DirectionalAnt``: OGBench's online ant seen through its directional
wrapper, seeded by Mango), the deterministic policy's evaluation there, and ``Expert``, a trained actor that acts in it.
``mango_learn.expert.training`` trains the expert on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mango_data.errors import MangoError
from mango_data.sim import actor as runtime_actor
from mango_learn.agents.sac import SAC, SACConfig

DIRECTION_INTERVAL = 100  # steps between direction changes (OGBench's GymXYWrapper resample_interval)
DT = 0.1  # seconds per environment step (frame_skip 5 × timestep 0.02)


class DirectionalAnt:
    """``online-ant-v0`` with OGBench's directional task, seeded: obs = [ant state (27), z (2)], reward = Δxy · z."""

    def __init__(self, rng: np.random.Generator) -> None:
        import gymnasium
        import ogbench.online_locomotion  # noqa: F401  (registers online-ant-v0)

        self.env = gymnasium.make("online-ant-v0")
        self.rng = rng
        self.z = np.zeros(2)
        self.steps = 0

    def reseed(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def _direction(self) -> np.ndarray:
        z = self.rng.standard_normal(2)
        return z / np.linalg.norm(z)

    def reset(self) -> np.ndarray:
        ob, _ = self.env.reset(seed=int(self.rng.integers(2**31)))
        self.z, self.steps = self._direction(), 0
        return np.concatenate([ob, self.z])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """(next obs, reward, terminated, truncated)."""
        data = self.env.unwrapped.data
        xy = data.qpos[:2].copy()
        ob, _, terminated, truncated, _ = self.env.step(action)
        reward = float((data.qpos[:2] - xy) @ self.z)
        self.steps += 1
        if self.steps % DIRECTION_INTERVAL == 0:  # as the wrapper: the next observation already shows the new z
            self.z = self._direction()
        return np.concatenate([ob, self.z]), reward, terminated, truncated


def env_rng(seed: int, env: int, segment: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, env, segment]))


@torch.no_grad()
def evaluate_expert(sac: SAC, episodes: int, seed: int) -> dict[str, float]:
    """The deterministic policy (tanh of the mean) on ``episodes`` full episodes: its mean speed along the commanded
    direction (m/s), mean return, and the fraction of episodes in which the ant fell over."""
    sac.eval()
    env = DirectionalAnt(env_rng(seed, 1_000_000, 0))
    speeds, returns, falls = [], [], 0
    for _ in range(episodes):
        obs, total, steps, done, terminated = env.reset(), 0.0, 0, False, False
        while not done:
            action = sac.act(torch.from_numpy(obs.astype(np.float32))[None], deterministic=True)[0]
            obs, reward, terminated, truncated = env.step(action.numpy().astype(np.float64))
            total, steps, done = total + reward, steps + 1, terminated or truncated
        speeds.append(total / (steps * DT))
        returns.append(total)
        falls += int(terminated)
    sac.train()
    return {"eval/speed": float(np.mean(speeds)), "eval/return": float(np.mean(returns)),
            "eval/fell": falls / episodes}  # fmt: skip


class Expert:
    """The shipped (or a trained) expert's actor: ``act(obs)`` maps [B, 29] = [ant state without xy, unit direction]
    to tanh(mean), OGBench's temperature-0 action."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        state, hidden, obs_dim, action_dim = runtime_actor.read_expert_file(path)
        self.info = {k: v for k, v in state.items() if k != "actor"}
        sac = SAC(SACConfig(hidden=hidden, precision="fp32"), obs_dim, action_dim)
        try:
            sac.actor.load_state_dict(state["actor"])
        except (RuntimeError, TypeError, AttributeError) as e:
            raise MangoError(f"{path}: actor weights do not fit ({str(e).splitlines()[0]})") from None
        self.actor = sac.actor.eval()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.actor.deterministic(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)


def shipped_expert_path() -> Path:
    """The expert Mango ships: package data of ``mango_data.sim``, where ``mango-data collect`` finds it."""
    return runtime_actor.shipped_expert_path()
