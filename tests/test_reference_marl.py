"""Golden reference tests: GCOMIGA against OMIGA's and GCOMAR against OMAR's own PyTorch code, number for number.

The fixtures in ``tests/reference/marl/`` hold what ``benchmarks/reference/marl_reference.py`` recorded running the
references on one batch (2 agents, local observations of 3 columns with a goal of 3 concatenated, 2 action columns,
hidden width 16, batch 8): initial parameters, losses, gradients before and after clipping, the parameters after one
step and, for OMAR, every random number it drew. Here the same parameters go into Mango's stacked networks, the same
batch into a ``Batch``, and one ``mango_learn.training.loop.gradient_step`` runs the agent's own ``updates()``,
``clip_gradients()`` and Adam; OMAR's random numbers are replayed through ``gcomar.draw``.

Tolerances (fp32): losses and gradients ``rtol=1e-5`` with ``atol = 1e-6 ×`` the largest entry of the tensor compared,
since a gradient holds entries near zero whose absolute error is set by the tensor's scale, not their own; parameters
after a step ``atol=1e-6`` (Adam's first step moves every entry by about lr, so 1e-6 is 2e-3 of a step). Each
comparison that needs more says why next to it.

Parameter mapping. OMIGA shares one network across agents with a one-hot agent id as the last inputs; Mango stacks one
network per agent (a deliberate deviation, see ``docs/fidelity.md``). Each agent slot gets the shared weights, with
the id columns folded into the first layer's bias: W [x; e_k] + b = W_x x + (b + W[:, k]). The shared network's
gradient is then the sum over the agent slots, and the id column k's gradient is slot k's first-layer bias gradient.
OMIGA's mixer reads its per-agent states (o_j, g_j) side by side, Mango's (state, goal state): the same columns in
another order. OMAR's agents are independent, as Mango's stacked ones: agent i's policy is actor slot i, its twin
critic (fc1-3, fc4-6) critic slots 2i and 2i + 1, which share OMAR's one input BatchNorm (each Mango twin has its own
copy: the BatchNorm's gradient is the sum of the twins').
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mango_learn.agents import gcomar
from mango_learn.agents.gcomar import GCOMAR, GCOMARConfig
from mango_learn.agents.gcomiga import GCOMIGA, GCOMIGAConfig
from mango_learn.batch import AgentDims, Batch
from mango_learn.training.loop import adam, gradient_step

FIXTURES = Path(__file__).parent / "reference" / "marl"
RTOL = 1e-5
ATOL_SCALE = 1e-6  # absolute tolerance of a tensor's entries, relative to its largest entry
PARAM_ATOL = 1e-6


def load(name):
    arrays = np.load(FIXTURES / f"{name}.npz")
    return {k: torch.from_numpy(arrays[k]) for k in arrays.files}, json.loads((FIXTURES / f"{name}.json").read_text())


def close(actual, expected, what, rtol=RTOL, scale=ATOL_SCALE):
    expected = expected.to(actual.dtype)
    atol = scale * float(expected.abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(actual.detach(), expected, rtol=rtol, atol=atol, msg=lambda m: f"{what}: {m}")


def mango_batch(f, global_views):
    """The fixture's batch as Mango's: agent tensors [N, B, ·], both goals the value goal (the references have one)."""
    obs, next_obs, goal, action = (f[f"batch/{k}"].transpose(0, 1).contiguous()
                                   for k in ("obs", "next_obs", "goal", "action"))  # fmt: skip

    def joint(x):  # [N, B, D] → [B, N·D], the agents' columns side by side
        return x.transpose(0, 1).reshape(x.shape[1], -1)

    views = {}
    if global_views:
        views = dict(state=joint(obs), next_state=joint(next_obs), value_goal_state=joint(goal),
                     actor_goal_state=joint(goal))  # fmt: skip
    return Batch(obs=obs, next_obs=next_obs, action=action, value_goal=goal, actor_goal=goal, reward=f["batch/reward"],
                 mask=f["batch/mask"], joint_action=joint(action), **views)  # fmt: skip


def step(agent, batch):
    """One ``gradient_step`` with the trainer's optimizers: (metrics, {group: (grads before, after clipping)})."""
    optimizers = {group: adam(params, agent.config.lr, torch.device("cpu"))
                  for group, params in agent.optimizer_groups().items()}  # fmt: skip
    names = {id(p): k for k, p in agent.named_parameters()}
    seen = {}
    clip_gradients = agent.clip_gradients

    def spy(group, grads):
        params = [p for p in agent.optimizer_groups()[group] if p.grad is not None]
        assert [id(p.grad) for p in params] == [id(g) for g in grads]  # the trainer hands over the groups' .grad
        pre = {names[id(p)]: p.grad.clone() for p in params}
        clip_gradients(group, grads)
        seen[group] = (pre, {names[id(p)]: p.grad.clone() for p in params})

    agent.clip_gradients = spy
    _, metrics = gradient_step(agent, optimizers, batch)
    return metrics, seen


