"""What every algorithm shares: the agent dimensions, target-network updates and the acting interface."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import replace
from typing import Any, ClassVar

import torch
from torch import nn
from torch.func import functional_call

from mango_data.errors import MangoError
from mango_learn.batch import AgentDims, Batch, BatchImages
from mango_learn.nets import GaussianActor, ImageEncoder

Metrics = dict[str, torch.Tensor]  # scalar tensors, detached by the trainer only when it logs
Update = tuple[str, torch.Tensor, Metrics]  # (optimizer group, loss, metrics): one optimizer step


class Agent(nn.Module):
    """One algorithm for all N agents at once. Subclasses define ``Config``, one ``*_loss(batch)`` per network they
    train (each returning ``(loss, metrics)``), ``total_loss`` and ``act``.

    One gradient step is the agent's ``loss_plan``: (optimizer group, loss method) pairs, each loss minimized by its
    group's own Adam (after ``clip_gradients`` may clip its gradients) before the next one is computed, so a later
    loss sees the parameters an earlier one just changed (OMAR's actor sees the critic it just updated). By default
    that is one group, ``all``, minimizing ``total_loss``. The plan is data (method names), so the eager trainer
    (``updates``) and the compiled one (``mango_learn.training.compiled``, which reaches a loss through ``forward``)
    run the same losses in the same order."""

    Config: ClassVar[type]
    # Read from the Config (``Config.sampler``, ``Config.train``) by ``__init_subclass__``: the algorithm's goal
    # sampling and training settings, where its whole configuration lives.
    sampler_defaults: ClassVar[dict[str, Any]] = {}
    train_defaults: ClassVar[dict[str, Any]] = {}
    hierarchical: ClassVar[bool] = False  # needs HIQL's subgoals and high-level targets in its batches
    global_views: ClassVar[bool] = False  # needs the global state of every row in its batches (centralized critics)
    takes_images: ClassVar[bool] = True  # can learn from camera images (through the shared per-agent encoder)
    # The agents' own views whose images its losses read (Batch field names); the others are not encoded (a view
    # left out here is not read at all: tests/test_manipulation.py). Every view by default; the global cameras'
    # views (centralized critics) are all encoded.
    image_views: ClassVar[tuple[str, ...]] = ("obs", "next_obs", "value_goal", "actor_goal", "low_goal", "high_target")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.sampler_defaults = dict(getattr(cls.Config, "sampler", {}))
        cls.train_defaults = dict(getattr(cls.Config, "train", {}))

    def __init__(self, config: Any, dims: AgentDims) -> None:
        super().__init__()
        self.config = config
        self.dims = dims
        self.register_buffer("action_mask", dims.action_mask.clone())
        self.encoder: ImageEncoder | None = None
        self.global_encoder: ImageEncoder | None = None
        if dims.image_size:
            if not self.takes_images:
                raise MangoError(f"{type(self).__name__.lower()} does not learn from images; train it on a dataset "
                                 "without them or with --set images=false")  # fmt: skip
            self.encoder = ImageEncoder(dims.n_agents, dims.image_size, dims.image_features)
        if dims.global_cameras:
            assert self.global_views and dims.image_size  # the sampler loads global cameras for critics only
            # The centralized critic's own encoder, one member per global camera (the paper's global visual goal).
            self.global_encoder = ImageEncoder(dims.global_cameras, dims.image_size, dims.image_features)

    def encode(self, batch: Batch) -> Batch:
        """With camera images: every observation and goal of the batch with its image's features appended (one
        encoder per agent, shared by the agent's networks and trained by all of its losses), and, for a centralized
        critic, every global view with the global cameras' features appended (their own encoder, trained by the
        losses that reach the global views). Without: the batch."""
        out = {}
        if self.encoder is not None and batch.images is not None:
            for name, features in _encoded(self.encoder, batch.images, _AGENT_VIEWS, self.image_views):
                out[name] = cat(getattr(batch, name), features)  # [N, B, F] beside [N, B, Do]
        if self.global_encoder is not None and batch.global_images is not None:
            for name, features in _encoded(self.global_encoder, batch.global_images, _GLOBAL_VIEWS, _AGENT_VIEWS):
                g, b, f = features.shape
                out[name] = cat(getattr(batch, name), features.transpose(0, 1).reshape(b, g * f))  # beside [B, D]
        return replace(batch, **out) if out else batch

    def act_on(self, obs: torch.Tensor, goal: torch.Tensor, obs_image: torch.Tensor | None = None,
               goal_image: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """``act`` from raw local observations and goals [N, B, Do] and, for image agents, their camera images
        uint8 [N, B, S, S, 3]."""
        if self.encoder is not None:
            if obs_image is None or goal_image is None:
                raise MangoError("this policy sees camera images: give obs_image and goal_image")
            features = self.encoder(torch.cat([obs_image, goal_image], dim=1)).split(obs.shape[1], dim=1)
            obs, goal = cat(obs, features[0]), cat(goal, features[1])
        return self.act(obs, goal)

    def total_loss(self, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        raise NotImplementedError

    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Deterministic local actions [N, B, Da] from local observations and goals [N, B, Do], clipped to [-1, 1]."""
        raise NotImplementedError

    def loss_plan(self) -> list[tuple[str, str]]:
        """(optimizer group, name of the loss method it minimizes), in the order they step (see the class
        docstring). A group's metrics are logged under ``<group>/`` when the plan has more than one group."""
        return [("all", "total_loss")]

    def forward(self, loss: str, batch: Batch) -> tuple[torch.Tensor, Metrics]:
        """The loss method named ``loss`` on the encoded ``batch`` (how the compiled step reaches a loss through
        ``torch.func.functional_call``, so that the encoder's parameters are the ones it differentiates)."""
        return getattr(self, loss)(self.encode(batch))

    def updates(self, batch: Batch) -> Iterator[Update]:
        """The optimizer steps of one gradient step, in order, each loss computed when its turn comes."""
        plan = self.loss_plan()
        for group, loss_name in plan:
            loss, info = getattr(self, loss_name)(batch)
            yield group, loss, group_metrics(plan, group, info)

    def draw_noise(self, batch_size: int, generator: torch.Generator) -> list[torch.Tensor]:
        """Every random number one step's losses draw from the batch's generator, drawn from ``generator`` in the
        order they use them (none by default). The compiled step draws them so, outside its graph, and gives the
        losses a ``Drawn`` of them as the batch's generator: the same numbers as an eager step."""
        return []

    def optimizer_groups(self) -> dict[str, list[nn.Parameter]]:
        """The parameters each optimizer group steps (one Adam per group)."""
        return {"all": self.trainable_parameters()}

    def clip_gradients(self, group: str, grads: list[torch.Tensor]) -> None:
        """Clip, in place, the gradients of ``group``'s parameters (in ``optimizer_groups`` order), between its
        backward pass and its optimizer step. Tensor operations only: the compiled step traces it."""

    def after_step(self) -> None:
        """Called after every gradient step (target-network updates)."""

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not name.startswith("target_")]


