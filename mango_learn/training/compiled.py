"""The whole training step as one compiled graph (``train.compile``).

Eager PyTorch pays Python and dispatch costs on each of the few hundred small kernels of a step; XLA (OGBench's JAX
agents) compiles the update once. ``CompiledStep`` does the same with ``torch.compile(fullgraph=True)`` of a
functional step: from the sampler's uniforms to the gathered batch (``Sampler.batch_from``), every loss of the
agent's ``loss_plan`` with its gradient (``torch.func.grad`` of ``functional_call``), gradient clipping
(``Agent.clip_gradients``), Adam on the group's parameters and the target updates (``Agent.after_step``). Only the
uniforms are drawn outside the graph, from the sampler's generator, so a compiled run draws the same batches as an
eager one and its checkpoint (the generator's state) resumes exactly.

Adam's state lives in the trainer's ``torch.optim.Adam`` objects (``exp_avg``, ``exp_avg_sq``, ``step`` per
parameter), stepped in place with PyTorch's own foreach formula; checkpoints are the same as an eager run's, and a
run may be resumed with or without compilation. The bias corrections are computed as eager Adam computes them, in
Python floats, outside the graph (``adam_scalars``); the fused kernels still round differently from eager's, so the
two agree to rounding, not bit for bit.

On CPU, inductor generates C++/OpenMP kernels; on CUDA, ``mode="reduce-overhead"`` replays the step as a CUDA graph.
Compiling takes tens of seconds, paid once per process and cached across runs by inductor's FX graph cache.
"""

from __future__ import annotations

import contextlib
import math
import time
import types
from dataclasses import dataclass
from typing import Any

import torch
from torch.func import functional_call, grad

from mango_data.errors import MangoError
from mango_learn.agents.base import Agent, Metrics, group_metrics
from mango_learn.agents.sac import ActionNoise
from mango_learn.batch import Drawn
from mango_learn.sampler import Sampler
from mango_learn.settings import COMPILE_MAX_WIDTH, COMPILE_MIN_STEPS


@dataclass
class AdamGroup:
    """One optimizer group's parameters and their Adam state, as lists in the group's parameter order."""

    names: list[str]  # the parameters' names in the agent's state_dict
    params: list[torch.Tensor]
    exp_avg: list[torch.Tensor]
    exp_avg_sq: list[torch.Tensor]
    steps: list[torch.Tensor]  # every parameter's step count (all equal; the first drives the bias corrections)
    lr: float
    beta1: float
    beta2: float
    eps: float


def adam_group(agent: Agent, group: str, optimizer: torch.optim.Optimizer) -> AdamGroup:
    """The state of ``optimizer`` (a plain Adam over ``agent.optimizer_groups()[group]``)."""
    return adam_state(agent, agent.optimizer_groups()[group], optimizer, f"optimizer group {group!r}")


def adam_state(module: torch.nn.Module, params: list[torch.Tensor], optimizer: torch.optim.Optimizer,
               what: str) -> AdamGroup:  # fmt: skip
    """The state of ``optimizer``, a plain Adam over ``params`` (parameters of ``module``), created as
    ``torch.optim.Adam`` creates it when it has none yet."""
    [settings] = optimizer.param_groups
    if not isinstance(optimizer, torch.optim.Adam) or settings["params"] != params:
        raise MangoError(f"compile: {what} is not a plain Adam over the parameters it trains")
    unsupported = {k: settings[k] for k in ("weight_decay", "amsgrad", "maximize", "capturable") if settings[k]}
    if unsupported or isinstance(settings["lr"], torch.Tensor):
        raise MangoError(f"compile: {what} uses Adam settings the compiled step does not "
                         f"implement ({unsupported or 'a tensor learning rate'})")  # fmt: skip
    for p in params:
        state = optimizer.state[p]
        if not state:
            state["step"] = torch.tensor(0.0, dtype=torch.float32)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    names = {id(p): name for name, p in module.named_parameters()}
    state = [optimizer.state[p] for p in params]
    beta1, beta2 = settings["betas"]
    return AdamGroup([names[id(p)] for p in params], list(params), [s["exp_avg"] for s in state],
                     [s["exp_avg_sq"] for s in state], [s["step"] for s in state], float(settings["lr"]),
                     float(beta1), float(beta2), float(settings["eps"]))  # fmt: skip


