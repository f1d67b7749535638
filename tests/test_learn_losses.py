"""Each loss against a hand computation on small tensors, and where gradients may and may not flow."""

import math

import pytest
import torch
import torch.nn.functional as F

from mango_learn.agents.base import awr_weight, expectile_weight
from mango_learn.agents.gcmbc import GCMBC, GCMBCConfig
from mango_learn.agents.icrl import ICRL, ICRLConfig
from mango_learn.agents.igcivl import IGCIVL, IGCIVLConfig
from mango_learn.agents.ihiql import IHIQL, IHIQLConfig
from mango_learn.batch import AgentDims, Batch
from mango_learn.nets import NARROW_OUT, GaussianActor, StackedLinear, StackedMLP, length_normalize

N, B, DO, DA = 2, 5, 3, 2
DIMS = AgentDims(N, DO, DA, 7, 4, torch.tensor([[[1.0, 1.0]], [[1.0, 0.0]]]))  # agent 1 has one action column


def member_forward(mlp: StackedMLP, m: int, x: torch.Tensor) -> torch.Tensor:
    """One member of a stacked MLP, evaluated by hand."""
    for i, layer in enumerate(mlp.layers):
        x = x @ layer.weight[m] + layer.bias[m]
        if i < mlp.activated:
            x = F.gelu(x)
            norm = mlp.norms[i]
            if hasattr(norm, "scale"):
                x = (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + 1e-6)
                x = x * norm.scale[m] + norm.shift[m]
    return x


