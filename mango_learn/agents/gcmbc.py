"""GCMBC: goal-conditioned behaviour cloning, one policy per agent (OGBench's GCBC applied to each agent).

Agent i maximizes log π_i(a_i | o_i, g_i) of the dataset action, where g_i is its local actor goal (a future state
of the episode, uniform by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from mango_learn.agents.base import Agent, Metrics, cat, combine
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import GaussianActor
from mango_learn.ranges import Positive, Widths


@dataclass
class GCMBCConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # actor MLP widths

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's GCBC actor goals
    sampler: ClassVar[dict[str, Any]] = dict(actor_p_traj=1.0, actor_p_rand=0.0, actor_geometric=False)


class GCMBC(Agent):
    Config = GCMBCConfig
    image_views: ClassVar[tuple[str, ...]] = ("obs", "actor_goal")  # its only loss reads these two

    def __init__(self, config: GCMBCConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        self.actor = GaussianActor(dims.n_agents, 2 * dims.input_dim, config.hidden, dims.action_dim)

    def actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        mean = self.actor(cat(batch.obs, batch.actor_goal))
        log_prob = GaussianActor.log_prob(mean, batch.action, self.action_mask)
        loss = -log_prob.mean()
        mse = (((mean - batch.action) * self.action_mask) ** 2).sum(-1).mean()
        return loss, {"actor_loss": loss, "bc_log_prob": log_prob.mean(), "mse": mse}

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        return combine(actor=self.actor_loss(batch))

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(cat(obs, goal)).clamp(-1.0, 1.0) * self.action_mask
