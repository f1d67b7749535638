"""Golden reference numbers from OMIGA's and OMAR's own PyTorch code, for ``tests/test_reference_marl.py``: on the same
(o, a, r, o′) with the goals concatenated to every observation, Mango's GCOMIGA and GCOMAR must reproduce them.

Goals enter the reference networks the way Mango feeds them: agent i's observation is (o_i, g_i) and its next
observation (o′_i, g_i), so OMIGA's Q(o, a, id), V(o, id), π(o, id) and OMAR's Q(o, a), μ(o) see (o_i, g_i) where
Mango's networks see ``cat(obs, goal)``. OMIGA's mixer reads the per-agent states ``s[:, j]`` side by side; here
``s = o``, each agent's (o_j, g_j): the columns of Mango's mixer input (state, goal state), in another order.

OMIGA (``algos/OMIGA.py``, MaMuJoCo master branch): one ``OMIGA.train_step`` on one batch. Recorded: every parameter
(online and target) before the step, the three losses and the metrics ``train_step`` returns, each optimizer's
gradients before and after ``clip_grad_norm_`` and the norm it returned, and every parameter after the step (Adam
steps and soft target updates). ``train_step`` draws no random numbers.

OMAR (``algorithms/maddpg.py``, ``MATD3`` with ``omar=1``, its MaMuJoCo branch, ``env_id='HalfCheetah-v2'``):
``update(sample, i)`` for every agent on the same batch, then ``update_all_targets()``. Recorded: parameters and
BatchNorm buffers before and after; every loss it backpropagates (critic, then actor, per agent); the two TD MSEs and
the two log-sum-exps of the CQL penalty; the policy action and the rectified target ã (the arguments of the actor's
``F.mse_loss``); the gradients before and after each ``clip_grad_norm`` and its norm; and every random number the
update drew: CQL's uniform actions and N(0, 1) noises (``Tensor.uniform_`` / ``normal_``, recorded as drawn) and the
CEM samples (``Normal.sample`` is replaced during the update by ``loc + scale * ε``, ε ~ N(0, 1) drawn by
``torch.randn`` and recorded: the same distribution, computed as Mango computes it). OMAR is run twice from the same
state and seed: ``published``, its code as it is, whose CQL subtracts the Gaussian *density* p(ε) of the policy-action
noise; and ``logp``, the same run with ``MATD3.calc_gaussian_pdf`` replaced on the instance by the log density, the
one deliberate change Mango makes there (CQL's importance-sampled estimator). Mango must match ``logp`` in everything;
``published`` pins that the change matters.

Both run on the CPU in fp32, their files imported unmodified. OMAR was written for torch < 1.5, and three things it
relies on are given back to it here, nothing else: ``torch.cuda.FloatTensor`` and ``.cuda()`` are the CPU's;
distributions do not validate their arguments (CEM's elites can collapse to σ = 0); and the CEM sample is returned
laid out so that OMAR's ``.permute(...).clamp(...).view(...)`` works (old ``clamp`` returned contiguous tensors).
The initial parameters are each network's own PyTorch initialization plus Gaussian noise (PARAM_NOISE; OMAR's
BatchNorm scale and shift too), and the targets get extra noise (TARGET_NOISE), so that mixing up a target and its
online network shows.

How it was run (the fixtures in ``tests/reference/marl/``; about 10 s on 2 CPU cores, most of it importing torch),
with checkouts of ZhengYinan-AIR/OMIGA at 39851c0 and ling-pan/OMAR at 0e52ad6 (here from the local git mirrors)::

    mkdir -p /tmp/omiga-checkout /tmp/omar-checkout
    git -C /work/.mirror/ZhengYinan-AIR+OMIGA/repo archive HEAD | tar -x -C /tmp/omiga-checkout
    git -C /work/.mirror/ling-pan+OMAR/repo archive HEAD | tar -x -C /tmp/omar-checkout
    python benchmarks/reference/marl_reference.py --omiga /tmp/omiga-checkout --omiga-commit 39851c0 \\
        --omar /tmp/omar-checkout --omar-commit 0e52ad6 --out tests/reference/

Their loss code imports only torch and numpy, so any Python with both runs it (the fixtures were made with torch
2.13.0+cpu, numpy 2.4.6, Python 3.11.7; each fixture's JSON records the versions). The script imports nothing from
Mango. Re-running it with the same versions gives the same numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

N_AGENTS = 2
OBS_DIM = 3  # each agent's local observation; its goal has the same width, so the networks see 6 columns
ACTION_DIM = 2
BATCH_SIZE = 8
HIDDEN = 16  # OMIGA's and OMAR's hidden width (both: 256)
MIX_HIDDEN = 8  # OMIGA's mixer width (64)
SEED = 0
PARAM_NOISE = 0.1
TARGET_NOISE = 0.05
SUCCESS_ROWS = (0, 3)  # rows whose value goal is their own observation (reward 0 and mask 0 there)
GROUPS = ("policy", "q", "v")  # OMIGA's optimizers, in the order train_step steps them

OMIGA_CONFIG = {"gamma": 0.99, "tau": 0.005, "hidden_sizes": HIDDEN, "mix_hidden_sizes": MIX_HIDDEN,
                "batch_size": BATCH_SIZE, "lr": 5e-4, "grad_norm_clip": 1.0, "device": "cpu"}  # fmt: skip
OMAR_CONFIG = {"gamma": 0.99, "tau": 0.005, "lr": 3e-4, "hidden_dim": HIDDEN, "cql_alpha": 1.0, "omar_coe": 0.7,
               "lse_temp": 1.0, "num_sampled_actions": 10, "cql_sample_noise_level": 0.2, "omar_mu": 0.0,
               "omar_sigma": 2.0, "omar_num_samples": 20, "omar_num_elites": 5, "omar_iters": 2}  # fmt: skip


def draw_batch(rng):
    """One batch, per agent [B, N, ·]: observations, next observations, value goals, actions; team reward and mask."""
    shape = (BATCH_SIZE, N_AGENTS, OBS_DIM)
    obs = rng.normal(size=shape)
    goal = rng.normal(size=shape)
    goal[list(SUCCESS_ROWS)] = obs[list(SUCCESS_ROWS)]
    success = np.zeros(BATCH_SIZE)
    success[list(SUCCESS_ROWS)] = 1.0
    batch = {
        "obs": obs,
        "next_obs": obs + 0.3 * rng.normal(size=shape),
        "goal": goal,
        "action": rng.uniform(-0.95, 0.95, size=(BATCH_SIZE, N_AGENTS, ACTION_DIM)),
        "reward": success - 1.0,
        "mask": 1.0 - success,
    }
    return {k: np.asarray(v, dtype=np.float32) for k, v in batch.items()}


def state_arrays(module, prefix):
    """``{prefix/name: array}`` of a module's parameters and buffers (BatchNorm's running statistics)."""
    return {f"{prefix}/{k}": v.detach().numpy().astype(np.float32 if v.is_floating_point() else np.int64)
            for k, v in module.state_dict().items()}  # fmt: skip


@torch.no_grad()
def perturb(module, gen, scale):
    for p in module.parameters():
        p.add_(scale * torch.randn(p.shape, generator=gen))


def param_names(networks):
    """id(parameter) → 'network/name' over ``{network: module}``."""
    return {id(p): f"{net}/{k}" for net, m in networks.items() for k, p in m.named_parameters()}


@contextlib.contextmanager
def patched(obj, name, value):
    original = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield original
    finally:
        setattr(obj, name, original)


class ClipRecorder:
    """Wraps a clip_grad_norm function: records each call's gradients before and after, and the norm it returned."""

    def __init__(self, clip, names):
        self.clip, self.names, self.calls = clip, names, []

    def __call__(self, parameters, max_norm, *args, **kwargs):
        parameters = list(parameters)
        before = {self.names[id(p)]: p.grad.detach().clone().numpy() for p in parameters if p.grad is not None}
        norm = self.clip(parameters, max_norm, *args, **kwargs)
        after = {self.names[id(p)]: p.grad.detach().clone().numpy() for p in parameters if p.grad is not None}
        self.calls.append({"before": before, "after": after, "norm": float(norm), "max_norm": float(max_norm)})
        return norm