def norm(tensors):
    return float(torch.sqrt(sum(t.double().pow(2).sum() for t in tensors)))


# ---------------------------------------------------------------- OMIGA

OMIGA_LAYERS = {"q": ("fc1", "fc2", "state_value"), "v": ("fc1", "fc2", "state_value")}
OMIGA_GROUPS = {"policy": ("policy",), "q": ("q", "mixer"), "v": ("v",)}  # OMIGA's optimizers and their networks
MIXER = (("embed.bias", "f_v.bias"), ("weights.weight", "w_v.weight"), ("weights.bias", "w_v.bias"),
         ("bias.weight", "b_v.weight"), ("bias.bias", "b_v.bias"))  # Mango's mixer names → OMIGA's (but embed.weight)


def omiga_agent(record):
    n, do, da = record["n_agents"], record["obs_dim"], record["action_dim"]
    c = record["config"]
    config = GCOMIGAConfig(lr=c["lr"], hidden=(c["hidden_sizes"],) * 2, mixer_hidden=c["mix_hidden_sizes"],
                           discount=c["gamma"], tau=c["tau"], alpha=float(record["alpha"]),
                           grad_clip=c["grad_norm_clip"])  # fmt: skip
    return GCOMIGA(config, AgentDims(n, do, da, n * do, n * da, torch.ones(n, 1, da)))


def mixer_columns(n, do):
    """Mango's mixer column of each of OMIGA's mixer inputs: OMIGA reads (o_j, g_j) for j = 1..N, Mango (o_1..o_N,
    g_1..g_N)."""
    return [j * do + c if c < do else n * do + j * do + c - do for j in range(n) for c in range(2 * do)]


def omiga_state_dict(agent, f, stage, n, do):
    """Mango's state dict holding OMIGA's parameters (``stage``: init or step) in every agent slot."""
    sd = {k: v.clone() for k, v in agent.state_dict().items()}

    def linear(prefix, w, b, first):
        if first:  # the agent-id columns (OMIGA's last n inputs) become each agent's bias
            w, b = w[:, :-n], b + w[:, -n:].T
        else:
            b = b.expand(n, -1)
        sd[f"{prefix}.weight"] = w.T.expand(n, -1, -1).clone()
        sd[f"{prefix}.bias"] = b[:, None, :].clone()

    for net in ("q", "v", "target_q", "target_v"):
        for i, layer in enumerate(OMIGA_LAYERS[net.removeprefix("target_")]):
            w, b = f[f"{stage}/{net}/{layer}.weight"], f[f"{stage}/{net}/{layer}.bias"]
            linear(f"{net}.layers.{i}", w, b, first=i == 0)
    p = f"{stage}/policy/"
    linear("actor.trunk.layers.0", f[p + "fc1.weight"], f[p + "fc1.bias"], first=True)
    linear("actor.trunk.layers.1", f[p + "fc2.weight"], f[p + "fc2.bias"], first=False)
    head_w = torch.cat([f[p + "mu_head.weight"], f[p + "sigma_head.weight"]])  # Mango's head: (mean, log std)
    linear("actor.head", head_w, torch.cat([f[p + "mu_head.bias"], f[p + "sigma_head.bias"]]), first=False)
    cols = mixer_columns(n, do)
    for net in ("mixer", "target_mixer"):
        embed = torch.empty_like(sd[f"{net}.embed.weight"])
        embed[:, cols] = f[f"{stage}/{net}/f_v.weight"]
        sd[f"{net}.embed.weight"] = embed
        for mango, omiga in MIXER:
            sd[f"{net}.{mango}"] = f[f"{stage}/{net}/{omiga}"]
    return sd


