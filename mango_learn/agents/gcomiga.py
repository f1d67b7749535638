"""GCOMIGA: OMIGA (offline MARL with implicit global-to-local value regularization, Wang et al. 2023) with goals.

Per agent i, with local goal g_i: Q_i(o_i, a_i, g_i) and V_i(o_i, g_i) with target copies, and a tanh-Gaussian actor
π_i(a_i | o_i, g_i). A mixer on the global state and goal (s, g) gives non-negative weights w_i(s, g) = |·| and a
bias b(s, g), with a target copy. The reward is the value goal's sparse goal reward r (0 at the goal, −1 elsewhere)
and m its mask (0 at the goal):

    Q_tot = Σ_i w_i(s, g) Q_i(o_i, a_i, g_i) + b(s, g)
    L_Q   = E[ (Q_tot − (r + γ m [Σ_i w'_i(s', g) V'_i(o'_i, g_i) + b'(s', g)]))² ]            (trains Q and the mixer)
    z_i   = clip( w'_i(s, g) (Q'_i(o_i, a_i, g_i) − V_i(o_i, g_i)) / α, −10, 10 )
    L_V   = E[ exp(z_i − M) + exp(−M) w'_i(s, g) V_i(o_i, g_i) / α ],   M = stopgrad(max(max_batch z, −1))
    L_π   = −E[ stopgrad(exp(z_i^a)) · log π_i(a_i | o_i, g_{a,i}) ]

L_V is the implicit local value objective that OMIGA derives from a reverse-KL regularized global value, rescaled by
exp(−M) for stability (its reference code does the same). z^a is z evaluated on the *actor* goal (a future state of
the same episode, OGBench's convention for advantage-weighted actors), while the critics learn on the value goals.
Three Adam optimizers (policy; Q + mixer; V) with their own gradient-norm clip, stepped in OMIGA's order, then soft
target updates of Q, V and the mixer. Acting: a_i = tanh(mean).

Differences from OMIGA's code, on purpose: every agent has its own weights (the networks are stacked per agent)
instead of one shared network with a one-hot agent id, because MangoBench's agents control different limbs with
different observations; the goal enters every per-agent network and the mixer. So each optimizer's gradient-norm
clip measures the agents' stacked gradients, where OMIGA's measures its shared network's (the agents' gradients
summed). ``tests/test_reference_marl.py`` checks GCOMIGA against OMIGA's own code, number for number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mango_learn.agents.base import (
    Agent,
    Metrics,
    cat,
    clip_grad_norm,
    make_target,
    soft_update,
    summed,
)
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import StackedMLP, TanhGaussianActor
from mango_learn.ranges import Discount, Positive, Rate, Width, Widths


@dataclass
class GCOMIGAConfig:
    lr: Positive = 5e-4  # Adam learning rate of all three optimizers (OMIGA's)
    hidden: Widths = (256, 256)  # Q, V and actor MLP widths (ReLU)
    mixer_hidden: Width = 64  # width of the mixer's hidden layer
    discount: Discount = 0.99  # γ
    tau: Rate = 0.005  # target update rate (Q, V, mixer)
    alpha: Positive = 10.0  # α, the strength of the value regularization (OMIGA hard-codes 10)
    grad_clip: Positive = 1.0  # max gradient norm of each optimizer's parameters

    # The goal sampling (SamplerConfig fields) and training (TrainConfig fields) it is trained with: with the
    # fields above, the algorithm's whole configuration (OGBench's get_config holds them together).
    # OGBench's value goals
    sampler: ClassVar[dict[str, Any]] = dict(value_p_cur=0.2, value_p_traj=0.5, value_p_rand=0.3, value_geometric=True)
    train: ClassVar[dict[str, Any]] = dict(batch_size=128)  # OMIGA's


class Mixer(nn.Module):
    """OMIGA's mixing network on (s, g): h = Linear(s, g); w = |Linear(relu h)| ∈ ℝ^N_{≥0}; b = Linear(relu h)."""

    def __init__(self, fan_in: int, n_agents: int, hidden: int) -> None:
        super().__init__()
        self.embed = nn.Linear(fan_in, hidden)
        self.weights = nn.Linear(hidden, n_agents)
        self.bias = nn.Linear(hidden, 1)

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, D] each → (w [N, B] ≥ 0, b [B])."""
        h = F.relu(self.embed(cat(state, goal)))
        return self.weights(h).abs().T, self.bias(h).squeeze(-1)


class GCOMIGA(Agent):
    Config = GCOMIGAConfig
    takes_images = False  # the paper leaves the offline-MARL baselines out of the image (manipulation) tasks
    global_views = True

    def __init__(self, config: GCOMIGAConfig, dims: AgentDims) -> None:
        super().__init__(config, dims)
        n, do, da, h = dims.n_agents, dims.input_dim, dims.action_dim, config.hidden
        self.q = StackedMLP(n, 2 * do + da, h, 1, activation="relu")
        self.target_q = make_target(self.q)
        self.v = StackedMLP(n, 2 * do, h, 1, activation="relu")
        self.target_v = make_target(self.v)
        self.mixer = Mixer(2 * dims.state_dim, n, config.mixer_hidden)
        self.target_mixer = make_target(self.mixer)
        self.actor = TanhGaussianActor(n, 2 * do, h, da)

    def optimizer_groups(self) -> dict[str, list[nn.Parameter]]:
        return {
            "policy": list(self.actor.parameters()),
            "q": [*self.q.parameters(), *self.mixer.parameters()],
            "v": list(self.v.parameters()),
        }

    def clip_gradients(self, group: str, grads: list[torch.Tensor]) -> None:
        clip_grad_norm(grads, self.config.grad_clip)

    def z(self, batch: Batch, goal: torch.Tensor, goal_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z [N, B] with gradient into V only, the target mixer weights w' [N, B]) for the given goals."""
        assert batch.state is not None
        with torch.no_grad():
            q_t = self.target_q(cat(batch.obs, goal, batch.action)).squeeze(-1)
            w_t, _ = self.target_mixer(batch.state, goal_state)
        v = self.v(cat(batch.obs, goal)).squeeze(-1)
        return ((w_t * q_t - w_t * v) / self.config.alpha).clamp(-10.0, 10.0), w_t

    def policy_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.actor_goal_state is not None
        with torch.no_grad():
            z, _ = self.z(batch, batch.actor_goal, batch.actor_goal_state)
            weight = z.exp()
        log_prob = self.actor.log_prob(cat(batch.obs, batch.actor_goal), batch.action, self.action_mask)
        loss = -(weight * log_prob).mean()
        return loss, {"policy_loss": loss, "weight_mean": weight.mean(), "log_prob": log_prob.mean()}

    def q_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.state is not None and batch.next_state is not None and batch.value_goal_state is not None
        g, gs = batch.value_goal, batch.value_goal_state
        q = self.q(cat(batch.obs, g, batch.action)).squeeze(-1)  # [N, B]
        w, b = self.mixer(batch.state, gs)
        q_total = (w * q).sum(0) + b
        with torch.no_grad():
            next_v = self.target_v(cat(batch.next_obs, g)).squeeze(-1)
            next_w, next_b = self.target_mixer(batch.next_state, gs)
            target = batch.reward + self.config.discount * batch.mask * ((next_w * next_v).sum(0) + next_b)
        loss = ((q_total - target) ** 2).mean()
        return loss, {"q_loss": loss, "q_total": q_total.mean(), "target": target.mean(), "w_mean": w.mean()}

    def v_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        assert batch.value_goal_state is not None
        z, w_t = self.z(batch, batch.value_goal, batch.value_goal_state)
        top = torch.clamp_min(z.max(), -1.0).detach()
        v = self.v(cat(batch.obs, batch.value_goal)).squeeze(-1)
        loss = (torch.exp(z - top) + torch.exp(-top) * w_t * v / self.config.alpha).mean()
        return loss, {"v_loss": loss, "v_mean": v.mean(), "z_max": z.max()}

    def loss_plan(self) -> list[tuple[str, str]]:
        return [("policy", "policy_loss"), ("q", "q_loss"), ("v", "v_loss")]

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        """The three losses on the current parameters, summed (they train disjoint parameters)."""
        return summed(self.updates(batch))

    def after_step(self) -> None:
        c = self.config
        soft_update(self.target_q, self.q, c.tau)
        soft_update(self.target_v, self.v, c.tau)
        soft_update(self.target_mixer, self.mixer, c.tau)

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor.deterministic(cat(obs, goal)) * self.action_mask