def adam_scalars(group: AdamGroup) -> torch.Tensor:
    """[−lr / (1 − β₁ᵗ), √(1 − β₂ᵗ)] for the group's coming step t, computed as ``torch.optim.Adam`` computes
    them (Python floats) and handed to the graph as a float32 tensor on the parameters' device. Outside the graph
    because inductor inlines a scalar into every vector loop of the update that uses it: computed inside, each
    16-element iteration of every parameter's update paid two ``pow`` in float64 (about 1 ms of a 5 ms SAC step)."""
    t = float(group.steps[0]) + 1.0
    values = [-group.lr / (1.0 - group.beta1**t), math.sqrt(1.0 - group.beta2**t)]
    return torch.tensor(values, dtype=torch.float32, device=group.params[0].device)


@torch.no_grad()
def adam_step(group: AdamGroup, grads: list[torch.Tensor], scalars: torch.Tensor) -> None:
    """``torch.optim.Adam``'s foreach update (no weight decay, no amsgrad), in place; ``scalars`` from
    ``adam_scalars``."""
    torch._foreach_add_(group.steps, 1.0)
    torch._foreach_lerp_(group.exp_avg, grads, 1.0 - group.beta1)
    torch._foreach_mul_(group.exp_avg_sq, group.beta2)
    torch._foreach_addcmul_(group.exp_avg_sq, grads, grads, 1.0 - group.beta2)
    denom = torch._foreach_sqrt(group.exp_avg_sq)
    torch._foreach_div_(denom, scalars[1])
    torch._foreach_add_(denom, group.eps)
    update = torch._foreach_div(group.exp_avg, denom)
    torch._foreach_mul_(update, scalars[0])
    torch._foreach_add_(group.params, update)


AVX2_COMPILE_MAX_WORK = 250_000_000  # batch rows × trainable parameters up to which compiling gains on an AVX2 CPU


def compile_gains(device_type: str = "cpu", work: int = 0) -> bool:
    """Whether a compiled step of networks narrower than ``COMPILE_MAX_WIDTH`` is measured faster than eager on this
    machine, for a step of ``work`` = batch rows × trainable parameters (proportional to its matmul FLOPs): on CUDA,
    and on a CPU whose torch kernels use AVX-512 (the Xeon with AMX: 5–48 % faster at 2×256 for every algorithm). On
    an AVX2-only CPU up to the largest step measured to gain, with ``CPU_INDUCTOR_OPTIONS``: on a 2-core AMD EPYC at
    one thread, (256, 2×256), compiled against eager in one process: GCMBC 1x8 (21 M) 3.0 against 4.4 ms, IGCIVL 1x8
    (63 M) 16.2 / 19.7, IHIQL 1x8 (103 M) 31.4 / 39.8, IHIQL 2x4 (205 M) 61.4 / 72.9, ICRL 1x8 (233 M) 44.3 / 51.4
    (docs/performance.md). Larger steps are bound by their matmuls, where compiling gains nothing (IHIQL 1x8 at
    (1024, 3×512): 627 against 606 ms)."""
    if device_type != "cpu":
        return True
    if torch.backends.cpu.get_cpu_capability().startswith("AVX512"):
        return True
    return 0 < work <= AVX2_COMPILE_MAX_WORK


def resolve_compile(setting: str, steps: int, widest: int = 0, device_type: str = "cpu", work: int = 0) -> str:
    """``train.compile`` as a run records it: "true" or "false". "auto" is true when the run has at least
    ``COMPILE_MIN_STEPS`` steps, its widest hidden layer (``widest``) is at most ``COMPILE_MAX_WIDTH`` and compiling
    gains on this machine for a step of ``work`` (``compile_gains``): at OGBench's 3×512 the compiled step is within
    ±11 % of eager on the Xeon and slower on an AVX2-only CPU (docs/performance.md)."""
    if setting == "auto":
        gains = steps >= COMPILE_MIN_STEPS and widest <= COMPILE_MAX_WIDTH and compile_gains(device_type, work)
        return "true" if gains else "false"
    return setting


