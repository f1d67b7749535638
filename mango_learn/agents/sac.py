"""SAC (soft actor-critic, Haarnoja et al. 2018) as OGBench configures it for its directional ant expert
(``impls/agents/sac.py``, trained by ``data_gen_scripts/main_sac.py --env_name=online-ant-xy-v0``).

This is the online, single-agent learner behind ``mango-learn expert train`` (``mango_learn.expert``), not one of the
offline goal-conditioned baselines, so it is in ``ONLINE_AGENTS``, not ``AGENTS``. With twin critics Q_1, Q_2
(targets Q'_k), a tanh-squashed Gaussian actor π with a state-dependent std, and a learned temperature
α = exp(log α):

    a' ~ π(·|s'),   y = r + γ m ( min_k Q'_k(s', a') − α log π(a'|s') )
    L_Q = mean_k E[ (Q_k(s, a) − y)² ]                   (m = 0 only when the ant fell over, not at a time limit)
    L_π = E[ α log π(ã|s) − min_k Q_k(s, ã) ],  ã ~ π(·|s)  (reparameterized; the critics are held fixed)
    L_α = α · ( H − H_target ),   H = −E[log π(ã|s)] (held fixed),   H_target = −0.5 · |A|

All three are taken on the same parameters and summed into one Adam step (one learning rate for every net), then
the target critics move by τ. Networks: 2×256 GELU MLPs with OGBench's variance-scaling initialization, the actor's
mean and log-std heads initialized at scale 0.01 and the log std clipped to [−5, 2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from mango_learn.agents.base import Metrics, frozen, make_target, soft_update
from mango_learn.nets import StackedLinear, StackedMLP, native_bf16
from mango_learn.ranges import Count, Discount, Finite, Positive, Rate, Widths


@dataclass
class SACConfig:
    lr: Positive = 1e-4  # Adam learning rate of the actor, the critics and α
    hidden: Widths = (256, 256)  # actor and critic MLP widths
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target critic update rate
    target_entropy_multiplier: Finite = 0.5  # H_target = −multiplier · |A|
    actor_init_scale: Positive = 0.01  # initialization scale of the actor's mean and log-std heads
    critics: Count = 2  # size of the critic ensemble; the target takes their minimum
    # hidden matmuls in bf16 (AMX) or fp32 (output layers always fp32); "auto": bf16 where the CPU multiplies bf16
    # natively (AMX or AVX512-BF16), fp32 where it would emulate it (nets.native_bf16), resolved when a run starts
    precision: Literal["auto", "bf16", "fp32"] = "auto"


def resolve_precision(setting: str) -> str:
    """``SACConfig.precision`` as a run records it: "auto" is bf16 on a CPU with native bf16 matmuls, else fp32."""
    if setting == "auto":
        return "bf16" if native_bf16("cpu") else "fp32"
    return setting


@dataclass
class Transitions:
    """A batch of replay rows, as float32 tensors [B, ·] (``reward`` and ``mask`` are [B])."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    mask: torch.Tensor  # 0 where the episode terminated (no bootstrap), 1 otherwise
    next_obs: torch.Tensor


@dataclass
class ActionNoise:
    """The standard normal draws of one update's two sampled actions, [B, A] each."""

    next_action: torch.Tensor  # for a' ~ π(·|s') in the critic's target (drawn first)
    action: torch.Tensor  # for ã ~ π(·|s) in the actor's loss


def draw(shape: torch.Size, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """The standard normal noise of every action SAC samples, drawn in this one place (the golden test replays
    OGBench's own draws through it)."""
    return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)


