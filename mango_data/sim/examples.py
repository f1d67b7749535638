"""Small datasets in OGBench's exact file format, made by running the real OGBench simulator (no downloads).

The antmaze examples are collected the way OGBench collected its ant datasets (``mango_data.sim.collect``, navigate):
a directional SAC expert — Mango's own, shipped with ``mango_data.sim``, since OGBench's is not released — steered by
the maze's BFS oracle, with N(0, 0.2²) action noise. Antsoccer has no expert (OGBench's dribbling expert is a second,
12M-step SAC run), so its example uses a scripted controller: a noisy trotting gait (diagonal legs in phase, random
frequency and heading per episode, Gaussian noise as in OGBench's generator), not goal-directed. PointMaze uses
OGBench's own kind of oracle: the unit direction toward the next waypoint on the maze's shortest path to the goal
(``get_oracle_subgoal``) plus N(0, 0.5²) noise, with a new random goal cell whenever the current one is reached (the
navigate protocol), so its data is goal-directed. (``mango-data collect pointmaze-…`` follows OGBench's generator to
the letter instead; this example predates it and the learning checks in ``docs/`` were made with it.)

The physics, observation layout, episode structure and file layout are OGBench's
(``data_gen_scripts/generate_locomaze.py``): row t holds the observation before action t, ``terminals`` is true on each
episode's last row, ``qpos``/``qvel`` are the simulator state of that row, everything float32 except ``terminals``
(bool), written with ``np.savez_compressed``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.sim.npz import KEYS, save_ogbench_npz


@dataclass(frozen=True)
class Example:
    env: str  # OGBench simulator id
    episodes: int  # default number of episodes
    episode_rows: int  # default rows per episode (OGBench's navigate files use 1001)
    controller: str = "gait"  # expert (ant: mango_data.sim.collect), gait (scripted ant) or oracle (point mass)


EXAMPLES = {
    "antmaze-medium-navigate-v0": Example("antmaze-medium-v0", episodes=8, episode_rows=201, controller="expert"),
    "antmaze-large-navigate-v0": Example("antmaze-large-v0", episodes=8, episode_rows=201, controller="expert"),
    "antsoccer-arena-navigate-v0": Example("antsoccer-arena-v0", episodes=8, episode_rows=201),
    "pointmaze-medium-navigate-v0": Example("pointmaze-medium-v0", episodes=40, episode_rows=1001, controller="oracle"),
}
POINT_GOAL_TOLERANCE = 1.0  # OGBench's success radius for the point mass
MANISKILL_EXAMPLE = "maniskill-two-robot"  # a ManiSkill3 multi-agent .h5 (needs the maniskill extra)


def oracle_action(env, xy: np.ndarray, goal_xy: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Unit direction toward the next waypoint on the maze's shortest path to ``goal_xy`` (the goal itself once the
    waypoint is the goal's cell), plus Gaussian noise."""
    maze = env.unwrapped
    waypoint, _ = maze.get_oracle_subgoal(xy, goal_xy)
    if maze.xy_to_ij(waypoint) == maze.xy_to_ij(goal_xy):
        waypoint = goal_xy
    direction = np.asarray(waypoint) - xy
    direction = direction / max(float(np.linalg.norm(direction)), 1e-6)
    return np.clip(direction + rng.normal(0.0, noise, size=2), -1.0, 1.0)


def _gait_action(t: int, freq: float, phase: np.ndarray, turn: float) -> np.ndarray:
    """Trot: hips swing and ankles lift in anti-phase for the two diagonal pairs. Actuator order is
    hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3."""
    s = np.sin(2 * np.pi * freq * t * 0.1 + phase)
    c = np.cos(2 * np.pi * freq * t * 0.1 + phase)
    a = np.empty(8)
    a[0::2] = 0.6 * s + turn  # hips
    a[1::2] = 0.6 * c  # ankles
    return a