def batch(seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    action = torch.tanh(r(N, B, DA)) * DIMS.action_mask
    return Batch(obs=r(N, B, DO), next_obs=r(N, B, DO), action=action, value_goal=r(N, B, DO), actor_goal=r(N, B, DO),
                 reward=torch.tensor([0.0, -1, -1, 0, -1]), mask=torch.tensor([0.0, 1, 1, 0, 1]), state=r(B, 7),
                 next_state=r(B, 7), joint_action=r(B, 4), value_goal_state=r(B, 7), actor_goal_state=r(B, 7),
                 low_goal=r(N, B, DO), high_target=r(N, B, DO), high_target_state=r(B, 7))  # fmt: skip


def test_weights_and_log_prob():
    adv = torch.tensor([-1.0, 0.0, 2.0])
    assert expectile_weight(adv, 0.9).tolist() == pytest.approx([0.1, 0.9, 0.9])
    assert awr_weight(torch.tensor([0.0, 1.0, 10.0]), 3.0).tolist() == pytest.approx([1.0, math.exp(3.0), 100.0])
    mean, action = torch.randn(N, B, DA), torch.randn(N, B, DA)
    expected = torch.distributions.Normal(mean, 1.0).log_prob(action)
    got = GaussianActor.log_prob(mean, action, DIMS.action_mask)
    torch.testing.assert_close(got[0], expected[0].sum(-1))
    torch.testing.assert_close(got[1], expected[1, :, 0])  # the padded column does not count
    assert length_normalize(torch.tensor([[3.0, 4.0]]))[0].tolist() == pytest.approx([3 / 5 * 2**0.5, 4 / 5 * 2**0.5])


def test_stacked_members_are_independent_networks():
    mlp = StackedMLP(3, 4, (8, 8), 2, layer_norm=True)
    x = torch.randn(3, 6, 4)
    out = mlp(x)
    for m in range(3):
        torch.testing.assert_close(out[m], member_forward(mlp, m, x[m]))


@pytest.mark.parametrize("members,activate_final", [(1, False), (3, False), (3, True)])
def test_layer_norm_affine_applied_to_the_next_weights_gives_the_same_values_and_gradients(
    monkeypatch, members, activate_final
):
    """Several members' hidden LayerNorm leaves its scale and shift to the next layer, which applies them to its
    weights (x @ (scaleᵀ·W) + (shift @ W + b)): values and every parameter's gradient are those of normalizing,
    scaling and shifting the rows (by hand, per member), and no addcmul runs over the rows, except for a final
    LayerNorm that no layer follows."""
    mlp = StackedMLP(members, 4, (8, 8), None if activate_final else 2, layer_norm=True, activate_final=activate_final)
    with torch.no_grad():
        for norm in mlp.norms:
            norm.scale.uniform_(0.5, 1.5)
            norm.shift.normal_()
    x = torch.randn(members, 6, 4)
    addcmul, calls = torch.addcmul, []
    monkeypatch.setattr(torch, "addcmul", lambda *a, **k: calls.append(a[1].shape) or addcmul(*a, **k))
    out = mlp(x)
    monkeypatch.setattr(torch, "addcmul", addcmul)
    assert calls == ([(members, 6, 8)] if activate_final and members > 1 else [])
    expected = torch.stack([member_forward(mlp, m, x[m]) for m in range(members)])
    torch.testing.assert_close(out, expected)
    weights = torch.randn_like(out)
    params = list(mlp.parameters())
    got = torch.autograd.grad((out * weights).sum(), params)
    want = torch.autograd.grad((expected * weights).sum(), params)
    for (name, _), a, b in zip(mlp.named_parameters(), got, want, strict=True):
        torch.testing.assert_close(a, b, msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.parametrize("members,fan_out", [(1, 1), (2, 1), (1, 10), (2, 8), (2, 15), (2, 16)])
def test_narrow_layers_are_computed_transposed_with_the_same_values_and_gradients(monkeypatch, members, fan_out):
    """A layer with fewer than NARROW_OUT outputs runs as (Wᵀ xᵀ + bᵀ)ᵀ on a CPU (MKL's gemm is slow with few output
    columns; one member's single output is a matrix-vector product either way): the matmul it calls has the
    outputs as rows, and its values and all three gradients are x @ W + b's."""
    layer = StackedLinear(members, 64, fan_out)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(members, 32, 64, requires_grad=True)
    calls = []
    baddbmm = torch.baddbmm
    monkeypatch.setattr(torch, "baddbmm", lambda *a: calls.append(a[1].shape) or baddbmm(*a))
    out = layer(x)
    narrow = fan_out < NARROW_OUT and (members, fan_out) != (1, 1)
    assert layer.transposed == narrow
    assert calls == [(members, fan_out, 64) if narrow else (members, 32, 64)]
    upstream = torch.randn(members, 32, fan_out)
    got = torch.autograd.grad(out, (x, layer.weight, layer.bias), upstream)
    expected_out = x @ layer.weight + layer.bias
    expected = torch.autograd.grad(expected_out, (x, layer.weight, layer.bias), upstream)
    assert out.shape == (members, 32, fan_out)
    torch.testing.assert_close(out, expected_out, rtol=1e-5, atol=1e-5)
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-5)


def test_a_layer_kept_as_columns_is_never_transposed():
    """narrow_as_rows=False (the expert's mean head, which mango_data.sim.actor matches bit for bit): x @ W + b as
    columns whatever the width."""
    layer = StackedLinear(1, 16, 8, narrow_as_rows=False)
    x = torch.randn(1, 4, 16)
    assert not layer.transposed and StackedLinear(1, 16, 8).transposed
    assert torch.equal(layer(x), torch.baddbmm(layer.bias, x, layer.weight))


def test_gcmbc_loss_is_the_gaussian_nll():
    torch.manual_seed(0)
    agent = GCMBC(GCMBCConfig(hidden=(8,)), DIMS)
    b = batch()
    loss, info = agent.actor_loss(b)
    mean = agent.actor(torch.cat([b.obs, b.actor_goal], -1))
    nll = 0.5 * ((mean - b.action) ** 2 * DIMS.action_mask).sum(-1) + 0.5 * math.log(
        2 * math.pi
    ) * DIMS.action_mask.sum(-1)
    torch.testing.assert_close(loss, nll.mean())
    assert float(info["bc_log_prob"].detach()) == pytest.approx(-float(loss.detach()))


def test_igcivl_value_loss_by_hand():
    torch.manual_seed(1)
    cfg = IGCIVLConfig(hidden=(8, 8), discount=0.9, expectile=0.8)
    agent = IGCIVL(cfg, DIMS)
    with torch.no_grad():  # make the target differ from the online net
        for p in agent.target_value.parameters():
            p.add_(0.1 * torch.randn_like(p))
    b = batch(2)
    loss, _ = agent.value_loss(b)
    total = 0.0
    for i in range(N):
        x, nx = torch.cat([b.obs[i], b.value_goal[i]], -1), torch.cat([b.next_obs[i], b.value_goal[i]], -1)
        v = [member_forward(agent.value, 2 * i + k, x).squeeze(-1) for k in range(2)]
        vt = [member_forward(agent.target_value, 2 * i + k, x).squeeze(-1) for k in range(2)]
        nvt = [member_forward(agent.target_value, 2 * i + k, nx).squeeze(-1) for k in range(2)]
        adv = b.reward + 0.9 * b.mask * torch.minimum(nvt[0], nvt[1]) - (vt[0] + vt[1]) / 2
        w = torch.where(adv >= 0, 0.8, 0.2)
        for k in range(2):
            total = total + (w * (b.reward + 0.9 * b.mask * nvt[k] - v[k]) ** 2).mean()
    torch.testing.assert_close(loss, total / N)


def test_icrl_critic_loss_by_hand_and_actor_leaves_the_critic_alone():
    torch.manual_seed(2)
    agent = ICRL(ICRLConfig(hidden=(8,), latent_dim=4), DIMS)
    b = batch(3)
    loss, _ = agent.critic_loss(b)
    total = 0.0
    for i in range(N):
        for k in range(2):
            phi = member_forward(agent.phi, 2 * i + k, torch.cat([b.obs[i], b.action[i]], -1))
            psi = member_forward(agent.psi, 2 * i + k, b.value_goal[i])
            for r in range(B):
                for c in range(B):
                    logit = (phi[r] * psi[c]).sum() / 2.0
                    label = 1.0 if r == c else 0.0
                    total = total + F.binary_cross_entropy_with_logits(logit, torch.tensor(label)) / (B * B)
    torch.testing.assert_close(loss, total / (2 * N))  # the mean over agents and ensemble members, as CRL

    agent.zero_grad()
    actor_loss, _ = agent.actor_loss(b)
    actor_loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in agent.phi.parameters())
    assert all(p.grad is None or not p.grad.any() for p in agent.psi.parameters())
    assert any(p.grad is not None and p.grad.any() for p in agent.actor.parameters())


