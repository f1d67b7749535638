"""What the format derives from the stored arrays: the arrays computed from ``data/state``, ``data/action`` and
``data/goal_index`` (the goals, the agents' columns, the rewards), and the manifest's per-column stats. The writer
records them, the validators recompute them."""

from __future__ import annotations

import numpy as np

from mango_data.relabel import RewardSpec, entity_rewards, goal_reward

STATS_BLOCK_ROWS = 1 << 16


def _rewards(kind: str, state: np.ndarray, goal_index: np.ndarray, params: dict, agents: list[dict]) -> np.ndarray:
    r = params["reward"]
    spec = RewardSpec(r["kind"], r["hit"], r["miss"], r["threshold"], tuple(r["columns"]))
    if kind == "multi-entity":
        return entity_rewards(state, goal_index, spec, agents)
    return goal_reward(np.arange(state.shape[0], dtype=np.int64), goal_index, spec, state)


def rebuild_derived(arrays: dict[str, np.ndarray], kind: str, params: dict, agents: list[dict]) -> None:
    """Recompute every array derived from ``data/state``, ``data/action`` and ``data/goal_index`` (in place)."""
    state, gi = arrays["data/state"], arrays["data/goal_index"]
    arrays["data/goal"] = state[gi]
    for k, agent in enumerate(agents):
        arrays[f"data/agents/{k}/obs"] = state[:, agent["obs_columns"]]
        arrays[f"data/agents/{k}/action"] = arrays["data/action"][:, agent["action_columns"]]
        arrays[f"data/agents/{k}/goal"] = arrays["data/goal"][:, agent["obs_columns"]]
    arrays["data/reward"] = _rewards(kind, state, gi, params, agents)


class ColumnStats:
    """Per-column (weighted) sums in float64, accumulated block by block in a fixed order."""

    def __init__(self) -> None:
        self.count = 0.0
        self.total: np.ndarray | float = 0.0
        self.total_sq: np.ndarray | float = 0.0
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None

    def add(self, b: np.ndarray, weight: np.ndarray | None = None) -> None:
        """Add a float64 block [rows, columns]; ``weight`` counts how often each row occurs."""
        if weight is None:
            self.count += b.shape[0]
            self.total = self.total + b.sum(0)
            self.total_sq = self.total_sq + np.einsum("ij,ij->j", b, b)
        else:
            keep = weight > 0
            if not keep.any():
                return
            w = weight.astype(np.float64)
            self.count += float(w.sum())
            self.total = self.total + np.einsum("i,ij->j", w, b)
            self.total_sq = self.total_sq + np.einsum("i,ij,ij->j", w, b, b)
            b = b[keep]
        mn, mx = b.min(0), b.max(0)
        self.lo = mn if self.lo is None else np.minimum(self.lo, mn)
        self.hi = mx if self.hi is None else np.maximum(self.hi, mx)

    def result(self) -> dict[str, np.ndarray]:
        mean = np.asarray(self.total) / self.count
        std = np.sqrt(np.maximum(np.asarray(self.total_sq) / self.count - mean * mean, 0.0))
        assert self.lo is not None and self.hi is not None
        return {"mean": mean, "std": std, "min": self.lo, "max": self.hi}


def derived_stats(state: np.ndarray, action: np.ndarray, goal_index: np.ndarray, reward: np.ndarray, agents) -> dict:
    """Per-column mean/std/min/max of the float arrays, over fixed blocks (independent of sharding and workers).

    ``data/goal`` = ``state[goal_index]``, so its stats are the state's weighted by how often each row is a goal.
    ``agents`` are manifest agent entries or anything with ``obs_columns`` and ``action_columns``; their arrays'
    stats are column picks."""
    n = state.shape[0]
    goal_weight = np.bincount(goal_index, minlength=n)
    acc = {name: ColumnStats() for name in ("data/state", "data/action", "data/goal", "data/reward")}
    for lo in range(0, n, STATS_BLOCK_ROWS):
        hi = min(lo + STATS_BLOCK_ROWS, n)
        block = state[lo:hi].astype(np.float64)
        acc["data/state"].add(block)
        acc["data/goal"].add(block, goal_weight[lo:hi])
        acc["data/action"].add(action[lo:hi].astype(np.float64))
        acc["data/reward"].add(reward[lo:hi].astype(np.float64).reshape(hi - lo, -1))
    base = {name: a.result() for name, a in acc.items()}

    def pick(s: dict, cols) -> dict:
        return {k: v[list(cols)] for k, v in s.items()}

    out = dict(base)
    for k, agent in enumerate(agents):
        obs, act = (agent["obs_columns"], agent["action_columns"]) if isinstance(agent, dict) else (
            agent.obs_columns, agent.action_columns)  # fmt: skip
        out[f"data/agents/{k}/obs"] = pick(base["data/state"], obs)
        out[f"data/agents/{k}/action"] = pick(base["data/action"], act)
        out[f"data/agents/{k}/goal"] = pick(base["data/goal"], obs)
    if reward.ndim == 1:
        out["data/reward"] = {k: float(v[0]) for k, v in out["data/reward"].items()}
    return {name: {k: np.asarray(v).tolist() for k, v in st.items()} for name, st in out.items()}


def stats_match(computed: dict, stored: object) -> bool:
    """Equal up to float64 rounding (summation order can differ between CPUs' SIMD paths)."""
    if not isinstance(stored, dict) or stored.keys() != computed.keys():
        return False
    for name, st in computed.items():
        other = stored[name]
        if not isinstance(other, dict) or other.keys() != st.keys():
            return False
        for k, v in st.items():
            a, b = np.asarray(v, dtype=np.float64), np.asarray(other[k], dtype=np.float64)
            if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=1e-12):
                return False
    return True