def _own_code(method: Any) -> Any:
    """``method`` bound to a copy of its function with a code object of its own. Dynamo keeps compiled graphs, and
    its limit of 8 recompilations, per code object: every CompiledStep (one per run; a benchmark or a sweep holds
    many in one process) gets its own, instead of all of them sharing ``CompiledStep._step``'s."""
    function = method.__func__
    code = function.__code__.replace(co_name=f"{function.__name__}_{id(method.__self__):x}")
    copy = types.FunctionType(code, function.__globals__, code.co_name, function.__defaults__, function.__closure__)
    return types.MethodType(copy, method.__self__)


# Inductor's CPU code generation, set for these steps. By default inductor inlines an elementwise result into every
# kernel that reads it when that is cheap by its count (fewer than 50 ops, at most 4 reads): each LayerNorm then
# recomputed the GELU before it in each of its three passes (mean, variance, normalization), and the next layer's
# kernels recomputed both again. erf and tanh are the costly ops on an AVX2 CPU, so an IHIQL 1x8 step (256, 2×256, one
# thread, AMD EPYC) spent 19.2 ms in generated kernels; with a result kept in memory once it is read twice or costs
# more than 4 ops, 10.7 ms, and the step 43.1 → 28.7 ms (docs/performance.md, "Inductor's recomputation").
CPU_INDUCTOR_OPTIONS = {"realize_reads_threshold": 1, "realize_cpu_acc_reads_threshold": 1,
                        "realize_cpu_opcount_threshold": 4}  # fmt: skip


def compile_function(function: Any, device_type: str, backend: str = "inductor", cuda_graphs: bool = False) -> Any:
    """``torch.compile`` of a whole step, one graph of fixed shapes: on a CPU with ``CPU_INDUCTOR_OPTIONS``; on
    CUDA with inductor's defaults, replayed as a CUDA graph (``reduce-overhead``) when ``cuda_graphs``."""
    if backend != "inductor" or (device_type == "cuda" and not cuda_graphs):
        return torch.compile(function, fullgraph=True, dynamic=False, backend=backend)
    if device_type == "cuda":
        return torch.compile(function, fullgraph=True, dynamic=False, mode="reduce-overhead")
    return torch.compile(function, fullgraph=True, dynamic=False, options=dict(CPU_INDUCTOR_OPTIONS))