def omiga_shared_gradients(grads, n, do):
    """Mango's per-agent gradients in OMIGA's layout: what the one shared network's gradient would be."""
    out = {}

    def linear(omiga, prefix, first):
        w, b = grads[f"{prefix}.weight"], grads[f"{prefix}.bias"]  # [N, in, out], [N, 1, out]
        weight = w.sum(0).T
        if first:
            weight = torch.cat([weight, b[:, 0, :].T], dim=1)  # the id column k: slot k's bias gradient
        out[f"{omiga}.weight"], out[f"{omiga}.bias"] = weight, b.sum(0)[0]

    for net in ("q", "v"):
        if f"{net}.layers.0.weight" in grads:
            for i, layer in enumerate(OMIGA_LAYERS[net]):
                linear(f"{net}/{layer}", f"{net}.layers.{i}", first=i == 0)
    if "actor.head.weight" in grads:
        linear("policy/fc1", "actor.trunk.layers.0", first=True)
        linear("policy/fc2", "actor.trunk.layers.1", first=False)
        linear("policy/head", "actor.head", first=False)
        head_w, head_b = out.pop("policy/head.weight"), out.pop("policy/head.bias")
        da = head_b.shape[0] // 2
        out["policy/mu_head.weight"], out["policy/sigma_head.weight"] = head_w[:da], head_w[da:]
        out["policy/mu_head.bias"], out["policy/sigma_head.bias"] = head_b[:da], head_b[da:]
    if "mixer.embed.weight" in grads:
        out["mixer/f_v.weight"] = grads["mixer.embed.weight"][:, mixer_columns(n, do)]
        for mango, omiga in MIXER:
            out[f"mixer/{omiga}"] = grads[f"mixer.{mango}"]
    return out


@pytest.fixture(scope="module")
def omiga():
    """GCOMIGA loaded with OMIGA's initial parameters, after one gradient step on the fixture's batch."""
    f, record = load("omiga")
    n, do = record["n_agents"], record["obs_dim"]
    torch.manual_seed(0)
    agent = omiga_agent(record)
    agent.load_state_dict(omiga_state_dict(agent, f, "init", n, do))
    metrics, grads = step(agent, mango_batch(f, global_views=True))
    return agent, f, record, metrics, grads


def test_gcomiga_losses_equal_omigas(omiga):
    """The three losses and the mixing quantities, on the same parameters and batch: OMIGA's L_Q, L_V and L_π are
    means over rows (and over agents), as GCOMIGA's."""
    _, f, _, m, _ = omiga
    for mango, ref in (("q/q_loss", "q_loss"), ("v/v_loss", "v_loss"), ("policy/policy_loss", "policy_loss"),
                       ("q/q_total", "q_total"), ("q/target", "expected_q_total")):  # fmt: skip
        close(m[mango], f[f"info/{ref}"], mango)
    close(m["q/w_mean"], (f["info/w1"] + f["info/w2"]) / 2, "q/w_mean")


