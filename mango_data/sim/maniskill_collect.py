"""`mango-data collect` for the two-arm manipulation tasks: scripted demonstrations recorded in RoboFactory's layout.

``MangoLiftBarrier-v1`` and ``MangoPlaceFood-v1`` (Mango's own ManiSkill3 tasks, :mod:`mango_data.sim.maniskill_tasks`)
and ManiSkill's ``TwoRobotStackCube-v1`` are each solved by a scripted planner
(:mod:`mango_data.sim.maniskill_planners`): attempt k resets the env with seed ``seed + k`` and steps the planner's
joint-target actions until its plan ends or the time limit. The env is made as RoboFactory's ``planner/run.py`` makes
its own (``obs_mode="rgb"``, ``control_mode="pd_joint_pos"``, ``sim_backend="cpu"``, two ``panda`` robots) and the
file is written in the layout of RoboFactory's ``RecordEpisodeMA`` (:mod:`mango_data.sim.maniskill_record`): an ``.h5``
with ``traj_<n>`` per kept episode and a ``.json`` with each episode's seed and reset kwargs, actions float64 as
RoboFactory's planner writes them.

``only_success`` keeps only the attempts that end in success, until ``episodes`` of them (RoboFactory's
``--only-count-success``); otherwise every attempt is kept with its ``success`` flag. Attempt k is a function of
(env, camera size, seed + k) alone, so the file is the same whatever the number of ``workers``: each worker process
makes one env, and every attempt resets it with ``options={"reconfigure": True}``, which rebuilds the physics scene
(without it, PhysX's contact state carries over from the previous episode, and a grasp 50 steps in differs by 4e-4
rad from the same seed in a fresh env). Those reset kwargs are what the .json records, so a replay is exact.

``noise`` / ``gripper_noise`` add Gaussian noise to the planner's arm joint targets and gripper command (from a
generator seeded by the attempt's seed, so the file still does not depend on ``workers``); the noisy commands are
executed and recorded. ``cameras=False`` records proprioception only (``obs_mode="state_dict"``, nothing rendered).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mango_data.errors import MangoError
from mango_data.sim import maniskill_record as record


@dataclass(frozen=True)
class ManipulationTask:
    max_episode_steps: int  # the time limit of a demonstration


TASKS = {
    "MangoLiftBarrier-v1": ManipulationTask(500),  # RoboFactory's LiftBarrier-rf time limit
    "MangoPlaceFood-v1": ManipulationTask(500),  # RoboFactory's PlaceFood-rf time limit
    "TwoRobotStackCube-v1": ManipulationTask(500),  # ManiSkill's own is 100 steps; the planner needs more
}
Progress = Callable[[int, int], None]  # (episodes kept, episodes wanted)
ARM_JOINTS = 7  # a Panda's pd_joint_pos action: 7 arm joint targets, then the gripper
MAX_NOISE = 1.0  # rad
NOISE_STREAM = 0x6E6F6973  # attempt k's noise generator is seeded with (seed + k, this), a stream apart from the env's


@dataclass(frozen=True)
class ManipulationSpec:
    env: str  # one of TASKS
    episodes: int  # episodes written (successful ones with only_success)
    seed: int  # attempt k resets with seed + k
    camera_size: tuple[int, int] | None  # (width, height) of every sensor camera; None: the task's own
    only_success: bool  # keep only the attempts that succeed
    max_attempts: int  # with only_success: give up after this many attempts
    noise: float = 0.0  # std (rad) of Gaussian noise added to every arm joint target the planner commands
    gripper_noise: float = 0.0  # std of Gaussian noise added to the gripper command (its range is [-1, 1])
    cameras: bool = True  # False: proprioception only (obs_mode state_dict, no camera rendered)

    def env_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"robot_uids": ("panda", "panda"), "obs_mode": "rgb" if self.cameras else "state_dict",
                                  "control_mode": "pd_joint_pos", "sim_backend": "cpu"}  # fmt: skip
        if self.camera_size is not None and self.cameras:
            kwargs["sensor_configs"] = {"width": self.camera_size[0], "height": self.camera_size[1]}
        return kwargs


@dataclass
class ManipulationResult:
    out: Path
    spec: ManipulationSpec
    attempts: int  # attempts made (= episodes without only_success)
    successes: int  # attempts that ended in success
    steps: int  # control steps in the written episodes
    wall_s: float

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts

    def to_json(self) -> dict:
        return {**asdict(self), "out": str(self.out), "success_rate": self.success_rate}


def is_manipulation_task(env: str) -> bool:
    return env in TASKS


def make_manipulation_spec(env: str, episodes: int, seed: int = 0, camera_size: tuple[int, int] | None = None,
                           only_success: bool = False, max_attempts: int | None = None, noise: float = 0.0,
                           gripper_noise: float = 0.0, cameras: bool = True) -> ManipulationSpec:  # fmt: skip
    """Check the request; one-line errors naming the option."""
    for flag, value, unit in (("--noise", noise, " rad"), ("--gripper-noise", gripper_noise, "")):
        if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value)
                                           and 0.0 <= value <= MAX_NOISE):  # fmt: skip
            raise MangoError(f"{flag} {value!r}: a noise std must be a number in [0, {MAX_NOISE}]{unit}")
    if camera_size is not None and not cameras:
        raise MangoError("--camera-size: not with --no-cameras (nothing is rendered)")
    if env not in TASKS:
        raise MangoError(f"unknown manipulation task {env!r}; known: {', '.join(TASKS)}")
    if episodes < 1:
        raise MangoError(f"--episodes {episodes}: need at least 1")
    if camera_size is not None and not all(8 <= s <= 4096 for s in camera_size):
        raise MangoError(f"--camera-size {camera_size[0]}x{camera_size[1]}: each side must be 8 to 4096 pixels")
    if max_attempts is None:
        max_attempts = 2 * episodes + 10 if only_success else episodes
    if max_attempts < episodes:
        raise MangoError(f"--max-attempts {max_attempts}: must be at least --episodes ({episodes})")
    return ManipulationSpec(env, episodes, seed, camera_size, only_success, max_attempts, float(noise),
                            float(gripper_noise), cameras)  # fmt: skip


def collect_manipulation(spec: ManipulationSpec, out: str | Path, workers: int = 1, force: bool = False,
                         progress: Progress | None = None) -> ManipulationResult:  # fmt: skip
    """Record ``spec`` into ``out`` (.h5) and its .json, renamed into place only when both are complete."""
    out = Path(out)
    record.check_outputs(out, force, "the output")
    if workers < 1:
        raise MangoError(f"--workers {workers}: need at least 1")
    record.require_maniskill(f"collecting {spec.env}")
    start = time.perf_counter()
    kept: list[Attempt] = []
    attempts = successes = 0
    with closing(_attempts(spec, workers)) as stream:  # closing it stops the workers
        for attempt in stream:
            attempts += 1
            successes += attempt.record.success
            if attempt.record.success or not spec.only_success:
                kept.append(attempt)
                if progress is not None:
                    progress(len(kept), spec.episodes)
            if len(kept) == spec.episodes:
                break
    if len(kept) < spec.episodes:
        raise MangoError(f"{spec.env}: only {successes} of {attempts} attempts succeeded (seeds {spec.seed} to "
                         f"{spec.seed + attempts - 1}), fewer than --episodes {spec.episodes}; nothing written — "
                         f"raise --max-attempts")  # fmt: skip
    import mani_skill

    entries = [{"episode_id": n, "episode_seed": a.seed, "control_mode": a.control_mode,
                "elapsed_steps": a.record.steps, "reset_kwargs": reset_kwargs(a.seed),
                "success": a.record.success} for n, a in enumerate(kept)]  # fmt: skip
    env_info = {"env_id": spec.env, "env_kwargs": record.json_kwargs(spec.env_kwargs()),
                "max_episode_steps": TASKS[spec.env].max_episode_steps}  # fmt: skip
    version = getattr(mani_skill, "__version__", "?")
    source = {"source_type": "motionplanning",
              "source_desc": (f"mango-data collect {spec.env}: Mango's scripted planner "
                              f"(mango_data.sim.maniskill_planners), seeds from {spec.seed}, "
                              f"noise std {spec.noise} rad on the joint targets and {spec.gripper_noise} on the "
                              f"gripper, mani_skill {version}; "
                              f"{successes} of {attempts} attempts succeeded")}  # fmt: skip
    uids = list(kept[0].control_mode)
    record.publish(out, [a.record for a in kept], entries, env_info, source, uids)
    steps = sum(a.record.steps for a in kept)
    return ManipulationResult(out, spec, attempts, successes, steps, time.perf_counter() - start)


def reset_kwargs(seed: int) -> dict:
    """How attempt ``seed`` is reset (and replayed): a fresh physics scene, then the seeded episode."""
    return {"options": {"reconfigure": True}, "seed": seed}


@dataclass
class Attempt:
    seed: int
    control_mode: dict[str, str]
    record: record.EpisodeRecord


def _attempts(spec: ManipulationSpec, workers: int) -> Iterator[Attempt]:
    """The attempts in seed order, made in this process or in ``workers`` processes (results in order)."""
    seeds = range(spec.seed, spec.seed + spec.max_attempts)
    if workers == 1 or spec.max_attempts == 1:
        recorder = _Recorder(spec)
        try:
            for seed in seeds:
                yield recorder.attempt(seed)
        finally:
            recorder.close()
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(min(workers, spec.max_attempts), initializer=_init_worker,
                                      initargs=(spec,)) as pool:  # fmt: skip
        yield from pool.imap(_work, seeds)


_WORKER: _Recorder | None = None


def _init_worker(spec: ManipulationSpec) -> None:
    global _WORKER
    _WORKER = _Recorder(spec)


def _work(seed: int) -> Attempt:
    assert _WORKER is not None
    return _WORKER.attempt(seed)


class _Recorder:
    """One env and the task's planner; ``attempt(seed)`` is a function of (spec, seed) alone."""

    def __init__(self, spec: ManipulationSpec) -> None:
        import torch

        torch.set_num_threads(1)  # one core per simulator
        from mango_data.sim.maniskill_planners import PLANNERS

        self.spec = spec
        self.planner = PLANNERS[spec.env]
        self.env = record.make_env(spec.env, spec.env_kwargs(), TASKS[spec.env].max_episode_steps,
                                   f"collecting {spec.env}")  # fmt: skip

    def attempt(self, seed: int) -> Attempt:
        obs, _ = self.env.reset(**reset_kwargs(seed))
        control_mode = {uid: str(mode) for uid, mode in self.env.unwrapped.agent.control_mode.items()}
        episode = record.EpisodeRecord(obs, self.spec.env, action_dtype=float)
        noisy = self.spec.noise or self.spec.gripper_noise
        noise = np.random.default_rng([seed, NOISE_STREAM]) if noisy else None
        for action in self.planner(self.env):
            if noise is not None:
                action = self._noisy(action, noise)
            obs, _, terminated, truncated, info = self.env.step(action)
            episode.add(action, obs, terminated, truncated, info)
            if bool(record.to_numpy(truncated)):
                break
        if not episode.steps:
            raise MangoError(f"{self.spec.env}: the planner made no step for seed {seed}")
        return Attempt(seed, control_mode, episode)

    def _noisy(self, action: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The planner's action with N(0, noise²) on every arm joint target and N(0, gripper_noise²) on the
        gripper command, clipped to the action space: what is executed and recorded, so a replay stays exact.
        OGBench's noisy-expert data, for a manipulation planner: states off the planned path, labelled with targets
        that lead back to it — and fingers a little open or closed whatever the phase, so a learner cannot read
        the phase from the finger width (a clean planner's fingers close only when the command does, and a
        cloned policy that closes them a little then reads 'closing' and closes them early)."""
        out = {}
        for uid in sorted(action):
            a = np.asarray(action[uid], np.float64).copy()
            a[:ARM_JOINTS] += rng.normal(0.0, self.spec.noise, ARM_JOINTS)
            a[ARM_JOINTS:] += rng.normal(0.0, self.spec.gripper_noise, len(a) - ARM_JOINTS)
            space = self.env.action_space[uid]
            out[uid] = np.clip(a, space.low, space.high).astype(np.float32)
        return {uid: out[uid] for uid in action}

    def close(self) -> None:
        self.env.close()
