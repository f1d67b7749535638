"""`mango-data collect`: new OGBench-style maze datasets made in the simulator, by OGBench's own procedure
(``data_gen_scripts/generate_locomaze.py``), written in OGBench's exact file format.

Each step the controller is given the unit direction toward the maze's BFS oracle subgoal
(``get_oracle_subgoal(xy, goal)``) — or, for ``explore``, a random direction redrawn every 10 steps — and its
action gets Gaussian noise and is clipped to [-1, 1]:

- the ant is driven by a directional policy: a callable mapping observations [B, 29] =
  ``[state without xy (27), direction (2)]`` to actions [B, 8]. By default it is the expert file's actor at temperature
  0 (tanh of its mean, ``mango_data.sim.actor``): the one Mango ships, or one ``mango-learn expert train`` made;
- the point mass's oracle action *is* the direction (OGBench's ``actor_fn = ob[-2:]``).

Kinds: ``navigate`` starts in a random free cell with a goal in a random non-corridor ("vertex") cell and draws a new
goal each time one is reached; ``stitch`` holds one goal 4 cells away (BFS) for the whole episode; ``explore``
follows random directions. Defaults are OGBench's (``commands.sh``): navigate 1001 steps per episode (giant 2001),
stitch 201, explore 501; noise 0.2 for the ant (1.0 for explore), 0.5 for the point mass; and a validation file
``<out>-val.npz`` with a tenth as many episodes. Episodes run with ``terminate_at_goal=False`` to the time limit, so
every episode has the same number of rows and ``terminals`` marks its last one.

Every episode's randomness — its cells, goals, directions, noise, and the simulator's own draws (OGBench's maze uses
NumPy's global generator; it is set per episode and restored afterwards) — comes from (seed, episode index) alone,
so a file is the same whatever the number of ``workers``.

Antsoccer needs OGBench's second expert (ant dribbling a ball, 12M SAC steps) and humanoidmaze a humanoid expert
(40M steps); neither is built, so those environments are refused.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.sim.actor import ExpertActor, shipped_expert_path
from mango_data.sim.npz import KEYS, save_ogbench_npz

KINDS = ("navigate", "stitch", "explore")
MAZES = ("medium", "large", "giant", "teleport")
STITCH_CELLS = 4  # BFS distance of a stitch goal
EXPLORE_INTERVAL = 10  # steps between random directions in explore
Progress = Callable[[int, int], None]  # (episodes done, episodes in all)
Policy = Callable[[np.ndarray], np.ndarray]  # the ant's: observations [B, 29] → actions [B, 8]


@dataclass(frozen=True)
class CollectSpec:
    env: str  # OGBench simulator id, e.g. antmaze-medium-v0
    kind: str  # navigate | stitch | explore
    episodes: int  # training episodes (written to --out)
    val_episodes: int  # validation episodes (written to <out>-val.npz; 0 for none)
    episode_steps: int  # rows per episode
    noise: float  # std of the Gaussian action noise
    seed: int
    expert: str  # path of the ant expert's weights ("" for the point mass)

    @property
    def robot(self) -> str:
        return self.env.split("maze")[0]  # "ant" or "point"


@dataclass
class CollectResult:
    out: Path
    val_out: Path | None
    spec: CollectSpec
    rows: int  # rows in --out
    goals_reached: int  # navigate: goals reached in the training episodes (each reached goal is replaced)
    episodes_at_goal: int  # episodes whose final state is within the success radius of their (last) goal
    episodes_in_goal_cell: int  # episodes that end in their (last) goal's cell (where the oracle leads)
    wall_s: float

    def to_json(self) -> dict:
        d = asdict(self)
        return {**d, "out": str(self.out), "val_out": str(self.val_out) if self.val_out else None}


def make_spec(env: str, kind: str, episodes: int, noise: float | None = None, expert: str | None = None,
              seed: int = 0, episode_steps: int | None = None,
              val_episodes: int | None = None) -> CollectSpec:  # fmt: skip
    """Check the request and fill in OGBench's defaults."""
    robot, _, rest = env.partition("maze-")
    maze = rest.removesuffix("-v0")
    if env.startswith(("antsoccer", "humanoidmaze")):
        which = "ant-with-ball (antball, 12M SAC steps)" if env.startswith("antsoccer") else "humanoid (40M SAC steps)"
        raise MangoError(f"{env}: collecting it needs OGBench's {which} expert, which Mango does not ship; "
                         f"ant and point mazes are supported")  # fmt: skip
    if robot not in ("ant", "point") or maze not in MAZES or not rest.endswith("-v0"):
        known = ", ".join(f"{r}maze-{m}-v0" for r in ("ant", "point") for m in MAZES)
        raise MangoError(f"unknown maze environment {env!r}; known: {known}")
    if kind not in KINDS:
        raise MangoError(f"--kind {kind!r}: expected one of {', '.join(KINDS)}")
    if episodes < 1:
        raise MangoError(f"--episodes {episodes}: need at least 1")
    if episode_steps is None:
        episode_steps = {"navigate": 2001 if maze == "giant" else 1001, "stitch": 201, "explore": 501}[kind]
    if episode_steps < 2:
        raise MangoError(f"--episode-steps {episode_steps}: need at least 2 rows per episode")
    if noise is None:
        noise = 0.5 if robot == "point" else (1.0 if kind == "explore" else 0.2)
    if not np.isfinite(noise) or noise < 0:
        raise MangoError(f"--noise {noise}: must be a finite number ≥ 0")
    if robot == "ant":
        if expert is None:
            expert = str(shipped_expert_path())
        if not Path(expert).is_file():
            raise MangoError(f"{expert}: no such expert file (train one with `mango-learn expert train`)")
    elif expert is not None:
        raise MangoError(f"--expert: {env} is driven by its oracle direction, not an expert")
    val = episodes // 10 if val_episodes is None else val_episodes
    if val < 0:
        raise MangoError(f"--val-episodes {val}: must be ≥ 0")
    return CollectSpec(env, kind, episodes, val, episode_steps, float(noise), seed, expert or "")


