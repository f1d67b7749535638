"""Golden reference tests: with one agent that has the whole body, Mango's GCMBC, IGCIVL, IHIQL and ICRL are OGBench's
GCBC, GCIVL, HIQL and CRL, number for number.

The fixtures in ``tests/reference/ogbench/`` are numbers that OGBench's own JAX agents produced (made by
``benchmarks/reference/ogbench_reference.py``, which says how it was run): parameters, two batches, every loss and
metric, the gradients of the total loss, and the parameters after one and after two Adam steps. The tests load those
parameters into Mango's networks (N = 1; an ensemble's copies are the members of a stacked module) and take Mango's
own training step (``train.gradient_step``, with one Adam per optimizer group as ``train._build`` makes them), which
must reproduce them. No randomness enters either side: every actor has a constant std and CRL's DDPG+BC actor uses
the mode, so neither side samples anything.

Every difference kept on purpose is listed in ``docs/fidelity.md`` ("Golden reference tests: OGBench") and pinned by
a test here. Tolerances are fp32: relative 1e-5, except where a comment says why not.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mango_learn.agents.base import Agent
from mango_learn.agents.gcmbc import GCMBC
from mango_learn.agents.icrl import ICRL
from mango_learn.agents.igcivl import IGCIVL
from mango_learn.agents.ihiql import IHIQL
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import ACTIVATIONS, GaussianActor, StackedLayerNorm, StackedMLP, length_normalize
from mango_learn.sampler import SamplerConfig
from mango_learn.training.loop import adam, gradient_step

FIXTURES = Path(__file__).parent / "reference" / "ogbench"

# OGBench agent → (Mango agent, {Mango module: flax path of the same network}).
CASES: dict[str, tuple[type[Agent], dict[str, str]]] = {
    "gcbc": (GCMBC, {"actor": "modules_actor"}),
    "gcivl": (IGCIVL, {"value": "modules_value/value_net", "target_value": "modules_target_value/value_net",
                       "actor": "modules_actor"}),
    "hiql": (IHIQL, {"goal_rep": "modules_goal_rep/layers_0", "value": "modules_value/value_net",
                     "target_value": "modules_target_value/value_net", "low_actor": "modules_low_actor",
                     "high_actor": "modules_high_actor"}),
    "crl": (ICRL, {"phi": "modules_critic/phi", "psi": "modules_critic/psi", "actor": "modules_actor"}),
}  # fmt: skip

# OGBench's flax MLP uses nn.gelu, whose default is the tanh approximation; Mango's "gelu" is the exact (erf) one,
# kept on purpose for speed (docs/fidelity.md). The number-for-number tests give Mango's networks OGBench's GELU;
# test_mango_gelu_is_exact_erf pins the difference and bounds its effect.
TANH_GELU = functools.partial(F.gelu, approximate="tanh")

RTOL = 1e-5  # fp32: every loss, metric and gradient, relative to the value (a tensor: to its largest entry)
# A parameter after an Adam step is θ − lr·m̂/(√v̂ + eps), rounded to fp32 by each side. A relative 1e-5 of θ would
# hide a wrong step (lr = 3e-4 in size), so it is compared to PARAM_ULPS ulps of θ plus STEP_RTOL of lr: a gradient
# entry much smaller than its tensor's largest agrees only to ~1e-6 of that largest entry, and Adam's normalized
# step m̂/√v̂ carries that relative error (seen: ≤ 2e-5 lr at step 2). lr off by 0.1 %, eps 1e-7, β₁ 0.85 or β₂ 0.99
# fail.
PARAM_ULPS = 2.0
STEP_RTOL = 1e-4
ADAM_EPS = 1e-8  # optax.adam's and torch.optim.Adam's default eps


def load(name: str) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(FIXTURES / f"{name}.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((FIXTURES / f"{name}.json").read_text())


def param_pairs(agent: Agent, modules: dict[str, str]) -> dict[str, str]:
    """Each Mango parameter name → the flax path of the same parameter (Dense kernel [in, out] ↔ weight [M, in, out],
    bias ↔ bias [M, 1, out], LayerNorm scale / bias ↔ scale / shift)."""
    pairs: dict[str, str] = {}

    def mlp(mango: str, net: StackedMLP, path: str) -> None:
        for i in range(len(net.layers)):
            pairs[f"{mango}.layers.{i}.weight"] = f"{path}/Dense_{i}/kernel"
            pairs[f"{mango}.layers.{i}.bias"] = f"{path}/Dense_{i}/bias"
        for i, norm in enumerate(net.norms):
            if isinstance(norm, StackedLayerNorm):
                pairs[f"{mango}.norms.{i}.scale"] = f"{path}/LayerNorm_{i}/scale"
                pairs[f"{mango}.norms.{i}.shift"] = f"{path}/LayerNorm_{i}/bias"

    for name, path in modules.items():
        module = getattr(agent, name)
        if isinstance(module, GaussianActor):  # GCActor: actor_net (MLP, activate_final) → mean_net (Dense)
            mlp(f"{name}.trunk", module.trunk, f"{path}/actor_net")
            pairs[f"{name}.mean.weight"] = f"{path}/mean_net/kernel"
            pairs[f"{name}.mean.bias"] = f"{path}/mean_net/bias"
        else:
            mlp(name, module, path)
    return pairs


def mango_config(agent_cls: type[Agent], config: dict):
    """Mango's config with the OGBench config's values: same field names, one ``hidden`` for every network."""
    widths = {tuple(config[k]) for k in ("actor_hidden_dims", "value_hidden_dims") if k in config}
    assert len(widths) == 1, f"Mango gives every network the same widths, OGBench's differ: {widths}"
    values = {f.name: config[f.name] for f in fields(agent_cls.Config) if f.name != "hidden"}
    return agent_cls.Config(**values, hidden=widths.pop())


def make_agent(name: str, record: dict) -> Agent:
    """Mango's agent with the config of the OGBench fixture ``name`` (and its own initial parameters)."""
    agent_cls = CASES[name][0]
    d, a = record["obs_dim"], record["action_dim"]
    dims = AgentDims(1, d, a, d, a, torch.ones(1, 1, a))  # one agent that sees the whole state and drives every joint
    return agent_cls(mango_config(agent_cls, record["config"]), dims)


