"""IHIQL: HIQL for every agent independently (OGBench's HIQL on each agent's (o_i, a_i, g_i)).

Per agent i:
- a goal representation φ_i([o; g]) → 10-d, length-normalized (x / ‖x‖ · √10);
- a value ensemble V_{i,k}(o, φ_i([o; g])) with target copies, trained with GCIVL's expectile loss (expectile 0.7).
  φ_i is trained **only** through this loss: the target values use the same φ_i without gradient;
- a low actor π^l_i(a | o, stopgrad φ_i([o; w])), w = the state ``subgoal_steps`` ahead, with AWR weight
  exp(α_l (mean V(o', w) − mean V(o, w)));
- a high actor π^h_i(z | o, g), a Gaussian over representations, with target z = φ_i([o; t]) (no gradient),
  t = the state ``subgoal_steps`` toward g, and AWR weight exp(α_h (mean V(t, g) − mean V(o, g))).
All advantages use the online networks without gradient. Acting: z = mean π^h(o, g), normalized; a = mean π^l(o, z).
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
from mango_learn.nets import GaussianActor, StackedMLP, length_normalize, repeat_members
from mango_learn.ranges import Discount, Expectile, NonNegative, Positive, Rate, Width, Widths

ENSEMBLE = 2


@dataclass
class IHIQLConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # widths of every MLP
    layer_norm: bool = True  # LayerNorm in the value and representation MLPs
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate
    expectile: Expectile = 0.7  # expectile of the value loss
    low_alpha: NonNegative = 3.0  # AWR inverse temperature of the low actor
    high_alpha: NonNegative = 3.0  # AWR inverse temperature of the high actor
    rep_dim: Width = 10  # goal representation width
    low_actor_rep_grad: bool = False  # let the low actor's loss train φ too (OGBench: only for pixels)

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)


class IHIQL(Agent):
    Config = IHIQLConfig
    hierarchical = True

    def __init__(self, config: IHIQLConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        n, do, h, z = dims.n_agents, dims.input_dim, config.hidden, config.rep_dim
        self.goal_rep = StackedMLP(n, 2 * do, h, z, layer_norm=config.layer_norm)
        self.value = StackedMLP(n * ENSEMBLE, do + z, h, 1, layer_norm=config.layer_norm)
        self.target_value = make_target(self.value)
        self.low_actor = GaussianActor(n, do + z, h, dims.action_dim)
        self.high_actor = GaussianActor(n, 2 * do, h, z)
        self.register_buffer("rep_mask", torch.ones(1, 1, z))

    def rep(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return length_normalize(self.goal_rep(cat(obs, goal)))

    def values(self, net: StackedMLP, obs: torch.Tensor, rep: torch.Tensor) -> torch.Tensor:
        """[N, B, Do] observations and [N, B, z] goal representations → [N, ENSEMBLE, B]."""
        v = net(repeat_members(cat(obs, rep), ENSEMBLE)).squeeze(-1)
        return v.reshape(self.dims.n_agents, ENSEMBLE, -1)

    @torch.no_grad()
    def mean_value(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.values(self.value, obs, self.rep(obs, goal)).mean(1)

    def value_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        rep = self.rep(batch.obs, batch.value_goal)  # trained by this loss only
        with torch.no_grad():
            next_v_t = self.values(self.target_value, batch.next_obs, self.rep(batch.next_obs, batch.value_goal))
            v_t = self.values(self.target_value, batch.obs, rep.detach())
        v = self.values(self.value, batch.obs, rep)
        c = self.config
        loss = expectile_value_loss(v, v_t, next_v_t, batch.reward, batch.mask, c.discount, c.expectile)
        return loss, {"value_loss": loss, "v_mean": v.mean(), "v_max": v.max(), "v_min": v.min()}

    def low_actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.low_goal is not None
        with torch.no_grad():
            rep = self.rep(batch.obs, batch.low_goal)
            next_v = self.mean_value(batch.next_obs, batch.low_goal)
            adv = next_v - self.values(self.value, batch.obs, rep).mean(1)
        if self.config.low_actor_rep_grad:
            rep = self.rep(batch.obs, batch.low_goal)
        mean = self.low_actor(cat(batch.obs, rep))
        return awr_actor_loss(mean, batch.action, self.action_mask, adv, self.config.low_alpha)

    def high_actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.high_target is not None
        with torch.no_grad():
            adv = self.mean_value(batch.high_target, batch.actor_goal) - self.mean_value(batch.obs, batch.actor_goal)
            target = self.rep(batch.obs, batch.high_target)
        mean = self.high_actor(cat(batch.obs, batch.actor_goal))
        return awr_actor_loss(mean, target, self.rep_mask, adv, self.config.high_alpha)

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        return combine(value=self.value_loss(batch), low_actor=self.low_actor_loss(batch),
                       high_actor=self.high_actor_loss(batch))  # fmt: skip

    def after_step(self) -> None:
        soft_update(self.target_value, self.value, self.config.tau)

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        z = length_normalize(self.high_actor(cat(obs, goal)))
        return self.low_actor(cat(obs, z)).clamp(-1.0, 1.0) * self.action_mask
