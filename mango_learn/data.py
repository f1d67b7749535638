"""The sampler: a Mango dataset held as tensors on the training device, and batches drawn for all agents at once.

Goal relabeling and rewards come from ``mango_data.relabel`` (the same code the converter used), evaluated on
tensors: every draw is vectorized over the batch, and every agent's local view is one gather through a column index
``[N, D_agent]`` (agents with fewer columns are padded with a constant-zero column).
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
from mango_learn.checks import Count, Discount, Positive, Probability
from mango_learn.nets import IMAGE_FEATURES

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


class Drawn:
    """Random numbers drawn in advance (``Agent.draw_noise``), handed out in the order a step's losses ask for them:
    what a compiled step gives its losses in place of a generator, which cannot live in a graph."""

    def __init__(self, tensors: list[torch.Tensor]) -> None:
        self.tensors = list(tensors)
        self.used = 0

    def take(self, shape: tuple[int, ...]) -> torch.Tensor:
        tensor = self.tensors[self.used]
        assert tuple(tensor.shape) == tuple(shape), (tensor.shape, shape)  # draw_noise lists the losses' draws
        self.used += 1
        return tensor


@dataclass
class BatchImages:
    """Camera images at the batch's rows, uint8 [M, B, S, S, 3] each: M = N agents' own cameras (``Batch.images``),
    or M global cameras at the rows of the global views (``Batch.global_images``: ``obs`` is the state's image,
    ``value_goal`` the value goal state's, and so on)."""

    obs: torch.Tensor
    next_obs: torch.Tensor
    value_goal: torch.Tensor
    actor_goal: torch.Tensor
    low_goal: torch.Tensor | None = None
    high_target: torch.Tensor | None = None


@dataclass
class Batch:
    """One batch for every agent. Agent tensors are [N, B, ...]; global ones [B, ...]."""

    obs: torch.Tensor  # [N, B, Do] local observations o_i
    next_obs: torch.Tensor  # [N, B, Do]
    action: torch.Tensor  # [N, B, Da] local actions a_i (padded columns are 0)
    value_goal: torch.Tensor  # [N, B, Do] local value goals
    actor_goal: torch.Tensor  # [N, B, Do] local actor goals
    reward: torch.Tensor  # [B] goal reward of the value goal
    mask: torch.Tensor  # [B] 0 where the value goal is reached, else 1
    joint_action: torch.Tensor  # [B, A] in actuator order
    # The sampler's (checkpointed) generator, for losses that draw noise; in a compiled step, the noise itself,
    # drawn in advance from that generator (``Drawn``).
    generator: torch.Generator | Drawn | None = None
    images: BatchImages | None = None  # the agents' camera images (multi-entity datasets with images)
    low_goal: torch.Tensor | None = None  # [N, B, Do] HIQL: the state subgoal_steps ahead (capped at episode end)
    high_target: torch.Tensor | None = None  # [N, B, Do] HIQL: the high actor's target (toward the actor goal)
    # Global views (``sample(..., global_views=True)``, for centralized critics): [B, D] each.
    state: torch.Tensor | None = None
    next_state: torch.Tensor | None = None
    value_goal_state: torch.Tensor | None = None
    actor_goal_state: torch.Tensor | None = None
    low_goal_state: torch.Tensor | None = None
    high_target_state: torch.Tensor | None = None
    # The global cameras at the global views' rows (centralized critics of image datasets; ``global_views`` only).
    global_images: BatchImages | None = None


@dataclass(frozen=True)
class ActionScale:
    """The affine map from a dataset's joint actions to the [-1, 1] the actors act in: a = mid + half · a_learned,
    per actuator column, from each column's range in the dataset (a constant column: half 1, learned as 0)."""

    mid: tuple[float, ...]  # per column (max + min) / 2
    half: tuple[float, ...]  # per column (max − min) / 2, > 0

    @staticmethod
    def of(action: np.ndarray) -> ActionScale | None:
        """The scale for a dataset's actions [T, A] (float32), or None where every action is within [-1, 1]."""
        if action.size == 0 or float(np.max(np.abs(action))) <= 1.0:
            return None
        lo, hi = action.min(axis=0).astype(np.float64), action.max(axis=0).astype(np.float64)
        half = (hi - lo) / 2
        return ActionScale(tuple(float(x) for x in (hi + lo) / 2), tuple(float(x) if x > 1e-6 else 1.0 for x in half))

    def learned(self, action: torch.Tensor) -> torch.Tensor:
        """Dataset actions [..., A] → the actors' [-1, 1]."""
        mid, half = self._tensors(action)
        return (action - mid) / half

    def applied(self, action: torch.Tensor) -> torch.Tensor:
        """The actors' actions [..., A] → the env's."""
        mid, half = self._tensors(action)
        return action * half + mid

    def _tensors(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        def tensor(x: tuple[float, ...]) -> torch.Tensor:
            return torch.tensor(x, dtype=torch.float64).to(like.dtype).to(like.device)

        return tensor(self.mid), tensor(self.half)

    def to_json(self) -> dict:
        return {"mid": list(self.mid), "half": list(self.half)}

    @staticmethod
    def from_json(record: object, width: int, where: str) -> ActionScale | None:
        """A run record's ``action_scale`` (None: actions as stored), checked against the joint action's width."""
        if record is None:
            return None
        ok = isinstance(record, dict) and set(record) == {"mid", "half"}
        cols = [record.get(k) for k in ("mid", "half")] if ok else []
        ok = ok and all(isinstance(c, list) and len(c) == width for c in cols)
        ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)
                        for c in cols for x in c)  # fmt: skip
        if not ok or any(x <= 0 for x in record["half"]):
            raise MangoError(f"{where}: dataset.action_scale is not {{mid, half}}: {width} finite numbers each, "
                             "half > 0")  # fmt: skip
        return ActionScale(tuple(float(x) for x in record["mid"]), tuple(float(x) for x in record["half"]))