def build(name: str, gelu=TANH_GELU) -> tuple[Agent, dict[str, str], dict[str, np.ndarray], dict]:
    """Mango's agent for the OGBench fixture ``name``, holding the fixture's initial parameters, its MLPs on ``gelu``
    (OGBench's tanh GELU unless told)."""
    arrays, record = load(name)
    agent = make_agent(name, record)
    for module in agent.modules():
        if isinstance(module, StackedMLP):
            module.activation = gelu
    pairs = param_pairs(agent, CASES[name][1])
    named = dict(agent.named_parameters())
    assert set(pairs) == set(named), "every Mango parameter has an OGBench counterpart"
    assert {f"params/{p}" for p in pairs.values()} == {k for k in arrays if k.startswith("params/")}, "and back"
    with torch.no_grad():
        for mango, path in pairs.items():
            named[mango].copy_(torch.from_numpy(arrays[f"params/{path}"]).reshape(named[mango].shape))
    return agent, pairs, arrays, record


def mango_batch(arrays: dict[str, np.ndarray], key: str) -> Batch:
    """The fixture's batch as Mango's one-agent Batch ([1, B, D] agent tensors). HIQL's high-level goal is the
    actor goal (the sampler draws it as the actor goal)."""

    def agent_view(k: str) -> torch.Tensor:
        return torch.from_numpy(arrays[f"{key}/{k}"])[None]

    def optional(k: str) -> torch.Tensor | None:
        return agent_view(k) if f"{key}/{k}" in arrays else None

    hierarchical = f"{key}/high_actor_goals" in arrays
    return Batch(
        obs=agent_view("observations"),
        next_obs=agent_view("next_observations"),
        action=agent_view("actions"),
        value_goal=agent_view("value_goals"),
        actor_goal=agent_view("high_actor_goals" if hierarchical else "actor_goals"),
        reward=torch.from_numpy(arrays[f"{key}/rewards"]),
        mask=torch.from_numpy(arrays[f"{key}/masks"]),
        joint_action=agent_view("actions")[0],
        low_goal=optional("low_actor_goals"),
        high_target=optional("high_actor_targets"),
    )