def collect(spec: CollectSpec, out: str | Path, workers: int = 1, force: bool = False,
            progress: Progress | None = None, policy: Policy | None = None) -> CollectResult:  # fmt: skip
    """Run ``spec`` and write ``out`` (and ``<out>-val.npz``), both renamed into place only when both are done.

    ``policy`` drives the ant (default: the actor of ``spec.expert``); it is pickled to each worker process when
    ``workers`` > 1, and must be deterministic for the file not to depend on ``workers``."""
    out = Path(out)
    if out.suffix != ".npz":
        raise MangoError(f"{out}: the output must be an .npz file (OGBench's format)")
    val_out = out.with_name(out.stem + "-val.npz") if spec.val_episodes else None
    for path in (out, val_out):
        if path is not None and path.exists() and not force:
            raise MangoError(f"{path}: already exists; pass --force to overwrite it")
    if workers < 1:
        raise MangoError(f"--workers {workers}: need at least 1")
    if spec.robot != "ant":
        if policy is not None:
            raise MangoError(f"policy: {spec.env} is driven by its oracle direction, not a policy")
    elif policy is None:
        policy = ExpertActor(spec.expert)
    start = time.perf_counter()
    total = spec.episodes + spec.val_episodes
    episodes = _run_all(spec, policy, total, workers, progress)
    train, val = episodes[: spec.episodes], episodes[spec.episodes :]
    arrays = {k: np.concatenate([e.arrays[k] for e in train]) for k in KEYS}
    staged = [(out, arrays)]
    if val_out is not None:
        staged.append((val_out, {k: np.concatenate([e.arrays[k] for e in val]) for k in KEYS}))
    tmp_paths = []
    try:
        for path, data in staged:
            tmp = path.with_name(f".{path.name}.collecting.npz")
            save_ogbench_npz(tmp, data)
            tmp_paths.append((tmp, path))
        for tmp, path in tmp_paths:
            os.replace(tmp, path)
    finally:
        for tmp, _ in tmp_paths:
            tmp.unlink(missing_ok=True)
    return CollectResult(out, val_out, spec, len(arrays["terminals"]), sum(e.goals_reached for e in train),
                         sum(e.at_goal for e in train), sum(e.in_goal_cell for e in train),
                         time.perf_counter() - start)  # fmt: skip


