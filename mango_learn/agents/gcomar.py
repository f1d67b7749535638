"""GCOMAR: OMAR (offline MARL with actor rectification, Pan et al. 2022) with goals.

Independent agents, as OMAR's MATD3: per agent i, a deterministic tanh actor μ_i(o_i, g_i) and twin critics
Q_{i,1}, Q_{i,2}(o_i, a_i, g_i), each with a target copy; every MLP normalizes its input with BatchNorm. The reward is
the value goal's sparse goal reward r (0 at the goal, −1 elsewhere) and m its mask (0 at the goal).

Critic (TD3 target without policy smoothing, plus the CQL penalty):

    y     = r + γ m min_k Q'_{i,k}(o'_i, μ'_i(o'_i, g_i), g_i)
    LSE_k = T log Σ_{a ∈ A} exp((Q_{i,k}(o_i, a, g_i) − log p(a)) / T)
    L_Q   = Σ_k E[(Q_{i,k}(o_i, a_i, g_i) − y)²] + cql_alpha · Σ_k E[LSE_k − Q_{i,k}(o_i, a_i, g_i)]

A holds ``cql_samples`` uniform actions (p = 0.5^d), and as many noisy policy actions μ_i(o_i) + ε and μ_i(o'_i) + ε
(ε ~ N(0, cql_noise²), p = its Gaussian density), all scored at o_i, each kind in its own critic call as OMAR does
(in training mode the input BatchNorm then normalizes each kind by its own batch statistics). OMAR's MaMuJoCo code
subtracts the density p(ε) itself rather than log p(ε); this follows CQL's importance-sampled estimator and subtracts
log p. Each twin critic has its own input BatchNorm (OMAR's twins share one). ``tests/test_reference_marl.py`` checks
all of this against OMAR's own code, number for number.

Actor, after the critic step (so it sees the critic just updated), on the actor goal g_a:

    â    = the best of a CEM search over actions on Q_{i,1}(o_i, ·, g_a): start N(cem_mu, cem_sigma²) per dimension,
           ``cem_iters`` rounds of ``cem_samples`` clipped samples, refit to the ``cem_elites`` best (the previous
           round's elites compete again)
    ã    = argmax over {μ_i(o_i, g_a), â} of Q_{i,1}(o_i, ·, g_a)                    (no gradient)
    L_μ  = omar_coe · E‖μ_i − ã‖² − (1 − omar_coe) · E[Q_{i,1}(o_i, μ_i, g_a)] + 10⁻³ E[μ_i²]

Critic and actor each have Adam and a gradient-norm clip per agent (0.5); targets of both are soft-updated after the
step. The losses are each agent's own loss summed over agents (an agent's squared errors and penalties averaged over
its rows and its own action columns), never averaged over agents: each agent's gradient is what OMAR, which trains
every agent with its own loss and optimizer, computes, so the 0.5 clip means what OMAR's does (an average over N
agents would make it 0.5·N in OMAR's units). OMAR's ``omar_coe``/``cql_alpha`` are set per dataset in its code
(HalfCheetah: random 1.0/1.0, medium-replay 0.9/5.0, medium 0.7/1.0, expert 0.5/5.0); the defaults here are its
"medium" pair.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from mango_data.errors import MangoError
from mango_learn.agents.base import (
    Agent,
    Metrics,
    cat,
    clip_grad_norm_per_agent,
    frozen,
    make_target,
    soft_update,
    summed,
)
from mango_learn.batch import AgentDims, Batch, Drawn
from mango_learn.nets import StackedMLP, repeat_members
from mango_learn.ranges import Count, Discount, Finite, NonNegative, Positive, Probability, Rate, Widths

TWIN = 2


@dataclass
class GCOMARConfig:
    lr: Positive = 3e-4  # Adam learning rate of the critics and the actors (OMAR's MaMuJoCo setting)
    hidden: Widths = (256, 256)  # actor and critic MLP widths (ReLU)
    batch_norm: bool = True  # BatchNorm on every MLP's input, as OMAR's networks
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate (critics and actors)
    cql_alpha: NonNegative = 1.0  # weight of the CQL penalty
    cql_samples: Count = 10  # CQL: actions of each kind (uniform, μ(o) + ε, μ(o') + ε) per row
    cql_noise: NonNegative = 0.2  # CQL: std of ε
    lse_temp: Positive = 1.0  # CQL: temperature T of the log-sum-exp
    omar_coe: Probability = 0.7  # weight of the rectification (imitation of ã) against Q maximization
    cem_iters: Count = 2  # CEM rounds
    cem_samples: Count = 20  # CEM samples per round
    cem_elites: Count = 5  # CEM elites kept per round
    cem_mu: Finite = 0.0  # CEM initial mean of every action dimension
    cem_sigma: Positive = 2.0  # CEM initial std of every action dimension
    grad_clip: Positive = 0.5  # max gradient norm of each agent's critic and actor

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)
    train: ClassVar[dict[str, Any]] = dict(batch_size=256)  # OMAR's MaMuJoCo setting


def draw(kind: str, shape: tuple[int, ...], generator: torch.Generator | Drawn | None,
         device: torch.device) -> torch.Tensor:  # fmt: skip
    """Every random number GCOMAR uses, drawn in this one place (the golden tests replay OMAR's own draws through it):
    ``uniform`` on [-1, 1) or standard ``normal``, of ``shape``; from ``generator``, or the next of the numbers a
    compiled step drew in advance (``Drawn``, made by ``GCOMAR.draw_noise`` through this function)."""
    if isinstance(generator, Drawn):
        return generator.take(shape)
    if kind == "uniform":
        return torch.rand(shape, generator=generator, device=device) * 2 - 1
    return torch.randn(shape, generator=generator, device=device)


def cem_search(
    score: Callable[[torch.Tensor], torch.Tensor],
    shape: tuple[int, int, int],
    mask: torch.Tensor,
    iters: int,
    samples: int,
    elites: int,
    mu: float,
    sigma: float,
    generator: torch.Generator | Drawn | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """OMAR's zeroth-order search: the best action (and its score) per row, found by a cross-entropy method.

    ``shape`` is (N, B, Da); ``score`` maps actions [N, B, S, Da] to scores [N, B, S]; actions are clipped to [-1, 1]
    and zero where ``mask`` [N, 1, Da] is. Returns ([N, B, Da], [N, B])."""
    n, b, da = shape
    device = mask.device
    mean = torch.full(shape, mu, device=device)
    std = torch.full(shape, sigma, device=device)
    kept_a: torch.Tensor | None = None
    kept_q: torch.Tensor | None = None
    for _ in range(iters):
        noise = draw("normal", (n, b, samples, da), generator, device)
        actions = (mean[:, :, None] + std[:, :, None] * noise).clamp(-1.0, 1.0) * mask[:, :, None]
        q = score(actions)
        if kept_a is not None and kept_q is not None:
            actions, q = torch.cat([actions, kept_a], 2), torch.cat([q, kept_q], 2)
        kept_q, top = q.topk(elites, dim=2)
        kept_a = actions.gather(2, top[..., None].expand(-1, -1, -1, da))
        mean, std = kept_a.mean(2), kept_a.std(2)
    assert kept_a is not None and kept_q is not None
    return kept_a[:, :, 0], kept_q[:, :, 0]  # topk sorts: the first elite is the best of the last round


class GCOMAR(Agent):
    Config = GCOMARConfig
    takes_images = False  # the paper leaves the offline-MARL baselines out of the image (manipulation) tasks

    def __init__(self, config: GCOMARConfig, dims: AgentDims) -> None:
        if config.cem_elites > config.cem_samples:
            raise MangoError(f"cem_elites ({config.cem_elites}) must be <= cem_samples ({config.cem_samples})")
        super().__init__(config, dims)
        n, do, da, h, bn = dims.n_agents, dims.input_dim, dims.action_dim, config.hidden, config.batch_norm
        self.actor = StackedMLP(n, 2 * do, h, da, activation="relu", input_batch_norm=bn, final_init_scale=1e-3)
        self.target_actor = make_target(self.actor)
        self.critic = StackedMLP(n * TWIN, 2 * do + da, h, 1, activation="relu", input_batch_norm=bn)
        self.target_critic = make_target(self.critic)
        self.register_buffer("action_dims", dims.action_mask.sum(-1))  # [N, 1], each agent's real action width

    def optimizer_groups(self) -> dict[str, list[nn.Parameter]]:
        return {"critic": list(self.critic.parameters()), "actor": list(self.actor.parameters())}

    def clip_gradients(self, group: str, grads: list[torch.Tensor]) -> None:
        clip_grad_norm_per_agent(grads, self.dims.n_agents, self.config.grad_clip)

    def policy(self, net: nn.Module, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """μ(o, g) ∈ [-1, 1]: [N, B, Da]."""
        return torch.tanh(net(cat(obs, goal))) * self.action_mask

    def q_values(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor, net: nn.Module | None = None,
                 frozen_weights: bool = False) -> torch.Tensor:  # fmt: skip
        """Both critics at [N, B, ...] inputs with actions [N, B, (S,) Da] → [N, TWIN, B(, S)]."""
        net = net if net is not None else self.critic
        n = self.dims.n_agents
        if action.ndim == 4:  # S actions per row: the row's observation and goal repeated
            s = action.shape[2]
            obs, goal = (x[:, :, None].expand(-1, -1, s, -1) for x in (obs, goal))
            x = cat(obs, goal, action).flatten(1, 2)
        else:
            x = cat(obs, goal, action)
        x = repeat_members(x, TWIN)
        q = (frozen(net, x) if frozen_weights else net(x)).squeeze(-1)
        return q.reshape(n, TWIN, *action.shape[1:-1])

    def critic_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        c, g, gen = self.config, batch.value_goal, batch.generator
        with torch.no_grad():
            next_a = self.policy(self.target_actor, batch.next_obs, g)
            next_q = self.q_values(batch.next_obs, g, next_a, self.target_critic).min(1).values  # [N, B]
            y = batch.reward + c.discount * batch.mask * next_q
        q = self.q_values(batch.obs, g, batch.action)  # [N, TWIN, B]
        td = ((q - y[:, None]) ** 2).mean(-1).sum(1).sum()  # each agent's own loss, summed: OMAR's units
        n, b, da, k = *batch.action.shape, c.cql_samples
        with torch.no_grad():
            uniform = draw("uniform", (n, b, k, da), gen, q.device) * self.action_mask[:, :, None]
            uniform_logp = (-math.log(2.0) * self.action_dims)[:, :, None].expand(n, b, k)
            noisy, noisy_logp = [], []
            for obs in (batch.obs, batch.next_obs):
                eps = draw("normal", (n, b, k, da), gen, q.device) * c.cql_noise
                eps = eps * self.action_mask[:, :, None]
                mu = self.policy(self.actor, obs, g)
                noisy.append((mu[:, :, None] + eps).clamp(-1.0, 1.0))
                logp = -0.5 * (eps / c.cql_noise) ** 2 - math.log(c.cql_noise) - 0.5 * math.log(2 * math.pi)
                noisy_logp.append((logp * self.action_mask[:, :, None]).sum(-1))
            log_p = torch.cat([uniform_logp, *noisy_logp], 2)  # [N, B, 3K]
        # All scored at o, each kind in its own critic call as OMAR's: in training mode the input BatchNorm then
        # normalizes each kind's actions by their own batch statistics, not by those of the three kinds pooled.
        sampled = torch.cat([self.q_values(batch.obs, g, a) for a in (uniform, *noisy)], -1)  # [N, TWIN, B, 3K]
        lse = c.lse_temp * torch.logsumexp((sampled - log_p[:, None]) / c.lse_temp, dim=-1)  # [N, TWIN, B]
        cql = (lse - q).mean(-1).sum(1).sum()
        loss = td + c.cql_alpha * cql
        return loss, {"critic_loss": loss, "td_loss": td, "cql_penalty": cql, "q_mean": q.mean()}

    def actor_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        c, g = self.config, batch.actor_goal
        mu = self.policy(self.actor, batch.obs, g)
        q_mu = self.q_values(batch.obs, g, mu, frozen_weights=True)[:, 0]  # Q_1, gradient into μ only
        with torch.no_grad():
            best, best_q = cem_search(
                lambda a: self.q_values(batch.obs, g, a)[:, 0], tuple(mu.shape), self.action_mask,
                c.cem_iters, c.cem_samples, c.cem_elites, c.cem_mu, c.cem_sigma, batch.generator,
            )  # fmt: skip
            target = torch.where((best_q > q_mu)[..., None], best, mu)
        width = self.action_dims  # [N, 1]: each agent's mean over its own action columns (padding left out)
        imitation = (((mu - target) ** 2).sum(-1) / width).mean(-1).sum()
        loss = (c.omar_coe * imitation - (1 - c.omar_coe) * q_mu.mean(-1).sum()
                + 1e-3 * ((mu**2).sum(-1) / width).mean(-1).sum())  # fmt: skip
        return loss, {"actor_loss": loss, "imitation": imitation, "q_pi": q_mu.mean(),
                      "rectified": (best_q > q_mu).float().mean()}  # fmt: skip

    def loss_plan(self) -> list[tuple[str, str]]:
        return [("critic", "critic_loss"), ("actor", "actor_loss")]

    def draw_noise(self, batch_size: int, generator: torch.Generator) -> list[torch.Tensor]:
        """A step's draws in the losses' order: the critic's CQL samples (uniform actions, then the noise of the
        actions at o and at o'), then the actor's CEM rounds."""
        c, n, da, device = self.config, self.dims.n_agents, self.dims.action_dim, self.action_mask.device
        cql, cem = (n, batch_size, c.cql_samples, da), (n, batch_size, c.cem_samples, da)
        plan = [("uniform", cql), ("normal", cql), ("normal", cql)] + [("normal", cem)] * c.cem_iters
        return [draw(kind, shape, generator, device) for kind, shape in plan]

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        """Both losses on the current parameters, summed (training steps the critic before the actor's loss)."""
        return summed(self.updates(batch))

    def after_step(self) -> None:
        soft_update(self.target_critic, self.critic, self.config.tau)
        soft_update(self.target_actor, self.actor, self.config.tau)

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.policy(self.actor, obs, goal)