def optimizers_of(agent: Agent) -> dict[str, torch.optim.Optimizer]:
    """One Adam per optimizer group, as the trainer builds them (``train._build``)."""
    return {g: adam(ps, agent.config.lr, torch.device("cpu")) for g, ps in agent.optimizer_groups().items()}


def assert_tensor_close(got: torch.Tensor, expected: np.ndarray, what: str, rtol: float = RTOL) -> None:
    """Entry-wise |got − expected| ≤ rtol · max|expected| (+ a tiny floor for all-zero tensors)."""
    expected_t = torch.from_numpy(np.asarray(expected, dtype=np.float32)).reshape(got.shape)
    scale = float(expected_t.abs().max())
    err = float((got.detach() - expected_t).abs().max())
    assert err <= rtol * scale + 1e-12, f"{what}: max error {err:.3g} vs max |value| {scale:.3g}"


def assert_target_close(got: torch.Tensor, lag: torch.Tensor, expected: np.ndarray, what: str) -> None:
    """Mango's target, less its lag (the test's docstring), equals OGBench's to PARAM_ULPS ulps; without the
    correction it would not (the lag, τ·lr-sized, is far above round-off)."""
    expected_t = torch.from_numpy(expected).reshape(got.shape)
    tol = PARAM_ULPS * torch.finfo(torch.float32).eps * expected_t.abs() + 1e-12
    assert float((got.detach() + lag - expected_t).abs().sub(tol).max()) <= 0, what
    assert float((got.detach() - expected_t).abs().sub(tol).max()) > 0, f"{what}: no lag to see"


def assert_params_close(got: torch.Tensor, arrays: dict, key: str, grad: np.ndarray, lr: float, scaled: bool,
                        what: str) -> None:  # fmt: skip
    """Mango's parameters after a step equal OGBench's to PARAM_ULPS ulps plus STEP_RTOL · lr. ``scaled``: Mango's loss
    for these parameters is twice OGBench's (CRL's critic). Adam undoes the factor but for its eps: each step is
    lr·2m̂/(2√v̂ + eps) instead of lr·m̂/(√v̂ + eps), a relative difference below eps/√v̂ ≤ 2 eps/|g₁| over the first
    two steps (√v̂ ≥ 0.7 |g₁| for them), which is then allowed on top (g₁: OGBench's first gradient)."""
    expected = torch.from_numpy(arrays[key]).reshape(got.shape)
    tol = PARAM_ULPS * torch.finfo(torch.float32).eps * expected.abs() + STEP_RTOL * lr
    if scaled:
        tol = tol + lr * 2 * ADAM_EPS / torch.from_numpy(np.abs(grad)).reshape(got.shape).clamp_min(1e-30)
    excess = float((got.detach() - expected).abs().sub(tol).max())
    assert excess <= 0, f"{what}: off by {excess:.3g} more than allowed (lr = {lr})"


# Mango metric → OGBench metric where the names differ.
RENAMED = {"critic/critic_loss": "critic/contrastive_loss"}
# Mango metrics whose definition differs from OGBench's metric of that name (docs/fidelity.md), checked on their own.
REDEFINED = {"gcbc": {"actor/mse"}, "gcivl": {"value/v_max", "value/v_min"}, "hiql": {"value/v_max", "value/v_min"},
             "crl": {"critic/accuracy"}}  # fmt: skip
# OGBench metrics Mango does not log (docs/fidelity.md): the constant std, and diagnostics of the same quantities.
NOT_LOGGED = {
    "gcbc": {"actor/std"},
    "gcivl": {"actor/mse", "actor/std"},
    "hiql": {"low_actor/mse", "low_actor/std", "high_actor/mse", "high_actor/std"},
    "crl": {"actor/q_abs_mean", "actor/bc_log_prob", "actor/mse", "actor/std", "critic/v_mean", "critic/v_max",
            "critic/v_min", "critic/binary_accuracy", "critic/categorical_accuracy", "critic/logits"},
}  # fmt: skip