# ---------------------------------------------------------------- OMIGA


def omiga_reference():
    from algos.OMIGA import OMIGA

    torch.manual_seed(SEED)
    gen = torch.Generator().manual_seed(SEED + 1)
    obs_dim = 2 * OBS_DIM  # (o_i, g_i)
    agent = OMIGA(obs_dim, ACTION_DIM, N_AGENTS, None, dict(OMIGA_CONFIG))
    nets = {"q": agent._q_network, "v": agent._v_network, "mixer": agent._mix_network,
            "policy": agent._policy_network}  # fmt: skip
    targets = {"target_q": agent._q_target_network, "target_v": agent._v_target_network,
               "target_mixer": agent._mix_target_network}  # fmt: skip
    for net in nets.values():
        perturb(net, gen, PARAM_NOISE)
    for name, target in targets.items():  # a target is its online network plus extra noise
        target.load_state_dict(nets[name.removeprefix("target_")].state_dict())
        perturb(target, gen, TARGET_NOISE)
    everything = {**nets, **targets}
    initial = {k: v for name, m in everything.items() for k, v in state_arrays(m, f"init/{name}").items()}

    batch = draw_batch(np.random.default_rng([SEED, 0]))
    t = {k: torch.from_numpy(v) for k, v in batch.items()}
    o = torch.cat([t["obs"], t["goal"]], -1)  # [B, N, 2 Do]
    o_next = torch.cat([t["next_obs"], t["goal"]], -1)
    a = t["action"]
    r, mask = t["reward"][:, None], t["mask"][:, None]
    recorder = ClipRecorder(torch.nn.utils.clip_grad_norm_, param_names(nets))
    with patched(torch.nn.utils, "clip_grad_norm_", recorder):
        result = agent.train_step(o, o, a, r, mask, o_next, o_next, a)
    if [sorted({k.split("/")[0] for k in c["before"]}) for c in recorder.calls] != [["policy"], ["mixer", "q"], ["v"]]:
        raise RuntimeError("OMIGA.train_step clipped other parameter groups than policy, q + mixer, v (in order)")

    arrays = {f"batch/{k}": v for k, v in batch.items()}
    arrays.update(initial)
    for group, call in zip(GROUPS, recorder.calls, strict=True):
        arrays.update({f"grad/{k}": v for k, v in call["before"].items()})
        arrays.update({f"clipped/{k}": v for k, v in call["after"].items()})
        arrays[f"grad_norm/{group}"] = np.float32(call["norm"])
    for name, m in everything.items():
        arrays.update(state_arrays(m, f"step/{name}"))
    arrays.update({f"info/{k}": np.float32(v.detach()) for k, v in result.items()})
    record = {
        "config": OMIGA_CONFIG,
        "alpha": agent._alpha,
        "n_agents": N_AGENTS,
        "obs_dim": OBS_DIM,
        "goal_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "metrics": sorted(result),
        "clip": {g: {k: c[k] for k in ("norm", "max_norm")} for g, c in zip(GROUPS, recorder.calls, strict=True)},
        "contents": {
            "batch/*": "obs, next_obs, goal [B, N, Do]; action [B, N, Da]; reward, mask [B]. The reference's "
                       "o = s = (obs, goal) and o' = s' = (next_obs, goal) per agent",
            "init/<net>/*": "parameters before the step, OMIGA's names (q, v, mixer, policy and the targets)",
            "grad/<net>/*, clipped/<net>/*": "each optimizer's gradients before and after clip_grad_norm_ "
                                             "(policy; q and mixer together; v)",
            "grad_norm/<group>": "the norm clip_grad_norm_ returned (before clipping)",
            "step/<net>/*": "parameters after train_step (Adam steps and soft target updates)",
            "info/*": "every value train_step returned (q_loss, v_loss, policy_loss, and its metrics)",
        },
    }
    return arrays, record


