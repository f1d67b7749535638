"""What a batch holds and where each agent's columns sit: ``Batch`` (every agent's tensors of one draw),
``BatchImages``, ``Drawn`` (a compiled step's noise), ``AgentDims`` and ``AgentLayout`` (the gather indices of each
agent's local view) and ``ActionScale`` (a dataset's actions mapped to the actors' [-1, 1]).

The sampler (``mango_learn.sampler``) fills them; the agents, the networks' users and the policy read them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mango_data.errors import MangoError
from mango_learn.nets import IMAGE_FEATURES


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
        return pad_zero_column(state)[:, self.obs_index].transpose(0, 1)

    def joint_action(self, local_action: torch.Tensor) -> torch.Tensor:
        """[N, B, Da] local actions → [B, A] joint action in actuator order."""
        _, b, _ = local_action.shape
        out = torch.zeros(b, self.dims.joint_action_dim + 1, dtype=local_action.dtype, device=local_action.device)
        out[:, self.act_index.reshape(-1)] = local_action.transpose(0, 1).reshape(b, -1)
        return out[:, :-1]


def pad_zero_column(x: torch.Tensor) -> torch.Tensor:
    """[T, C] → [T, C + 1] with a zero last column (what padded agent columns point at)."""
    return torch.cat([x, torch.zeros_like(x[:, :1])], dim=1)