@pytest.mark.parametrize("group", ["policy", "q", "v"])
def test_gcomiga_gradients_summed_over_agents_equal_omigas_shared_gradient(omiga, group):
    _, f, record, _, grads = omiga
    shared = omiga_shared_gradients(grads[group][0], record["n_agents"], record["obs_dim"])
    expected = {k.removeprefix("grad/"): v for k, v in f.items()
                if k.startswith("grad/") and k.split("/")[1] in OMIGA_GROUPS[group]}  # fmt: skip
    assert sorted(shared) == sorted(expected)
    # L_V's gradient is exp(−M) w'/α (1 − exp(z)) ∂V/∂θ: at z ≈ 0 two terms ~300 times larger than their difference
    # cancel, and fp32 rounding of those terms (~2e-10 here, entries up to 4e-5) sets the error: 5e-5 of the largest.
    scale = 5e-5 if group == "v" else ATOL_SCALE
    for k, v in expected.items():
        close(shared[k], v, k, scale=scale)


def test_gcomiga_clips_each_group_over_all_agents_stacked_gradients(omiga):
    """Where the clip applies is OMIGA's: one norm per optimizer (policy; Q with the mixer; V), max 1.0. What it
    measures differs, because the weights do: OMIGA's norm is the shared network's (the agents' gradients summed),
    GCOMIGA's the stacked per-agent gradients'. Both are computed here from GCOMIGA's own gradients and checked, the
    first against OMIGA's recorded norm. On this batch GCOMIGA's norms are 7-21 % smaller, and OMIGA clips its policy
    gradient (norm 1.062) where GCOMIGA does not (0.986): pinned, see docs/fidelity.md."""
    _, f, record, _, grads = omiga
    n, do = record["n_agents"], record["obs_dim"]
    measured = {}
    for group, (pre, post) in grads.items():
        shared = norm(omiga_shared_gradients(pre, n, do).values())
        close(torch.tensor(shared), f[f"grad_norm/{group}"], f"{group} norm in OMIGA's layout")
        stacked = norm(pre.values())
        scale = min(1.0, 1.0 / (stacked + 1e-6))  # torch.nn.utils.clip_grad_norm_, max_norm 1.0
        for k, g in pre.items():
            close(post[k], g * scale, f"{group} clipped {k}")
        omiga_scale = min(1.0, 1.0 / (float(f[f"grad_norm/{group}"]) + 1e-6))
        for k, g in f.items():
            if k.startswith("clipped/") and k.split("/")[1] in OMIGA_GROUPS[group]:
                close(g, f[k.replace("clipped/", "grad/")] * omiga_scale, f"OMIGA's clip of {k}")
        measured[group] = (f"{shared:.4g}", f"{stacked:.4g}")
    expected = {"policy": ("1.062", "0.9858"), "q": ("2.952", "2.706"), "v": ("0.0006005", "0.0004747")}
    assert measured == expected, measured


def test_gcomiga_mixer_step_and_target_updates_equal_omigas(omiga):
    """After the step: the mixer (one network in both) equals OMIGA's. Adam's first step moves each entry by lr ×
    g / (|g| + 1e-8), which does not depend on the clip's scale, so the two clip norms leave it equal. The per-agent
    networks cannot be compared after the step: OMIGA's Adam steps the summed gradient, GCOMIGA's each agent's own
    (the deviation itself). Every target is τ-averaged toward its online network (τ = 0.005) as in OMIGA: compared
    after the step with GCOMIGA's own online networks, and the target mixer with OMIGA's."""
    agent, f, record, _, _ = omiga
    n, do = record["n_agents"], record["obs_dim"]
    after = omiga_state_dict(agent, f, "step", n, do)
    state = agent.state_dict()
    for k in [k for k in state if "mixer" in k]:
        torch.testing.assert_close(state[k], after[k], rtol=0, atol=PARAM_ATOL, msg=lambda m, k=k: f"{k}: {m}")
    before = omiga_state_dict(agent, f, "init", n, do)
    tau = record["config"]["tau"]
    for k in [k for k in state if k.startswith(("target_q.", "target_v."))]:
        online = state[k.removeprefix("target_")]
        torch.testing.assert_close(state[k], tau * online + (1 - tau) * before[k], rtol=0, atol=1e-7)


