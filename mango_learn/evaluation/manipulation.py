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

With ``goal_stages`` (the paper's multi-goal evaluation: five sequential goals per task) the goals are that
demonstration's goal stages instead (``mango_data.relabel.GoalStages``, the converter's definition: by default its
frames at 20, 40, …, 100 % of the way to its success frame), fed one after another: the agents pursue stage k until
every arm's joint positions are within ``STAGE_TOLERANCE`` of stage k's (the goal is reached) or they have pursued
it ``HORIZON_FACTOR`` times as long as the demonstration took from stage k − 1 to stage k (it is given up), then
stage k + 1; the last stage until the episode ends. The score is the env's ``success`` either way; each episode also
reports how many of its goals were reached.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_data.images import DEFAULT_FIT, check_fit, resize_frames
from mango_data.relabel import GoalStages
from mango_data.sim.maniskill_rollout import RolloutPool, RolloutSpec, checked_env_kwargs
from mango_data.sources.maniskill import load_h5, read_resets

Progress = Callable[[int, int], None]
HORIZON_FACTOR = 2  # an episode may take this many times its demonstration's length


STAGE_TOLERANCE = 0.1  # a goal stage is reached when every joint position is this close (rad; m for the fingers)
SCENE_TOLERANCE = 8  # a reset reproduces its demonstration when every pixel is this close (of 255) to its first frame


@dataclass(frozen=True)
class GoalFrame:
    """One goal: a frame of a demonstration."""

    step: int  # its offset in the demonstration (0: the observation after the reset)
    obs: tuple[np.ndarray, ...]  # per agent float32 [D_k]: qpos ‖ qvel there
    images: tuple[np.ndarray, ...] | None  # per agent uint8 [S, S, 3] there (None: the run sees no images)


@dataclass(frozen=True)
class DemoGoal:
    episode: int  # the demonstration's index in the file
    reset: dict  # its reset_kwargs
    frames: tuple[GoalFrame, ...]  # its goals, pursued one after another: the success frame alone, or its stages
    length: int  # the demonstration's steps up to its success frame
    first: GoalFrame | None = None  # its first frame (what the reset should reproduce), for a run that sees images


def scene_matches(view_images: tuple[np.ndarray, ...], first: GoalFrame) -> bool:
    """Whether the cameras after a reset show the demonstration's first frame: every agent's frame within
    ``SCENE_TOLERANCE`` of it in every pixel (a seeded reset of Mango's tasks renders it again exactly)."""
    assert first.images is not None
    return all(int(np.max(np.abs(a.astype(np.int16) - b.astype(np.int16)), initial=0)) <= SCENE_TOLERANCE
               for a, b in zip(view_images, first.images, strict=True))  # fmt: skip


@dataclass(frozen=True)
class EpisodeResult:
    demo: int
    seed: int
    success: bool
    length: int
    goals: int  # how many goals it was given one after another (1: the success frame)
    goals_reached: int  # how many of them the arms' joint positions came within STAGE_TOLERANCE of
    scene_matches_demo: bool | None = None  # the reset's camera frames are the demonstration's first (None: no images)


def demo_goals(demos: Path, uids: tuple[str, ...], cameras: tuple[str | None, ...], image_size: int,
               episodes: int, stages: GoalStages | None = None,
               image_fit: str = DEFAULT_FIT) -> tuple[list[DemoGoal], dict]:  # fmt: skip
    """The first ``episodes`` successful demonstrations of ``demos`` as goals (their success frames, or their
    ``stages``), and the file's env_info with each agent's joint-position columns (``qpos``)."""
    source = load_h5(demos)
    resets = read_resets(demos)
    if tuple(source.agent_names) != uids:
        raise MangoError(f"{demos}: its agents {', '.join(source.agent_names)} are not the run's ({', '.join(uids)})")
    starts = np.concatenate([[0], source.episode_ends[:-1]])
    stage_rows = stages.rows(source.episode_ends, source.success) if stages is not None else None
    goals = []
    for e, (lo, hi) in enumerate(zip(starts, source.episode_ends, strict=True)):
        hits = np.flatnonzero(source.success[lo:hi])
        if not len(hits):
            continue
        rows = [int(lo + hits[0])] if stage_rows is None else [int(r) for r in stage_rows[lo]]
        images: list = [None] * (len(rows) + 1)
        if image_size:
            offsets = np.asarray([*rows, lo]) - lo  # the goals' frames, then the first
            per_camera = [resize_frames(source.frames.read(cam, e)[offsets], image_size, image_fit)
                          for cam in cameras]  # fmt: skip
            images = [tuple(frames[j] for frames in per_camera) for j in range(len(rows) + 1)]
        frames = tuple(GoalFrame(row - int(lo), tuple(o[row] for o in source.obs), images[j])
                       for j, row in enumerate(rows))  # fmt: skip
        first = GoalFrame(0, tuple(o[lo] for o in source.obs), images[-1]) if image_size else None
        goals.append(DemoGoal(e, resets.resets[e], frames, int(hits[0]), first))
        if len(goals) == episodes:
            break
    if len(goals) < episodes:
        raise MangoError(f"{demos}: has {len(goals)} successful demonstration(s), fewer than --episodes {episodes}")
    qpos = tuple(np.array([i for i, name in enumerate(names) if "/qpos_" in name]) for names in source.obs_names)
    info = {"env_id": resets.env_id, "env_kwargs": resets.env_kwargs, "max_episode_steps": resets.max_episode_steps,
            "qpos": qpos}  # fmt: skip
    return goals, info