@dataclass(frozen=True)
class AgentDims:
    """What the networks need to know about the agents."""

    n_agents: int
    obs_dim: int  # local observation width (the widest agent; narrower ones are zero-padded)
    action_dim: int  # local action width (padded likewise)
    state_dim: int
    joint_action_dim: int
    action_mask: torch.Tensor  # [N, 1, Da], 1 on each agent's real action columns
    image_size: int = 0  # S of each agent's camera images [S, S, 3]; 0: no images
    image_features: int = 0  # width of an encoded image (ImageEncoder), appended to the observation
    global_cameras: int = 0  # global cameras a centralized critic sees, each encoded and appended to the state

    @property
    def input_dim(self) -> int:
        """What an agent's networks see of one observation (or goal): its columns, plus its image's features."""
        return self.obs_dim + self.image_features

    @property
    def state_input_dim(self) -> int:
        """What a centralized critic sees of one global state (or goal): its columns, plus every global camera's
        features."""
        return self.state_dim + self.global_cameras * self.image_features


@dataclass(frozen=True)
class AgentLayout:
    """Where each agent's columns sit in the global state and the joint action, as gather indices."""

    obs_index: torch.Tensor  # [N, Do] columns of the (zero-padded) state; padding points at the zero column D
    act_index: torch.Tensor  # [N, Da] columns of the (zero-padded) joint action
    dims: AgentDims

    @staticmethod
    def of(agents: list[dict], state_dim: int, joint_action_dim: int, device: torch.device,
           image_size: int = 0, global_cameras: int = 0) -> AgentLayout:  # fmt: skip
        """From a manifest's ``agents`` entries (``image_size``: the agents see their camera images too;
        ``global_cameras``: a centralized critic sees that many global cameras, at the same size)."""
        assert image_size or not global_cameras
        do = max(len(a["obs_columns"]) for a in agents)
        da = max(len(a["action_columns"]) for a in agents)
        obs = [list(a["obs_columns"]) + [state_dim] * (do - len(a["obs_columns"])) for a in agents]
        act = [list(a["action_columns"]) + [joint_action_dim] * (da - len(a["action_columns"])) for a in agents]
        mask = torch.tensor([[1.0] * len(a["action_columns"]) + [0.0] * (da - len(a["action_columns"]))
                             for a in agents])  # fmt: skip
        features = IMAGE_FEATURES if image_size else 0
        dims = AgentDims(len(agents), do, da, state_dim, joint_action_dim, mask[:, None, :].to(device), image_size,
                         features, global_cameras)  # fmt: skip
        return AgentLayout(torch.tensor(obs, device=device), torch.tensor(act, device=device), dims)

    def local(self, state: torch.Tensor) -> torch.Tensor:
        """[B, D] global states → [N, B, Do] local views."""
        return _pad(state)[:, self.obs_index].transpose(0, 1)

    def joint_action(self, local_action: torch.Tensor) -> torch.Tensor:
        """[N, B, Da] local actions → [B, A] joint action in actuator order."""
        _, b, _ = local_action.shape
        out = torch.zeros(b, self.dims.joint_action_dim + 1, dtype=local_action.dtype, device=local_action.device)
        out[:, self.act_index.reshape(-1)] = local_action.transpose(0, 1).reshape(b, -1)
        return out[:, :-1]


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
        self.local_table = _pad(self.global_state)[:, self.obs_index.reshape(-1)].contiguous()
        self.action_table = _pad(self.global_action)[:, self.act_index.reshape(-1)].contiguous()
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


def _pad(x: torch.Tensor) -> torch.Tensor:
    """[T, C] → [T, C + 1] with a zero last column (what padded agent columns point at)."""
    return torch.cat([x, torch.zeros_like(x[:, :1])], dim=1)