def test_gcomiga_policy_weight_reads_the_actor_goal():
    """OMIGA has one goal-free z for V and π; GCOMIGA's critics learn on the value goal and its policy weight exp(z)
    reads the actor goal (OGBench's convention). With the actor goal the value goal, the three losses are OMIGA's
    (the tests above); with another actor goal only the policy loss moves."""
    f, record = load("omiga")
    agent = omiga_agent(record)
    agent.load_state_dict(omiga_state_dict(agent, f, "init", record["n_agents"], record["obs_dim"]))
    batch = mango_batch(f, global_views=True)
    batch.actor_goal, batch.actor_goal_state = batch.next_obs, batch.next_state
    for loss, ref in ((agent.q_loss, "q_loss"), (agent.v_loss, "v_loss")):
        close(loss(batch)[0], f[f"info/{ref}"], ref)
    assert abs(float(agent.policy_loss(batch)[0].detach()) - float(f["info/policy_loss"])) > 1e-3


def test_initialization_is_mangos_not_the_references():
    """The golden tests load the references' parameters, so they compare everything but the initialization: Mango's
    per-agent networks start from OGBench's variance scaling with zero biases (GCOMAR's actor output at scale 1e-3),
    OMIGA's and OMAR's from PyTorch's default U(±1/√fan_in) weights and biases (OMAR's actor output U(±3e-3)).
    GCOMIGA's mixer is a plain ``nn.Linear`` stack with PyTorch's default, as OMIGA's."""
    torch.manual_seed(0)
    dims = AgentDims(2, 3, 2, 6, 4, torch.ones(2, 1, 2))
    for agent in (GCOMIGA(GCOMIGAConfig(hidden=(16, 16)), dims), GCOMAR(GCOMARConfig(hidden=(16, 16)), dims)):
        for name, p in agent.state_dict().items():
            if name.endswith(".bias") and p.ndim == 3:  # every stacked Linear's bias
                assert not bool(p.any()), name
            if name.endswith(".weight") and p.ndim == 3:
                scale = 1e-3 if name.endswith("actor.layers.2.weight") else 1.0  # GCOMAR's actor output
                limit = (3.0 * scale / ((p.shape[1] + p.shape[2]) / 2)) ** 0.5
                assert float(p.abs().max()) <= limit and float(p.abs().max()) > 0.8 * limit, name
        if isinstance(agent, GCOMIGA):
            assert float(agent.mixer.embed.bias.detach().abs().min()) > 0


# ---------------------------------------------------------------- OMAR

OMAR_LAYERS = {"policy": (("fc1", "fc2", "fc3"),), "critic": (("fc1", "fc2", "fc3"), ("fc4", "fc5", "fc6"))}
BN = ("weight", "bias", "running_mean", "running_var")


def omar_agent(record):
    n, do, da = record["n_agents"], record["obs_dim"], record["action_dim"]
    c = record["config"]
    config = GCOMARConfig(
        lr=c["lr"], hidden=(c["hidden_dim"],) * 2, discount=c["gamma"], tau=c["tau"], cql_alpha=c["cql_alpha"],
        cql_samples=c["num_sampled_actions"], cql_noise=c["cql_sample_noise_level"], lse_temp=c["lse_temp"],
        omar_coe=c["omar_coe"], cem_iters=c["omar_iters"], cem_samples=c["omar_num_samples"],
        cem_elites=c["omar_num_elites"], cem_mu=c["omar_mu"], cem_sigma=c["omar_sigma"], grad_clip=0.5,
    )  # fmt: skip
    return GCOMAR(config, AgentDims(n, do, da, n * do, n * da, torch.ones(n, 1, da)))


