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
the current state's goal columns (torso xy, or the ball's xy) are within ``threshold`` of the goal's. Multi-entity
datasets have one reward per agent (``entity_rewards``), each on the agent's own observation columns.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from mango_data import numbers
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
        for key in ("p_cur", "p_traj", "p_rand"):
            numbers.probability(getattr(self, key), f"goal probability {key}")
        numbers.real(self.discount, "discount", 0.0, 1.0, lo_open=True, hi_open=True)
        if not isinstance(self.geometric, bool):
            raise MangoError(f"geometric: expected true or false, got {self.geometric!r}")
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
        numbers.real(self.hit, "reward hit", float32=True)  # written into data/reward as float32
        numbers.real(self.miss, "reward miss", float32=True)
        numbers.real(self.threshold, "reward threshold", 0.0)
        for c in self.columns:
            numbers.integer(c, "reward column", 0, 2**31 - 1)
        if self.kind == "distance" and self.threshold <= 0:
            raise MangoError(f"distance reward threshold must be > 0, got {self.threshold}")

    def to_json(self) -> dict:
        out = asdict(self)
        out["columns"] = list(self.columns)
        return out


DEFAULT_STAGE_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)


@dataclass(frozen=True)
class GoalStages:
    """The sequential goals of a manipulation task (the paper evaluates five per task), taken from each demo's
    progress: stage k of an episode is its row at ``fractions[k]`` of the way from its first row to its anchor,
    the episode's final observation (``episode``) or its first success frame (``success``; episodes that never
    succeed use their final observation). ``--goal-stages`` spells it ``0.2,0.4,0.6,0.8,1``, ``success`` (five
    equal steps to the first success) or ``success:0.5,1``."""

    anchor: Literal["episode", "success"] = "success"
    fractions: tuple[float, ...] = DEFAULT_STAGE_FRACTIONS

    @staticmethod
    def parse(text: str) -> GoalStages:
        anchor, _, rest = text.partition(":")
        if anchor not in ("episode", "success"):
            anchor, rest = "episode", text
        try:
            fractions = tuple(float(x) for x in rest.split(",")) if rest.strip() else DEFAULT_STAGE_FRACTIONS
        except ValueError:
            raise MangoError(f"--goal-stages {text!r}: expected fractions like 0.2,0.4,0.6,0.8,1, 'success' or "
                             "'success:0.5,1'") from None  # fmt: skip
        if not fractions or any(not 0.0 <= f <= 1.0 for f in fractions) or list(fractions) != sorted(fractions):
            raise MangoError(f"--goal-stages {text!r}: fractions must increase within [0, 1]")
        return GoalStages(anchor, fractions)  # type: ignore[arg-type]

    def to_json(self) -> dict:
        return {"anchor": self.anchor, "fractions": list(self.fractions)}

    def rows(self, episode_ends: np.ndarray, success: np.ndarray) -> np.ndarray:
        """int64 [R, K]: every row's K stage goal rows (those of its episode)."""
        ends = np.asarray(episode_ends, dtype=np.int64)
        starts = np.concatenate([[0], ends[:-1]])
        anchor = ends - 1
        if self.anchor == "success":
            for e, (lo, hi) in enumerate(zip(starts, ends, strict=True)):
                hits = np.flatnonzero(success[lo:hi])
                if hits.size:
                    anchor[e] = lo + hits[0]
        f = np.asarray(self.fractions, dtype=np.float64)
        per_episode = starts[:, None] + np.rint(f[None, :] * (anchor - starts)[:, None]).astype(np.int64)
        return np.repeat(per_episode, ends - starts, axis=0)