class GoalClock:
    """Which of an episode's goals its agents pursue (see the module's docstring), and which they have reached."""

    def __init__(self, goal: DemoGoal, qpos: tuple[np.ndarray, ...]) -> None:
        self.frames, self.qpos = goal.frames, qpos
        self.stage = 0  # the goal pursued now
        self.since = 0  # the step at which it became the goal
        self.reached: set[int] = set()

    @property
    def goal(self) -> GoalFrame:
        return self.frames[self.stage]

    def update(self, proprio: tuple[np.ndarray, ...], step: int) -> None:
        """After step ``step`` (1, 2, …): the arms' joint positions ``proprio`` against the current goal."""
        near = all(float(np.max(np.abs(p[c] - g[c]), initial=0.0)) <= STAGE_TOLERANCE
                   for p, g, c in zip(proprio, self.goal.obs, self.qpos, strict=True))  # fmt: skip
        if near:
            self.reached.add(self.stage)
        if self.stage + 1 < len(self.frames):
            took = self.goal.step - (self.frames[self.stage - 1].step if self.stage else 0)
            if near or step - self.since >= HORIZON_FACTOR * max(took, 1):
                self.stage, self.since = self.stage + 1, step


def run_manipulation(policy, env_id: str, demos: str | Path, episodes: int = 20, workers: int = 1,
                     progress: Progress | None = None, max_steps: int | None = None,
                     goal_stages: GoalStages | None = None) -> list[EpisodeResult]:  # fmt: skip
    """Evaluate ``policy`` (a ``mango_learn.evaluation.policy.Policy`` of a manipulation run) on ``episodes`` held-out
    demonstrations of ``demos`` in ``env_id``; ``max_steps`` caps every episode (default: twice its
    demonstration's length, at most the env's time limit); ``goal_stages`` feeds each demonstration's goal stages
    one after another instead of its success frame."""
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
    fit = check_fit(policy.config["dataset"].get("image_fit") or "stretch", "the run's dataset.image_fit")
    goals, info = demo_goals(demos, uids, cameras, image_size, episodes, goal_stages, fit)
    if info["env_id"] != env_id:
        raise MangoError(f"{demos}: its demonstrations were recorded in {info['env_id']}, not {env_id}")
    limit = info["max_episode_steps"] or 500
    kwargs = checked_env_kwargs(env_id, info["env_kwargs"], str(demos.with_suffix(".json")))
    if not image_size:  # a state-only run: the same physics, without rendering the cameras it does not see
        kwargs["obs_mode"] = "state_dict"
    spec = RolloutSpec(env_id, kwargs, limit, uids, cameras, image_size, fit)
    columns = [np.asarray(a["action_columns"]) for a in agents]
    agent_ids = range(len(uids))
    results: list[EpisodeResult] = []
    with RolloutPool(spec, min(workers, episodes)) as pool:
        for start in range(0, episodes, pool.size):
            wave = goals[start : start + pool.size]
            views = pool.run({s: ("reset", g.reset) for s, g in enumerate(wave)})
            matches = [scene_matches(views[s].images, g.first) if g.first is not None else None
                       for s, g in enumerate(wave)]  # fmt: skip
            clocks = [GoalClock(g, info["qpos"]) for g in wave]
            steps = [0] * len(wave)
            horizon = [min(limit, max_steps or HORIZON_FACTOR * max(g.length, 1)) for g in wave]
            active = list(range(len(wave)))
            while active:
                obs = [np.stack([views[s].proprio[k] for s in active]) for k in agent_ids]
                goal = [np.stack([clocks[s].goal.obs[k] for s in active]) for k in agent_ids]
                images = goal_images = None
                if image_size:
                    images = np.stack([np.stack([views[s].images[k] for s in active]) for k in agent_ids])
                    goal_images = np.stack([np.stack([clocks[s].goal.images[k] for s in active]) for k in agent_ids])
                joint = policy.act(obs, goal, images, goal_images)
                commands = {s: ("step", {u: joint[j, columns[k]] for k, u in enumerate(uids)})
                            for j, s in enumerate(active)}  # fmt: skip
                views = {**views, **pool.run(commands)}
                still = []
                for s in active:
                    steps[s] += 1
                    clocks[s].update(views[s].proprio, steps[s])
                    if not views[s].success and not views[s].done and steps[s] < horizon[s]:
                        still.append(s)
                        continue
                    results.append(EpisodeResult(wave[s].episode, int(wave[s].reset["seed"]), views[s].success,
                                                 steps[s], len(wave[s].frames), len(clocks[s].reached),
                                                 matches[s]))  # fmt: skip
                    if progress is not None:
                        progress(len(results), episodes)
                active = still
    return sorted(results, key=lambda r: r.demo)