class CompiledStep:
    """``step()``: one gradient step of ``agent`` on a fresh batch, compiled on its first call. Returns the summed
    loss and the metrics, as ``train.gradient_step`` does."""

    def __init__(self, agent: Agent, optimizers: dict[str, torch.optim.Optimizer], sampler: Sampler,
                 batch_size: int, precision: str = "fp32", backend: str = "inductor") -> None:  # fmt: skip
        kind = type(agent)
        self.agent, self.sampler, self.batch_size = agent, sampler, batch_size
        self.hierarchical, self.global_views = kind.hierarchical, kind.global_views
        self.plan = agent.loss_plan()
        self.groups = {group: adam_group(agent, group, optimizers[group]) for group, _ in self.plan}
        self.device_type = sampler.device.type
        self.bf16 = precision == "bf16"
        # backend "aot_eager" traces the same graph (forward and backward) but runs it with eager kernels: the
        # tests check every algorithm's graph that way in seconds, and inductor's code for a few.
        self._compiled = compile_function(_own_code(self._step), self.device_type, backend, cuda_graphs=True)
        self.compile_seconds: float | None = None  # the first call's time (tracing, compiling or cache loading)

    def _autocast(self) -> Any:
        if self.bf16:
            return torch.autocast(device_type=self.device_type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _step(self, uniforms: torch.Tensor, noise: list[torch.Tensor],
              scalars: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
        agent = self.agent
        batch = self.sampler.batch_from(uniforms, self.hierarchical, self.global_views)
        if noise:
            batch.generator = Drawn(noise)
        total = torch.zeros((), device=uniforms.device)
        metrics: Metrics = {}
        for group, loss_name in self.plan:
            adam = self.groups[group]

            def loss_of(params: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor],
                        loss_name: str = loss_name) -> tuple[torch.Tensor, Any]:  # fmt: skip
                with self._autocast():
                    loss, info = functional_call(agent, {**params, **buffers}, (loss_name, batch), strict=False)
                return loss, (loss.detach(), {k: v.detach() for k, v in info.items()})

            # The buffers go in as an argument (not differentiated): BatchNorm updates its running statistics in
            # place, which torch.func.grad allows on its inputs, not on tensors it captures.
            params = dict(zip(adam.names, adam.params, strict=True))
            grads, (loss, info) = grad(loss_of, has_aux=True)(params, dict(agent.named_buffers()))
            gradients = [grads[name] for name in adam.names]
            agent.clip_gradients(group, gradients)
            adam_step(adam, gradients, scalars[group])
            total = total + loss
            metrics.update(group_metrics(self.plan, group, info))
        agent.after_step()
        return total, metrics

    def __call__(self) -> tuple[torch.Tensor, Metrics]:
        uniforms = self.sampler.uniforms(self.batch_size)
        noise = self.agent.draw_noise(self.batch_size, self.sampler.generator)  # after the batch's, as eager draws
        scalars = {group: adam_scalars(adam) for group, adam in self.groups.items()}
        return _timed_call(self, uniforms, noise, scalars)


class CompiledSACUpdate:
    """``update()``: one SAC update of the expert (``mango_learn.expert``) on a fresh replay batch, compiled on its
    first call; returns the summed loss and the metrics, as the eager update's ``total_loss``.

    The batch's indices and the two actions' noise are drawn outside the graph, from the run's generator and in the
    eager update's order (``Replay.indices``, as ``Replay.sample`` draws them, then ``SAC.draw_noise``), so a
    compiled run draws the same numbers as an eager one; the graph gathers the batch from the replay tensors
    (``Replay.gather``; fixed-size, filled in place), differentiates ``total_loss`` with ``torch.func.grad``, steps
    Adam on the optimizer's own state and moves the target critics."""

    def __init__(self, sac: torch.nn.Module, optimizer: torch.optim.Optimizer, replay: Any, batch_size: int,
                 generator: torch.Generator, backend: str = "inductor") -> None:  # fmt: skip
        self.sac, self.replay, self.batch_size, self.generator = sac, replay, batch_size, generator
        self.adam = adam_state(sac, sac.trainable_parameters(), optimizer, "the expert's optimizer")
        device_type = next(sac.parameters()).device.type
        self._compiled = compile_function(_own_code(self._update), device_type, backend)
        self.compile_seconds: float | None = None

    def _update(self, stored: tuple[torch.Tensor, ...], index: torch.Tensor, noise_next: torch.Tensor,
                noise: torch.Tensor, scalars: torch.Tensor) -> tuple[torch.Tensor, Metrics]:  # fmt: skip
        sac, adam = self.sac, self.adam
        batch = self.replay.gather(stored, index)
        draws = ActionNoise(noise_next, noise)

        def loss_of(params: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Any]:
            loss, info = functional_call(sac, params, (batch, draws), strict=False)
            return loss, (loss.detach(), {k: v.detach() for k, v in info.items()})

        grads, (loss, info) = grad(loss_of, has_aux=True)(dict(zip(adam.names, adam.params, strict=True)))
        adam_step(adam, [grads[name] for name in adam.names], scalars)
        sac.after_step()
        return loss, info

    def __call__(self) -> tuple[torch.Tensor, Metrics]:
        stored = self.replay.tensors()
        index = self.replay.indices(self.batch_size, self.generator)
        noise = self.sac.draw_noise(self.batch_size, self.generator, stored[0])
        return _timed_call(self, stored, index, noise.next_action, noise.action, adam_scalars(self.adam))


def _timed_call(step: CompiledStep | CompiledSACUpdate, *args: Any) -> tuple[torch.Tensor, Metrics]:
    """``step._compiled(*args)``, its first call's time (tracing, compiling or cache loading) kept in
    ``step.compile_seconds``. Under no_grad: the outputs need no backward of their own (torch.func.grad inside
    still differentiates the losses), so AOTAutograd compiles a forward-only graph and saves no activations."""
    with torch.no_grad():
        if step.compile_seconds is not None:
            return step._compiled(*args)
        start = time.perf_counter()
        out = step._compiled(*args)
    step.compile_seconds = time.perf_counter() - start
    return out