def omar_slots(n):
    """(Mango network, OMAR network of agent i, its layers, Mango member, members per agent) for every member."""
    for mango, omar in (("actor", "policy"), ("target_actor", "target_policy"), ("critic", "critic"),
                        ("target_critic", "target_critic")):  # fmt: skip
        twins = OMAR_LAYERS[omar.removeprefix("target_")]
        for i in range(n):
            for k, layers in enumerate(twins):
                yield mango, f"{omar}{i}", layers, i * len(twins) + k, len(twins)


def omar_state_dict(agent, f, stage, n):
    """Mango's state dict holding OMAR's parameters and BatchNorm buffers (``stage``: init or step)."""
    sd = {k: v.clone() for k, v in agent.state_dict().items()}
    for mango, omar, layers, m, _ in omar_slots(n):
        for j, layer in enumerate(layers):
            sd[f"{mango}.layers.{j}.weight"][m] = f[f"{stage}/{omar}/{layer}.weight"].T
            sd[f"{mango}.layers.{j}.bias"][m, 0] = f[f"{stage}/{omar}/{layer}.bias"]
        for k in BN:  # each member's columns of the stacked BatchNorm; OMAR's twins share one
            x = sd[f"{mango}.input_norm.norm.{k}"].view(-1, f[f"{stage}/{omar}/in_fn.{k}"].shape[0])
            x[m] = f[f"{stage}/{omar}/in_fn.{k}"]
        sd[f"{mango}.input_norm.norm.num_batches_tracked"] = f[f"{stage}/{omar}/in_fn.num_batches_tracked"]
    return sd


def omar_gradients(grads, n):
    """Mango's stacked gradients as OMAR's per-agent ones: {'critic0/fc1.weight': ...}; a twin critic's input
    BatchNorm gradient is the sum of Mango's two twins'."""
    out = {}
    for mango, omar, layers, m, members in omar_slots(n):
        if f"{mango}.layers.0.weight" not in grads:
            continue
        for j, layer in enumerate(layers):
            out[f"{omar}/{layer}.weight"] = grads[f"{mango}.layers.{j}.weight"][m].T
            out[f"{omar}/{layer}.bias"] = grads[f"{mango}.layers.{j}.bias"][m, 0]
        for k in ("weight", "bias"):
            g = grads[f"{mango}.input_norm.norm.{k}"].view(n * members, -1)[m]
            key = f"{omar}/in_fn.{k}"
            out[key] = out[key] + g if key in out else g
    return out


class Replay:
    """``gcomar.draw`` replaying OMAR's recorded random numbers, in Mango's order of draws."""

    def __init__(self, f, iters):
        self.queue = [("uniform", f["draws/cql_uniform"]), ("normal", f["draws/cql_normal_obs"]),
                      ("normal", f["draws/cql_normal_next_obs"])]  # fmt: skip
        self.queue += [("normal", f["draws/cem_normal"][i]) for i in range(iters)]

    def __call__(self, kind, shape, generator, device):
        expected_kind, x = self.queue.pop(0)
        assert (kind, tuple(shape)) == (expected_kind, tuple(x.shape)), (kind, shape, expected_kind, x.shape)
        return x.clone().to(device)


def omar_step(f, record, share_batch_norm=False):
    """GCOMAR loaded with OMAR's initial parameters after one gradient step replaying OMAR's random numbers:
    (agent, metrics, grads, the CEM search's result). ``share_batch_norm``: before the actor's loss, both twin
    critics get OMAR's stepped (shared) input BatchNorm scale and shift."""
    n = record["n_agents"]
    agent = omar_agent(record)
    agent.load_state_dict(omar_state_dict(agent, f, "init", n))
    agent.train()
    replay = Replay(f, record["config"]["omar_iters"])
    searched = []
    search, actor_loss = gcomar.cem_search, agent.actor_loss

    def cem_search(*args, **kwargs):
        searched.append(search(*args, **kwargs))
        return searched[-1]

    def shared_actor_loss(batch):
        with torch.no_grad():
            for k in ("weight", "bias"):
                twins = getattr(agent.critic.input_norm.norm, k).view(n, 2, -1)
                twins.copy_(torch.stack([f[f"step/critic{i}/in_fn.{k}"] for i in range(n)])[:, None])
        return actor_loss(batch)

    if share_batch_norm:
        agent.actor_loss = shared_actor_loss
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gcomar, "draw", replay)
        mp.setattr(gcomar, "cem_search", cem_search)
        metrics, grads = step(agent, mango_batch(f, global_views=False))
    assert not replay.queue, "GCOMAR drew fewer random numbers than OMAR"
    return agent, metrics, grads, searched[0]