def test_ihiql_representation_is_trained_by_the_value_loss_only():
    torch.manual_seed(3)
    agent = IHIQL(IHIQLConfig(hidden=(8,), rep_dim=3), DIMS)
    b = batch(4)
    rep = agent.rep(b.obs, b.value_goal)
    torch.testing.assert_close(rep.norm(dim=-1), torch.full((N, B), math.sqrt(3.0)))
    for name in ("low_actor_loss", "high_actor_loss"):
        agent.zero_grad()
        getattr(agent, name)(b)[0].backward()
        assert all(p.grad is None or not p.grad.any() for p in agent.goal_rep.parameters()), name
        assert all(p.grad is None or not p.grad.any() for p in agent.value.parameters()), name
    agent.zero_grad()
    agent.value_loss(b)[0].backward()
    assert any(p.grad is not None and p.grad.any() for p in agent.goal_rep.parameters())
    assert all(p.grad is None for p in agent.target_value.parameters())
    # the high actor regresses onto φ([o; t]) of the high target
    mean = agent.high_actor(torch.cat([b.obs, b.actor_goal], -1))
    with torch.no_grad():
        target = agent.rep(b.obs, b.high_target)
        adv = agent.mean_value(b.high_target, b.actor_goal) - agent.mean_value(b.obs, b.actor_goal)
    expected = -(
        torch.clamp(torch.exp(3.0 * adv), max=100) * GaussianActor.log_prob(mean, target, agent.rep_mask)
    ).mean()
    torch.testing.assert_close(agent.high_actor_loss(b)[0], expected)


def test_target_update_is_polyak():
    agent = IGCIVL(IGCIVLConfig(hidden=(4,), tau=0.25), DIMS)
    with torch.no_grad():
        for p in agent.value.parameters():
            p.fill_(1.0)
        for p in agent.target_value.parameters():
            p.fill_(0.0)
    agent.after_step()
    assert all(torch.allclose(p, torch.full_like(p, 0.25)) for p in agent.target_value.parameters())
