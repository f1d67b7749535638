"""ICRL: contrastive RL for every agent independently (OGBench's CRL on each agent's (o_i, a_i, g_i)).

Per agent i, a bilinear critic Q_{i,k}(o, a, g) = φ_{i,k}(o, a) · ψ_{i,k}(g) / √d (ensemble of two) trained with the
binary NCE loss: within a batch of B rows, (o_j, a_j) and the goal g_j of the same row are positives, the other
B − 1 goals negatives (value goals: future states, geometric). No reward and no target networks. The actor is
DDPG+BC on the actor goal, with the critic held fixed:

    a_π = clip(mean π_i(o, g_a), −1, 1),   q = min_k Q_{i,k}(o, a_π, g_a)
    L_π = −E[q] / stopgrad(E|q| + 1e-6) − α · E[log π_i(a | o, g_a)]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F

from mango_learn.agents.base import Agent, Metrics, cat, combine, frozen
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import GaussianActor, StackedMLP, repeat_members
from mango_learn.ranges import Discount, NonNegative, Positive, Width, Widths

ENSEMBLE = 2


@dataclass
class ICRLConfig:
    lr: Positive = 3e-4  # Adam learning rate
    hidden: Widths = (512, 512, 512)  # widths of every MLP
    layer_norm: bool = True  # LayerNorm in the critic's φ and ψ
    latent_dim: Width = 512  # width of φ(o, a) and ψ(g)
    alpha: NonNegative = 0.1  # weight of the BC term in the actor loss
    discount: Discount = 0.99  # (sets the geometric goal offsets; the critic has no TD target)

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's CRL: future states only
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.0, value_p_traj=1.0, value_p_rand=0.0, value_geometric=True)


class ICRL(Agent):
    Config = ICRLConfig
    image_views: ClassVar[tuple[str, ...]] = ("obs", "value_goal", "actor_goal")  # no loss reads next_obs

    def __init__(self, config: ICRLConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        n, do, da, h = dims.n_agents, dims.input_dim, dims.action_dim, config.hidden
        self.phi = StackedMLP(n * ENSEMBLE, do + da, h, config.latent_dim, layer_norm=config.layer_norm)
        self.psi = StackedMLP(n * ENSEMBLE, do, h, config.latent_dim, layer_norm=config.layer_norm)
        self.actor = GaussianActor(n, 2 * do, h, da)

    def embeddings(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """φ(o, a) and ψ(g): [N * ENSEMBLE, B, d] each."""
        return self.phi(repeat_members(cat(obs, action), ENSEMBLE)), self.psi(repeat_members(goal, ENSEMBLE))

    def critic_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        phi, psi = self.embeddings(batch.obs, batch.action, batch.value_goal)
        logits = torch.bmm(phi, psi.transpose(1, 2)) / math.sqrt(self.config.latent_dim)  # [M, B, B]
        eye = torch.eye(logits.shape[-1], device=logits.device, dtype=logits.dtype).expand_as(logits)
        loss = F.binary_cross_entropy_with_logits(logits, eye, reduction="none").mean((1, 2))
        loss = loss.mean()  # over agents and the two ensemble members, as CRL averages its members
        with torch.no_grad():
            diag = logits.diagonal(dim1=1, dim2=2)
            accuracy = (logits.argmax(-1) == torch.arange(logits.shape[-1], device=logits.device)).float().mean()
            off = (logits.sum((1, 2)) - diag.sum(-1)) / (logits.shape[-1] * (logits.shape[-1] - 1))
        return loss, {"critic_loss": loss, "logits_pos": diag.mean(), "logits_neg": off.mean(), "accuracy": accuracy}

    def actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        mean = self.actor(cat(batch.obs, batch.actor_goal))
        q_action = mean.clamp(-1.0, 1.0) * self.action_mask
        phi = frozen(self.phi, repeat_members(cat(batch.obs, q_action), ENSEMBLE))
        psi = frozen(self.psi, repeat_members(batch.actor_goal, ENSEMBLE))
        q = (phi * psi).sum(-1) / math.sqrt(self.config.latent_dim)  # [M, B]
        q = q.reshape(self.dims.n_agents, ENSEMBLE, -1).min(1).values  # [N, B]
        q_loss = -(q.mean(-1) / (q.abs().mean(-1).detach() + 1e-6)).mean()
        log_prob = GaussianActor.log_prob(mean, batch.action, self.action_mask)
        bc_loss = -(self.config.alpha * log_prob).mean()
        loss = q_loss + bc_loss
        return loss, {"actor_loss": loss, "q_loss": q_loss, "bc_loss": bc_loss, "q_mean": q.mean()}

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        return combine(critic=self.critic_loss(batch), actor=self.actor_loss(batch))

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(cat(obs, goal)).clamp(-1.0, 1.0) * self.action_mask