def episode_last_rows(episode_ends: np.ndarray) -> np.ndarray:
    """For every row, the index of the last row of its episode (``episode_ends`` cumulative, exclusive)."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    lengths = np.diff(ends, prepend=0)
    return np.repeat(ends - 1, lengths)


@dataclass(frozen=True)
class GoalDraw:
    """Goal rows drawn for a batch of rows (numpy arrays or torch tensors, as given)."""

    index: Any  # int64 goal row of each row
    future: Any  # bool: the goal came from the trajectory branch (a future row of the same episode)


def goals_from_uniforms(
    rows: Any, last_rows: Any, n_rows: int, sampling: GoalSampling, branch: Any, offset: Any, pick: Any
) -> GoalDraw:
    """The goal rows for ``rows`` given three uniform [0, 1) draws per row; works on numpy arrays and torch tensors
    alike (the converter uses numpy, the learner draws on its training device).

    ``last_rows[i]`` is the last row of the episode holding ``rows[i]``. ``branch`` picks current / future / random,
    ``offset`` sets how far ahead a future goal lies, ``pick`` chooses the random row ``floor(pick * n_rows)``."""
    xp = _namespace(rows)
    if sampling.geometric:
        # Inverse CDF of Geometric(p = 1 - discount) on {1, 2, ...}, capped so it cannot overflow.
        k = xp.floor(xp.log1p(-offset) / math.log(sampling.discount)) + 1.0
        future = rows + _as_int(xp.minimum(k, k * 0 + float(n_rows)))
    else:
        future = rows + 1 + _as_int(xp.floor(offset * (last_rows - rows)))
    future = xp.minimum(future, last_rows)
    random_rows = xp.minimum(_as_int(xp.floor(pick * n_rows)), rows * 0 + (n_rows - 1))
    is_future = (branch >= sampling.p_cur) & (branch < sampling.p_cur + sampling.p_traj)
    index = xp.where(branch < sampling.p_cur, rows, xp.where(is_future, future, random_rows))
    return GoalDraw(index, is_future)


def sample_goals(
    rows: np.ndarray,
    last_rows: np.ndarray,
    n_rows: int,
    sampling: GoalSampling,
    rng: np.random.Generator,
) -> np.ndarray:
    """Goal row for each of ``rows`` (int64), vectorized, with a numpy generator.

    The draws are made in a fixed order (branch, offset, random pick), so the same generator state gives the same
    goals."""
    rows = np.asarray(rows, dtype=np.int64)
    n = rows.shape[0]
    branch, offset, pick = rng.random(n), rng.random(n), rng.random(n)
    return goals_from_uniforms(
        rows, np.asarray(last_rows, dtype=np.int64), n_rows, sampling, branch, offset, pick
    ).index


def relabel_rows(episode_ends: np.ndarray, sampling: GoalSampling, seed: int) -> np.ndarray:
    """The goal row of every row of a dataset with these episodes: ``sample_goals`` over all rows, with
    ``numpy.random.default_rng(seed)``. This is the draw the converter materializes as ``data/goal_index``."""
    n = int(episode_ends[-1])
    rows = np.arange(n, dtype=np.int64)
    return sample_goals(rows, episode_last_rows(episode_ends), n, sampling, np.random.default_rng(seed))


def goal_reached(rows: Any, goal_index: Any, spec: RewardSpec, state: Any = None) -> Any:
    """Whether each row has reached its goal under ``spec`` (numpy or torch, as given)."""
    if spec.kind == "index":
        return rows == goal_index
    assert state is not None and spec.columns, "distance reward needs the state and its goal columns"
    cols = list(spec.columns)
    diff = state[goal_index][:, cols] - state[rows][:, cols]
    diff = diff.astype(np.float64) if isinstance(diff, np.ndarray) else diff.double()
    return (diff * diff).sum(-1) <= spec.threshold * spec.threshold


def goal_reward(rows: Any, goal_index: Any, spec: RewardSpec, state: Any = None) -> Any:
    """Sparse goal reward (float32) of each row for its goal; ``distance`` needs ``state``, the global state."""
    reached = goal_reached(rows, goal_index, spec, state)
    if isinstance(reached, np.ndarray):
        return np.where(reached, np.float32(spec.hit), np.float32(spec.miss)).astype(np.float32)
    return (reached.float() * (spec.hit - spec.miss) + spec.miss).float()


def entity_rewards(state: np.ndarray, goal_index: np.ndarray, spec: RewardSpec, agents: list[dict]) -> np.ndarray:
    """float32 [R, N]: each agent's goal reward (multi-entity datasets); ``distance`` compares the agent's own
    observation columns (``agents``: the manifest's agent entries)."""
    rows = np.arange(state.shape[0], dtype=np.int64)
    out = []
    for agent in agents:
        agent_spec = replace(spec, columns=tuple(agent["obs_columns"])) if spec.kind == "distance" else spec
        out.append(goal_reward(rows, goal_index, agent_spec, state))
    return np.stack(out, axis=1).astype(np.float32)


def shaped_goal_reward(
    rows: Any, goal_index: Any, spec: RewardSpec, state: Any, columns: tuple[int, ...], radius: float
) -> Any:  # fmt: skip
    """A denser reward than the goal reward, for experiments on reward sparsity (the MangoBench paper's §5.4): ``hit``
    where the goal is reached (as ``goal_reached`` decides), else ``hit + (miss − hit) · min(d / radius, 1)``, d the
    Euclidean distance between the row's and the goal's ``columns`` (the torso or ball xy). A small ``radius`` makes it
    dense only near the goal; a radius as wide as the maze makes it dense everywhere. float32, numpy or torch."""
    if radius <= 0:
        raise MangoError(f"shaped reward radius must be > 0, got {radius}")
    if not columns:
        raise MangoError("shaped reward needs the goal columns (the layout's goal_xy)")
    cols = list(columns)
    diff = state[goal_index][:, cols] - state[rows][:, cols]
    xp = _namespace(diff)
    distance = xp.sqrt((diff * diff).sum(-1))
    ramp = xp.clip(distance / radius, 0.0, 1.0) if xp is np else distance.div(radius).clamp(0.0, 1.0)
    shaped = spec.hit + (spec.miss - spec.hit) * ramp
    reached = goal_reached(rows, goal_index, spec, state)
    if xp is np:
        return np.where(reached, spec.hit, shaped).astype(np.float32)
    return xp.where(reached, xp.full_like(shaped, spec.hit), shaped).float()


def _namespace(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np
    import torch

    return torch


def _as_int(x: Any) -> Any:
    return x.astype(np.int64) if isinstance(x, np.ndarray) else x.long()