def make_example(
    name: str,
    out: str | Path,
    episodes: int | None = None,
    episode_rows: int | None = None,
    seed: int = 0,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Run the simulator and write ``out`` (an .npz in OGBench's format). Returns the path."""
    if name == MANISKILL_EXAMPLE:  # ManiSkill3's TwoRobotStackCube-v1, an .h5 + .json (sim.maniskill_example)
        from mango_data.sim.maniskill_example import make_maniskill_example

        return make_maniskill_example(out, 2 if episodes is None else episodes,
                                      20 if episode_rows is None else episode_rows, seed, force, progress)  # fmt: skip
    if name not in EXAMPLES:
        raise MangoError(f"unknown example {name!r}; known: {', '.join([*EXAMPLES, MANISKILL_EXAMPLE])}")
    spec = EXAMPLES[name]
    episodes = spec.episodes if episodes is None else episodes
    episode_rows = spec.episode_rows if episode_rows is None else episode_rows
    if episodes < 1 or episode_rows < 2:
        raise MangoError(f"an example needs at least 1 episode of at least 2 rows (got {episodes} x {episode_rows})")
    out = Path(out)
    if out.suffix != ".npz":
        raise MangoError(f"{out}: the example file must end in .npz (OGBench's format)")
    if out.exists() and not force:
        raise MangoError(f"{out}: already exists; pass --force to overwrite it")
    if spec.controller == "expert":
        from mango_data.sim.collect import collect, make_spec

        task = make_spec(spec.env, "navigate", episodes, seed=seed, episode_steps=episode_rows, val_episodes=0)
        rows = None if progress is None else (lambda done, total: progress(done * episode_rows, total * episode_rows))
        return collect(task, out, force=force, progress=rows).out

    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium
    import ogbench  # noqa: F401  (registers the OGBench environments)

    env = gymnasium.make(spec.env, terminate_at_goal=False, max_episode_steps=episode_rows)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    free_cells = [tuple(int(x) for x in ij) for ij in np.argwhere(env.unwrapped.maze_map == 0)]
    data: dict[str, list] = {k: [] for k in KEYS}
    total = episodes * episode_rows
    global_state = np.random.get_state()  # OGBench's maze draws its noise from numpy's global generator
    np.random.seed(seed)
    try:
        for ep in range(episodes):
            # As OGBench's navigate generator: start in a random free cell, with a random goal cell.
            picks = rng.choice(len(free_cells), size=3, replace=False)
            cells = [free_cells[i] for i in picks]
            if "agent_init_ij" in env.unwrapped.task_infos[0]:
                task = {"agent_init_ij": cells[0], "ball_init_ij": cells[1], "goal_ij": cells[2]}
            else:
                task = {"init_ij": cells[0], "goal_ij": cells[2]}
            ob, _ = env.reset(seed=seed if ep == 0 else None, options={"task_info": task})
            freq = rng.uniform(0.8, 1.6)
            turn = rng.uniform(-0.25, 0.25)
            phase = np.array([0.0, np.pi, np.pi, 0.0])  # legs 4, 1, 2, 3: diagonals (1, 4) and (2, 3) in phase
            for t in range(episode_rows):
                if spec.controller == "oracle":
                    goal_xy = np.asarray(env.unwrapped.cur_goal_xy)
                    if np.linalg.norm(ob[:2] - goal_xy) <= POINT_GOAL_TOLERANCE:  # reached: a new goal cell
                        env.unwrapped.set_goal(goal_ij=free_cells[int(rng.integers(len(free_cells)))])
                        goal_xy = np.asarray(env.unwrapped.cur_goal_xy)
                    action = oracle_action(env, ob[:2], goal_xy, rng, noise=0.5)
                else:
                    action = np.clip(_gait_action(t, freq, phase, turn) + rng.normal(0.0, 0.2, size=8), -1.0, 1.0)
                next_ob, _, terminated, truncated, info = env.step(action)
                data["observations"].append(ob)
                data["actions"].append(action)
                data["terminals"].append(terminated or truncated)
                data["qpos"].append(info["prev_qpos"])
                data["qvel"].append(info["prev_qvel"])
                ob = next_ob
            if progress is not None:
                progress((ep + 1) * episode_rows, total)
    finally:
        np.random.set_state(global_state)
    env.close()
    arrays = {k: np.asarray(v, dtype=bool if k == "terminals" else np.float32) for k, v in data.items()}
    assert arrays["terminals"].sum() == episodes and arrays["terminals"][-1]

    save_ogbench_npz(out, arrays)
    return out
