"""Networks with the agents as a tensor dimension.

Every module holds one set of weights per *member* (an agent, or an agent's ensemble copy) stacked on the first
axis, and maps ``[M, B, in]`` to ``[M, B, out]`` with one batched matmul (``torch.baddbmm``), so N agents cost one
computation, not a Python loop. Initialization and layer order follow OGBench's ``impls/utils/networks.py``: Dense with
variance-scaling (fan_avg, uniform) → GELU → LayerNorm (value nets only), no activation after the last layer.
"""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


def variance_scaling_(weight: torch.Tensor, scale: float = 1.0) -> None:
    """JAX's variance_scaling(scale, 'fan_avg', 'uniform') for weights shaped [members, fan_in, fan_out]."""
    fan_in, fan_out = weight.shape[-2], weight.shape[-1]
    limit = math.sqrt(3.0 * scale / ((fan_in + fan_out) / 2.0))
    with torch.no_grad():
        weight.uniform_(-limit, limit)


class StackedLinear(nn.Module):
    def __init__(self, members: int, fan_in: int, fan_out: int, init_scale: float = 1.0) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, fan_in, fan_out))
        self.bias = nn.Parameter(torch.zeros(members, 1, fan_out))
        variance_scaling_(self.weight, init_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class StackedLayerNorm(nn.Module):
    def __init__(self, members: int, dim: int) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(members, 1, dim))
        self.shift = nn.Parameter(torch.zeros(members, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.shift, F.layer_norm(x, x.shape[-1:], eps=1e-6), self.scale)


class StackedMLP(nn.Module):
    """Dense → GELU (→ LayerNorm) per hidden layer; the last layer is linear unless ``activate_final``."""

    def __init__(
        self,
        members: int,
        fan_in: int,
        hidden: tuple[int, ...],
        out: int | None,
        layer_norm: bool = False,
        activate_final: bool = False,
        final_init_scale: float = 1.0,
    ) -> None:
        super().__init__()
        sizes = [fan_in, *hidden] + ([out] if out is not None else [])
        self.layers = nn.ModuleList(
            StackedLinear(members, a, b, final_init_scale if (out is not None and i == len(sizes) - 2) else 1.0)
            for i, (a, b) in enumerate(itertools.pairwise(sizes))
        )
        activated = len(self.layers) if (activate_final or out is None) else len(self.layers) - 1
        self.norms = nn.ModuleList(
            StackedLayerNorm(members, sizes[i + 1]) if layer_norm else nn.Identity() for i in range(activated)
        )
        self.activated = activated
        self.out_dim = sizes[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < self.activated:
                x = self.norms[i](F.gelu(x))
        return x


def repeat_members(x: torch.Tensor, copies: int) -> torch.Tensor:
    """[N, B, D] → [N * copies, B, D], each agent's rows repeated for its ensemble copies (agent-major)."""
    return x.repeat_interleave(copies, dim=0) if copies > 1 else x


def length_normalize(x: torch.Tensor) -> torch.Tensor:
    """x / ||x|| * sqrt(dim) (HIQL's goal representation)."""
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-6) * math.sqrt(x.shape[-1])


class GaussianActor(nn.Module):
    """OGBench's GCActor: MLP(activate_final) → mean; constant std 1 (``const_std``), no tanh. Actions beyond an
    agent's own dimensions (``action_mask`` false) are ignored in the log-likelihood."""

    def __init__(self, members: int, fan_in: int, hidden: tuple[int, ...], action_dim: int) -> None:
        super().__init__()
        self.trunk = StackedMLP(members, fan_in, hidden, None)
        self.mean = StackedLinear(members, hidden[-1], action_dim, init_scale=1e-2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mean(self.trunk(x))

    @staticmethod
    def log_prob(mean: torch.Tensor, action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Diagonal Gaussian with std 1: [M, B]."""
        per_dim = -0.5 * (action - mean) ** 2 - 0.5 * math.log(2 * math.pi)
        return (per_dim * mask).sum(-1)
