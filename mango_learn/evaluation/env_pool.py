"""The simulators of an evaluation's episodes, split over worker processes and stepped in lockstep.

``EpisodeEnvs(env_id, episodes, workers)`` holds one OGBench env per episode; episode ``e`` belongs to worker
``e * workers // episodes`` (contiguous chunks). The workers are a ``mango_data.sim.lockstep.Lockstep``: worker 0 is
the calling process itself and workers 1… are spawned processes; each step sends every process its share at once,
steps worker 0's share here meanwhile, then collects the answers, so ``workers`` simulators run at once on
``workers`` cores and the caller makes one batched policy call per step. With one worker everything stays in this
process.

Every episode's reset is seeded on its own: the env's ``seed``, its action space's (OGBench's reset steps the robot
with a few sampled actions before it reads the goal observation) and, because OGBench's mazes draw their start and
goal noise from numpy's global generator, ``np.random.seed`` with a value derived from (seed, task, episode) right
before that episode's reset; each episode then keeps that generator's stream as its own through its steps (the
teleport mazes draw teleporter exits from it in ``step``). The episodes are the same whatever the number of
workers, and from run to run (tested).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mango_data.errors import MangoError
from mango_data.sim.lockstep import Lockstep


def make_env(env_id: str):
    """OGBench's env ``env_id`` (a one-line MangoError when OGBench has none of that name)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    try:
        return gymnasium.make(env_id)
    except gymnasium.error.Error as exc:
        raise MangoError(f"--env {env_id}: not an environment OGBench provides ({exc})") from None


def numpy_seed(seed: int, task_id: int, episode: int) -> int:
    """The global-generator seed of one episode's reset."""
    return int(np.random.SeedSequence([seed, task_id, episode]).generate_state(1)[0])


@dataclass
class Stepped:
    """What a step of some episodes returned, in the order they were given."""

    obs: np.ndarray  # float32 [K, D]
    terminated: np.ndarray  # bool [K]
    truncated: np.ndarray  # bool [K]
    success: np.ndarray  # bool [K]: info["success"]


class _Envs:
    """The envs of some episodes, in one process (a worker's, or the caller's with one worker)."""

    def __init__(self, env_id: str, episodes: list[int]) -> None:
        self.envs = {e: make_env(env_id) for e in episodes}
        self.streams: dict[int, tuple] = {}  # each episode's own state of numpy's global generator

    def info(self) -> tuple[int, int]:
        env = next(iter(self.envs.values()))
        return int(env.observation_space.shape[0]), int(env.unwrapped.num_tasks)

    def reset(self, task_id: int, seeds: list[tuple[int, int, int]]) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        saved = np.random.get_state()
        try:
            for e, env_seed, global_seed in seeds:
                np.random.seed(global_seed)
                # OGBench's reset takes a few action_space.sample() steps before it reads the goal observation (the
                # ant's joint angles in it come from them); unseeded, that space draws from fresh OS entropy.
                self.envs[e].action_space.seed(env_seed)
                ob, info = self.envs[e].reset(seed=env_seed, options={"task_id": task_id})
                self.streams[e] = np.random.get_state()
                out.append((np.asarray(ob, np.float32), np.asarray(info["goal"], np.float32)))
        finally:
            np.random.set_state(saved)
        return out

    def step(self, actions: list[tuple[int, np.ndarray]]) -> list[tuple[np.ndarray, bool, bool, bool]]:
        """Each env steps with numpy's global generator set to its episode's own stream (the teleport mazes draw
        where a teleporter sends the ant from it during ``step``), so no episode's draws depend on another's."""
        out = []
        saved = np.random.get_state()
        try:
            for e, action in actions:
                np.random.set_state(self.streams[e])
                ob, _, terminated, truncated, info = self.envs[e].step(action)
                self.streams[e] = np.random.get_state()
                out.append((np.asarray(ob, np.float32), bool(terminated), bool(truncated), bool(info["success"])))
        finally:
            np.random.set_state(saved)
        return out

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


class EpisodeEnvs:
    def __init__(self, env_id: str, episodes: int, workers: int = 1) -> None:
        workers = max(1, min(workers, episodes))
        self.env_id, self.episodes = env_id, episodes
        self.owner = [e * workers // episodes for e in range(episodes)]  # episode → worker
        chunks = [[e for e in range(episodes) if self.owner[e] == w] for w in range(workers)]
        self.group = Lockstep(_Envs, [(env_id, chunk) for chunk in chunks], env_id)
        self.width, self.num_tasks = self.group.call({0: ("info", ())})[0]

    def reset(self, task_id: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Every episode reset for ``task_id``: (observations, goals), float32 [E, D] each."""
        shares: dict[int, list[tuple[int, int, int]]] = {}
        for e in range(self.episodes):
            shares.setdefault(self.owner[e], []).append((e, seed * 100_000 + task_id * 1000 + e,
                                                         numpy_seed(seed, task_id, e)))  # fmt: skip
        answers = self.group.call({w: ("reset", (task_id, share)) for w, share in shares.items()})
        pairs = [pair for w in sorted(answers) for pair in answers[w]]  # chunks are contiguous, in order
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def step(self, episodes: np.ndarray, actions: np.ndarray) -> Stepped:
        """Step ``episodes`` (ascending indices) with their ``actions`` [K, A]."""
        shares: dict[int, list[tuple[int, np.ndarray]]] = {}
        for e, action in zip(episodes.tolist(), actions, strict=True):
            shares.setdefault(self.owner[e], []).append((e, action))
        answers = self.group.call({w: ("step", (share,)) for w, share in shares.items()})
        out = [x for w in sorted(answers) for x in answers[w]]
        return Stepped(np.stack([x[0] for x in out]), np.array([x[1] for x in out]), np.array([x[2] for x in out]),
                       np.array([x[3] for x in out]))  # fmt: skip

    def close(self) -> None:
        self.group.close()

    def __enter__(self) -> EpisodeEnvs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