# ---------------------------------------------------------------- OMAR


class DrawRecorder:
    """Records every random number an OMAR update draws, in order, as (kind, tensor)."""

    def __init__(self):
        self.draws = []

    @contextlib.contextmanager
    def active(self):
        recorder = self
        uniform, normal = torch.Tensor.uniform_, torch.Tensor.normal_

        def uniform_(self, *args, **kwargs):
            out = uniform(self, *args, **kwargs)
            recorder.draws.append(("uniform", out.detach().clone()))
            return out

        def normal_(self, *args, **kwargs):
            out = normal(self, *args, **kwargs)
            recorder.draws.append(("normal", out.detach().clone()))
            return out

        def sample(dist, sample_shape=torch.Size()):  # noqa: B008 (torch's own signature)
            shape = dist._extended_shape(sample_shape)
            if len(shape) != 3:
                raise RuntimeError(f"Normal.sample of shape {tuple(shape)}: only OMAR's CEM [S, B, Da] is expected")
            with torch.no_grad():
                eps = torch.randn(shape, dtype=dist.loc.dtype)
                recorder.draws.append(("cem", eps.clone()))
                x = dist.loc.expand(shape) + dist.scale.expand(shape) * eps
            # OMAR then calls .permute(1, 0, 2).clamp(...).view(...), which needs clamp to return a contiguous tensor
            # (old torch did; torch >= 1.5 keeps the permuted strides): the same values, laid out as [B, S, Da].
            return x.permute(1, 0, 2).contiguous().permute(1, 0, 2)

        with (patched(torch.Tensor, "uniform_", uniform_), patched(torch.Tensor, "normal_", normal_),
              patched(torch.distributions.Normal, "sample", sample)):  # fmt: skip
            yield