# The batch fields each BatchImages field is the image of: the agents' own views, or the global views.
_AGENT_VIEWS = ("obs", "next_obs", "value_goal", "actor_goal", "low_goal", "high_target")
_GLOBAL_VIEWS = ("state", "next_state", "value_goal_state", "actor_goal_state", "low_goal_state", "high_target_state")


def _encoded(encoder: ImageEncoder, images: BatchImages, views: tuple[str, ...],
             wanted: tuple[str, ...]) -> list[tuple[str, torch.Tensor]]:  # fmt: skip
    """(batch field, [M, B, F] features) for every image ``images`` has of a view in ``wanted`` (``BatchImages``
    field names), through one encoder pass over them all."""
    present = [(view, getattr(images, field)) for view, field in zip(views, _AGENT_VIEWS, strict=True)
               if field in wanted and getattr(images, field) is not None]  # fmt: skip
    features = encoder(torch.cat([x for _, x in present], dim=1)).split(present[0][1].shape[1], dim=1)
    return [(view, f) for (view, _), f in zip(present, features, strict=True)]


def group_metrics(plan: list[tuple[str, str]], group: str, info: Metrics) -> Metrics:
    """A loss's metrics as the trainer logs them: under ``<group>/`` when the plan has more than one group."""
    return {f"{group}/{k}": v for k, v in info.items()} if len(plan) > 1 else info


def summed(updates: Iterator[Update]) -> tuple[torch.Tensor, Metrics]:
    """All of a staged agent's losses on its current parameters (no optimizer step in between), summed."""
    items = list(updates)
    return torch.stack([loss for _, loss, _ in items]).sum(), {k: v for *_, info in items for k, v in info.items()}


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


@torch.no_grad()
def clip_grad_norm(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` (same formula: the global 2-norm, scaled by min(1, max / (norm + 1e-6)))
    on gradient tensors, in place. Returns the norm before clipping."""
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, (max_norm / (norm + 1e-6)).clamp(max=1.0))
    return norm


@torch.no_grad()
def clip_grad_norm_per_agent(grads: list[torch.Tensor], n_agents: int, max_norm: float) -> torch.Tensor:
    """``clip_grad_norm`` for each agent separately, as if every agent had its own networks and optimizer (OMAR's
    independent agents). Stacked parameters hold agent k's weights in the k-th slice of the first axis (agent-major,
    also for ensemble copies). Returns the agents' norms before clipping, [N]."""
    if not grads:
        return torch.zeros(n_agents)
    norms = torch.stack([g.reshape(n_agents, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:  # in place, whatever a gradient's strides (a narrow layer's is transposed in a compiled step)
        if g.is_contiguous():
            g.view(n_agents, -1).mul_(scale[:, None])
        else:
            g.copy_((g.reshape(n_agents, -1) * scale[:, None]).view(g.shape))
    return norms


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


def awr_actor_loss(
    mean: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, adv: torch.Tensor, alpha: float
) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
    """Advantage-weighted regression of a constant-std Gaussian actor: −E[min(exp(α A), 100) · log π(target)], with
    ``mean`` the actor's output [N, B, D], ``adv`` the (gradient-free) advantage, averaged over agents and rows."""
    log_prob = GaussianActor.log_prob(mean, target, mask)
    loss = -(awr_weight(adv, alpha) * log_prob).mean()
    return loss, {"actor_loss": loss, "adv": adv.mean(), "bc_log_prob": log_prob.mean()}


def combine(**parts: tuple[torch.Tensor, Metrics]) -> tuple[torch.Tensor, Metrics]:
    """Several named losses as one: their sum, and each one's metrics under ``<name>/``."""
    losses = [loss for loss, _ in parts.values()]
    total = losses[0]
    for loss in losses[1:]:
        total = total + loss
    return total, {f"{name}/{k}": v for name, (_, info) in parts.items() for k, v in info.items()}


def cat(*xs: torch.Tensor) -> torch.Tensor:
    return torch.cat(xs, dim=-1)