@pytest.fixture(scope="module")
def omar():
    f, record = load("omar")
    agent, metrics, grads, searched = omar_step(f, record)
    return agent, f, record, metrics, grads, searched


def test_gcomar_losses_are_omars_summed_over_agents(omar):
    _, f, record, m, _, _ = omar
    n, alpha = record["n_agents"], record["config"]["cql_alpha"]

    def total(name):
        return sum(f[f"loss/{name}{i}"] for i in range(n))

    close(m["critic/critic_loss"], total("critic"), "critic loss")
    close(m["critic/td_loss"], total("td"), "TD loss")
    close(m["critic/cql_penalty"], (total("critic") - total("td")) / alpha, "CQL penalty")
    # The actor's loss reads Q₁ after the critic step, where the twins' input BatchNorm differs from OMAR's shared
    # one by up to 2 lr per entry (the deviation pinned below): 3e-5 relative here.
    close(m["actor/actor_loss"], total("actor"), "actor loss", rtol=2e-4)
    target = torch.stack([f[f"rectified_target/agent{i}"] for i in range(n)])
    policy = torch.stack([f[f"policy_action/agent{i}"] for i in range(n)])
    rectified = (target != policy).any(-1)
    close(m["actor/rectified"], rectified.float().mean(), "rectified fraction")


def test_gcomar_cem_finds_omars_rectified_actions(omar):
    """The CEM search on OMAR's own draws finds OMAR's action wherever OMAR's target is not the policy's action."""
    _, f, record, _, _, (best, _) = omar
    n = record["n_agents"]
    target = torch.stack([f[f"rectified_target/agent{i}"] for i in range(n)])
    policy = torch.stack([f[f"policy_action/agent{i}"] for i in range(n)])
    rectified = (target != policy).any(-1)
    assert bool(rectified.any()) and not bool(rectified.all())  # the fixture exercises both branches
    close(best[rectified], target[rectified], "CEM's best action")


@pytest.mark.parametrize("net", ["policy", "critic"])
def test_gcomar_each_agents_gradient_is_omars_for_that_agent(omar, net):
    """Each agent slot's gradient (before clipping) is what OMAR computes for that agent with its own loss and
    optimizer: GCOMAR sums the agents' losses, so no 1/N enters."""
    _, f, record, _, grads, _ = omar
    group = "actor" if net == "policy" else "critic"
    got = omar_gradients(grads[group][0], record["n_agents"])
    expected = {k.removeprefix("grad/"): v for k, v in f.items() if k.startswith(f"grad/{net}")}
    assert sorted(got) == sorted(expected)
    for k, v in expected.items():
        close(got[k], v, k)