def log_gaussian_density(level):
    """``MATD3.calc_gaussian_pdf`` in logs: Σ_d log N(ε_d; 0, level²) (Mango's deliberate change)."""

    def log_pdf(samples, mu=0):
        return (-((samples - mu) ** 2) / (2 * level**2) - math.log(level * math.sqrt(2 * math.pi))).sum(-1)

    return log_pdf


def omar_agent():
    from algorithms.maddpg import MATD3

    c = OMAR_CONFIG
    torch.manual_seed(SEED)
    params = [{"num_in_pol": 2 * OBS_DIM, "num_out_pol": ACTION_DIM, "num_in_critic": 2 * OBS_DIM + ACTION_DIM}
              for _ in range(N_AGENTS)]  # fmt: skip
    matd3 = MATD3(
        params, ["td3"] * N_AGENTS, gamma=c["gamma"], tau=c["tau"], lr=c["lr"], hidden_dim=c["hidden_dim"],
        discrete_action=False, gaussian_noise_std=0.1, agent_max_actions=[1.0] * N_AGENTS, cql=True,
        cql_alpha=c["cql_alpha"], lse_temp=c["lse_temp"], num_sampled_actions=c["num_sampled_actions"],
        cql_sample_noise_level=c["cql_sample_noise_level"], omar=True, omar_coe=c["omar_coe"], omar_mu=c["omar_mu"],
        omar_sigma=c["omar_sigma"], omar_num_samples=c["omar_num_samples"], omar_num_elites=c["omar_num_elites"],
        omar_iters=c["omar_iters"], batch_size=BATCH_SIZE, env_id="HalfCheetah-v2",
    )  # fmt: skip
    if not matd3.is_mamujoco:
        raise RuntimeError("MATD3 did not take its MaMuJoCo branch")
    gen = torch.Generator().manual_seed(SEED + 1)
    for agent in matd3.agents:
        perturb(agent.policy, gen, PARAM_NOISE)
        perturb(agent.critic, gen, PARAM_NOISE)
        for online, target in ((agent.policy, agent.target_policy), (agent.critic, agent.target_critic)):
            target.load_state_dict(online.state_dict())
            perturb(target, gen, TARGET_NOISE)
    matd3.prep_training(device="cpu")  # train mode: every BatchNorm on batch statistics, as in OMAR's loop
    return matd3