def check_metrics(name: str, metrics: dict[str, torch.Tensor], loss: torch.Tensor, arrays: dict, key: str) -> None:
    """Every metric both sides log, and the total loss."""
    theirs = {k[len(key) + 1 :]: float(v) for k, v in arrays.items() if k.startswith(f"{key}/")}
    ours = {RENAMED.get(k, k): float(v.detach()) for k, v in metrics.items() if k not in REDEFINED.get(name, set())}
    assert set(ours) <= set(theirs), f"Mango metrics OGBench does not have: {set(ours) - set(theirs)}"
    redefined = {RENAMED.get(k, k) for k in REDEFINED.get(name, set())}
    assert set(theirs) - set(ours) - redefined == NOT_LOGGED[name]
    for k, v in ours.items():
        assert v == pytest.approx(theirs[k], rel=RTOL, abs=1e-6), k  # abs: a mean of ± values near 0 (e.g. adv)
    total = float(arrays["loss" if key == "info" else "loss2"])
    assert float(loss) == pytest.approx(total, rel=RTOL)


def grad_factor(name: str, mango_param: str) -> float:
    """Mango's gradient / OGBench's: 1 everywhere (ICRL's critic loss averages its ensemble members, as CRL's)."""
    return 1.0


@pytest.mark.parametrize("name", list(CASES))
def test_one_agent_is_ogbench(name: str) -> None:
    """Evaluation actions, losses, metrics, every gradient and the parameters after two of the trainer's steps."""
    agent, pairs, arrays, _ = build(name)
    named = dict(agent.named_parameters())
    optimizers = optimizers_of(agent)
    lr, tau = agent.config.lr, getattr(agent.config, "tau", None)

    batch = mango_batch(arrays, "batch")
    with torch.no_grad():  # evaluation actions: OGBench's sample_actions at temperature 0 (the mean, clipped)
        assert_tensor_close(agent.act(batch.obs, batch.actor_goal)[0], arrays["eval_actions"], "eval actions")
    before = {k: p.detach().clone() for k, p in named.items()}
    loss, metrics = gradient_step(agent, optimizers, batch)
    check_metrics(name, metrics, loss, arrays, "info")
    for mango, path in pairs.items():
        p = named[mango]
        if mango.startswith("target_"):
            assert p.grad is None  # OGBench computes no gradient for the target either (stored params)
            # Mango's target update follows the step, OGBench's uses the parameters from before it (fidelity.md):
            # θ'₁ = τ θ₁ + (1 − τ) θ'₀ here, τ θ₀ + (1 − τ) θ'₀ there, so they differ by τ (θ₁ − θ₀).
            lag = tau * (before[mango.removeprefix("target_")] - named[mango.removeprefix("target_")].detach())
            assert_target_close(p, lag, arrays[f"params_step1/{path}"], f"step 1 {mango}")
            continue
        factor = grad_factor(name, mango)
        assert_tensor_close(p.grad / factor, arrays[f"grads/{path}"], f"grad {mango}")
        assert_params_close(p, arrays, f"params_step1/{path}", arrays[f"grads/{path}"], lr, factor != 1,
                            f"step 1 {mango}")  # fmt: skip

    # A second step, from OGBench's target after its first step, so both sides see the same state (the online
    # parameters already agree; Mango's Adam moments are its own).
    with torch.no_grad():
        for mango, path in pairs.items():
            if mango.startswith("target_"):
                named[mango].copy_(torch.from_numpy(arrays[f"params_step1/{path}"]).reshape(named[mango].shape))
    step1 = {k: p.detach().clone() for k, p in named.items()}
    loss, metrics = gradient_step(agent, optimizers, mango_batch(arrays, "batch2"))
    check_metrics(name, metrics, loss, arrays, "info2")
    for mango, path in pairs.items():
        p = named[mango]
        if mango.startswith("target_"):
            lag = tau * (step1[mango.removeprefix("target_")] - named[mango.removeprefix("target_")].detach())
            assert_target_close(p, lag, arrays[f"params_step2/{path}"], f"step 2 {mango}")
            continue
        assert_params_close(p, arrays, f"params_step2/{path}", arrays[f"grads/{path}"], lr,
                            grad_factor(name, mango) != 1, f"step 2 {mango}")  # fmt: skip


