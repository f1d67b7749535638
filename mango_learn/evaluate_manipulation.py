"""Closed-loop evaluation of a manipulation run in the simulator, on held-out demonstrations' goals.

A held-out demonstrations file (``mango-data collect ENV --seed S`` with seeds the training data does not use, or
RoboFactory's own recording) gives the episodes: episode e resets with the ``reset_kwargs`` (seed) of the e-th
successful demonstration and its goal is that demonstration's success frame — the first observation where the task
reports success: each agent's proprioception (``qpos ‖ qvel``) and, for a run trained on images, its own camera's
frame, resized by the converter's function. Each agent acts from its own camera and proprioception (decentralized
execution), deterministic actions, clipped to the env's action space; a run trained without images is evaluated with
``obs_mode="state_dict"`` (the same physics and proprioception, no camera rendered). An episode succeeds when the
env's ``success`` is true at any step (RoboFactory's protocol); it ends then, or after twice the demonstration's
length (at most the env's time limit). Episodes run in ``workers`` processes in lockstep, one batched policy call
per step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.convert.images import resize_frames
from mango_data.errors import MangoError
from mango_data.sim.maniskill_rollout import RolloutPool, RolloutSpec
from mango_data.sources.maniskill import load_h5, read_resets

Progress = Callable[[int, int], None]
HORIZON_FACTOR = 2  # an episode may take this many times its demonstration's length


@dataclass(frozen=True)
class DemoGoal:
    episode: int  # the demonstration's index in the file
    reset: dict  # its reset_kwargs
    obs: tuple[np.ndarray, ...]  # per agent float32 [D_k] at the success frame
    images: tuple[np.ndarray, ...] | None  # per agent uint8 [S, S, 3] at the success frame
    length: int  # the demonstration's steps up to its success frame


@dataclass(frozen=True)
class EpisodeResult:
    demo: int
    seed: int
    success: bool
    length: int


def demo_goals(demos: Path, uids: tuple[str, ...], cameras: tuple[str | None, ...], image_size: int,
               episodes: int) -> tuple[list[DemoGoal], dict]:  # fmt: skip
    """The first ``episodes`` successful demonstrations of ``demos`` as goals, and the file's env_info."""
    source = load_h5(demos)
    resets = read_resets(demos)
    if tuple(source.agent_names) != uids:
        raise MangoError(f"{demos}: its agents {', '.join(source.agent_names)} are not the run's ({', '.join(uids)})")
    starts = np.concatenate([[0], source.episode_ends[:-1]])
    goals = []
    for e, (lo, hi) in enumerate(zip(starts, source.episode_ends, strict=True)):
        hits = np.flatnonzero(source.success[lo:hi])
        if not len(hits):
            continue
        row = int(lo + hits[0])
        images = None
        if image_size:
            images = tuple(resize_frames(source.frames.read(cam, e)[row - lo : row - lo + 1], image_size)[0]
                           for cam in cameras)  # fmt: skip
        goals.append(DemoGoal(e, resets.resets[e], tuple(o[row] for o in source.obs), images, int(hits[0])))
        if len(goals) == episodes:
            break
    if len(goals) < episodes:
        raise MangoError(f"{demos}: has {len(goals)} successful demonstration(s), fewer than --episodes {episodes}")
    info = {"env_id": resets.env_id, "env_kwargs": resets.env_kwargs, "max_episode_steps": resets.max_episode_steps}
    return goals, info


def run_manipulation(policy, env_id: str, demos: str | Path, episodes: int = 20, workers: int = 1,
                     progress: Progress | None = None,
                     max_steps: int | None = None) -> list[EpisodeResult]:  # fmt: skip
    """Evaluate ``policy`` (a ``mango_learn.policy.Policy`` of a manipulation run) on ``episodes`` held-out
    demonstrations of ``demos`` in ``env_id``; ``max_steps`` caps every episode (default: twice its
    demonstration's length, at most the env's time limit)."""
    episodes = numbers.count(episodes, "--episodes")
    workers = numbers.integer(workers, "--workers", 1, 256)
    if max_steps is not None:
        max_steps = numbers.count(max_steps, "--max-steps")
    demos = files.regular_file(files.local_path(demos, "--demos"), "--demos")
    agents = policy.config["dataset"]["agents"]
    uids = tuple(a["name"] for a in agents)
    image_size = policy.layout.dims.image_size
    cameras = tuple(a.get("camera") for a in agents)
    if image_size and not all(cameras):
        raise MangoError("the run sees camera images, but its dataset names no camera for some agent")
    goals, info = demo_goals(demos, uids, cameras, image_size, episodes)
    if info["env_id"] != env_id:
        raise MangoError(f"{demos}: its demonstrations were recorded in {info['env_id']}, not {env_id}")
    limit = info["max_episode_steps"] or 500
    kwargs = dict(info["env_kwargs"])
    if not image_size:  # a state-only run: the same physics, without rendering the cameras it does not see
        kwargs["obs_mode"] = "state_dict"
    spec = RolloutSpec(env_id, kwargs, limit, uids, cameras, image_size)
    columns = [np.asarray(a["action_columns"]) for a in agents]
    results: list[EpisodeResult] = []
    with RolloutPool(spec, min(workers, episodes)) as pool:
        for start in range(0, episodes, pool.size):
            wave = goals[start : start + pool.size]
            views = pool.run({s: ("reset", g.reset) for s, g in enumerate(wave)})
            steps = [0] * len(wave)
            success = [False] * len(wave)
            horizon = [min(limit, max_steps or HORIZON_FACTOR * max(g.length, 1)) for g in wave]
            active = list(range(len(wave)))
            while active:
                obs = [np.stack([views[s].proprio[k] for s in active]) for k in range(len(uids))]
                goal = [np.stack([wave[s].obs[k] for s in active]) for k in range(len(uids))]
                images = goal_images = None
                if image_size:
                    images = np.stack([np.stack([views[s].images[k] for s in active]) for k in range(len(uids))])
                    goal_images = np.stack([np.stack([wave[s].images[k] for s in active])
                                            for k in range(len(uids))])  # fmt: skip
                joint = policy.act(obs, goal, images, goal_images)
                commands = {s: ("step", {u: joint[j, columns[k]] for k, u in enumerate(uids)})
                            for j, s in enumerate(active)}  # fmt: skip
                views = {**views, **pool.run(commands)}
                still = []
                for s in active:
                    steps[s] += 1
                    if views[s].success:
                        success[s] = True
                    elif not views[s].done and steps[s] < horizon[s]:
                        still.append(s)
                        continue
                    results.append(EpisodeResult(wave[s].episode, int(wave[s].reset["seed"]), success[s], steps[s]))
                    if progress is not None:
                        progress(len(results), episodes)
                active = still
    return sorted(results, key=lambda r: r.demo)
