"""Multi-goal evaluation in the real simulator (OGBench's protocol), vectorized over episodes.

For each task k of the env (1..5): ``reset(options=dict(task_id=k))``, goal = ``info['goal']``; every agent acts from
its own projection of the observation and of the goal (decentralized execution), deterministic actions clipped to
[-1, 1], until the env terminates (goal reached) or truncates (1000 steps); the score is ``info['success']`` at the
last step. All episodes of a task step together: one batched policy call per step for all episodes and agents,
their simulators in ``workers`` processes (``mango_learn.evaluation.env_pool``). Each episode's reset is seeded on
its own (env seed and numpy's global generator), so the result is the same for any number of workers.
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_data.factorization import PER_ROBOT
from mango_data.relabel import GoalStages
from mango_learn import threads as torch_threads
from mango_learn.config import open_dataset
from mango_learn.evaluation.env_pool import EpisodeEnvs
from mango_learn.evaluation.policy import load_policy
from mango_learn.run_files import CHECKPOINT, EVAL_PREFIX, run_dir

Progress = Callable[[int, int], None]  # (episodes done, episodes in all)
PROTOCOL_TASKS = (1, 2, 3, 4, 5)  # every OGBench env's five evaluation goals


class ActsFromState(Protocol):
    state_dim: int

    def act_from_state(self, state: np.ndarray, goal_state: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class TaskResult:
    task_id: int
    episodes: int
    success: float  # fraction of episodes whose last step has info['success']
    mean_length: float  # mean episode length in steps
    final_distance: float = float("nan")  # mean distance between the goal columns and the goal's at the last step
    min_distance: float = float("nan")  # mean over episodes of the closest approach to the goal


def goal_columns(width: int) -> tuple[int, ...]:
    """The observation columns a goal is reached in (the reward's ``distance`` columns): the point mass's or the
    ant torso's xy, antsoccer's ball xy; the first two columns for layouts Mango does not know."""
    from mango_data.factorization import factorization_names, load_factorization

    for name in factorization_names():
        try:
            return load_factorization(name).layout_for_width(width, "").goal_xy or (0, 1)
        except MangoError:
            continue
    return (0, 1)


def run_tasks(
    policy: ActsFromState,
    env_id: str,
    tasks: tuple[int, ...] = PROTOCOL_TASKS,
    episodes: int = 50,
    seed: int = 0,
    progress: Progress | None = None,
    workers: int = 1,
) -> list[TaskResult]:
    """Evaluate ``policy`` on ``tasks`` of ``env_id``, ``episodes`` episodes each, the simulators split over
    ``workers`` processes (the same result for any number: ``mango_learn.evaluation.env_pool``)."""
    episodes = numbers.count(episodes, "--episodes")
    seed = numbers.seed(seed, "--seed")
    workers = numbers.count(workers, "--workers")
    tasks = tuple(numbers.integer(k, "--tasks", 1) for k in tasks)
    if not tasks:
        raise MangoError("--tasks: give at least one task id")
    results, done_episodes = [], 0
    with EpisodeEnvs(env_id, episodes, workers) as envs:
        width = envs.width
        if width != policy.state_dim:
            raise MangoError(f"{env_id}: observations have {width} columns, but the run's factorization was built "
                             f"for {policy.state_dim}; pass --env with an environment of that layout")  # fmt: skip
        bad = [k for k in tasks if not 1 <= k <= envs.num_tasks]
        if bad:
            raise MangoError(f"{env_id}: no task {bad[0]}; tasks are 1..{envs.num_tasks}")
        cols = list(goal_columns(width))
        for k in tasks:
            state, goal = envs.reset(k, seed)
            active = np.ones(episodes, dtype=bool)
            success = np.zeros(episodes, dtype=bool)
            length = np.zeros(episodes, dtype=np.int64)
            distance = np.linalg.norm(state[:, cols] - goal[:, cols], axis=1)
            closest = distance.copy()
            while active.any():
                idx = np.flatnonzero(active)
                actions = np.clip(policy.act_from_state(state[idx], goal[idx]), -1.0, 1.0)
                stepped = envs.step(idx, actions)
                state[idx] = stepped.obs
                length[idx] += 1
                distance[idx] = np.linalg.norm(stepped.obs[:, cols] - goal[idx][:, cols], axis=1)
                closest[idx] = np.minimum(closest[idx], distance[idx])
                ended = stepped.terminated | stepped.truncated
                success[idx[ended]] = stepped.success[ended]
                active[idx[ended]] = False
                for _ in range(int(ended.sum())):
                    done_episodes += 1
                    if progress is not None:
                        progress(done_episodes, episodes * len(tasks))
            results.append(TaskResult(k, episodes, float(success.mean()), float(length.mean()),
                                      float(distance.mean()), float(closest.mean())))  # fmt: skip
    return results


def record_videos(policy: ActsFromState, env_id: str, tasks: tuple[int, ...], directory: Path, seed: int = 0,
                  size: int = 200, every: int = 2) -> list[Path]:  # fmt: skip
    """One extra, unscored episode per task rendered by the simulator (as OGBench adds one video episode per task),
    written as ``task-<k>.gif`` (every ``every``-th frame, ``size`` pixels square)."""
    import gymnasium
    from PIL import Image

    os.environ.setdefault("MUJOCO_GL", "egl")
    env = gymnasium.make(env_id, render_mode="rgb_array", width=size, height=size)
    files.make_dirs(directory)
    paths = []
    global_state = np.random.get_state()
    try:
        for k in tasks:
            np.random.seed(seed * 1000 + k)
            env.action_space.seed(seed * 100_000 + k * 1000 + 999)  # its goal observation's random steps
            ob, info = env.reset(seed=seed * 100_000 + k * 1000 + 999, options={"task_id": k})
            goal = np.asarray(info["goal"], np.float32)[None]
            frames, done, t = [], False, 0
            while not done:
                if t % every == 0:
                    frames.append(Image.fromarray(env.render()))
                action = np.clip(policy.act_from_state(np.asarray(ob, np.float32)[None], goal), -1.0, 1.0)[0]
                ob, _, terminated, truncated, _ = env.step(action)
                done, t = terminated or truncated, t + 1
            frames.append(Image.fromarray(env.render()))
            path = directory / f"task-{k}.gif"
            gif = io.BytesIO()
            frames[0].save(gif, format="GIF", save_all=True, append_images=frames[1:],
                           duration=int(1000 * 0.1 * every), loop=0)  # fmt: skip
            files.write_atomic(path, gif.getvalue())
            paths.append(path)
    except Exception as exc:  # no OpenGL (EGL/OSMesa) on this machine: say so on one line
        if isinstance(exc, MangoError):
            raise
        raise MangoError(f"--video: the simulator cannot render here ({type(exc).__name__}: {exc}); "
                         "set MUJOCO_GL=egl or osmesa, or drop --video") from None  # fmt: skip
    finally:
        np.random.set_state(global_state)
        env.close()
    return paths


def evaluate(
    run: str | Path,
    env_id: str | None = None,
    tasks: tuple[int, ...] = PROTOCOL_TASKS,
    episodes: int = 50,
    seed: int = 0,
    out: str | Path | None = None,
    progress: Progress | None = None,
    video: str | Path | None = None,
    demos: str | Path | None = None,
    workers: int = 1,
    max_steps: int | None = None,
    goal_stages: str | None = None,
    threads: int = 0,
) -> dict:
    """Evaluate the run directory ``run`` (its latest checkpoint) and return (and write to ``out``) the result.

    The run's dataset, when it is still there, must be the one the run was trained on, with an intact manifest (its
    env is what the simulator is chosen by); a run whose dataset is gone is evaluated from its own ``config.json``.
    A manipulation run (a multi-entity dataset) is evaluated closed loop on the held-out demonstrations ``demos``
    (``mango_learn.evaluation.manipulation``), on their success frames or, with ``goal_stages``, on their goal stages
    one after another; ``tasks`` and ``video`` are for locomotion. Either way the simulators run in ``workers``
    processes. The policy runs on ``threads`` torch threads (0: one per CPU that other processes leave free,
    ``mango_learn.threads``), recorded in the result."""
    run = run_dir(run, "RUN")
    threads = numbers.integer(threads, "threads", 0, numbers.COUNT_MAX)
    out = files.local_path(out, "--out") if out is not None else None
    video_dir = files.local_path(video, "--video") if video is not None else None
    policy = load_policy(run)
    chosen = torch_threads.use(threads)
    checked = check_dataset(run, policy.config["dataset"])
    trained_env = policy.config["dataset"].get("env")
    env_id = env_id or trained_env
    if not env_id or not isinstance(env_id, str):
        raise MangoError(f"{run}: its dataset names no simulator; pass --env (e.g. antmaze-medium-v0)")
    start = time.perf_counter()
    extra: dict = {}
    if policy.config["dataset"].get("factorization") == PER_ROBOT:
        if demos is None:
            raise MangoError(f"{run}: a manipulation run is evaluated on held-out demonstrations: pass --demos "
                             f"FILE.h5 (e.g. mango-data collect {env_id} --episodes 20 --seed 100000 "
                             f"--only-success)")  # fmt: skip
        if video_dir is not None:
            raise MangoError("--video: only for locomotion runs")
        from mango_learn.evaluation.manipulation import run_manipulation

        stages = GoalStages.parse(goal_stages) if goal_stages is not None else None
        episodes_run = run_manipulation(policy, env_id, demos, episodes, workers, progress, max_steps, stages)
        results = [TaskResult(1, len(episodes_run), float(np.mean([e.success for e in episodes_run])),
                              float(np.mean([e.length for e in episodes_run])))]  # fmt: skip
        goals = "their goal stages, one after another" if stages else "their success frames"
        extra = {"protocol": f"held-out demonstrations: their seeds and {goals} (docs/evaluation.md)",
                 "goal_stages": stages.to_json() if stages else None,
                 "goals_reached": float(np.mean([e.goals_reached / e.goals for e in episodes_run])),
                 "scenes_matching_demos": _scenes_matching(episodes_run),
                 "demos": {"path": str(Path(demos).resolve()), "sha256": _sha256(Path(demos), "--demos")},
                 "episodes": [asdict(e) for e in episodes_run]}  # fmt: skip
    elif demos is not None or max_steps is not None or goal_stages is not None:
        flag = "demos" if demos is not None else "max-steps" if max_steps is not None else "goal-stages"
        raise MangoError(f"--{flag}: only for manipulation runs (a locomotion run is scored on the env's own "
                         f"goals, to its time limit)")  # fmt: skip
    else:
        results = run_tasks(policy, env_id, tasks, episodes, seed, progress, workers)
    videos = [str(p) for p in record_videos(policy, env_id, tasks, video_dir, seed)] if video_dir else []
    result = {
        "tasks": [asdict(r) for r in results],
        "overall_success": float(np.mean([r.success for r in results])),
        "env": env_id,
        "episodes_per_task": episodes,
        "seed": seed,
        "algo": policy.config["algo"],
        "step": policy.step,
        "run": str(run),
        "checkpoint_sha256": _sha256(run / CHECKPOINT),
        "dataset": {k: policy.config["dataset"].get(k) for k in ("name", "content_sha256", "factorization", "env")},
        "dataset_checked": checked,
        "wall_s": round(time.perf_counter() - start, 3),
        "threads": chosen.threads,
        "videos": videos,
        **extra,
    }
    files.write_json_atomic(run / evaluation_name(policy.step, env_id, trained_env, goal_stages is not None), result)
    if out is not None:
        files.make_dirs(out.parent)
        files.write_json_atomic(out, result)
    return result


def evaluation_name(step: int, env_id: str, trained_env: str | None, staged: bool = False) -> str:
    """The run's file for this evaluation: ``eval-step-N.json`` on the simulator of the run's dataset, which
    ``report`` aggregates; ``eval-step-N-ENV.json`` on any other, and ``…-goal-stages.json`` for a manipulation
    run's evaluation on sequential goals, so that neither ever replaces the run's own result."""
    name = f"{EVAL_PREFIX}{step}"
    if env_id != trained_env:
        name += f"-{files.component(env_id, '--env')}"
    return f"{name}-goal-stages.json" if staged else f"{name}.json"


def check_dataset(run: Path, record: dict) -> bool:
    """Whether the run's dataset was there to check; a MangoError if it is there but its manifest was edited
    (``check_identity``) or it is not the dataset the run was trained on."""
    path = record["path"]
    if not files.is_url(path) and not files.exists(Path(path)):
        return False
    ds = open_dataset(path)
    if ds.content_sha256 != record["content_sha256"]:
        raise MangoError(f"{ds.root}: content_sha256 {ds.content_sha256[:12]}… differs from the one {run} was "
                         f"trained on ({record['content_sha256'][:12]}…); it is not the run's dataset")  # fmt: skip
    return True


def _sha256(path: Path, what: str = "checkpoint") -> str:
    digest = hashlib.sha256()
    with open(files.regular_file(path, what), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _scenes_matching(episodes: list) -> float | None:
    """The fraction of episodes whose reset showed its demonstration's first frame (None: the run sees no images)."""
    checked = [e.scene_matches_demo for e in episodes if e.scene_matches_demo is not None]
    return float(np.mean(checked)) if checked else None