def test_gcomar_clips_each_agent_at_omars_half(omar):
    """The per-agent clip at 0.5 sees each agent's own norm, OMAR's, up to the twin critics' input BatchNorm: OMAR's
    twins share it, so its gradient enters OMAR's norm as ‖g₁ + g₂‖², GCOMAR's as ‖g₁‖² + ‖g₂‖² (exactly pinned; the
    critics' norms are 3-5e-4 smaller here, and so their clipped gradients as much larger). The actors' clipped
    gradients are OMAR's."""
    _, f, record, _, grads, _ = omar
    n = record["n_agents"]
    for group, net in (("actor", "policy"), ("critic", "critic")):
        pre, post = grads[group]
        per_agent = {k: g.view(n, -1) for k, g in pre.items()}
        norms = torch.stack([g.pow(2).sum(1) for g in per_agent.values()]).sum(0).sqrt()
        clipped = omar_gradients(post, n)
        for i in range(n):
            ref = float(f[f"grad_norm/{net}{i}"])
            if net == "critic":  # ‖g₁ + g₂‖² = ‖g₁‖² + ‖g₂‖² + 2 g₁·g₂ on the BatchNorm's scale and shift
                bn = [pre[f"critic.input_norm.norm.{k}"].view(n, 2, -1)[i] for k in ("weight", "bias")]
                cross = sum(torch.dot(twin1, twin2) for twin1, twin2 in bn)
                close(norms[i], torch.tensor((ref**2 - 2 * float(cross)) ** 0.5), f"{net}{i} norm")
            else:
                close(norms[i], torch.tensor(ref), f"{net}{i} norm")
            scale = min(1.0, 0.5 / (float(norms[i]) + 1e-6))  # torch.nn.utils.clip_grad_norm_, max_norm 0.5
            for k, g in per_agent.items():
                close(post[k].view(n, -1)[i], g[i] * scale, f"{net}{i} clipped {k}")
            ratio = scale / min(1.0, 0.5 / (ref + 1e-6))  # GCOMAR's clip scale over OMAR's
            for k, v in f.items():
                if k.startswith(f"clipped/{net}{i}/"):
                    close(clipped[k.removeprefix("clipped/")], v * ratio, k)


def test_gcomar_step_equals_omars(omar):
    """Every parameter and BatchNorm statistic after the step, online and target, is OMAR's, except the twin
    critics' input BatchNorm scale and shift: OMAR steps one shared copy with the twins' summed gradient, GCOMAR each
    twin's copy with its own (so they, and their targets, are compared only before the step)."""
    agent, f, record, _, _, _ = omar
    expected = omar_state_dict(agent, f, "step", record["n_agents"])
    skipped = []
    for k, v in agent.state_dict().items():
        if k.endswith(("action_mask", "action_dims")):
            continue
        if "critic.input_norm.norm." in k and k.endswith(("weight", "bias")):
            skipped.append(k)
            continue
        atol = PARAM_ATOL if v.is_floating_point() else 0
        torch.testing.assert_close(v, expected[k], rtol=RTOL, atol=atol, msg=lambda m, k=k: f"{k}: {m}")
    assert len(skipped) == 4


def test_gcomar_subtracts_log_p_where_omars_code_subtracts_p(omar):
    """The deliberate CQL change: OMAR's published code subtracts the Gaussian density p(ε) of the policy-action
    noise in the log-sum-exp, GCOMAR log p(ε) (CQL's importance-sampled estimator). GCOMAR reproduces OMAR's code with
    only that change (the other tests); the published penalty is different."""
    _, f, record, m, _, _ = omar
    n = record["n_agents"]
    published = sum(f[f"published/loss/critic{i}"] for i in range(n))
    td = sum(f[f"published/loss/td{i}"] for i in range(n))
    close(m["critic/td_loss"], td, "TD loss of the published code")
    assert float(m["critic/critic_loss"].detach()) - float(published) > 1.0  # log p vs p: 21.1 vs 19.0 here


def test_gcomar_actor_loss_differs_from_omars_only_through_the_twins_batchnorm():
    """The one structural deviation in GCOMAR's networks: OMAR's twin critics share one input BatchNorm, whose scale
    and shift Adam steps with the twins' summed gradient; GCOMAR's twins each have their own copy, stepped with
    their own gradient. The actor reads Q₁ after the critic step: given OMAR's stepped copy in both twins, its loss is
    OMAR's at the default tolerance."""
    f, record = load("omar")
    _, m, _, _ = omar_step(f, record, share_batch_norm=True)
    close(m["actor/actor_loss"], sum(f[f"loss/actor{i}"] for i in range(record["n_agents"])), "actor loss")
