"""HIQL-CTDE: HIQL with a centralized value during training and decentralized hierarchical actors.

Training sees the joint observation o = the global state s (the union of every agent's observation columns) and the
global goal g; execution sees only (o_i, g_i). That takes **two kinds of goal representation**:

- φ_c([s; g]) → 10-d, length-normalized: the centralized value's. V_k(s, φ_c([s; g])) is an ensemble of two with
  target copies, trained with HIQL's expectile loss (expectile 0.7) on the value goal's sparse reward. **Only the
  value loss reaches φ_c** (the target values use the same φ_c without gradient), exactly as in HIQL.
- φ_i([o_i; g_i]) → 10-d, length-normalized, one per agent: the actors' language for subgoals. The centralized value
  never sees φ_i, so HIQL's rule (φ trained by the value) cannot train it; instead **only the low actor's loss reaches
  φ_i**: π^l_i(a_i | o_i, φ_i([o_i; w_i])) is trained end to end through φ_i, w = the state ``subgoal_steps`` ahead.
  The high actor's target uses φ_i without gradient.

Losses (advantages from the centralized value, online networks, no gradient; the same team advantage for every agent):

    L_V   = Σ_k E[ |τ − 1(A < 0)| (r + γ m V'_k(s', φ_c([s'; g])) − V_k(s, φ_c([s; g])))² ]
    A_l   = mean_k V(s', φ_c([s'; w])) − mean_k V(s, φ_c([s; w]))
    L_l   = −mean_i E[ min(exp(α_l A_l), 100) · log π^l_i(a_i | o_i, φ_i([o_i; w_i])) ]        (trains π^l_i and φ_i)
    A_h   = mean_k V(t, φ_c([t; g_a])) − mean_k V(s, φ_c([s; g_a])),  t = the state ``subgoal_steps`` toward g_a
    L_h   = −mean_i E[ min(exp(α_h A_h), 100) · log π^h_i(stopgrad φ_i([o_i; t_i]) | o_i, g_{a,i}) ]   (trains π^h_i)

One Adam over everything (the losses touch disjoint parameters). Acting: z_i = mean π^h_i(o_i, g_i), normalized;
a_i = mean π^l_i(o_i, z_i). The paper attributes HIQL-CTDE's weaker results to this pair of representations that must
agree only through the advantages.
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
from mango_learn.nets import GaussianActor, StackedMLP, length_normalize
from mango_learn.ranges import Discount, Expectile, NonNegative, Positive, Rate, Width, Widths

ENSEMBLE = 2


@dataclass
class HIQLCTDEConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # widths of every MLP
    layer_norm: bool = True  # LayerNorm in the value and representation MLPs
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate
    expectile: Expectile = 0.7  # expectile of the value loss
    low_alpha: NonNegative = 3.0  # AWR inverse temperature of the low actors
    high_alpha: NonNegative = 3.0  # AWR inverse temperature of the high actors
    rep_dim: Width = 10  # width of both goal representations

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)


class HIQLCTDE(Agent):
    Config = HIQLCTDEConfig
    hierarchical = True
    global_views = True
    # Its agents' own views that its actors read (the critics read the global views, through the global encoder).
    image_views: ClassVar[tuple[str, ...]] = ("obs", "actor_goal", "low_goal", "high_target")

    def __init__(self, config: HIQLCTDEConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        n, do, d, h, z = dims.n_agents, dims.input_dim, dims.state_input_dim, config.hidden, config.rep_dim
        self.central_rep = StackedMLP(1, 2 * d, h, z, layer_norm=config.layer_norm)
        self.value = StackedMLP(ENSEMBLE, d + z, h, 1, layer_norm=config.layer_norm)
        self.target_value = make_target(self.value)
        self.local_rep = StackedMLP(n, 2 * do, h, z, layer_norm=config.layer_norm)
        self.low_actor = GaussianActor(n, do + z, h, dims.action_dim)
        self.high_actor = GaussianActor(n, 2 * do, h, z)
        self.register_buffer("rep_mask", torch.ones(1, 1, z))

    def central(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """φ_c([s; g]): [B, D] → [1, B, z]."""
        return length_normalize(self.central_rep(cat(state, goal)[None]))

    def local(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """φ_i([o_i; g_i]): [N, B, Do] → [N, B, z]."""
        return length_normalize(self.local_rep(cat(obs, goal)))

    def values(self, net: StackedMLP, state: torch.Tensor, rep: torch.Tensor) -> torch.Tensor:
        """[B, D] states and [1, B, z] central representations → [1, ENSEMBLE, B]."""
        return net(cat(state[None], rep).expand(ENSEMBLE, -1, -1)).squeeze(-1)[None]

    @torch.no_grad()
    def mean_value(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """mean_k V(s, φ_c([s; g])): [B]."""
        return self.values(self.value, state, self.central(state, goal)).mean((0, 1))

    def value_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        s, s2, g = batch.state, batch.next_state, batch.value_goal_state
        assert s is not None and s2 is not None and g is not None
        rep = self.central(s, g)  # trained by this loss only
        with torch.no_grad():
            next_v_t = self.values(self.target_value, s2, self.central(s2, g))
            v_t = self.values(self.target_value, s, rep.detach())
        v = self.values(self.value, s, rep)
        c = self.config
        loss = expectile_value_loss(v, v_t, next_v_t, batch.reward, batch.mask, c.discount, c.expectile)
        return loss, {"value_loss": loss, "v_mean": v.mean(), "v_max": v.max(), "v_min": v.min()}

    def low_actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.low_goal is not None and batch.low_goal_state is not None
        assert batch.state is not None and batch.next_state is not None
        with torch.no_grad():
            w = batch.low_goal_state
            adv = self.mean_value(batch.next_state, w) - self.mean_value(batch.state, w)  # [B], the team's
        rep = self.local(batch.obs, batch.low_goal)  # trained by this loss only
        mean = self.low_actor(cat(batch.obs, rep))
        return awr_actor_loss(mean, batch.action, self.action_mask, adv, self.config.low_alpha)

    def high_actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.high_target is not None and batch.high_target_state is not None
        assert batch.state is not None and batch.actor_goal_state is not None
        with torch.no_grad():
            g = batch.actor_goal_state
            adv = self.mean_value(batch.high_target_state, g) - self.mean_value(batch.state, g)
            target = self.local(batch.obs, batch.high_target)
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
