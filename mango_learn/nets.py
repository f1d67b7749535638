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


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether bf16 matmuls run natively on ``device``: a CUDA GPU that supports bf16, or a CPU with AMX or
    AVX512-BF16. Elsewhere (an AVX2-only CPU) oneDNN emulates them, and bf16 autocast makes training slower than
    fp32, not faster (an IHIQL image step here: 5.4 s against 0.40 s)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(check() for check in checks if check is not None)


def variance_scaling_(weight: torch.Tensor, scale: float = 1.0) -> None:
    """JAX's variance_scaling(scale, 'fan_avg', 'uniform') for weights shaped [members, fan_in, fan_out]."""
    fan_in, fan_out = weight.shape[-2], weight.shape[-1]
    limit = math.sqrt(3.0 * scale / ((fan_in + fan_out) / 2.0))
    with torch.no_grad():
        weight.uniform_(-limit, limit)


NARROW_OUT = 16  # output widths below this are computed transposed on a CPU (StackedLinear)


class StackedLinear(nn.Module):
    """Every member's ``x @ W + b`` as one batched matmul. A layer narrower than ``NARROW_OUT`` outputs (a value
    head of 1, a goal representation of 10, an ant's 8 actions) is computed transposed on a CPU, as
    ``(Wᵀ xᵀ + bᵀ)ᵀ``: the same products, but MKL's fp32 gemm with fewer than 16 output columns takes a slow path
    there (on an AVX2 AMD EPYC, one thread, forward and backward: [2, 256, 256] → 1, 641 → 326 µs; [1, 1024, 512]
    → 10, 3.0 → 0.9 ms; ``python -m benchmarks.narrow_matmul``), while a narrow *row* count is fast."""

    def __init__(self, members: int, fan_in: int, fan_out: int, init_scale: float = 1.0,
                 narrow_as_rows: bool = True) -> None:  # fmt: skip
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, fan_in, fan_out))
        self.bias = nn.Parameter(torch.zeros(members, 1, fan_out))
        # With the outputs as rows on a CPU: narrower than NARROW_OUT, except one member's single output (a
        # matrix-vector product, as fast either way: 114 µs forward and backward as columns, 139 as rows), and
        # unless narrow_as_rows is False (a layer another module must match bit for bit).
        self.transposed = narrow_as_rows and fan_out < NARROW_OUT and (members, fan_out) != (1, 1)
        variance_scaling_(self.weight, init_scale)

    def forward(self, x: torch.Tensor, affine: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``x @ W + b``, or with ``affine`` = (scale, shift), each [M, 1, in], ``(x·scale + shift) @ W + b``
        computed as ``x @ (scaleᵀ·W) + (shift @ W + b)``: a LayerNorm's affine applied to the weights, [M, in, out],
        instead of to every row of ``x`` (``StackedMLP``)."""
        weight, bias = self.weight, self.bias
        if affine is not None:
            scale, shift = affine
            bias, weight = torch.baddbmm(bias, shift, weight), scale.mT * weight
        if self.transposed and x.device.type == "cpu":
            return torch.baddbmm(bias.mT, weight.mT, x.mT).mT.contiguous()  # a few columns: cheap
        return torch.baddbmm(bias, x, weight)


class StackedLayerNorm(nn.Module):
    """LayerNorm of every member's rows with the member's own scale and shift.

    One member: ``F.layer_norm`` with the scale and shift as its affine weights, one fused kernel (forward and
    backward 1.9x faster than normalizing and then ``addcmul``, on an AVX2 CPU at [1, 256, 256]). Several: the
    normalization with a weight of ones, then each member's affine (``addcmul``); ATen's kernel without a weight
    takes a slower path (forward 1.5x slower) for the same numbers. Inside a ``StackedMLP`` several members' affine
    is applied by the next layer to its weights instead, ``x @ (scaleᵀ·W) + (shift @ W + b)``: the same function,
    without the ``addcmul`` pass over every row and its backward (a value MLP of 2 or 4 members, forward and
    backward, on an AVX2 AMD EPYC: 0.80–0.88× the time at one thread, 0.82–0.94× at two, at (256, 2×256) and
    (1024, 3×512); ``python -m benchmarks.layer_norm_affine``; with one member ATen's fused affine is as fast, so
    it stays)."""

    def __init__(self, members: int, dim: int) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(members, 1, dim))
        self.shift = nn.Parameter(torch.zeros(members, 1, dim))
        self.register_buffer("ones", torch.ones(dim), persistent=False)
        # Several members' affine is left to the next layer inside a StackedMLP (``normalize`` here, the affine on
        # that layer's weights): one pass over the rows fewer, forward and backward.
        self.defers_affine = members > 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dim = x.shape[-1:]
        if self.scale.shape[0] == 1:
            return F.layer_norm(x, dim, self.scale.view(dim), self.shift.view(dim), eps=1e-6)
        return torch.addcmul(self.shift, self.normalize(x), self.scale)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """The normalization without the affine."""
        ones = self.ones if self.ones.dtype == x.dtype else None  # under bf16 autocast layer_norm runs in fp32
        return F.layer_norm(x, x.shape[-1:], ones, eps=1e-6)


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
        activation: str = "gelu",
        input_batch_norm: bool = False,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation {activation!r}: expected one of {', '.join(ACTIVATIONS)}")
        self.activation = ACTIVATIONS[activation]
        self.input_norm = StackedBatchNorm(members, fan_in) if input_batch_norm else nn.Identity()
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
        x = self.input_norm(x)
        affine = None  # a hidden LayerNorm's (scale, shift), applied by the layer after it to its weights
        for i, layer in enumerate(self.layers):
            x, affine = layer(x, affine), None
            if i < self.activated:
                x, norm = self.activation(x), self.norms[i]
                if isinstance(norm, StackedLayerNorm) and norm.defers_affine and i + 1 < len(self.layers):
                    x, affine = norm.normalize(x), (norm.scale, norm.shift)
                else:
                    x = norm(x)
        return x


def tanh_gelu(x: torch.Tensor) -> torch.Tensor:
    """GELU by its tanh approximation: flax's ``nn.gelu`` default, so what OGBench's networks compute."""
    return F.gelu(x, approximate="tanh")


# "gelu" is the exact (erf) GELU, kept on purpose: OGBench's flax MLPs compute the tanh approximation ("gelu_tanh"),
# which differs by at most 4.7e-4 and is the slower of the two in ATen on both CPUs measured: 14 % (fp32) to 23 %
# (bf16) more per IHIQL step on the Xeon with AMX, and on an AVX2-only AMD EPYC its forward kernel is 3.1x (256x256)
# to 4.2x (1024x512) slower than the erf one, forward + backward 1.8-3.1x (docs/performance.md, "GELU"; written as
# x·sigmoid(·) it is still 1.5x slower; compiled by inductor either is slower than ATen's erf kernel there). So the
# default stays the erf GELU; "gelu_tanh" is OGBench's function (the golden tests use it), "gelu_erf" the exact one
# by name, as the shipped SAC ant expert was trained with it.
ACTIVATIONS = {"gelu": F.gelu, "gelu_erf": F.gelu, "gelu_tanh": tanh_gelu, "relu": F.relu}


class StackedBatchNorm(nn.Module):
    """``BatchNorm1d`` of every member's [B, D] input separately (OMAR's input normalization): batch statistics in
    training mode, the running ones in eval mode."""

    def __init__(self, members: int, dim: int) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(members * dim)
        self.members, self.dim = members, dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m, b, d = x.shape
        flat = x.transpose(0, 1).reshape(b, m * d)
        return self.norm(flat).reshape(b, m, d).transpose(0, 1)


class TanhGaussianActor(nn.Module):
    """OMIGA's actor: ReLU MLP → a mean and a state-dependent log std (clipped to [-5, 2]); actions are tanh of a
    Gaussian sample. The deterministic action is tanh of the mean (clipped to [-9, 9])."""

    LOG_STD = (-5.0, 2.0)
    MEAN = (-9.0, 9.0)
    EPS = 1e-7  # dataset actions are clipped to ±(1 − EPS) before atanh

    def __init__(self, members: int, fan_in: int, hidden: tuple[int, ...], action_dim: int) -> None:
        super().__init__()
        self.trunk = StackedMLP(members, fan_in, hidden, None, activation="relu")
        self.head = StackedLinear(members, hidden[-1], 2 * action_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log std), each [M, B, Da], clipped."""
        mean, log_std = self.head(self.trunk(x)).chunk(2, dim=-1)
        return mean.clamp(*self.MEAN), log_std.clamp(*self.LOG_STD)

    def deterministic(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(x)[0])

    def log_prob(self, x: torch.Tensor, action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """log π(action | x) [M, B] of actions in (-1, 1): the Gaussian density at atanh(action) with the tanh
        change of variables, log(1 − tanh²u) = 2 (log 2 − u − softplus(−2u)); padded dimensions are ignored."""
        mean, log_std = self(x)
        u = torch.atanh(action.clamp(-1.0 + self.EPS, 1.0 - self.EPS))
        gaussian = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return ((gaussian - jacobian) * mask).sum(-1)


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


IMAGE_FEATURES = 512  # width of an encoded camera image


class ImageEncoder(nn.Module):
    """A per-agent IMPALA-small encoder (OGBench's ``impala_small``: stacks of 16, 32, 32 channels, each a 3×3 conv,
    a 3×3 max-pool of stride 2 and one residual block; then ReLU, flatten and a 512-wide GELU layer), with every
    agent's weights stacked: each convolution's parameters are one grouped ``Conv2d``'s, agent k's the k-th group.
    uint8 [M, B, S, S, 3] → [M, B, features].

    The forward pass runs agent k's images through its own group alone, one plain convolution per agent
    (``GroupedConv2d.member``): on a CPU, oneDNN's plain 3×3 kernels make a whole forward + backward pass 2.0×
    faster than its grouped ones in fp32 and 2.7× in bf16 (``benchmarks/image_encoder.py``), for the same parameters
    and the same numbers to rounding (tested against the grouped convolution)."""

    STACKS = (16, 32, 32)

    def __init__(self, members: int, size: int, features: int = IMAGE_FEATURES) -> None:
        super().__init__()
        self.members = members
        layers: list[nn.Module] = []
        channels = 3
        side = size
        for width in self.STACKS:
            layers.append(GroupedConv2d(members, channels, width))
            layers.append(nn.MaxPool2d(3, stride=2, padding=1))
            layers.append(_Residual(members, width))
            channels, side = width, (side + 1) // 2
        self.convs = nn.Sequential(*layers)  # grouped as a whole (forward_grouped); forward walks it per agent
        self.flat = channels * side * side
        self.out = StackedLinear(members, self.flat, features)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 1, 4, 2, 3).float() / 255.0  # [M, B, 3, S, S]
        flat = torch.stack([self.member(k, x[k]) for k in range(self.members)])  # [M, B, flat]
        return F.gelu(self.out(flat))

    def member(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Agent ``k``'s float images [B, 3, S, S] → its flattened conv features [B, flat]."""
        for layer in self.convs:
            x = layer(x) if isinstance(layer, nn.MaxPool2d) else layer.member(k, x)
        return F.relu(x).flatten(1)

    def forward_grouped(self, images: torch.Tensor) -> torch.Tensor:
        """The same function with one grouped convolution per layer over every agent's channels at once: the
        reference the per-agent forward is tested and timed against."""
        m, b, s, _, c = images.shape
        x = images.permute(1, 0, 4, 2, 3).reshape(b, m * c, s, s).float() / 255.0  # [B, M·3, S, S]
        x = F.relu(self.convs(x)).reshape(b, m, self.flat).transpose(0, 1)  # [M, B, flat]
        return F.gelu(self.out(x))


class GroupedConv2d(nn.Conv2d):
    """``members`` 3×3 convolutions (padding 1) held as one grouped ``Conv2d``'s parameters (the layout checkpoints
    store), applied one member at a time."""

    def __init__(self, members: int, fan_in: int, fan_out: int) -> None:
        super().__init__(members * fan_in, members * fan_out, 3, padding=1, groups=members)
        self.fan_out = fan_out

    def member(self, k: int, x: torch.Tensor) -> torch.Tensor:
        rows = slice(k * self.fan_out, (k + 1) * self.fan_out)
        return F.conv2d(x, self.weight[rows], self.bias[rows], padding=1)


class _Residual(nn.Module):
    def __init__(self, members: int, channels: int) -> None:
        super().__init__()
        self.conv1 = GroupedConv2d(members, channels, channels)
        self.conv2 = GroupedConv2d(members, channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # every member at once (grouped)
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))

    def member(self, k: int, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2.member(k, F.relu(self.conv1.member(k, F.relu(x))))
