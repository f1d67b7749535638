"""IGCIVL: independent goal-conditioned implicit V-learning (OGBench's GCIVL per agent; HIQL's value, one actor).

Per agent i, an ensemble of two values V_{i,k}(o_i, g_i) with target copies V'_{i,k}. With the value goal's sparse
reward r and mask m (0 at the goal):

    A   = r + γ m min_k V'_k(o', g) − mean_k V'_k(o, g)                        (target nets; only a weight)
    L_V = Σ_k E[ |τ − 1(A < 0)| (r + γ m V'_k(o', g) − V_k(o, g))² ]           (τ = expectile, 0.9)

and an AWR actor on the actor goal g_a, with the online value held fixed:

    L_π = −E[ min(exp(α (mean_k V(o', g_a) − mean_k V(o, g_a))), 100) · log π_i(a_i | o_i, g_a) ]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from mango_learn.agents.base import (
    Agent,
    Metrics,
    awr_actor_loss,
    cat,
    combine,
    expectile_value_loss,
    make_target,
    soft_update,
)
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import GaussianActor, StackedMLP, repeat_members
from mango_learn.ranges import Discount, Expectile, NonNegative, Positive, Rate, Widths

ENSEMBLE = 2


@dataclass
class IGCIVLConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # value and actor MLP widths
    layer_norm: bool = True  # LayerNorm in the value MLPs
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate
    expectile: Expectile = 0.9  # expectile of the value loss
    alpha: NonNegative = 10.0  # AWR inverse temperature

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)


class IGCIVL(Agent):
    Config = IGCIVLConfig

    def __init__(self, config: IGCIVLConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        n, do = dims.n_agents, dims.input_dim
        self.value = StackedMLP(n * ENSEMBLE, 2 * do, config.hidden, 1, layer_norm=config.layer_norm)
        self.target_value = make_target(self.value)
        self.actor = GaussianActor(n, 2 * do, config.hidden, dims.action_dim)

    def values(self, net: StackedMLP, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """[N, B, Do] inputs → [N, ENSEMBLE, B] values."""
        v = net(repeat_members(cat(obs, goal), ENSEMBLE)).squeeze(-1)
        return v.reshape(self.dims.n_agents, ENSEMBLE, -1)

    def value_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        with torch.no_grad():
            next_v_t = self.values(self.target_value, batch.next_obs, batch.value_goal)  # [N, E, B]
            v_t = self.values(self.target_value, batch.obs, batch.value_goal)
        v = self.values(self.value, batch.obs, batch.value_goal)
        c = self.config
        loss = expectile_value_loss(v, v_t, next_v_t, batch.reward, batch.mask, c.discount, c.expectile)
        return loss, {"value_loss": loss, "v_mean": v.mean(), "v_max": v.max(), "v_min": v.min()}

    def actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        with torch.no_grad():
            v = self.values(self.value, batch.obs, batch.actor_goal).mean(1)
            next_v = self.values(self.value, batch.next_obs, batch.actor_goal).mean(1)
        mean = self.actor(cat(batch.obs, batch.actor_goal))
        return awr_actor_loss(mean, batch.action, self.action_mask, next_v - v, self.config.alpha)

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        return combine(value=self.value_loss(batch), actor=self.actor_loss(batch))

    def after_step(self) -> None:
        soft_update(self.target_value, self.value, self.config.tau)

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(cat(obs, goal)).clamp(-1.0, 1.0) * self.action_mask