@dataclass
class Episode:
    arrays: dict[str, np.ndarray]
    goals_reached: int
    at_goal: bool
    in_goal_cell: bool


def _run_all(spec: CollectSpec, policy: Policy | None, total: int, workers: int, progress: Progress | None
             ) -> list[Episode]:  # fmt: skip
    if workers == 1 or total == 1:
        episodes = []
        with _Collector(spec, policy) as collector:
            for i in range(total):
                episodes.append(collector.episode(i))
                if progress is not None:
                    progress(i + 1, total)
        return episodes
    import multiprocessing as mp

    chunks = [list(range(i, min(i + 8, total))) for i in range(0, total, 8)]
    results: dict[int, list[Episode]] = {}
    with mp.get_context("spawn").Pool(min(workers, len(chunks)), initializer=_init_worker,
                                        initargs=(spec, policy)) as pool:  # fmt: skip
        for first, chunk in pool.imap_unordered(_work, chunks):
            results[first] = chunk
            if progress is not None:
                progress(sum(len(c) for c in results.values()), total)
    return [e for first in sorted(results) for e in results[first]]


_WORKER: _Collector | None = None


def _init_worker(spec: CollectSpec, policy: Policy | None) -> None:
    global _WORKER
    _WORKER = _Collector(spec, policy).__enter__()


def _work(indices: list[int]) -> tuple[int, list[Episode]]:
    assert _WORKER is not None
    return indices[0], [_WORKER.episode(i) for i in indices]


