"""The distinctive pieces of the CTDE and offline-MARL baselines: OMIGA's mixer and value regularization, OMAR's CEM
rectification and CQL penalty, centralized values over joint inputs with local actors, per-agent gradient clipping,
and which update trains which network."""

import math

import numpy as np
import pytest
import torch

import mango_data
from mango_data.relabel import RewardSpec, shaped_goal_reward
from mango_learn.agents import AGENTS
from mango_learn.agents.base import clip_grad_norm, clip_grad_norm_per_agent
from mango_learn.agents.gcomar import cem_search
from mango_learn.agents.gcomiga import GCOMIGA, GCOMIGAConfig, Mixer
from mango_learn.batch import AgentDims
from mango_learn.config import TrainConfig
from mango_learn.nets import StackedMLP, TanhGaussianActor
from mango_learn.sampler import Sampler, SamplerConfig
from mango_learn.training.loop import gradient_step, start

SMALL = {"hidden": "32,32"}


def small_run(algo, dataset, tmp_path, **sets):
    return start(algo, str(dataset), tmp_path / algo, TrainConfig(steps=4, batch_size=16, seed=1), {**SMALL, **sets})


def test_mixer_weights_are_non_negative_and_q_total_is_monotone():
    torch.manual_seed(0)
    mixer = Mixer(fan_in=6, n_agents=3, hidden=8)
    with torch.no_grad():
        mixer.weights.weight.fill_(-1.0)  # weights that would be negative without |·|
    state, goal = torch.randn(50, 3), torch.randn(50, 3)
    w, b = mixer(state, goal)
    assert w.shape == (3, 50) and b.shape == (50,)
    assert bool((w >= 0).all()) and float(w.detach().max()) > 0
    q = torch.randn(3, 50)
    q_more = q.clone()
    q_more[1] += 1.0  # one agent's value up: the team's value cannot go down
    assert bool(((w * q_more).sum(0) + b >= (w * q).sum(0) + b).all())


def test_omiga_value_loss_is_the_implicit_regularized_objective():
    """L_V against a hand computation of E[exp(z − M) + exp(−M) w' V / α] with z from the target Q and mixer."""
    torch.manual_seed(0)
    dims = AgentDims(2, 3, 2, 5, 4, torch.ones(2, 1, 2))
    agent = GCOMIGA(GCOMIGAConfig(hidden=(8, 8), alpha=10.0), dims)
    b = 6
    g = torch.Generator().manual_seed(1)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    from mango_learn.batch import Batch

    batch = Batch(obs=r(2, b, 3), next_obs=r(2, b, 3), action=torch.tanh(r(2, b, 2)), value_goal=r(2, b, 3),
                  actor_goal=r(2, b, 3), reward=-torch.ones(b), mask=torch.ones(b), joint_action=r(b, 4),
                  state=r(b, 5), next_state=r(b, 5), value_goal_state=r(b, 5), actor_goal_state=r(b, 5))  # fmt: skip
    loss, _ = agent.v_loss(batch)
    with torch.no_grad():
        q_t = agent.target_q(torch.cat([batch.obs, batch.value_goal, batch.action], -1)).squeeze(-1)
        w_t = agent.target_mixer(batch.state, batch.value_goal_state)[0]
        v = agent.v(torch.cat([batch.obs, batch.value_goal], -1)).squeeze(-1)
        z = ((w_t * q_t - w_t * v) / 10.0).clamp(-10, 10)
        m = max(float(z.max()), -1.0)
        expected = (torch.exp(z - m) + math.exp(-m) * w_t * v / 10.0).mean()
    torch.testing.assert_close(loss, expected)


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = TanhGaussianActor(2, 4, (8,), 3)
    x, action = torch.randn(2, 5, 4), torch.rand(2, 5, 3) * 1.8 - 0.9
    mask = torch.tensor([[[1.0, 1.0, 1.0]], [[1.0, 1.0, 0.0]]])
    mean, log_std = actor(x)
    base = torch.distributions.Normal(mean, log_std.exp())
    dist = torch.distributions.TransformedDistribution(base, [torch.distributions.TanhTransform()])
    per_dim = dist.log_prob(action)
    got = actor.log_prob(x, action, mask)
    torch.testing.assert_close(got[0], per_dim[0].sum(-1), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got[1], per_dim[1, :, :2].sum(-1), rtol=1e-4, atol=1e-4)
    assert bool((actor.deterministic(x).abs() <= 1).all())


