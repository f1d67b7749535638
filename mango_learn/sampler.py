"""The sampler: a Mango dataset held as tensors on the training device, and batches drawn for all agents at once.

Goal relabeling and rewards come from ``mango_data.relabel`` (the same code the converter used), evaluated on
tensors: every draw is vectorized over the batch, and every agent's local view is one gather through a column index
``[N, D_agent]`` (agents with fewer columns are padded with a constant-zero column). What a batch holds, and the
column indices, are ``mango_learn.batch``'s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params
from mango_data.format.reader import Dataset
from mango_data.relabel import (
    GoalSampling,
    RewardSpec,
    episode_last_rows,
    goal_reached,
    goals_from_uniforms,
    shaped_goal_reward,
)
from mango_learn.batch import ActionScale, AgentLayout, Batch, BatchImages, pad_zero_column
from mango_learn.ranges import Count, Discount, Positive, Probability

# Every array the sampler reads (with Dataset.array, which verifies each against the manifest's checksums as it
# decodes); multi-entity datasets with cameras add data/agents/<k>/image.
SAMPLER_ARRAYS = ("data/state", "data/action", "meta/episode_ends", "data/valid", "data/goal_index", "data/reward")


@dataclass(frozen=True)
class SamplerConfig:
    """How batches are drawn (OGBench's GCDataset / HGCDataset settings)."""

    value_p_cur: Probability = 0.2  # value goals: probability of the current state
    value_p_traj: Probability = 0.5  # value goals: probability of a future state of the same episode
    value_p_rand: Probability = 0.3  # value goals: probability of a random dataset state
    value_geometric: bool = True  # value goals: geometric future offsets (else uniform)
    actor_p_traj: Probability = 1.0  # actor goals: probability of a future state (the rest: random states)
    actor_p_rand: Probability = 0.0  # actor goals: probability of a random dataset state
    actor_geometric: bool = False  # actor goals: geometric future offsets (else uniform, OGBench's default)
    discount: Discount = 0.99  # sets the mean geometric offset, 1 / (1 - discount); the agents' discount too
    subgoal_steps: Count = 25  # HIQL: the low-level subgoal lies this many rows ahead
    goals: Literal["relabel", "stored"] = "relabel"  # stored: train on the goals materialized in the shards
    images: bool = True  # multi-entity datasets: give the agents their camera images (when the dataset has them)
    global_images: bool = True  # with images: centralized critics also see the dataset's global cameras
    reward: Literal["sparse", "shaped"] = "sparse"  # shaped: mango_data.relabel.shaped_goal_reward (experiments)
    # auto: a dataset whose actions leave [-1, 1] (joint-position targets) is learned in [-1, 1], each action column
    # mapped by its range in the dataset (ActionScale), and acting maps it back; none: actions as stored
    action_scaling: Literal["auto", "none"] = "auto"
    shaped_radius: Positive = 10.0  # shaped reward: the xy distance at which it reaches the miss value

    def value_sampling(self) -> GoalSampling:
        return GoalSampling(self.value_p_cur, self.value_p_traj, self.value_p_rand, self.value_geometric, self.discount)

    def actor_sampling(self) -> GoalSampling:
        return GoalSampling(0.0, self.actor_p_traj, self.actor_p_rand, self.actor_geometric, self.discount)

    def to_json(self) -> dict:
        return asdict(self)


class Sampler:
    """Draws batches from a Mango dataset held on ``device``. ``global_views``: batches for a centralized critic,
    which on an image dataset also sees its global cameras (loaded only then)."""

    def __init__(self, dataset: Dataset, config: SamplerConfig, device: torch.device, seed: int,
                 global_views: bool = False) -> None:  # fmt: skip
        kind = dataset.manifest.get("kind")
        if kind not in ("joint-control", "multi-entity"):
            raise MangoError(f"{dataset.root}: a {kind!r} dataset; the learner reads joint-control and "
                             "multi-entity datasets")  # fmt: skip
        config.value_sampling(), config.actor_sampling()  # validates the probabilities
        if config.subgoal_steps < 1:
            raise MangoError(f"subgoal_steps must be >= 1, got {config.subgoal_steps}")
        self.config = config
        self.device = device
        state = dataset.array("data/state")
        n, d = state.shape
        self.n_rows = n
        action = dataset.array("data/action")
        self.global_state = torch.from_numpy(state).to(device)  # [T, D]
        # [T, A], actuator order, in [-1, 1] when the dataset's actions leave it (``action_scaling``)
        self.action_scale = ActionScale.of(action) if config.action_scaling == "auto" else None
        self.global_action = torch.from_numpy(action).to(device)
        if self.action_scale is not None:
            self.global_action = self.action_scale.learned(self.global_action).contiguous()
        valid = dataset.array("data/valid")
        valid_rows = np.flatnonzero(valid).astype(np.int64)
        if valid_rows.size == 0:
            raise MangoError(f"{dataset.root}: has no valid transitions (every episode is one row long)")
        self.valid_rows = torch.from_numpy(valid_rows).to(device)
        # The last row of each valid row's episode, beside it: a batch then looks both up at the same random
        # position (two independent loads), not the last row at a position the first lookup returns.
        self.valid_last = torch.from_numpy(episode_last_rows(dataset.episode_ends)[valid_rows]).to(device)
        self.stored_goal = torch.from_numpy(dataset.array("data/goal_index")).to(device)
        self.stored_reward = torch.from_numpy(dataset.array("data/reward")).to(device)
        params = dataset.manifest["params"]
        r = params["reward"]
        self.reward_spec = RewardSpec(r["kind"], r["hit"], r["miss"], r["threshold"], tuple(r["columns"]))
        self.goal_xy: tuple[int, ...] = self.reward_spec.columns or _layout_goal_xy(params, d)
        if config.reward == "shaped" and (config.shaped_radius <= 0 or not self.goal_xy):
            raise MangoError(f"{dataset.root}: the shaped reward needs shaped_radius > 0 and the layout's goal "
                             "columns")  # fmt: skip

        if kind == "multi-entity" and self.reward_spec.kind != "index":
            raise MangoError(f"{dataset.root}: per-agent {self.reward_spec.kind} rewards; the learner relabels "
                             "multi-entity datasets with the index reward (convert with --reward index)")  # fmt: skip
        self.image_table: torch.Tensor | None = None  # [T, N, S, S, 3] uint8
        cameras = [a.get("camera") for a in dataset.manifest["agents"]]
        image_size = int(params.get("image_size") or 0) if config.images and all(cameras) else 0
        if image_size:
            names = [f"data/agents/{k}/image" for k in range(len(cameras))]
            self.image_table = _camera_table(dataset, names, n, image_size).to(device)
        # The global cameras (in the manifest's order) a centralized critic sees; [T, G, S, S, 3] uint8.
        self.global_cameras: list[str] = []
        self.global_image_table: torch.Tensor | None = None
        if image_size and global_views and config.global_images:
            self.global_cameras = list(params.get("global_cameras") or [])
        if self.global_cameras:
            names = [f"data/images/{c}" for c in self.global_cameras]
            self.global_image_table = _camera_table(dataset, names, n, image_size).to(device)
        self.layout = AgentLayout.of(dataset.manifest["agents"], d, action.shape[1], device, image_size,
                                     len(self.global_cameras))  # fmt: skip
        self.obs_index, self.act_index, self.dims = self.layout.obs_index, self.layout.act_index, self.layout.dims
        # Every agent's columns laid out once, [T, N * Do] and [T, N * Da] (padding reads an appended zero column): a
        # batch is then row gathers only (index_select), never a column gather.
        self.local_table = pad_zero_column(self.global_state)[:, self.obs_index.reshape(-1)].contiguous()
        self.action_table = pad_zero_column(self.global_action)[:, self.act_index.reshape(-1)].contiguous()
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        self._value = config.value_sampling()
        self._actor = config.actor_sampling()

    def sample(self, batch_size: int, hierarchical: bool = False, global_views: bool = False) -> Batch:
        """A batch of ``batch_size`` valid rows with goals, rewards, (``hierarchical``) HIQL's subgoals and
        (``global_views``) the global states of every row involved."""
        batch = self.batch_from(self.uniforms(batch_size), hierarchical, global_views)
        batch.generator = self.generator
        return batch

    def uniforms(self, batch_size: int) -> torch.Tensor:
        """The sampler's only random draw of a batch: [7, batch_size] float64 uniforms from its generator."""
        return torch.rand(7, batch_size, generator=self.generator, device=self.device, dtype=torch.float64)

    def batch_from(self, u: torch.Tensor, hierarchical: bool = False, global_views: bool = False) -> Batch:
        """The batch the uniforms ``u`` ([7, B], from ``uniforms``) pick: tensor operations only, no randomness and
        no Python work per row, so a compiled training step can trace it (its ``generator`` is left unset)."""
        batch_size = u.shape[1]
        nv = self.valid_rows.numel()
        pick = torch.clamp((u[0] * nv).long(), max=nv - 1)
        i, last = self.valid_rows.index_select(0, pick), self.valid_last.index_select(0, pick)
        if self.config.goals == "stored":
            value_goal = actor_goal = self.stored_goal.index_select(0, i)
            reward = self.stored_reward.index_select(0, i)
            future = (actor_goal > i) & (actor_goal <= last)
        else:
            value_goal = goals_from_uniforms(i, last, self.n_rows, self._value, u[1], u[2], u[3]).index
            draw = goals_from_uniforms(i, last, self.n_rows, self._actor, u[4], u[5], u[6])
            actor_goal, future = draw.index, draw.future
            reward = None
        reached = goal_reached(i, value_goal, self.reward_spec, self.global_state)
        if reward is None and self.config.reward == "shaped":
            reward = shaped_goal_reward(i, value_goal, self.reward_spec, self.global_state, self.goal_xy,
                                        self.config.shaped_radius)  # fmt: skip
        elif reward is None:
            reward = reached.float() * (self.reward_spec.hit - self.reward_spec.miss) + self.reward_spec.miss
        rows = [i, i + 1, value_goal, actor_goal]
        if hierarchical:
            k = self.config.subgoal_steps
            low = torch.minimum(i + k, last)
            target = torch.where(future, torch.minimum(i + k, actor_goal), low)
            rows += [low, target]
        everything = torch.cat(rows)
        r, b, n, do, da = len(rows), batch_size, self.dims.n_agents, self.dims.obs_dim, self.dims.action_dim
        local = self.local_table.index_select(0, everything).view(r, b, n, do).permute(2, 0, 1, 3)  # [N, R, B, Do]
        batch = Batch(
            obs=local[:, 0],
            next_obs=local[:, 1],
            action=self.action_table.index_select(0, i).view(b, n, da).transpose(0, 1),
            value_goal=local[:, 2],
            actor_goal=local[:, 3],
            reward=reward.float(),
            mask=1.0 - reached.float(),
            joint_action=self.global_action.index_select(0, i),
        )
        if hierarchical:
            batch.low_goal = local[:, 4]
            batch.high_target = local[:, 5]
        if self.image_table is not None:
            batch.images = _batch_images(self.image_table, everything, b, hierarchical)
        if global_views:
            states = self.global_state.index_select(0, everything).view(r, b, -1)
            batch.state, batch.next_state, batch.value_goal_state, batch.actor_goal_state = states[:4]
            if hierarchical:
                batch.low_goal_state, batch.high_target_state = states[4], states[5]
            if self.global_image_table is not None:
                batch.global_images = _batch_images(self.global_image_table, everything, b, hierarchical)
        return batch


def _batch_images(table: torch.Tensor, rows: torch.Tensor, batch_size: int, hierarchical: bool) -> BatchImages:
    """A batch's images from a camera table [T, M, S, S, 3] at ``rows``, the batch's row groups one after another
    (row, next row, value goal, actor goal and, ``hierarchical``, subgoal and high target; ``batch_size`` each)."""
    _, m, *frame = table.shape
    frames = table.index_select(0, rows).view(-1, batch_size, m, *frame).permute(2, 0, 1, 3, 4, 5)  # [M, R, B, …]
    images = BatchImages(frames[:, 0], frames[:, 1], frames[:, 2], frames[:, 3])
    if hierarchical:
        images.low_goal, images.high_target = frames[:, 4], frames[:, 5]
    return images


def _camera_table(dataset: Dataset, names: list[str], rows: int, size: int) -> torch.Tensor:
    """The image arrays ``names``, each uint8 [rows, size, size, 3], stacked: [rows, len(names), size, size, 3]."""
    frames = []
    for name in names:
        frame = dataset.array(name)
        if frame.shape != (rows, size, size, 3) or frame.dtype != np.uint8:
            raise MangoError(f"{dataset.root}: {name} is {frame.dtype} {list(frame.shape)}, expected uint8 "
                             f"{[rows, size, size, 3]} (params.image_size {size})")  # fmt: skip
        frames.append(frame)
    return torch.from_numpy(np.stack(frames, axis=1))


def _layout_goal_xy(params: dict, width: int) -> tuple[int, ...]:
    """The goal columns (torso or ball xy) of the dataset's observation layout; () when it is not known."""
    try:
        factorization = factorization_from_params(params)
        return factorization.layout_for_width(width, "").goal_xy
    except (MangoError, KeyError):
        return ()