class _Collector:
    """One simulator and controller; ``episode(i)`` is a pure function of (spec, policy, i). ``policy`` drives the
    ant (default: the actor of ``spec.expert``) and is ignored for the point mass."""

    def __init__(self, spec: CollectSpec, policy: Policy | None = None) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import gymnasium
        import ogbench  # noqa: F401  (registers the environments)

        self.spec = spec
        self.env = gymnasium.make(spec.env, terminate_at_goal=False, max_episode_steps=spec.episode_steps)
        maze = self.env.unwrapped
        self.maze_map = np.asarray(maze.maze_map)
        self.all_cells = [tuple(int(x) for x in ij) for ij in np.argwhere(self.maze_map == 0)]
        self.vertex_cells = [c for c in self.all_cells if not self._corridor(c)]
        self.tolerance = 0.5 if spec.robot == "ant" else 1.0  # OGBench's success radius
        self._subgoals: dict[tuple, np.ndarray] = {}
        self.policy: Policy | None = None
        if spec.robot == "ant":
            import torch

            torch.set_num_threads(1)  # one core per simulator (and the same arithmetic in every worker)
            self.policy = policy if policy is not None else ExpertActor(spec.expert)

    def __enter__(self) -> _Collector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.env.close()

    def _oracle_subgoal(self, xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        """The maze's own ``get_oracle_subgoal``, remembered per (cell, goal cell): its answer depends on nothing
        else, and its breadth-first search would otherwise run every step."""
        maze = self.env.unwrapped
        key = (maze.xy_to_ij(xy), maze.xy_to_ij(goal_xy))
        subgoal = self._subgoals.get(key)
        if subgoal is None:
            subgoal = self._subgoals[key] = maze.get_oracle_subgoal(xy, goal_xy)[0]
        return subgoal

    def _corridor(self, ij: tuple[int, int]) -> bool:
        """A straight hallway cell: open on two opposite sides, walled on the other two (OGBench excludes these
        from goal cells)."""
        m, (i, j) = self.maze_map, ij
        vertical = m[i - 1, j] == 0 and m[i + 1, j] == 0 and m[i, j - 1] == 1 and m[i, j + 1] == 1
        horizontal = m[i, j - 1] == 0 and m[i, j + 1] == 0 and m[i - 1, j] == 1 and m[i + 1, j] == 1
        return bool(vertical or horizontal)

    def _stitch_goal(self, init: tuple[int, int], rng: np.random.Generator) -> tuple[int, int]:
        """A free cell exactly STITCH_CELLS moves away (breadth-first), or the start cell if there is none."""
        dist = {init: 0}
        frontier = [init]
        ring = []
        while frontier:
            nxt = []
            for i, j in frontier:
                for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
                    c = (i + di, j + dj)
                    if (0 <= c[0] < self.maze_map.shape[0] and 0 <= c[1] < self.maze_map.shape[1]
                            and self.maze_map[c] == 0 and c not in dist):  # fmt: skip
                        dist[c] = dist[(i, j)] + 1
                        nxt.append(c)
                        if dist[c] == STITCH_CELLS:
                            ring.append(c)
            frontier = [] if ring else nxt
        return ring[int(rng.integers(len(ring)))] if ring else init

    def episode(self, index: int) -> Episode:
        spec, env, maze = self.spec, self.env, self.env.unwrapped
        seeds = np.random.SeedSequence([spec.seed, index]).generate_state(2)
        rng = np.random.default_rng(seeds[0])
        saved = np.random.get_state()
        np.random.seed(int(seeds[1]))  # the maze's own draws (reset noise, teleport exits) use the global generator
        try:
            init = self.all_cells[int(rng.integers(len(self.all_cells)))]
            if spec.kind == "stitch":
                goal = self._stitch_goal(init, rng)
            else:
                goal = self.vertex_cells[int(rng.integers(len(self.vertex_cells)))]
            ob, _ = env.reset(seed=int(seeds[1] % 2**31), options={"task_info": {"init_ij": init, "goal_ij": goal}})
            rows = spec.episode_steps
            data = {"observations": np.empty((rows, len(ob)), np.float32), "actions": np.empty((rows, 2 if self.policy
                    is None else 8), np.float32), "terminals": np.zeros(rows, bool)}  # fmt: skip
            qpos, qvel = [], []
            reached = 0
            direction = np.zeros(2)
            for t in range(rows):
                xy = maze.get_xy()
                if spec.kind == "explore":
                    if t % EXPLORE_INTERVAL == 0:
                        direction = rng.standard_normal(2)
                        direction = direction / (np.linalg.norm(direction) + 1e-6)
                else:
                    subgoal = self._oracle_subgoal(xy, maze.cur_goal_xy)
                    direction = (subgoal - xy) / (np.linalg.norm(subgoal - xy) + 1e-6)
                if self.policy is None:
                    action = direction.copy()
                else:
                    state = maze.get_ob(ob_type="states")
                    action = np.asarray(self.policy(np.concatenate([state[2:], direction])[None]), np.float64)[0]
                action = np.clip(action + rng.normal(0.0, spec.noise, action.shape), -1.0, 1.0)
                next_ob, _, terminated, truncated, info = env.step(action)
                if info["success"] and spec.kind == "navigate":
                    reached += 1
                    maze.set_goal(self.vertex_cells[int(rng.integers(len(self.vertex_cells)))])
                data["observations"][t] = ob
                data["actions"][t] = action
                data["terminals"][t] = terminated or truncated
                qpos.append(info["prev_qpos"])
                qvel.append(info["prev_qvel"])
                ob = next_ob
            at_goal = bool(np.linalg.norm(maze.get_xy() - np.asarray(maze.cur_goal_xy)) <= self.tolerance)
            in_goal_cell = maze.xy_to_ij(maze.get_xy()) == maze.xy_to_ij(maze.cur_goal_xy)
        finally:
            np.random.set_state(saved)
        assert data["terminals"][-1] and data["terminals"].sum() == 1, "an episode ended before its time limit"
        data["qpos"] = np.asarray(qpos, np.float32)
        data["qvel"] = np.asarray(qvel, np.float32)
        return Episode(data, reached, at_goal, in_goal_cell)
