"""What every algorithm shares: the agent dimensions, target-network updates and the acting interface."""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import torch
from torch import nn
from torch.func import functional_call

from mango_learn.data import AgentDims, Batch

Metrics = dict[str, torch.Tensor]  # scalar tensors, detached by the trainer only when it logs


class Agent(nn.Module):
    """One algorithm for all N agents at once. Subclasses define ``Config``, one ``*_loss(batch)`` per network they
    train (each returning ``(loss, metrics)``), ``total_loss`` and ``act``."""

    Config: ClassVar[type]
    sampler_defaults: ClassVar[dict[str, Any]] = {}  # the algorithm's own goal-sampling defaults (OGBench's)
    hierarchical: ClassVar[bool] = False  # needs HIQL's subgoals and high-level targets in its batches

    def __init__(self, config: Any, dims: AgentDims) -> None:
        super().__init__()
        self.config = config
        self.dims = dims
        self.register_buffer("action_mask", dims.action_mask.clone())

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        raise NotImplementedError

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Deterministic local actions [N, B, Da] from local observations and goals [N, B, Do], clipped to [-1, 1]."""
        raise NotImplementedError

    def after_step(self) -> None:
        """Called after every optimizer step (target-network updates)."""

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not name.startswith("target_")]


def make_target(module: nn.Module) -> nn.Module:
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ'."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


def frozen(module: nn.Module, *args: torch.Tensor) -> torch.Tensor:
    """``module(*args)`` with its parameters held fixed: gradients reach the inputs but not the module."""
    params = {name: p.detach() for name, p in module.named_parameters()}
    return functional_call(module, params, args)


def expectile_weight(adv: torch.Tensor, expectile: float) -> torch.Tensor:
    return torch.where(adv >= 0, expectile, 1.0 - expectile)


def expectile_value_loss(
    v: torch.Tensor, v_target: torch.Tensor, next_v_target: torch.Tensor, reward: torch.Tensor, mask: torch.Tensor,
    discount: float, expectile: float,
) -> torch.Tensor:  # fmt: skip
    """GCIVL's (and HIQL's) value loss. ``v`` and ``next_v_target`` are [N, E, B] (online V_k(o, g) and target
    V'_k(o', g)), ``v_target`` is [N, E, B] target V'_k(o, g); ``reward`` and ``mask`` [B]. With
    A = r + γ m min_k V'_k(o', g) − mean_k V'_k(o, g), the loss is Σ_k E[|τ − 1(A < 0)| (r + γ m V'_k(o', g) − V_k)²],
    averaged over agents."""
    adv = reward + discount * mask * next_v_target.min(1).values - v_target.mean(1)  # [N, B]
    q = reward + discount * mask * next_v_target
    return (expectile_weight(adv, expectile)[:, None] * (q - v) ** 2).mean(-1).sum(1).mean()


def awr_weight(adv: torch.Tensor, alpha: float) -> torch.Tensor:
    return torch.clamp(torch.exp(alpha * adv), max=100.0)


def cat(*xs: torch.Tensor) -> torch.Tensor:
    return torch.cat(xs, dim=-1)