def omar_networks(matd3):
    return {f"{kind}{i}": getattr(a, attr) for i, a in enumerate(matd3.agents)
            for kind, attr in (("policy", "policy"), ("critic", "critic"), ("target_policy", "target_policy"),
                               ("target_critic", "target_critic"))}  # fmt: skip


def omar_run(batch, variant):
    """One OMAR gradient step (every agent's update, then the targets) from the fixed initial state."""
    import algorithms.maddpg as maddpg

    matd3 = omar_agent()
    nets = omar_networks(matd3)
    initial = {k: v for name, m in nets.items() for k, v in state_arrays(m, f"init/{name}").items()}
    if variant == "logp":
        matd3.calc_gaussian_pdf = log_gaussian_density(OMAR_CONFIG["cql_sample_noise_level"])

    t = {k: torch.from_numpy(v) for k, v in batch.items()}
    obs = [torch.cat([t["obs"][:, i], t["goal"][:, i]], -1) for i in range(N_AGENTS)]
    next_obs = [torch.cat([t["next_obs"][:, i], t["goal"][:, i]], -1) for i in range(N_AGENTS)]
    acs = [t["action"][:, i] for i in range(N_AGENTS)]
    rews = [t["reward"]] * N_AGENTS
    dones = [1.0 - t["mask"]] * N_AGENTS
    sample = (obs, obs, acs, rews, next_obs, next_obs, dones)  # (states, obs, ...): states are unused

    draws, losses, mses, lses, mimics = DrawRecorder(), [], [], [], []
    clip = ClipRecorder(torch.nn.utils.clip_grad_norm_, param_names(nets))
    backward, lse, f_mse = torch.Tensor.backward, torch.logsumexp, maddpg.F.mse_loss

    def backward_(loss, *args, **kwargs):
        losses.append(float(loss.detach()))
        return backward(loss, *args, **kwargs)

    def mse_(x, y):  # MSELoss() is F.mse_loss(x, y): called directly, so that f_mse_ sees only the actor's
        out = f_mse(x, y)
        mses.append(float(out.detach()))
        return out

    def lse_(x, *args, **kwargs):
        out = lse(x, *args, **kwargs)
        lses.append(out.detach().clone().numpy())
        return out

    def f_mse_(x, target, *args, **kwargs):
        mimics.append((x.detach().clone().numpy(), target.detach().clone().numpy()))
        return f_mse(x, target, *args, **kwargs)

    torch.manual_seed(SEED + 2)
    with (draws.active(), patched(torch.nn.utils, "clip_grad_norm", lambda p, m: clip(p, m)),
          patched(torch.Tensor, "backward", backward_), patched(maddpg, "MSELoss", mse_),
          patched(torch, "logsumexp", lse_), patched(maddpg.F, "mse_loss", f_mse_)):  # fmt: skip
        for i in range(N_AGENTS):
            matd3.update(sample, i)
    matd3.update_all_targets()

    per_agent = 2 * N_AGENTS
    if len(losses) != per_agent or len(mses) != per_agent or len(lses) != per_agent or len(mimics) != N_AGENTS:
        raise RuntimeError("OMAR's update did not take the expected path (critic with CQL, then OMAR's actor)")
    kinds = [k for k, _ in draws.draws]
    if kinds != ["uniform", "normal", "normal", *["cem"] * OMAR_CONFIG["omar_iters"]] * N_AGENTS:
        raise RuntimeError(f"unexpected random draws in OMAR's update: {kinds}")
    b, k, s, da = BATCH_SIZE, OMAR_CONFIG["num_sampled_actions"], OMAR_CONFIG["omar_num_samples"], ACTION_DIM
    per = [draws.draws[j::len(draws.draws) // N_AGENTS] for j in range(len(draws.draws) // N_AGENTS)]
    arrays = {f"batch/{key}": v for key, v in batch.items()}
    arrays.update(initial)
    arrays["draws/cql_uniform"] = np.stack([x.reshape(b, k, da).numpy() for _, x in per[0]])  # [N, B, K, Da]
    arrays["draws/cql_normal_obs"] = np.stack([x.reshape(b, k, da).numpy() for _, x in per[1]])
    arrays["draws/cql_normal_next_obs"] = np.stack([x.reshape(b, k, da).numpy() for _, x in per[2]])
    arrays["draws/cem_normal"] = np.stack([np.stack([x.permute(1, 0, 2).reshape(b, s, da).numpy() for _, x in it])
                                           for it in per[3:]])  # fmt: skip  # [iters, N, B, S, Da]
    for i in range(N_AGENTS):
        arrays[f"loss/critic{i}"] = np.float32(losses[2 * i])
        arrays[f"loss/actor{i}"] = np.float32(losses[2 * i + 1])
        arrays[f"loss/td{i}"] = np.float32(mses[2 * i] + mses[2 * i + 1])
        arrays[f"lse/critic{i}"] = np.stack([lses[2 * i], lses[2 * i + 1]]).astype(np.float32)  # [TWIN, B]
        arrays[f"policy_action/agent{i}"], arrays[f"rectified_target/agent{i}"] = mimics[i]
    for call in clip.calls:
        net = next(iter(call["before"])).split("/")[0]
        arrays.update({f"grad/{key}": v for key, v in call["before"].items()})
        arrays.update({f"clipped/{key}": v for key, v in call["after"].items()})
        arrays[f"grad_norm/{net}"] = np.float32(call["norm"])
    for name, m in nets.items():
        arrays.update(state_arrays(m, f"step/{name}"))
    return arrays


def omar_reference():
    batch = draw_batch(np.random.default_rng([SEED, 1]))
    logp = omar_run(batch, "logp")
    published = omar_run(batch, "published")
    for key in [k for k in logp if k.startswith(("draws/", "init/", "batch/"))]:
        if not np.array_equal(logp[key], published[key]):
            raise RuntimeError(f"the two OMAR runs differ in {key}: they must start from the same state and draws")
    keep = ("loss/", "lse/", "grad_norm/critic")  # the published run: its losses, for the pin
    arrays = {**logp, **{f"published/{k}": v for k, v in published.items() if k.startswith(keep)}}
    record = {
        "config": OMAR_CONFIG,
        "n_agents": N_AGENTS,
        "obs_dim": OBS_DIM,
        "goal_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "variants": {
            "logp": "OMAR's code with MATD3.calc_gaussian_pdf returning the log density (Mango's CQL estimator)",
            "published": "OMAR's code as it is: CQL subtracts the density p(ε) of the policy-action noise",
        },
        "contents": {
            "batch/*": "obs, next_obs, goal [B, N, Do]; action [B, N, Da]; reward, mask [B] (done = 1 - mask). "
                       "Agent i's observation is (obs_i, goal_i), its next observation (next_obs_i, goal_i)",
            "init/<net><i>/*, step/<net><i>/*": "parameters and BatchNorm buffers of agent i's policy, critic "
                                                "(DoubleMLPNetwork: fc1-3 Q1, fc4-6 Q2, one in_fn) and targets, "
                                                "before and after the step",
            "draws/*": "the random numbers, per agent: CQL's uniform actions and N(0, 1) noises (before × 0.2) "
                       "[N, B, K, Da]; CEM's N(0, 1) draws [iters, N, B, S, Da]",
            "loss/critic<i>, loss/actor<i>": "the losses OMAR backpropagates for agent i",
            "loss/td<i>": "the two TD MSEs of agent i, summed (the critic loss less cql_alpha x its CQL term)",
            "lse/critic<i>": "the CQL log-sum-exps of agent i's two critics [TWIN, B]",
            "policy_action/agent<i>, rectified_target/agent<i>": "μ_i(o_i) in the actor's loss (after the "
                                                                  "critic step) and ã, the action it imitates "
                                                                  "[B, Da] (the arguments of F.mse_loss)",
            "grad/<net><i>/*, clipped/<net><i>/*, grad_norm/<net><i>": "gradients before and after "
                                                                        "clip_grad_norm(…, 0.5) and its norm",
            "published/*": "the losses, log-sum-exps and critic gradient norms of the published variant",
        },
    }
    return arrays, record


# ---------------------------------------------------------------- main


def torch_shims():
    """What OMAR's code needs of the torch it was written for (before 1.5) that a current CPU build does otherwise:
    ``torch.cuda.FloatTensor`` and ``.cuda()`` are the CPU's, and distributions do not validate their arguments (the
    default before torch 1.8): CEM's elites can all be clipped to the same corner of the action box, and
    ``Normal(μ, σ = 0)`` then samples μ instead of raising."""
    torch.cuda.FloatTensor = torch.FloatTensor
    torch.Tensor.cuda = lambda self, *args, **kwargs: self
    torch.distributions.Distribution.set_default_validate_args(False)


def commit_of(path, given):
    if given:
        return given
    try:
        return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], check=True, capture_output=True,
                              text=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown (pass --omiga-commit / --omar-commit)"


