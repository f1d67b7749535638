"""PyTorch datasets over a Mango dataset: transitions and fixed-length windows, per agent or joint, held in memory
(``TransitionDataset``, ``WindowDataset``) or streamed one shard at a time (``ShardStream``), with the goals stored in
the shards or goals relabeled by ``mango_data.relabel``. docs/python.md shows each in use.

torch is imported here only: ``import mango_data`` does not import it (``import mango_data.torch`` does).

Every item is a dict of tensors (the TypedDicts below name the keys), so ``torch.utils.data.DataLoader``'s default
collate batches it: per-agent entries are lists of one tensor per agent, in ``dataset.agents`` order (agent k is
``data/agents/<k>``), because agents may have different widths. Rows, goal rows and episodes are dataset-global.

Goals. ``relabel=None`` (the default) gives each row the goal stored in the shards (``data/goal_index``,
``data/goal``, ``data/reward``). ``relabel=GoalSampling(...)`` draws every row's goal with
``mango_data.relabel.relabel_rows`` and its reward with ``goal_reward`` (``entity_rewards`` for multi-entity
datasets), under the dataset's own reward spec (``params.reward``), deterministically for ``seed`` and the epoch
(``set_epoch``). The map-style datasets draw over the whole dataset; ``ShardStream`` draws within the shard in memory,
so its random goals (``p_rand``) are rows of the same shard.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np
import torch
from torch.utils.data import Dataset as _TorchDataset
from torch.utils.data import IterableDataset, get_worker_info

from mango_data import numbers
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.reader import Dataset, open_dataset
from mango_data.format.shard_files import ShardInfo
from mango_data.relabel import GoalSampling, RewardSpec, entity_rewards, goal_reward, relabel_rows

View = Literal["agents", "joint"]
Tensor = torch.Tensor


class AgentTransition(TypedDict):
    """One row, per agent (``view="agents"``). Lists hold one tensor per agent."""

    obs: list[Tensor]  # float32 [D_k]: agent k's observation (data/agents/<k>/obs)
    action: list[Tensor]  # float32 [A_k]: agent k's action (data/agents/<k>/action)
    goal: list[Tensor]  # float32 [D_k]: agent k's goal (its columns of the goal row's state)
    next_obs: list[Tensor]  # float32 [D_k]: at the next row (the row itself where valid is false)
    reward: Tensor  # float32 []: the goal reward ([N], one per agent, for multi-entity datasets)
    valid: Tensor  # bool []: the row has a successor (false on each episode's last row)
    row: Tensor  # int64 []
    goal_row: Tensor  # int64 []
    episode: Tensor  # int64 []


class JointTransition(TypedDict):
    """One row, joint (``view="joint"``)."""

    state: Tensor  # float32 [D]: data/state
    action: Tensor  # float32 [A]: data/action (actuator order)
    goal: Tensor  # float32 [D]: the goal row's state
    next_state: Tensor  # float32 [D]: at the next row (the row itself where valid is false)
    reward: Tensor  # float32 [] ([N] for multi-entity datasets)
    valid: Tensor  # bool []
    row: Tensor  # int64 []
    goal_row: Tensor  # int64 []
    episode: Tensor  # int64 []


class AgentWindow(TypedDict):
    """``horizon`` consecutive rows of one episode, per agent. Positions outside the episode (``pad``) repeat its
    first or last row."""

    obs: list[Tensor]  # float32 [H, D_k]
    action: list[Tensor]  # float32 [H, A_k]
    goal: list[Tensor]  # float32 [D_k]: the goal of the window's first row
    valid: Tensor  # bool [H]: data/valid of each position's row
    pad: Tensor  # bool [H]: the position lies outside the episode (its row is the nearest edge row)
    rows: Tensor  # int64 [H]: the row each position shows
    goal_row: Tensor  # int64 []: the goal row of rows[0]
    episode: Tensor  # int64 []


class JointWindow(TypedDict):
    """``horizon`` consecutive rows of one episode, joint."""

    state: Tensor  # float32 [H, D]
    action: Tensor  # float32 [H, A]
    goal: Tensor  # float32 [D]: the goal of the window's first row
    valid: Tensor  # bool [H]
    pad: Tensor  # bool [H]
    rows: Tensor  # int64 [H]
    goal_row: Tensor  # int64 []
    episode: Tensor  # int64 []


@dataclass
class _Rows:
    """The arrays of a run of whole episodes (the whole dataset, or one shard) in memory; row indices are local."""

    state: np.ndarray  # [T, D]
    action: np.ndarray  # [T, A]
    valid: np.ndarray  # [T] bool
    goal: np.ndarray  # [T, D]: each row's goal state
    goal_row: np.ndarray  # [T] int64, dataset-global
    reward: np.ndarray  # [T] or [T, N]
    ends: np.ndarray  # [E] local cumulative episode ends
    row_offset: int  # dataset-global row of local row 0
    episode_offset: int  # dataset-global episode of local episode 0

    def episode_of(self, local_row: int) -> int:
        return self.episode_offset + int(np.searchsorted(self.ends, local_row, side="right"))


def _rows(manifest: dict, arrays: dict[str, np.ndarray], ends: np.ndarray, row_offset: int, episode_offset: int,
          relabel: GoalSampling | None, seed: int) -> _Rows:  # fmt: skip
    """``_Rows`` from the arrays read (``relabel``: goals drawn with ``relabel_rows(ends, relabel, seed)``)."""
    state = arrays["data/state"]
    if relabel is None:
        goal, goal_row, reward = arrays["data/goal"], arrays["data/goal_index"], arrays["data/reward"]
    else:
        local = relabel_rows(ends, relabel, seed)
        goal, goal_row = state[local], local + row_offset
        r = manifest["params"]["reward"]
        spec = RewardSpec(r["kind"], r["hit"], r["miss"], r["threshold"], tuple(r["columns"]))
        if manifest.get("kind") == "multi-entity":
            reward = entity_rewards(state, local, spec, manifest["agents"])
        else:
            reward = goal_reward(np.arange(len(state), dtype=np.int64), local, spec, state)
    return _Rows(state, arrays["data/action"], arrays["data/valid"].astype(bool), goal, goal_row.astype(np.int64),
                 reward.astype(np.float32), ends.astype(np.int64), row_offset, episode_offset)  # fmt: skip


def _names(relabel: GoalSampling | None) -> tuple[str, ...]:
    stored = () if relabel is not None else ("data/goal", "data/goal_index", "data/reward")
    return ("data/state", "data/action", "data/valid", *stored)


def _open(dataset: Dataset | str | os.PathLike) -> Dataset:
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(os.fspath(dataset))
    ds.check_identity()
    return ds


def _check(view: str, relabel: GoalSampling | None, seed: int) -> None:
    if view not in ("agents", "joint"):
        raise MangoError(f"view: expected 'agents' or 'joint', got {view!r}")
    if relabel is not None and not isinstance(relabel, GoalSampling):
        raise MangoError(f"relabel: expected a mango_data.relabel.GoalSampling or None, got {relabel!r}")
    numbers.seed(seed)


def _epoch_seed(seed: int, *more: int) -> int:
    """``seed`` itself for epoch 0 of the whole dataset, else a seed derived from ``(seed, *more)``."""
    if not any(more):
        return seed
    return int(np.random.SeedSequence([seed, *more]).generate_state(2, np.uint64)[0] >> np.uint64(1))


class _Items:
    """Turns rows of a ``_Rows`` into items of one view."""

    def __init__(self, ds: Dataset, view: View) -> None:
        self.view = view
        self.obs = [np.asarray(a.obs_columns, dtype=np.int64) for a in ds.agents]
        self.act = [np.asarray(a.action_columns, dtype=np.int64) for a in ds.agents]

    def transition(self, r: _Rows, i: int) -> dict:
        nxt = i + 1 if r.valid[i] else i
        common = {"reward": torch.from_numpy(np.array(r.reward[i])), "valid": torch.tensor(bool(r.valid[i])),
                  "row": torch.tensor(r.row_offset + i), "goal_row": torch.tensor(int(r.goal_row[i])),
                  "episode": torch.tensor(r.episode_of(i))}  # fmt: skip
        if self.view == "joint":
            return {"state": _t(r.state[i]), "action": _t(r.action[i]), "goal": _t(r.goal[i]),
                    "next_state": _t(r.state[nxt]), **common}  # fmt: skip
        return {"obs": [_t(r.state[i, c]) for c in self.obs], "action": [_t(r.action[i, c]) for c in self.act],
                "goal": [_t(r.goal[i, c]) for c in self.obs], "next_obs": [_t(r.state[nxt, c]) for c in self.obs],
                **common}  # fmt: skip

    def window(self, r: _Rows, start: int, lo: int, hi: int, horizon: int) -> dict:
        wanted = start + np.arange(horizon)
        rows = np.clip(wanted, lo, hi - 1)
        first = int(rows[0])
        common = {"valid": torch.from_numpy(r.valid[rows]), "pad": torch.from_numpy((wanted < lo) | (wanted >= hi)),
                  "rows": torch.from_numpy(rows + r.row_offset), "goal_row": torch.tensor(int(r.goal_row[first])),
                  "episode": torch.tensor(r.episode_of(lo))}  # fmt: skip
        if self.view == "joint":
            return {"state": _t(r.state[rows]), "action": _t(r.action[rows]), "goal": _t(r.goal[first]), **common}
        return {"obs": [_t(r.state[np.ix_(rows, c)]) for c in self.obs],
                "action": [_t(r.action[np.ix_(rows, c)]) for c in self.act],
                "goal": [_t(r.goal[first, c]) for c in self.obs], **common}  # fmt: skip


def _t(x: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


def _transition_rows(r: _Rows, valid_only: bool) -> np.ndarray:
    return np.flatnonzero(r.valid) if valid_only else np.arange(len(r.valid))


def _windows(ends: np.ndarray, horizon: int, pad_before: int, pad_after: int) -> np.ndarray:
    """int64 [W, 3]: (start, episode first row, episode end) of every window of ``horizon`` rows whose positions lie
    in its episode, or at most ``pad_before`` before its first row and ``pad_after`` after its last."""
    out = []
    for lo, hi in zip(np.concatenate([[0], ends[:-1]]), ends, strict=True):
        starts = np.arange(lo - pad_before, hi - horizon + pad_after + 1, dtype=np.int64)
        out.append(np.stack([starts, np.full_like(starts, lo), np.full_like(starts, hi)], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _check_window(horizon: int, pad_before: int, pad_after: int) -> None:
    numbers.count(horizon, "horizon")
    numbers.integer(pad_before, "pad_before", 0, horizon - 1)
    numbers.integer(pad_after, "pad_after", 0, horizon - 1)


class _InMemory(_TorchDataset):
    """The whole dataset's rows in memory (read with ``Dataset.array``, which verifies every checksum)."""

    def __init__(self, dataset: Dataset | str | os.PathLike, view: View, relabel: GoalSampling | None,
                 seed: int) -> None:  # fmt: skip
        _check(view, relabel, seed)
        ds = _open(dataset)
        self.agents = ds.agents
        self.relabel, self.seed, self.epoch = relabel, seed, 0
        self._manifest = ds.manifest
        self._arrays = {name: ds.array(name) for name in _names(relabel)}
        self._ends = ds.episode_ends
        self._items = _Items(ds, view)
        self._draw()

    def _draw(self) -> None:
        seed = _epoch_seed(self.seed, self.epoch)
        self.rows = _rows(self._manifest, self._arrays, self._ends, 0, 0, self.relabel, seed)

    def set_epoch(self, epoch: int) -> None:
        """Redraw the relabeled goals for ``epoch`` (epoch 0 draws with ``seed`` itself; no effect on stored goals)."""
        self.epoch = numbers.integer(epoch, "epoch", 0)
        if self.relabel is not None:
            self._draw()


