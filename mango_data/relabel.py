"""Goal relabeling and goal rewards: the one place that defines them (the converter and the learner both use it).

A goal for row ``t`` is the index of another row of the dataset. It is drawn, as in OGBench's ``GCDataset``, from
- the current state (``p_cur``): the goal is ``t`` itself;
- a future state of the same episode (``p_traj``): ``t + k`` with ``k ~ Geometric(1 - discount)`` (or uniform over
  ``t+1 .. last``), capped at the episode's last row;
- a random state of the dataset (``p_rand``).

Unlike OGBench, whose regular loader drops each episode's last observation, the last row of an episode is a goal like
any other: it is a real state that the last transition reaches.

Rewards are sparse goal rewards: ``index`` gives ``hit`` (0) when the goal *is* the current row (OGBench's
``gc_negative`` reward, ``success = (t == goal_index)``) and ``miss`` (-1) otherwise; ``distance`` gives ``hit`` when
the current state's goal columns (torso xy, or the ball's xy) are within ``threshold`` of the goal's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from mango_data.errors import MangoError


@dataclass(frozen=True)
class GoalSampling:
    """How a goal row is drawn for each row (defaults: OGBench's value-goal mix)."""

    p_cur: float = 0.2  # probability that the goal is the current row
    p_traj: float = 0.5  # probability of a future row of the same episode
    p_rand: float = 0.3  # probability of a uniformly random row of the dataset
    geometric: bool = True  # future offsets ~ Geometric(1 - discount); False: uniform over the rest of the episode
    discount: float = 0.99  # the discount that sets the geometric offsets' mean, 1 / (1 - discount)

    def __post_init__(self) -> None:
        probs = (self.p_cur, self.p_traj, self.p_rand)
        if any(not 0.0 <= p <= 1.0 for p in probs) or abs(sum(probs) - 1.0) > 1e-6:
            raise MangoError(
                f"goal probabilities p_cur={self.p_cur}, p_traj={self.p_traj}, p_rand={self.p_rand} "
                "must each lie in [0, 1] and sum to 1"
            )
        if not 0.0 < self.discount < 1.0:
            raise MangoError(f"discount must lie in (0, 1), got {self.discount}")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RewardSpec:
    """The sparse goal reward."""

    kind: Literal["index", "distance"] = "index"  # index: goal_index == t; distance: goal columns within threshold
    hit: float = 0.0  # reward when the goal is reached
    miss: float = -1.0  # reward otherwise
    threshold: float = 0.5  # distance kind: success radius (OGBench's ant goal tolerance)
    columns: tuple[int, ...] = field(default=())  # distance kind: state columns compared (set from the layout)

    def __post_init__(self) -> None:
        if self.kind not in ("index", "distance"):
            raise MangoError(f"unknown reward kind {self.kind!r}; expected 'index' or 'distance'")
        if self.kind == "distance" and self.threshold <= 0:
            raise MangoError(f"distance reward threshold must be > 0, got {self.threshold}")

    def to_json(self) -> dict:
        out = asdict(self)
        out["columns"] = list(self.columns)
        return out


def episode_last_rows(episode_ends: np.ndarray) -> np.ndarray:
    """For every row, the index of the last row of its episode (``episode_ends`` cumulative, exclusive)."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    lengths = np.diff(ends, prepend=0)
    return np.repeat(ends - 1, lengths)


def sample_goals(
    rows: np.ndarray,
    last_rows: np.ndarray,
    n_rows: int,
    sampling: GoalSampling,
    rng: np.random.Generator,
) -> np.ndarray:
    """Goal row for each of ``rows`` (int64), vectorized.

    ``last_rows[i]`` is the last row of the episode holding ``rows[i]``; random goals are drawn from ``0 .. n_rows-1``.
    The draws are made in a fixed order (branch, offset, random row), so the same generator state gives the same goals.
    """
    rows = np.asarray(rows, dtype=np.int64)
    n = rows.shape[0]
    branch = rng.random(n)
    offset_u = rng.random(n)
    random_rows = rng.integers(0, n_rows, size=n, dtype=np.int64)

    if sampling.geometric:
        # Inverse CDF of Geometric(p = 1 - discount) on {1, 2, ...}.
        k = np.floor(np.log1p(-offset_u) / np.log(sampling.discount)) + 1.0
        future = rows + np.minimum(k, np.float64(n_rows)).astype(np.int64)
    else:
        remaining = last_rows - rows  # number of rows after t in the episode
        future = rows + 1 + np.floor(offset_u * remaining).astype(np.int64)
    future = np.minimum(future, last_rows)

    goals = np.where(
        branch < sampling.p_cur, rows, np.where(branch < sampling.p_cur + sampling.p_traj, future, random_rows)
    )
    return goals.astype(np.int64)


def relabel_rows(episode_ends: np.ndarray, sampling: GoalSampling, seed: int) -> np.ndarray:
    """The goal row of every row of a dataset with these episodes: ``sample_goals`` over all rows, with
    ``numpy.random.default_rng(seed)``. This is the draw the converter materializes as ``data/goal_index``."""
    n = int(episode_ends[-1])
    rows = np.arange(n, dtype=np.int64)
    return sample_goals(rows, episode_last_rows(episode_ends), n, sampling, np.random.default_rng(seed))


def goal_reward(
    rows: np.ndarray, goal_index: np.ndarray, spec: RewardSpec, state: np.ndarray | None = None
) -> np.ndarray:
    """Sparse goal reward (float32) of each row for its goal; ``distance`` needs ``state``, the global state."""
    if spec.kind == "index":
        reached = np.asarray(rows) == np.asarray(goal_index)
    else:
        assert state is not None and spec.columns, "distance reward needs the state and its goal columns"
        cols = list(spec.columns)
        here = state[rows][:, cols].astype(np.float64)
        there = state[goal_index][:, cols].astype(np.float64)
        reached = np.linalg.norm(here - there, axis=1) <= spec.threshold
    return np.where(reached, np.float32(spec.hit), np.float32(spec.miss)).astype(np.float32)