@contextlib.contextmanager
def imported_from(root):
    """Their top-level packages (utils, networks, algos, algorithms) on sys.path for one reference at a time."""
    sys.path.insert(0, str(root))
    before = set(sys.modules)
    try:
        yield
    finally:
        sys.path.remove(str(root))
        for name in set(sys.modules) - before:
            del sys.modules[name]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--omiga", type=Path, required=True, help="an OMIGA checkout (MaMuJoCo master branch)")
    parser.add_argument("--omar", type=Path, required=True, help="an OMAR checkout")
    parser.add_argument("--out", type=Path, required=True, help="fixtures go to OUT/marl/")
    parser.add_argument("--omiga-commit", default=None, help="the OMIGA checkout's commit (when not a git work tree)")
    parser.add_argument("--omar-commit", default=None, help="the OMAR checkout's commit (when not a git work tree)")
    args = parser.parse_args(argv)
    if not (args.omiga / "algos" / "OMIGA.py").is_file():
        parser.error(f"--omiga {args.omiga}: no algos/OMIGA.py there; give an OMIGA checkout")
    if not (args.omar / "algorithms" / "maddpg.py").is_file():
        parser.error(f"--omar {args.omar}: no algorithms/maddpg.py there; give an OMAR checkout")

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    torch_shims()
    out = args.out / "marl"
    out.mkdir(parents=True, exist_ok=True)
    common = {"versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__},
              "generator": "benchmarks/reference/marl_reference.py", "seed": SEED, "param_noise": PARAM_NOISE,
              "target_noise": TARGET_NOISE, "batch_size": BATCH_SIZE, "success_rows": list(SUCCESS_ROWS)}  # fmt: skip
    for name, root, given, make in (("omiga", args.omiga, args.omiga_commit, omiga_reference),
                                    ("omar", args.omar, args.omar_commit, omar_reference)):  # fmt: skip
        start = time.perf_counter()
        with imported_from(root):
            arrays, record = make()
        for key, v in arrays.items():
            if not np.isfinite(v).all():
                raise RuntimeError(f"{name}: non-finite {key}")
        np.savez_compressed(out / f"{name}.npz", **arrays)
        commit = commit_of(root, given)
        record = {**record, **common, f"{name}_commit": commit,
                  "command": f"python benchmarks/reference/marl_reference.py --omiga DIR --omiga-commit "
                             f"{commit_of(args.omiga, args.omiga_commit)} --omar DIR --omar-commit "
                             f"{commit_of(args.omar, args.omar_commit)} --out tests/reference/"}  # fmt: skip
        (out / f"{name}.json").write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        size = (out / f"{name}.npz").stat().st_size
        print(f"{name}: {len(arrays)} arrays, {size / 1024:.0f} KiB, {time.perf_counter() - start:.1f} s",
              file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    main()