class TransitionDataset(_InMemory):
    """Map-style dataset of transitions: item ``j`` is a row (``AgentTransition`` or ``JointTransition``).

    ``dataset``: a ``mango_data.Dataset`` or its path. ``view``: ``"agents"`` (each agent's observation, action and
    goal) or ``"joint"`` (the global state and joint action). ``relabel``: draw goals with this ``GoalSampling``
    (with ``seed``; epoch 0 draws with ``seed`` itself, so the manifest's ``params.goals`` and ``params.seed``
    reproduce the stored goals) instead of using the stored ones. ``valid_only``: only rows with a successor (real
    transitions); else every row, ``next_*`` being the row itself where ``valid`` is false."""

    def __init__(self, dataset: Dataset | str | os.PathLike, view: View = "agents",
                 relabel: GoalSampling | None = None, seed: int = 0, valid_only: bool = True) -> None:  # fmt: skip
        super().__init__(dataset, view, relabel, seed)
        self.index = _transition_rows(self.rows, valid_only)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, j: int) -> dict:
        return self._items.transition(self.rows, int(self.index[j]))


class WindowDataset(_InMemory):
    """Map-style dataset of windows of ``horizon`` consecutive rows of one episode (``AgentWindow`` or
    ``JointWindow``), as Diffusion Policy samples sequences: every start such that the window lies in its episode,
    or hangs at most ``pad_before`` positions before its first row and ``pad_after`` after its last; those
    positions repeat the edge row and are marked in ``pad``. An episode shorter than ``horizon - pad_before -
    pad_after`` gives no window. The goal is that of the window's first row. Other arguments as
    ``TransitionDataset``."""

    def __init__(self, dataset: Dataset | str | os.PathLike, horizon: int, view: View = "agents",
                 pad_before: int = 0, pad_after: int = 0, relabel: GoalSampling | None = None,
                 seed: int = 0) -> None:  # fmt: skip
        _check_window(horizon, pad_before, pad_after)
        super().__init__(dataset, view, relabel, seed)
        self.horizon = horizon
        self.index = _windows(self.rows.ends, horizon, pad_before, pad_after)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, j: int) -> dict:
        start, lo, hi = (int(x) for x in self.index[j])
        return self._items.window(self.rows, start, lo, hi, self.horizon)


