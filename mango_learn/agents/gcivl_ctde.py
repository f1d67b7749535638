"""GCIVL-CTDE: goal-conditioned implicit V-learning with one centralized value and decentralized actors.

Training sees the joint observation o = the global state s (the union of every agent's observation columns) and the
global goal g (the goal row's global state); execution sees only (o_i, g_i).

- A centralized value ensemble V_k(s, g) with target copies V'_k, trained with GCIVL's expectile loss on the value
  goal's sparse reward r and mask m (0 at the goal):

      A   = r + γ m min_k V'_k(s', g) − mean_k V'_k(s, g)                         (target nets; only a weight)
      L_V = Σ_k E[ |τ − 1(A < 0)| (r + γ m V'_k(s', g) − V_k(s, g))² ]            (τ = expectile, 0.9)

- Decentralized AWR actors π_i(a_i | o_i, g_i) on the actor goal, every agent weighted by the same team advantage
  from the centralized value (held fixed):

      L_π = −mean_i E[ min(exp(α (mean_k V(s', g_a) − mean_k V(s, g_a))), 100) · log π_i(a_i | o_i, g_{a,i}) ]

Compared with IGCIVL only the value changes: one network over (s, g) instead of N over (o_i, g_i).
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
from mango_learn.nets import GaussianActor, StackedMLP
from mango_learn.ranges import Discount, Expectile, NonNegative, Positive, Rate, Widths

ENSEMBLE = 2


@dataclass
class GCIVLCTDEConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # value and actor MLP widths
    layer_norm: bool = True  # LayerNorm in the value MLP
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate
    expectile: Expectile = 0.9  # expectile of the value loss
    alpha: NonNegative = 10.0  # AWR inverse temperature

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)


class GCIVLCTDE(Agent):
    Config = GCIVLCTDEConfig
    global_views = True
    image_views: ClassVar[tuple[str, ...]] = ("obs", "actor_goal")  # its actor's; the critic reads global views

    def __init__(self, config: GCIVLCTDEConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        self.value = StackedMLP(ENSEMBLE, 2 * dims.state_input_dim, config.hidden, 1, layer_norm=config.layer_norm)
        self.target_value = make_target(self.value)
        self.actor = GaussianActor(dims.n_agents, 2 * dims.input_dim, config.hidden, dims.action_dim)

    def values(self, net: StackedMLP, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """[B, D] global states and goals → [1, ENSEMBLE, B] (one 'agent': the team)."""
        x = cat(state, goal).expand(ENSEMBLE, -1, -1)
        return net(x).squeeze(-1)[None]

    def value_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.state is not None and batch.next_state is not None and batch.value_goal_state is not None
        with torch.no_grad():
            next_v_t = self.values(self.target_value, batch.next_state, batch.value_goal_state)
            v_t = self.values(self.target_value, batch.state, batch.value_goal_state)
        v = self.values(self.value, batch.state, batch.value_goal_state)
        c = self.config
        loss = expectile_value_loss(v, v_t, next_v_t, batch.reward, batch.mask, c.discount, c.expectile)
        return loss, {"value_loss": loss, "v_mean": v.mean(), "v_max": v.max(), "v_min": v.min()}

    def actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.state is not None and batch.next_state is not None and batch.actor_goal_state is not None
        with torch.no_grad():
            v = self.values(self.value, batch.state, batch.actor_goal_state).mean((0, 1))
            next_v = self.values(self.value, batch.next_state, batch.actor_goal_state).mean((0, 1))
            adv = next_v - v  # [B], the team's, for every agent
        mean = self.actor(cat(batch.obs, batch.actor_goal))
        return awr_actor_loss(mean, batch.action, self.action_mask, adv, self.config.alpha)

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        return combine(value=self.value_loss(batch), actor=self.actor_loss(batch))

    def after_step(self) -> None:
        soft_update(self.target_value, self.value, self.config.tau)

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(cat(obs, goal)).clamp(-1.0, 1.0) * self.action_mask