def _trunk(mlp: StackedMLP, x: torch.Tensor, bf16: bool) -> torch.Tensor:
    """The hidden layers, with their matmuls in bf16 when asked; the features come back as fp32."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16 and x.device.type == "cpu"):
        return mlp(x).float()


class SquashedGaussianActor(nn.Module):
    """MLP (activated last layer) → mean and log std heads; a = tanh(u), u ~ N(mean, std²)."""

    LOG_STD = (-5.0, 2.0)

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...], init_scale: float) -> None:
        super().__init__()
        self.trunk = StackedMLP(1, obs_dim, hidden, None, activation="gelu_erf")  # as the shipped expert was trained
        # As columns: mango_data.sim.actor computes the expert's action so, and it is the learner's bit for bit.
        self.mean = StackedLinear(1, hidden[-1], action_dim, init_scale, narrow_as_rows=False)
        self.log_std = StackedLinear(1, hidden[-1], action_dim, init_scale)
        self.action_dim = action_dim
        self.bf16 = False

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = _trunk(self.trunk, obs.unsqueeze(0), self.bf16)
        return self.mean(h)[0], self.log_std(h)[0].clamp(*self.LOG_STD)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterized action [B, A] and its log-density [B], its noise drawn from ``generator``."""
        return self.squash(obs, draw(torch.Size((obs.shape[0], self.action_dim)), generator, obs))

    def squash(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The reparameterized action of standard normal ``noise`` [B, A] and its log-density [B] (with the tanh
        change of variables, log(1 − tanh²u) = 2 (log 2 − u − softplus(−2u)))."""
        mean, log_std = self(obs)
        u = mean + noise * log_std.exp()
        gaussian = -0.5 * noise**2 - log_std - 0.5 * math.log(2 * math.pi)
        jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u), (gaussian - jacobian).sum(-1)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean): the action at temperature 0 (how OGBench's generator drives the expert)."""
        return torch.tanh(self(obs)[0])


class Critics(nn.Module):
    """``critics`` Q(s, a) MLPs stacked into one batched network: [B, S], [B, A] → [critics, B]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...], critics: int) -> None:
        super().__init__()
        self.critics = critics
        self.trunk = StackedMLP(critics, obs_dim + action_dim, hidden, None, activation="gelu_erf")
        self.out = StackedLinear(critics, hidden[-1], 1)
        self.bf16 = False

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], dim=-1).expand(self.critics, -1, -1)
        return self.out(_trunk(self.trunk, x, self.bf16)).squeeze(-1)


class SAC(nn.Module):
    Config = SACConfig

    def __init__(self, config: SACConfig, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        self.actor = SquashedGaussianActor(obs_dim, action_dim, config.hidden, config.actor_init_scale)
        self.critic = Critics(obs_dim, action_dim, config.hidden, config.critics)
        self.target_critic = make_target(self.critic)
        if config.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision {config.precision!r}: expected auto, bf16 or fp32")
        for net in (self.actor, self.critic, self.target_critic):
            net.bf16 = resolve_precision(config.precision) == "bf16"
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.target_entropy = -config.target_entropy_multiplier * action_dim

    def draw_noise(self, batch_size: int, generator: torch.Generator | None, like: torch.Tensor) -> ActionNoise:
        """One update's noise, in the order the losses use it: the next action's, then the action's."""
        shape = torch.Size((batch_size, self.action_dim))
        return ActionNoise(draw(shape, generator, like), draw(shape, generator, like))

    def critic_loss(self, batch: Transitions, generator: torch.Generator | None,
                    noise: torch.Tensor | None = None) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
        """``noise``: the next action's draws (from ``generator`` when None)."""
        c = self.config
        with torch.no_grad():
            if noise is None:
                next_action, next_log_prob = self.actor.sample(batch.next_obs, generator)
            else:
                next_action, next_log_prob = self.actor.squash(batch.next_obs, noise)
            next_q = self.target_critic(batch.next_obs, next_action).min(0).values
            alpha = self.log_alpha.exp()
            target = batch.reward + c.discount * batch.mask * (next_q - alpha * next_log_prob)
        q = self.critic(batch.obs, batch.action)
        loss = (q - target).pow(2).mean()
        return loss, {"critic_loss": loss.detach(), "q_mean": q.detach().mean()}

    def actor_loss(self, batch: Transitions, generator: torch.Generator | None,
                   noise: torch.Tensor | None = None) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
        """``noise``: the action's draws (from ``generator`` when None)."""
        if noise is None:
            action, log_prob = self.actor.sample(batch.obs, generator)
        else:
            action, log_prob = self.actor.squash(batch.obs, noise)
        q = frozen(self.critic, batch.obs, action).min(0).values
        alpha = self.log_alpha.exp()
        loss = (alpha.detach() * log_prob - q).mean()
        entropy = -log_prob.detach().mean()
        return loss, {"actor_loss": loss.detach(), "entropy": entropy}

    def alpha_loss(self, entropy: torch.Tensor) -> tuple[torch.Tensor, Metrics]:
        alpha = self.log_alpha.exp()
        loss = alpha * (entropy - self.target_entropy)
        return loss, {"alpha_loss": loss.detach(), "alpha": alpha.detach()}

    def total_loss(self, batch: Transitions, generator: torch.Generator | None,
                   noise: ActionNoise | None = None) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
        """The three losses, summed; ``noise`` drawn from ``generator`` when None (the same draws either way)."""
        if noise is None:
            noise = self.draw_noise(batch.obs.shape[0], generator, batch.obs)
        critic, critic_info = self.critic_loss(batch, None, noise.next_action)
        actor, actor_info = self.actor_loss(batch, None, noise.action)
        alpha, alpha_info = self.alpha_loss(actor_info["entropy"])
        return critic + actor + alpha, {**critic_info, **actor_info, **alpha_info}

    def forward(self, batch: Transitions, noise: ActionNoise) -> tuple[torch.Tensor, Metrics]:
        """``total_loss`` of given noise: what the compiled update differentiates (``functional_call``)."""
        return self.total_loss(batch, None, noise)

    def after_step(self) -> None:
        soft_update(self.target_critic, self.critic, self.config.tau)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not name.startswith("target_")]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False
            ) -> torch.Tensor:  # fmt: skip
        if deterministic:
            return self.actor.deterministic(obs)
        return self.actor.sample(obs, generator)[0]