class ShardStream(IterableDataset):
    """Iterable dataset that reads one shard at a time: transitions (``horizon=None``) or windows (``horizon``,
    ``pad_before``, ``pad_after`` as ``WindowDataset``), in the view and with the goals of ``TransitionDataset``.

    Each shard's arrays are checked against that shard's checksums as ``Dataset.pin`` proved them, when the stream
    is made, by what ``content_sha256`` covers: one pass over the arrays it reads (their whole-array checksums;
    the manifest's per-shard checksums alone are not covered). ``shuffle``: the shards' order,
    and the items within each shard (the shard is the shuffle buffer), are permuted by a generator seeded from
    ``(seed, epoch)``; without it, shards and rows come in order. In a ``DataLoader`` with workers, worker ``w`` of
    ``W`` takes every ``W``-th shard of that order, so each item comes exactly once per epoch over all workers (a
    worker beyond the number of shards gets none). ``set_epoch`` before iterating changes the order and, with
    ``relabel``, the goals (non-persistent workers see it: the loader copies the dataset at each ``iter``).
    Relabeled goals are drawn within each shard (``relabel_rows`` on its episodes), with a seed derived from
    ``(seed, epoch, shard)``."""

    def __init__(self, dataset: Dataset | str | os.PathLike, view: View = "agents", horizon: int | None = None,
                 pad_before: int = 0, pad_after: int = 0, relabel: GoalSampling | None = None, seed: int = 0,
                 shuffle: bool = True, valid_only: bool = True) -> None:  # fmt: skip
        _check(view, relabel, seed)
        if horizon is not None:
            _check_window(horizon, pad_before, pad_after)
        ds = _open(dataset)
        ds.pin((*_names(relabel), fmt.EPISODE_ENDS))  # once, here: the workers check against what it proved
        self.pinned = dict(ds.pinned)
        self.root, self.manifest, self.identity = ds.root, ds.manifest, ds.identity
        self.agents, self.view, self.horizon = ds.agents, view, horizon
        self.pad_before, self.pad_after = pad_before, pad_after
        self.relabel, self.seed, self.shuffle, self.valid_only = relabel, seed, bool(shuffle), bool(valid_only)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = numbers.integer(epoch, "epoch", 0)

    def shard_order(self) -> list[int]:
        """The shards of this epoch, in the order they are read (before the split among workers)."""
        order = np.arange(len(self.manifest["shards"]))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(order)
        return [int(k) for k in order]

    def __iter__(self):
        ds = Dataset(self.root, self.manifest, self.identity)  # a fresh reader in each worker process
        ds.pinned.update(self.pinned)
        items = _Items(ds, self.view)
        worker = get_worker_info()
        mine = self.shard_order()[worker.id :: worker.num_workers] if worker is not None else self.shard_order()
        first_episode = np.cumsum([0] + [s.episodes for s in ds.shards])
        for k in mine:
            rows = self._load(ds, ds.shards[k], int(first_episode[k]), k)
            if self.horizon is None:
                index = _transition_rows(rows, self.valid_only)
            else:
                index = _windows(rows.ends, self.horizon, self.pad_before, self.pad_after)
            if self.shuffle:
                index = index[np.random.default_rng([self.seed, self.epoch, k, 1]).permutation(len(index))]
            for entry in index:
                if self.horizon is None:
                    yield items.transition(rows, int(entry))
                else:
                    yield items.window(rows, int(entry[0]), int(entry[1]), int(entry[2]), self.horizon)

    def _load(self, ds: Dataset, shard: ShardInfo, episode_offset: int, k: int) -> _Rows:
        arrays = {name: ds.shard_array(shard, name) for name in (*_names(self.relabel), fmt.EPISODE_ENDS)}
        seed = _epoch_seed(self.seed, self.epoch, k, 2)
        return _rows(self.manifest, arrays, arrays[fmt.EPISODE_ENDS], shard.row_offset, episode_offset,
                     self.relabel, seed)  # fmt: skip
