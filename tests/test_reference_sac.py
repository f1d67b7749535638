"""Golden reference tests: Mango's SAC (the learner of the ant expert, ``mango_learn/agents/sac.py``) is OGBench's SAC
(``impls/agents/sac.py``), number for number.

The fixtures in ``tests/reference/sac/`` are numbers that OGBench's own JAX agent produced (made by
``benchmarks/reference/sac_reference.py``, which says how it was run): parameters, two batches, every loss and metric,
the gradients of the total loss, and the parameters after one and after two ``update`` steps. SAC samples its actions,
so the fixtures also hold the standard normal noise ε of each sample (the critic target's next action, then the actor's
action); the tests replay it through ``sac.draw``, Mango's one source of that noise, in the order Mango draws (critic
loss first, as OGBench's ``total_loss``). The step is the expert trainer's (``expert.train``): one ``torch.optim.Adam``
over ``sac.trainable_parameters()``, ``total_loss``, backward, step, ``after_step``.

Every difference kept on purpose is listed in ``docs/fidelity.md`` ("Golden reference tests: SAC expert") and pinned
by a test here. Tolerances are fp32: relative 1e-5, except where a comment says why not.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mango_learn.agents import sac as sac_module
from mango_learn.agents.sac import SAC, SACConfig, SquashedGaussianActor, Transitions
from mango_learn.expert.training import ExpertConfig
from mango_learn.nets import ACTIVATIONS, StackedMLP
from tests.test_reference_ogbench import (
    PARAM_ULPS,
    RTOL,
    STEP_RTOL,
    TANH_GELU,
    assert_target_close,
    assert_tensor_close,
    check_initial_distribution,
)

FIXTURES = Path(__file__).parent / "reference" / "sac"

# Mango metric → OGBench metric (OGBench prefixes the critic's and the actor's, and logs α's with the actor's).
METRICS = {"critic_loss": "critic/critic_loss", "q_mean": "critic/q_mean", "actor_loss": "actor/actor_loss",
           "entropy": "actor/entropy", "alpha_loss": "actor/alpha_loss", "alpha": "actor/alpha"}  # fmt: skip
# OGBench metrics Mango does not log (docs/fidelity.md): diagnostics of the same quantities.
NOT_LOGGED = {"critic/q_max", "critic/q_min", "actor/std", "actor/total_loss"}


def load() -> tuple[dict[str, np.ndarray], dict]:
    with np.load(FIXTURES / "sac.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((FIXTURES / "sac.json").read_text())


def param_pairs() -> dict[str, str]:
    """Each Mango parameter name → the flax path of the same parameter (Dense kernel [in, out] ↔ weight [M, in, out],
    bias ↔ bias [M, 1, out]; the critic ensemble's leading axis of 2 ↔ the stacked members)."""
    pairs = {"log_alpha": "modules_alpha/log_value"}
    for i in range(2):
        pairs[f"actor.trunk.layers.{i}.weight"] = f"modules_actor/actor_net/Dense_{i}/kernel"
        pairs[f"actor.trunk.layers.{i}.bias"] = f"modules_actor/actor_net/Dense_{i}/bias"
    for head, net in (("mean", "mean_net"), ("log_std", "log_std_net")):
        pairs[f"actor.{head}.weight"] = f"modules_actor/{net}/kernel"
        pairs[f"actor.{head}.bias"] = f"modules_actor/{net}/bias"
    for mango, flax in (("critic", "modules_critic"), ("target_critic", "modules_target_critic")):
        for i, layer in enumerate(("trunk.layers.0", "trunk.layers.1", "out")):
            pairs[f"{mango}.{layer}.weight"] = f"{flax}/value_net/Dense_{i}/kernel"
            pairs[f"{mango}.{layer}.bias"] = f"{flax}/value_net/Dense_{i}/bias"
    return pairs


def mango_config(config: dict) -> SACConfig:
    """Mango's SACConfig with the OGBench config's values (fp32: the comparison is at fp32 tolerances)."""
    assert tuple(config["actor_hidden_dims"]) == tuple(config["value_hidden_dims"]), "Mango has one hidden"
    return SACConfig(lr=config["lr"], hidden=tuple(config["value_hidden_dims"]), discount=config["discount"],
                     tau=config["tau"], target_entropy_multiplier=config["target_entropy_multiplier"],
                     actor_init_scale=config["actor_fc_scale"], precision="fp32")  # fmt: skip


def build(gelu=TANH_GELU) -> tuple[SAC, dict[str, np.ndarray], dict]:
    """Mango's SAC holding the fixture's initial parameters, its MLPs on ``gelu`` (OGBench's tanh GELU unless told:
    Mango's SAC keeps the exact one, deviation 1)."""
    arrays, record = load()
    sac = SAC(mango_config(record["config"]), record["obs_dim"], record["action_dim"])
    for module in sac.modules():
        if isinstance(module, StackedMLP):
            module.activation = gelu
    pairs, named = param_pairs(), dict(sac.named_parameters())
    assert set(pairs) == set(named), "every Mango parameter has an OGBench counterpart"
    assert {f"params/{p}" for p in pairs.values()} == {k for k in arrays if k.startswith("params/")}, "and back"
    with torch.no_grad():
        for mango, path in pairs.items():
            named[mango].copy_(torch.from_numpy(arrays[f"params/{path}"]).reshape(named[mango].shape))
    return sac, arrays, record


def transitions(arrays: dict[str, np.ndarray], key: str) -> Transitions:
    def t(k: str) -> torch.Tensor:
        return torch.from_numpy(arrays[f"{key}/{k}"])

    return Transitions(obs=t("observations"), action=t("actions"), reward=t("rewards"), mask=t("masks"),
                       next_obs=t("next_observations"))  # fmt: skip


@contextmanager
def replayed_noise(monkeypatch: pytest.MonkeyPatch, arrays: dict[str, np.ndarray], step: str) -> Iterator[None]:
    """``sac.draw`` returns OGBench's noise of ``step``: the critic target's, then the actor's, and nothing more."""
    queue = [torch.from_numpy(arrays[f"{step}/noise/{which}"]) for which in ("critic", "actor")]

    def draw(shape: torch.Size, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
        assert queue, "Mango draws more noise than OGBench"
        noise = queue.pop(0)
        assert noise.shape == shape
        return noise.to(like)

    with monkeypatch.context() as m:
        m.setattr(sac_module, "draw", draw)
        yield
    assert not queue, "Mango draws less noise than OGBench"


def check_metrics(metrics: dict[str, torch.Tensor], loss: torch.Tensor, arrays: dict, step: str) -> None:
    """Every metric both sides log, and the total loss."""
    theirs = {k.removeprefix(f"{step}/info/"): float(v) for k, v in arrays.items() if k.startswith(f"{step}/info/")}
    assert set(metrics) == set(METRICS) and set(theirs) == set(METRICS.values()) | NOT_LOGGED
    for k, v in metrics.items():
        assert float(v) == pytest.approx(theirs[METRICS[k]], rel=RTOL), k
    assert float(loss.detach()) == pytest.approx(float(arrays[f"{step}/loss"]), rel=RTOL)


def assert_params_close(got: torch.Tensor, expected: np.ndarray, lr: float, what: str) -> None:
    """Mango's parameters after a step equal OGBench's to PARAM_ULPS ulps plus STEP_RTOL · lr (test_reference_ogbench's
    reasoning: a relative 1e-5 of θ would hide a wrong step of lr = 1e-4)."""
    expected_t = torch.from_numpy(expected).reshape(got.shape)
    tol = PARAM_ULPS * torch.finfo(torch.float32).eps * expected_t.abs() + STEP_RTOL * lr
    excess = float((got.detach() - expected_t).abs().sub(tol).max())
    assert excess <= 0, f"{what}: off by {excess:.3g} more than allowed (lr = {lr})"


def expert_step(sac: SAC, optimizer: torch.optim.Optimizer, batch: Transitions) -> tuple[torch.Tensor, dict]:
    """One update as ``expert.train`` takes it."""
    loss, metrics = sac.total_loss(batch, None)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    sac.after_step()
    return loss, metrics


def test_sac_is_ogbench(monkeypatch: pytest.MonkeyPatch) -> None:
    """Evaluation actions, the sampled actions and their log-densities, losses, metrics, every gradient, and the
    parameters (α and the target critic included) after two of the expert trainer's steps."""
    sac, arrays, _ = build()
    pairs, named = param_pairs(), dict(sac.named_parameters())
    optimizer = torch.optim.Adam(sac.trainable_parameters(), lr=sac.config.lr, foreach=True)
    lr, tau = sac.config.lr, sac.config.tau

    batch = transitions(arrays, "batch1")
    with torch.no_grad():  # OGBench's sample_actions at temperature 0: tanh of the mean
        assert_tensor_close(sac.act(batch.obs, deterministic=True), arrays["eval_actions"], "eval actions")
    for step, key in (("step1", "batch1"), ("step2", "batch2")):
        batch = transitions(arrays, key)
        with torch.no_grad(), replayed_noise(monkeypatch, arrays, step):  # distrax's tanh-Gaussian, replayed
            for which, obs in (("critic", batch.next_obs), ("actor", batch.obs)):
                action, log_prob = sac.actor.sample(obs, None)
                assert_tensor_close(action, arrays[f"{step}/sampled_actions/{which}"], f"{step} {which} action")
                assert_tensor_close(log_prob, arrays[f"{step}/log_probs/{which}"], f"{step} {which} log-prob")
        before = {k: p.detach().clone() for k, p in named.items()}
        with replayed_noise(monkeypatch, arrays, step):
            loss, metrics = expert_step(sac, optimizer, batch)
        check_metrics(metrics, loss, arrays, step)
        for mango, path in pairs.items():
            p, expected = named[mango], arrays[f"{step}/params_after/{path}"]
            if mango.startswith("target_"):
                assert p.grad is None  # OGBench computes no gradient for the target either
                # Mango's target update follows the step, OGBench's reads the critic from before it (deviation 2):
                # θ'₁ = τ θ₁ + (1 − τ) θ'₀ here, τ θ₀ + (1 − τ) θ'₀ there, so they differ by τ (θ₁ − θ₀).
                online = mango.removeprefix("target_")
                lag = tau * (before[online] - named[online].detach())
                assert_target_close(p, lag, expected, f"{step} {mango}")
                continue
            assert_tensor_close(p.grad, arrays[f"{step}/grads/{path}"], f"{step} grad {mango}")
            assert_params_close(p, expected, lr, f"{step} {mango}")
        # The second step starts from OGBench's target after its first, so both sides see the same state (the online
        # parameters already agree; Mango's Adam moments are its own).
        with torch.no_grad():
            for mango, path in pairs.items():
                if mango.startswith("target_"):
                    theirs = torch.from_numpy(arrays[f"{step}/params_after/{path}"])
                    named[mango].copy_(theirs.reshape(named[mango].shape))


def test_log_std_clip_is_ogbench(monkeypatch: pytest.MonkeyPatch) -> None:
    """At observations where some log stds are clipped at −5 and some at 2 (and tanh saturates), the sampled
    actions, their log-densities and the gradient of the mean log-density wrt the actor are OGBench's: the clip
    passes no gradient on either side."""
    sac, arrays, _ = build()
    obs = torch.from_numpy(arrays["probe/observations"])
    with torch.no_grad():
        log_std = sac.actor(obs)[1]
    assert (log_std == -5).any() and (log_std == 2).any()
    monkeypatch.setattr(sac_module, "draw", lambda shape, generator, like: torch.from_numpy(arrays["probe/noise"]))
    action, log_prob = sac.actor.sample(obs, None)
    log_prob.mean().backward()
    assert_tensor_close(action, arrays["probe/sampled_actions"], "probe actions")
    assert_tensor_close(log_prob, arrays["probe/log_probs"], "probe log-probs")
    named = dict(sac.named_parameters())
    for mango, path in param_pairs().items():
        if mango.startswith("actor."):
            assert_tensor_close(named[mango].grad, arrays[f"probe/grads/{path}"], f"probe grad {mango}")


def test_mango_defaults_are_ogbench_defaults() -> None:
    """Every hyperparameter both sides have at their defaults (OGBench's ``get_config()`` and ``create``): the actor is
    a state-dependent-std tanh Gaussian with log std in [−5, 2], twin critics without LayerNorm whose minimum makes the
    target, the target entropy −0.5 · |A|, and a batch of 256."""
    defaults = load()[1]["ogbench_defaults"]
    ours = mango_config(defaults)
    assert SACConfig() == SACConfig(**{**vars(ours), "precision": SACConfig().precision})
    assert SACConfig().critics == 2  # OGBench's GCValue ensemble is always 2
    assert defaults["tanh_squash"] and defaults["state_dependent_std"] and defaults["min_q"]
    assert not defaults["layer_norm"] and defaults["target_entropy"] is None  # None: −multiplier · |A|
    assert SAC(SACConfig(hidden=(16, 16)), 6, 2).target_entropy == -defaults["target_entropy_multiplier"] * 2
    assert SquashedGaussianActor.LOG_STD == (-5.0, 2.0)  # GCActor's log_std_min (SAC passes −5) and log_std_max
    assert ExpertConfig().batch_size == defaults["batch_size"]


def test_initialization_is_ogbench_distribution() -> None:
    """Deviation 3 (docs/fidelity.md): Mango draws its initial parameters with torch's generator, so they are not
    OGBench's numbers, but they come from the same distributions: each tensor's std and largest |entry| are those of
    OGBench's initial tensor (recorded by the generator) within sampling error, the constant tensors (biases, log α = 0)
    are the same constants, and the target critic starts as a copy of the online one."""
    torch.manual_seed(0)
    record = load()[1]
    sac = SAC(mango_config(record["config"]), record["obs_dim"], record["action_dim"])
    check_initial_distribution(dict(sac.named_parameters()), param_pairs(), record)


def test_sac_keeps_exact_gelu(monkeypatch: pytest.MonkeyPatch) -> None:
    """Deviation 1 (docs/fidelity.md): Mango's SAC uses the exact (erf) GELU the shipped ant expert was trained with;
    OGBench's flax MLPs use ``nn.gelu``, the tanh approximation (which ``test_sac_is_ogbench`` swaps in). On the
    fixture the exact GELU moves the losses by more than 10× the tests' tolerance, and by less than 1 %."""
    default = SAC(SACConfig(hidden=(16, 16)), 6, 2)
    mlps = [m for m in default.modules() if isinstance(m, StackedMLP)]
    assert len(mlps) == 3 and all(m.activation is ACTIVATIONS["gelu_erf"] is F.gelu for m in mlps)
    sac, arrays, _ = build(gelu=ACTIVATIONS["gelu_erf"])
    with torch.no_grad(), replayed_noise(monkeypatch, arrays, "step1"):
        _, metrics = sac.total_loss(transitions(arrays, "batch1"), None)
    moved = []
    for k in ("critic_loss", "actor_loss", "alpha_loss"):
        theirs = float(arrays[f"step1/info/{METRICS[k]}"])
        assert float(metrics[k]) == pytest.approx(theirs, rel=1e-2), k
        moved.append(abs(float(metrics[k]) - theirs) / abs(theirs))
    assert max(moved) > 10 * RTOL, moved


def test_default_precision_is_bf16_where_the_cpu_has_it(monkeypatch) -> None:
    """Deviation 4 (docs/fidelity.md): the expert's hidden matmuls run in bf16 by default where the CPU multiplies
    bf16 natively (AMX or AVX512-BF16), in fp32 where it would emulate it; ``precision="fp32"``, which the comparison
    uses, is OGBench's fp32 throughout. The output layers and the losses are fp32 either way."""
    from mango_learn.agents import sac as sac_module

    assert SACConfig().precision == "auto"
    for native, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(sac_module, "native_bf16", lambda device, native=native: native)
        assert sac_module.resolve_precision("auto") == expected
        sac = SAC(SACConfig(hidden=(16, 16)), 6, 2)
        assert sac.actor.bf16 == sac.critic.bf16 == sac.target_critic.bf16 == native
        assert sac_module.resolve_precision("bf16") == "bf16" and sac_module.resolve_precision("fp32") == "fp32"
        bf16 = SAC(SACConfig(hidden=(16, 16), precision="bf16"), 6, 2)
        assert bf16.actor.bf16 and bf16.critic.bf16 and bf16.target_critic.bf16
    fp32 = SAC(SACConfig(hidden=(16, 16), precision="fp32"), 6, 2)
    assert not (fp32.actor.bf16 or fp32.critic.bf16 or fp32.target_critic.bf16)