def test_mango_defaults_are_ogbench_defaults() -> None:
    """Every hyperparameter both sides have, and the goal sampling, at their defaults (OGBench's ``get_config()``)."""
    goal_keys = {"value_p_curgoal": "value_p_cur", "value_p_trajgoal": "value_p_traj",
                 "value_p_randomgoal": "value_p_rand", "value_geom_sample": "value_geometric",
                 "actor_p_trajgoal": "actor_p_traj", "actor_p_randomgoal": "actor_p_rand",
                 "actor_geom_sample": "actor_geometric", "discount": "discount",
                 "subgoal_steps": "subgoal_steps"}  # fmt: skip
    for name, (agent_cls, _) in CASES.items():
        defaults = load(name)[1]["ogbench_defaults"]
        assert mango_config(agent_cls, defaults) == agent_cls.Config(), name
        assert defaults["const_std"] and not defaults["discrete"] and defaults["encoder"] is None
        sampler = SamplerConfig(**agent_cls.sampler_defaults)
        used = {k: v for k, v in goal_keys.items() if k in defaults}
        if name == "gcbc":  # OGBench marks GCBC's value-goal keys "Unused"; GCMBC has no value goals either
            used = {k: v for k, v in used.items() if not k.startswith("value_")}
        assert {k: defaults[k] for k in used} == {k: getattr(sampler, v) for k, v in used.items()}, name
        assert defaults["actor_p_curgoal"] == 0.0  # Mango's actor goals have no "current state" share
        assert agent_cls.train_defaults.get("batch_size", 1024) == defaults["batch_size"]


def test_initialization_is_ogbench_distribution() -> None:
    """Deviation (docs/fidelity.md): Mango draws its initial parameters with torch's generator, so they are not
    OGBench's numbers, but they come from the same distributions: each tensor's std and largest |entry| are those of
    OGBench's initial tensor (recorded by the generator) within sampling error, constant tensors (biases, LayerNorm)
    are the same constants, and the target value net starts as a copy of the online one."""
    torch.manual_seed(0)
    for name, (_, modules) in CASES.items():
        record = load(name)[1]
        agent = make_agent(name, record)
        check_initial_distribution(dict(agent.named_parameters()), param_pairs(agent, modules), record)


def check_initial_distribution(named: dict, pairs: dict[str, str], record: dict) -> None:
    """Each Mango initial tensor against the statistics of its reference counterpart: constants equal, uniform draws
    of the same std and largest |entry| within sampling error, targets starting as copies of their online nets."""
    for mango, path in pairs.items():
        p = named[mango].detach()
        if mango.startswith("target_"):
            assert torch.equal(p, named[mango.removeprefix("target_")]), mango
            continue
        stats = record["init_stats"][path]
        if stats["std"] == 0:
            assert torch.all(p == stats["mean"]), mango
        else:  # uniform draws: 32 to 512 entries a tensor, so a 25 % band is ≥ 3 standard errors of the std
            assert float(p.std()) == pytest.approx(stats["std"], rel=0.25), mango
            assert float(p.abs().max()) == pytest.approx(stats["max_abs"], rel=0.25), mango


def test_mango_gelu_is_exact_erf() -> None:
    """Deviation kept (docs/fidelity.md): Mango's GELU is the exact one, OGBench's (flax ``nn.gelu``) the tanh
    approximation, which costs 14-23 % more per step in eager PyTorch. They differ by at most 4.7e-4 per
    activation; on these networks the losses move by up to 1.4e-3 relative (HIQL's low actor), which the tests above
    would see. The SAC expert uses the exact one too (``gelu_erf``), as it was trained."""
    from mango_learn.agents.sac import SAC, SACConfig

    x = torch.linspace(-6, 6, 1001)
    assert ACTIVATIONS["gelu"] is F.gelu and torch.equal(ACTIVATIONS["gelu_tanh"](x), TANH_GELU(x))
    assert float((F.gelu(x) - TANH_GELU(x)).abs().max()) == pytest.approx(4.7e-4, abs=1e-5)
    moved = []
    for name in CASES:
        agent, _, arrays, _ = build(name, gelu=F.gelu)
        with torch.no_grad():
            _, info = agent.total_loss(mango_batch(arrays, "batch"))
        for k, v in info.items():
            if k.endswith("_loss") and k not in REDEFINED.get(name, set()):
                theirs = float(arrays[f"info/{RENAMED.get(k, k)}"])
                assert float(v) == pytest.approx(theirs, rel=5e-3), (name, k)
                moved.append(abs(float(v) - theirs) / abs(theirs))
    assert max(moved) > 10 * RTOL  # visible at the tests' tolerance: they need OGBench's GELU
    sac_mlps = [m for m in SAC(SACConfig(hidden=(16, 16)), 29, 8).modules() if isinstance(m, StackedMLP)]
    assert sac_mlps and all(m.activation is ACTIVATIONS["gelu_erf"] is F.gelu for m in sac_mlps)