def test_cem_rectification_improves_q_on_a_known_quadratic():
    """Q(a) = −‖a − a*‖² with a* inside [-1, 1]: the search gets far closer to a* than OMAR's N(0, 2²) start."""
    n, b, da = 2, 64, 3
    best_action = torch.tensor([[0.6, -0.3, 0.8], [-0.7, 0.2, 0.0]])[:, None, :].expand(n, b, da)
    mask = torch.tensor([[[1.0, 1.0, 1.0]], [[1.0, 1.0, 0.0]]])  # agent 1 has two action dimensions
    target = best_action * mask

    def q(actions):  # [N, B, S, Da] → [N, B, S]
        return -((actions - target[:, :, None]) ** 2).sum(-1)

    g = torch.Generator().manual_seed(0)
    initial = (torch.randn(n, b, 20, da, generator=g) * 2.0).clamp(-1, 1) * mask[:, :, None]
    start_q = q(initial).mean()  # the search's first round, unrefined
    policy_q = q(torch.zeros(n, b, 1, da)).squeeze(-1)  # the actor at its initialization (μ ≈ 0)
    found, found_q = cem_search(q, (n, b, da), mask, iters=2, samples=20, elites=5, mu=0.0, sigma=2.0,
                                generator=torch.Generator().manual_seed(1))  # fmt: skip
    assert found.shape == (n, b, da) and found_q.shape == (n, b)
    torch.testing.assert_close(found_q, q(found[:, :, None]).squeeze(-1))  # the score is the action's
    assert bool((found.abs() <= 1).all()) and bool((found[1, :, 2] == 0).all())  # bounds and padding respected
    assert float(found_q.mean()) > float(start_q) + 0.5
    assert float(found_q.mean()) > float(policy_q.mean())  # better than μ = 0 on average
    _, more_q = cem_search(q, (n, b, da), mask, iters=6, samples=64, elites=8, mu=0.0, sigma=2.0,
                           generator=torch.Generator().manual_seed(1))  # fmt: skip
    assert float(more_q.mean()) > float(found_q.mean()) and float(more_q.mean()) > -0.02  # converges on a*


@pytest.mark.parametrize("algo", ["gcivl-ctde", "hiql-ctde", "gcomiga"])
def test_centralized_critics_see_joint_inputs_and_actors_only_local_ones(algo, antmaze_2x4, tmp_path):
    run = small_run(algo, antmaze_2x4, tmp_path)
    layout, agent = run.sampler.layout, run.agent
    ds = mango_data.open(str(antmaze_2x4))
    own0, own1 = set(ds.agents[0].obs_columns), set(ds.agents[1].obs_columns)
    column = sorted(own1 - own0)[0]  # a joint column agent 1 sees and agent 0 does not
    state = torch.from_numpy(ds.array("data/state")[:16])
    goal = torch.from_numpy(ds.array("data/goal")[:16])
    moved = state.clone()
    moved[:, column] += 1.0
    agent.eval()
    with torch.no_grad():
        a, b = agent.act(layout.local(state), layout.local(goal)), agent.act(layout.local(moved), layout.local(goal))
        assert torch.equal(a[0], b[0]) and not torch.equal(a[1], b[1])  # decentralized execution
        if algo == "gcomiga":
            w, _ = agent.mixer(state, goal)
            w_moved, _ = agent.mixer(moved, goal)
            assert agent.mixer.embed.in_features == 2 * ds.manifest["arrays"]["data/state"]["shape"][1]
            assert not torch.equal(w, w_moved)  # the mixer sees the whole state
        else:
            v = agent.values(agent.value, state, goal if algo == "gcivl-ctde" else agent.central(state, goal))
            v_moved = agent.values(agent.value, moved, goal if algo == "gcivl-ctde" else agent.central(moved, goal))
            assert v.shape[0] == 1 and not torch.equal(v, v_moved)  # one team value over the joint input
    batch = run.sampler.sample(16, type(agent).hierarchical, global_views=True)
    torch.testing.assert_close(layout.local(batch.state), batch.obs)  # the global views are the same rows


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_each_update_trains_only_its_own_networks(algo, antmaze_2x4, tmp_path):
    run = small_run(algo, antmaze_2x4, tmp_path)
    kind = type(run.agent)
    batch = run.sampler.sample(16, kind.hierarchical, kind.global_views)
    groups = run.agent.optimizer_groups()
    for group, loss, _ in run.agent.updates(batch):
        run.agent.zero_grad(set_to_none=True)
        loss.backward()
        reached = {id(p) for p in run.agent.parameters() if p.grad is not None and bool(p.grad.abs().sum() > 0)}
        assert reached and reached <= {id(p) for p in groups[group]}, group


