"""The ant expert at run time: an ``expert.pt`` file's actor weights and its deterministic action, without the learner.

``mango-learn expert train`` (``mango_learn.expert``) writes ``expert.pt``: the state dict of SAC's squashed Gaussian
actor (``mango_learn.agents.sac.SquashedGaussianActor``) with ``hidden``, ``obs_dim``, ``action_dim`` and its
provenance. The actor is an MLP of GELU layers (no LayerNorm, every hidden layer activated) followed by a linear mean
head; its temperature-0 action is ``tanh(mean)``. Each layer holds one member's weights stacked on a first axis of
size 1 ([1, in, out] weights, [1, 1, out] biases: ``mango_learn.nets.StackedLinear``), and is applied here with the
same ``torch.baddbmm`` in fp32, so the actions are the learner's own, bit for bit.

Mango ships one expert (``experts/ant-xy.pt`` beside this module, package data of ``mango_data``): ``collect`` loads it
unless it is given another file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mango_data import numbers
from mango_data.errors import MangoError

WIDTH_MAX = 1 << 16  # as mango_learn.ranges: a layer wider than this is a typo


def shipped_expert_path() -> Path:
    """The directional ant expert Mango ships (SAC on online-ant-xy-v0, 400k steps)."""
    return Path(__file__).parent / "experts" / "ant-xy.pt"


def read_expert_file(path: Path) -> tuple[dict, tuple[int, ...], int, int]:
    """An expert file's fields, checked: (the whole state, hidden widths, obs_dim, action_dim); one MangoError line
    for a missing, damaged or foreign file. Loaded with ``torch.load(weights_only=True)``."""
    import torch

    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise MangoError(f"{path}: no such expert file") from None
    except Exception as e:  # a damaged or foreign file: torch raises many kinds
        raise MangoError(f"{path}: not a Mango expert file ({type(e).__name__}: {str(e).splitlines()[0]})"
                         ) from None  # fmt: skip
    if not isinstance(state, dict) or "actor" not in state:
        raise MangoError(f"{path}: not a Mango expert file (no actor weights)")
    hidden = _widths(state.get("hidden"), f"{path}: hidden")
    obs_dim = numbers.integer(state.get("obs_dim"), f"{path}: obs_dim", 1, 1 << 16)
    action_dim = numbers.integer(state.get("action_dim"), f"{path}: action_dim", 1, 1 << 16)
    return state, hidden, obs_dim, action_dim


class ExpertActor:
    """``actor(obs)`` maps a batch [B, obs_dim] (for the ant: [state without xy (27), unit direction (2)]) to
    tanh(mean) [B, action_dim] as float64 — the policy ``collect`` drives the ant with. ``info``: the file's other
    fields (env, step, seed, eval_speed, …). Picklable, so it can be handed to worker processes."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        state, hidden, obs_dim, action_dim = read_expert_file(path)
        self.info = {k: v for k, v in state.items() if k != "actor"}
        self.obs_dim, self.action_dim = obs_dim, action_dim
        weights = _fit(state["actor"], _shapes(obs_dim, hidden, action_dim), path)
        self.layers = [(weights[f"trunk.layers.{i}.weight"], weights[f"trunk.layers.{i}.bias"])
                       for i in range(len(hidden))]  # fmt: skip
        self.mean = (weights["mean.weight"], weights["mean.bias"])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)  # [1, B, obs_dim]: one stacked member
            for weight, bias in self.layers:
                x = F.gelu(torch.baddbmm(bias, x, weight))
            weight, bias = self.mean
            return torch.tanh(torch.baddbmm(bias, x, weight)[0]).numpy().astype(np.float64)


def _widths(value: object, what: str) -> tuple[int, ...]:
    if not (isinstance(value, list | tuple) and value):
        raise MangoError(f"{what}: expected a non-empty list of integers, got {value!r}")
    return tuple(numbers.integer(x, what, 1, WIDTH_MAX) for x in value)


def _shapes(obs_dim: int, hidden: tuple[int, ...], action_dim: int) -> dict[str, tuple[int, ...]]:
    """The actor's state dict: trunk layers, then the mean and log-std heads (the log std is not used to act)."""
    shapes: dict[str, tuple[int, ...]] = {}
    sizes = [obs_dim, *hidden]
    for i in range(len(hidden)):
        shapes[f"trunk.layers.{i}.weight"] = (1, sizes[i], sizes[i + 1])
        shapes[f"trunk.layers.{i}.bias"] = (1, 1, sizes[i + 1])
    for head in ("mean", "log_std"):
        shapes[f"{head}.weight"] = (1, hidden[-1], action_dim)
        shapes[f"{head}.bias"] = (1, 1, action_dim)
    return shapes


def _fit(actor: Any, shapes: dict[str, tuple[int, ...]], path: Path) -> dict[str, Any]:
    """The actor's tensors as fresh contiguous fp32 copies, each name and shape checked (a one-line MangoError)."""
    import torch

    if not isinstance(actor, dict):
        raise MangoError(f"{path}: actor weights do not fit (not a state dict: {type(actor).__name__})")
    missing = [k for k in shapes if k not in actor]
    unexpected = [k for k in actor if k not in shapes]
    if missing or unexpected:
        which = f"missing {missing[0]!r}" if missing else f"unexpected {unexpected[0]!r}"
        raise MangoError(f"{path}: actor weights do not fit ({which})")
    out = {}
    for name, shape in shapes.items():
        value = actor[name]
        if not isinstance(value, torch.Tensor):
            raise MangoError(f"{path}: actor weights do not fit ({name} is a {type(value).__name__}, not a tensor)")
        if tuple(value.shape) != shape:
            raise MangoError(f"{path}: actor weights do not fit ({name} has shape {tuple(value.shape)}, expected "
                             f"{shape})")  # fmt: skip
        out[name] = torch.empty(shape, dtype=torch.float32).copy_(value)
    return out