def test_metric_definitions_that_differ() -> None:
    """Deviations (docs/fidelity.md): GCMBC's ``mse`` sums the action dimensions (OGBench: mean over them); IGCIVL's
    and IHIQL's ``v_max`` / ``v_min`` are over both ensemble members (OGBench: of the members' mean); ICRL's
    ``critic_loss`` is OGBench's ``contrastive_loss`` (it was their sum: the fixed deviation), and its ``accuracy``
    averages each member's categorical accuracy (OGBench's ``categorical_accuracy``: the accuracy of the members'
    mean logits)."""
    agent, _, arrays, record = build("gcbc")
    with torch.no_grad():
        _, info = agent.total_loss(mango_batch(arrays, "batch"))
    assert float(info["actor/mse"]) == pytest.approx(record["action_dim"] * float(arrays["info/actor/mse"]), rel=RTOL)

    for name in ("gcivl", "hiql"):
        agent, _, arrays, _ = build(name)
        b = mango_batch(arrays, "batch")
        with torch.no_grad():
            _, info = agent.total_loss(b)
            goal = b.value_goal if name == "gcivl" else agent.rep(b.obs, b.value_goal)
            v = agent.values(agent.value, b.obs, goal)  # [1, 2, B]
        for stat in ("max", "min"):
            assert float(info[f"value/v_{stat}"]) == pytest.approx(float(getattr(v, stat)()), rel=RTOL)
            ogbench = float(getattr(v.mean(1), stat)())
            assert ogbench == pytest.approx(float(arrays[f"info/value/v_{stat}"]), rel=RTOL)
            assert float(info[f"value/v_{stat}"]) != pytest.approx(ogbench, rel=1e-3), "the definitions must differ"

    agent, _, arrays, _ = build("crl")
    b = mango_batch(arrays, "batch")
    with torch.no_grad():
        _, info = agent.total_loss(b)
    assert float(info["critic/critic_loss"]) == pytest.approx(float(arrays["info/critic/contrastive_loss"]),
                                                              rel=RTOL)  # fmt: skip
    with torch.no_grad():
        phi, psi = agent.embeddings(b.obs, b.action, b.value_goal)
        logits = torch.bmm(phi, psi.transpose(1, 2)) / math.sqrt(agent.config.latent_dim)  # [2, B, B]
    rows = torch.arange(logits.shape[-1])
    per_member = (logits.argmax(-1) == rows).float().mean()
    of_mean = (logits.mean(0).argmax(-1) == rows).float().mean()
    assert float(info["critic/accuracy"]) == pytest.approx(float(per_member))
    assert float(of_mean) == pytest.approx(float(arrays["info/critic/categorical_accuracy"]))
    assert float(per_member) != float(of_mean)  # on this batch the two definitions give different numbers
    binary = ((logits.mean(0) > 0) == torch.eye(len(rows), dtype=torch.bool)).float().mean()
    assert float(binary) == pytest.approx(float(arrays["info/critic/binary_accuracy"]))


def test_length_normalize_guards_zero() -> None:
    """Deviation (docs/fidelity.md): HIQL's x / ‖x‖ · √d divides by max(‖x‖, 1e-6) in Mango, so a zero
    representation gives zeros instead of NaN; any other input is unchanged."""
    assert torch.equal(length_normalize(torch.zeros(1, 1, 4)), torch.zeros(1, 1, 4))
    x = torch.randn(3, 5, 10)
    torch.testing.assert_close(length_normalize(x), x / x.norm(dim=-1, keepdim=True) * math.sqrt(10), rtol=0, atol=0)