def test_hiql_ctde_representations_are_trained_by_the_documented_losses(antmaze_2x4, tmp_path):
    run = small_run("hiql-ctde", antmaze_2x4, tmp_path)
    agent = run.agent
    batch = run.sampler.sample(16, hierarchical=True, global_views=True)
    for loss_fn, trains, untouched in (
        (agent.value_loss, ("central_rep", "value"), ("local_rep", "low_actor", "high_actor")),
        (agent.low_actor_loss, ("local_rep", "low_actor"), ("central_rep", "value", "high_actor")),
        (agent.high_actor_loss, ("high_actor",), ("central_rep", "value", "local_rep", "low_actor")),
    ):
        agent.zero_grad(set_to_none=True)
        loss_fn(batch)[0].backward()
        for name in trains:
            assert any(p.grad is not None for p in getattr(agent, name).parameters()), (loss_fn.__name__, name)
        for name in untouched:
            assert all(p.grad is None for p in getattr(agent, name).parameters()), (loss_fn.__name__, name)


def test_omar_actor_sees_the_critic_it_just_updated(antmaze_2x4, tmp_path):
    """The trainer steps the critic before computing the actor's loss (OMAR's order): the actor's Q term equals
    the updated critic's value at the policy action."""
    run = small_run("gcomar", antmaze_2x4, tmp_path)
    agent = run.agent
    batch = run.sampler.sample(16, global_views=False)
    seen = {}
    original = agent.actor_loss

    def spy(b):
        loss, info = original(b)
        with torch.no_grad():
            mu = agent.policy(agent.actor, b.obs, b.actor_goal)
            seen["q_now"] = agent.q_values(b.obs, b.actor_goal, mu)[:, 0].mean()
        seen["q_pi"] = info["q_pi"].detach()
        return loss, info

    with torch.no_grad():
        mu = agent.policy(agent.actor, batch.obs, batch.actor_goal)
        q_before = agent.q_values(batch.obs, batch.actor_goal, mu)[:, 0].mean()
    agent.actor_loss = spy
    gradient_step(agent, run.optimizers, batch)
    assert torch.equal(seen["q_pi"], seen["q_now"]) and not torch.equal(seen["q_pi"], q_before)


def test_per_agent_gradient_clipping_equals_clipping_each_agent_alone():
    torch.manual_seed(0)
    net = StackedMLP(3 * 2, 4, (8,), 1)  # 3 agents x 2 ensemble copies, agent-major
    net(torch.randn(6, 10, 4)).pow(2).sum().backward()
    grads = {name: p.grad.clone() for name, p in net.named_parameters()}
    norms = clip_grad_norm_per_agent([p.grad for p in net.parameters()], 3, max_norm=0.5)
    for k in range(3):
        alone = {name: g.view(3, -1)[k] for name, g in grads.items()}
        norm = torch.sqrt(sum(g.pow(2).sum() for g in alone.values()))
        torch.testing.assert_close(norms[k], norm)
        scale = min(1.0, 0.5 / (float(norm) + 1e-6))
        for name, p in net.named_parameters():
            torch.testing.assert_close(p.grad.view(3, -1)[k], alone[name] * scale)


@pytest.mark.parametrize("max_norm", [0.05, 1e3])  # clipping, and none
def test_clip_grad_norm_is_torchs(max_norm):
    """GCOMIGA's clip on gradient tensors (what the compiled step holds) is torch.nn.utils.clip_grad_norm_."""
    torch.manual_seed(0)
    net = StackedMLP(3, 4, (8,), 1)
    net(torch.randn(3, 10, 4)).pow(2).sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    expected = torch.nn.utils.clip_grad_norm_(list(net.parameters()), max_norm, foreach=True)
    norm = clip_grad_norm(grads, max_norm)
    assert torch.equal(norm, expected)
    for g, p in zip(grads, net.parameters(), strict=True):
        assert torch.equal(g, p.grad)


def test_omar_cql_penalty_pushes_down_unseen_actions(antmaze_2x4, tmp_path):
    """The same critic steps with and without the CQL penalty: with it, Q at random actions ends up lower relative to
    Q at the dataset's actions."""

    def gap(cql_alpha):
        run = small_run("gcomar", antmaze_2x4, tmp_path / cql_alpha, cql_alpha=cql_alpha, omar_coe="1.0", lr="1e-3")
        agent, sampler = run.agent, run.sampler
        for _ in range(150):
            gradient_step(agent, run.optimizers, sampler.sample(64))
        batch = sampler.sample(256)
        agent.eval()
        with torch.no_grad():
            data_q = agent.q_values(batch.obs, batch.value_goal, batch.action).mean()
            rand = torch.rand(batch.action.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
            rand_q = agent.q_values(batch.obs, batch.value_goal, rand * agent.action_mask).mean()
        return float(data_q - rand_q)

    with_cql, without = gap("10.0"), gap("0.0")
    assert with_cql > without + 0.2, (with_cql, without)


def test_shaped_reward_exact_values():
    state = np.array([[0.0, 0.0, 9.0], [3.0, 4.0, 9.0], [30.0, 40.0, 9.0], [0.5, 0.0, 9.0]], dtype=np.float32)
    spec = RewardSpec("index", hit=0.0, miss=-1.0)
    rows = np.array([1, 2, 3, 0])
    goal = np.array([0, 0, 0, 0])  # the last row is its own goal
    got = shaped_goal_reward(rows, goal, spec, state, (0, 1), radius=10.0)
    np.testing.assert_allclose(got, [-0.5, -1.0, -0.05, 0.0])
    torch_got = shaped_goal_reward(torch.from_numpy(rows), torch.from_numpy(goal), spec, torch.from_numpy(state),
                                   (0, 1), radius=10.0)  # fmt: skip
    np.testing.assert_allclose(torch_got.numpy(), got, rtol=1e-6)
    with pytest.raises(mango_data.MangoError, match="radius must be > 0"):
        shaped_goal_reward(rows, goal, spec, state, (0, 1), radius=0.0)


def test_sampler_shaped_reward_uses_the_layout_goal_columns(antmaze_2x4):
    ds = mango_data.open(str(antmaze_2x4))
    sparse = Sampler(ds, SamplerConfig(), torch.device("cpu"), seed=5)
    shaped = Sampler(ds, SamplerConfig(reward="shaped", shaped_radius=4.0), torch.device("cpu"), seed=5)
    assert shaped.goal_xy == (0, 1)  # antmaze: the torso xy
    a, b = sparse.sample(512, global_views=True), shaped.sample(512, global_views=True)
    torch.testing.assert_close(a.state, b.state)  # same rows and goals, only the reward differs
    d = torch.linalg.vector_norm(b.value_goal_state[:, :2] - b.state[:, :2], dim=-1)
    expected = torch.where(a.mask == 0, 0.0, -(d / 4.0).clamp(max=1.0))
    torch.testing.assert_close(b.reward, expected)
    assert torch.equal(a.mask, b.mask) and bool(((b.reward > -1) & (b.reward < 0)).any())


def test_gcomar_gradients_are_in_omars_units_whatever_the_number_of_agents():
    """OMAR trains each agent with its own loss: three identical agents trained together must each get exactly the
    gradient one of them gets alone (an average over agents would give a third of it, and the 0.5 clip would then
    mean 1.5 in OMAR's units). The losses without their random parts (cql_alpha 0, omar_coe 0) make it exact."""
    from mango_learn.agents.gcomar import GCOMAR, GCOMARConfig
    from mango_learn.batch import Batch

    config = GCOMARConfig(hidden=(8, 8), cql_alpha=0.0, omar_coe=0.0)
    torch.manual_seed(0)
    one = GCOMAR(config, AgentDims(1, 3, 2, 5, 2, torch.ones(1, 1, 2)))
    three = GCOMAR(config, AgentDims(3, 3, 2, 5, 6, torch.ones(3, 1, 2)))
    with torch.no_grad():  # every agent of `three` is a copy of `one`'s agent (stacked members are agent-major)
        for (name, x1), (_, x3) in zip(one.state_dict().items(), three.state_dict().items(), strict=True):
            if x1.ndim and x3.shape[0] == 3 * x1.shape[0]:
                x3.copy_(x1.repeat(3, *([1] * (x1.ndim - 1))))
            else:
                assert torch.equal(x1, x3) or name.endswith("action_dims"), name
    one.train(), three.train()
    g = torch.Generator().manual_seed(1)
    b = 7
    local = {k: torch.randn(1, b, 3, generator=g) for k in ("obs", "next_obs", "value_goal", "actor_goal")}
    action = torch.tanh(torch.randn(1, b, 2, generator=g))
    common = dict(reward=-torch.ones(b), mask=torch.ones(b))

    def batch(n):
        return Batch(**{k: v.repeat(n, 1, 1) for k, v in local.items()}, action=action.repeat(n, 1, 1),
                     joint_action=action.repeat(n, 1, 1).transpose(0, 1).reshape(b, -1), **common)  # fmt: skip

    for loss_name, net_name in (("critic_loss", "critic"), ("actor_loss", "actor")):
        grads = []
        for agent, n in ((one, 1), (three, 3)):
            agent.zero_grad(set_to_none=True)
            getattr(agent, loss_name)(batch(n))[0].backward()
            grads.append({k: p.grad for k, p in getattr(agent, net_name).named_parameters()})
        for k, g1 in grads[0].items():
            for slot in range(3):
                m = g1.shape[0]
                torch.testing.assert_close(grads[1][k][slot * m : (slot + 1) * m], g1, rtol=1e-5, atol=1e-7)
        grads_of = {a: [p.grad for p in getattr(a, net_name).parameters()] for a in (one, three)}
        norms_one = clip_grad_norm_per_agent(grads_of[one], 1, config.grad_clip)
        norms_three = clip_grad_norm_per_agent(grads_of[three], 3, config.grad_clip)
        torch.testing.assert_close(norms_three, norms_one.expand(3))  # the clip sees each agent's own norm
