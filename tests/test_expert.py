"""The SAC ant expert: its losses against hand computations and torch.distributions, the directional environment
against the simulator, exact resume, the expert file, and the shipped expert actually walking."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mango_data.errors import MangoError
from mango_learn.agents.sac import SAC, SACConfig, Transitions
from mango_learn.cli import cli
from mango_learn.expert.ant import DIRECTION_INTERVAL, DirectionalAnt, Expert, evaluate_expert, shipped_expert_path
from mango_learn.expert.training import ExpertConfig, train_expert


def _batch(n: int = 32, seed: int = 0) -> Transitions:
    g = torch.Generator().manual_seed(seed)
    return Transitions(torch.randn(n, 29, generator=g), torch.rand(n, 8, generator=g) * 2 - 1,
                       torch.randn(n, generator=g), (torch.rand(n, generator=g) > 0.2).float(),
                       torch.randn(n, 29, generator=g))  # fmt: skip


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_squashed_gaussian_log_prob_matches_torch_distributions(precision):
    torch.manual_seed(0)
    sac = SAC(SACConfig(precision=precision), 29, 8)
    obs = torch.randn(64, 29)
    action, log_prob = sac.actor.sample(obs, torch.Generator().manual_seed(1))
    mean, log_std = sac.actor(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    expected = dist.log_prob(action.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    assert action.shape == (64, 8) and log_prob.shape == (64,)
    assert torch.allclose(log_prob, expected, atol=2e-3, rtol=1e-4)
    assert action.abs().max() < 1


def test_critic_loss_is_the_soft_bellman_error_with_the_min_of_the_target_critics():
    torch.manual_seed(0)
    sac = SAC(SACConfig(precision="fp32"), 29, 8)
    with torch.no_grad():
        for p in sac.target_critic.parameters():
            p.add_(0.1 * torch.randn_like(p))  # targets differ from the online critics
    sac.log_alpha.data.fill_(math.log(0.3))
    b = _batch()
    loss, _ = sac.critic_loss(b, torch.Generator().manual_seed(5))
    with torch.no_grad():
        a2, logp2 = sac.actor.sample(b.next_obs, torch.Generator().manual_seed(5))
        q_next = torch.minimum(*sac.target_critic(b.next_obs, a2))
        y = b.reward + 0.99 * b.mask * (q_next - 0.3 * logp2)
        q = sac.critic(b.obs, b.action)
    assert torch.allclose(loss, ((q[0] - y) ** 2 + (q[1] - y) ** 2).mean() / 2, rtol=1e-5)


def test_each_loss_trains_only_its_own_parameters():
    torch.manual_seed(0)
    sac = SAC(SACConfig(precision="fp32"), 29, 8)
    b, g = _batch(), torch.Generator().manual_seed(0)

    def grads(loss):
        sac.zero_grad(set_to_none=True)
        loss.backward()
        return {n for n, p in sac.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}

    assert {n.split(".")[0] for n in grads(sac.critic_loss(b, g)[0])} == {"critic"}
    assert {n.split(".")[0] for n in grads(sac.actor_loss(b, g)[0])} == {"actor"}
    alpha_loss, _ = sac.alpha_loss(torch.tensor(7.0))  # entropy above the target −4: α must shrink
    assert grads(alpha_loss) == {"log_alpha"} and sac.log_alpha.grad > 0
    assert sac.target_entropy == -4.0


def test_directional_ant_reward_is_displacement_along_the_direction():
    env = DirectionalAnt(np.random.default_rng(0))
    obs = env.reset()
    assert obs.shape == (29,) and np.isclose(np.linalg.norm(obs[27:]), 1.0)
    data = env.env.unwrapped.data
    zs = [obs[27:].copy()]
    for t in range(1, 2 * DIRECTION_INTERVAL + 1):
        xy, z = data.qpos[:2].copy(), env.z.copy()
        obs, reward, _, truncated = env.step(np.zeros(8) if t % 2 else np.full(8, 0.5))
        assert reward == pytest.approx(float((data.qpos[:2] - xy) @ z))
        np.testing.assert_array_equal(obs[:27], np.concatenate([data.qpos[2:], data.qvel]))
        zs.append(obs[27:].copy())
        assert not truncated
    changes = [t for t in range(1, len(zs)) if not np.array_equal(zs[t], zs[t - 1])]
    assert changes == [DIRECTION_INTERVAL, 2 * DIRECTION_INTERVAL]


def _tiny(**kw) -> ExpertConfig:
    return ExpertConfig(**{"steps": 300, "seed_steps": 100, "checkpoint_every": 100, "eval_every": 300,
                           "eval_episodes": 1, "log_every": 50, **kw})  # fmt: skip


def test_resumed_expert_training_equals_an_uninterrupted_run(tmp_path):
    whole = train_expert(tmp_path / "whole", _tiny())
    train_expert(tmp_path / "part", _tiny(steps=200))
    resumed = train_expert(tmp_path / "part", _tiny(steps=300), resume=True)
    assert resumed.step == whole.step == 300
    for key, value in whole.sac.state_dict().items():
        assert torch.equal(value, resumed.sac.state_dict()[key]), key
    assert torch.equal(whole.replay.obs[:300], resumed.replay.obs[:300])
    lines = [json.loads(x) for x in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "eval/speed" in x] == [300]
    assert {"critic_loss", "actor_loss", "alpha"} <= set(lines[0])
    expert = Expert(tmp_path / "whole" / "expert.pt")
    assert expert.info["step"] == 300 and expert.act(np.zeros((3, 29))).shape == (3, 8)


def test_expert_cli_errors(tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["expert", "train", "--out", str(tmp_path / "none"), "--resume"])
    assert r.exit_code == 1 and "no expert run to resume" in r.output
    r = runner.invoke(cli, ["expert", "train", "--out", str(tmp_path / "x"), "--env", "online-humanoid-xy-v0"])
    assert r.exit_code == 1
    assert r.output == "Error: expert.env 'online-humanoid-xy-v0': only online-ant-xy-v0 is known\n"
    r = runner.invoke(cli, ["expert", "train", "--out", str(tmp_path / "x"), "--envs", "3"])
    assert r.exit_code == 1 and r.output.startswith("Error: expert.envs 3: must divide expert.checkpoint_every (")
    with pytest.raises(MangoError, match=r"^expert\.envs 3: must divide expert\.checkpoint_every \(100\) and "
                                         r"expert\.eval_every \(300\)$"):
        train_expert(tmp_path / "x", _tiny(envs=3))
    assert not (tmp_path / "x").exists()
    r = runner.invoke(cli, ["expert", "train", "--out", str(tmp_path / "x"), "--set", "nope=1"])
    assert r.exit_code == 1 and "--set nope: unknown field" in r.output
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "file").write_text("mine")
    r = runner.invoke(cli, ["expert", "train", "--out", str(tmp_path / "busy")])
    assert r.exit_code == 1 and "is not empty and holds no mango-learn run; choose another --out" in r.output
    assert (tmp_path / "busy" / "file").read_text() == "mine"


def test_expert_file_errors(tmp_path):
    with pytest.raises(MangoError, match="no such expert file"):
        Expert(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(MangoError, match=r"junk\.pt: not a Mango expert file"):
        Expert(tmp_path / "junk.pt")
    torch.save({"something": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(MangoError, match="no actor weights"):
        Expert(tmp_path / "other.pt")


def test_shipped_expert_walks_in_the_commanded_direction():
    path = shipped_expert_path()
    expert = Expert(path)
    assert expert.info["env"] == "online-ant-xy-v0" and expert.info["step"] == 400_000
    sac = SAC(SACConfig(precision="fp32"), 29, 8)
    sac.actor.load_state_dict(expert.actor.state_dict())
    scores = evaluate_expert(sac, episodes=1, seed=123)
    assert scores["eval/fell"] == 0.0
    assert scores["eval/speed"] > 0.5 * expert.info["eval_speed"] > 0


@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_compiled_update_agrees_with_the_eager_one(backend):
    """The compiled SAC update (traced, and compiled by inductor) draws the same indices and noise as the eager
    update and lands on the same parameters, Adam state and metrics, to rounding."""
    import copy

    from mango_learn.expert.training import Replay
    from mango_learn.training.compiled import CompiledSACUpdate

    rng = np.random.default_rng(0)
    replay = Replay(1000, 29, 8)
    replay.add(rng.standard_normal((600, 29)).astype(np.float32), rng.uniform(-1, 1, (600, 8)).astype(np.float32),
               rng.standard_normal(600).astype(np.float32), (rng.random(600) > 0.1).astype(np.float32),
               rng.standard_normal((600, 29)).astype(np.float32))  # fmt: skip
    torch.manual_seed(0)
    eager = SAC(SACConfig(precision="fp32"), 29, 8)
    traced = copy.deepcopy(eager)
    eager_opt = torch.optim.Adam(eager.trainable_parameters(), lr=eager.config.lr, foreach=True)
    traced_opt = torch.optim.Adam(traced.trainable_parameters(), lr=traced.config.lr, foreach=True)
    g_eager, g_traced = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    update = CompiledSACUpdate(traced, traced_opt, replay, 64, g_traced, backend=backend)
    for _ in range(4):
        loss, metrics = eager.total_loss(replay.sample(64, g_eager), g_eager)
        eager_opt.zero_grad(set_to_none=True)
        loss.backward()
        eager_opt.step()
        eager.after_step()
        traced_loss, traced_metrics = update()
        assert torch.allclose(traced_loss, loss.detach(), rtol=1e-5)
        assert set(traced_metrics) == set(metrics)
        for k in metrics:
            assert torch.allclose(traced_metrics[k], metrics[k], rtol=1e-4, atol=1e-6), k
    assert torch.equal(g_eager.get_state(), g_traced.get_state())  # the same draws, in the same order
    for (name, a), b in zip(eager.state_dict().items(), traced.state_dict().values(), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-7), name
    for p, q in zip(eager.trainable_parameters(), traced.trainable_parameters(), strict=True):
        for key in ("step", "exp_avg", "exp_avg_sq"):  # an entry far below its tensor's largest agrees to ~1e-6 of it
            a, b = eager_opt.state[p][key], traced_opt.state[q][key]
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * float(a.abs().max())), key
    assert update.compile_seconds is not None


def test_compiled_expert_training_resumes_exactly_and_records_its_mode(tmp_path, monkeypatch):
    from mango_learn.expert import training as expert_module

    monkeypatch.setattr(expert_module, "COMPILE_BACKEND", "aot_eager")
    whole = train_expert(tmp_path / "whole", _tiny(compile="true"))
    train_expert(tmp_path / "part", _tiny(steps=200, compile="true"))
    resumed = train_expert(tmp_path / "part", _tiny(steps=300), resume=True)
    for key, value in whole.sac.state_dict().items():
        assert torch.equal(value, resumed.sac.state_dict()[key]), key
    config = json.loads((tmp_path / "part" / "config.json").read_text())
    assert config["expert"]["compile"] == "true"
    lines = [json.loads(x) for x in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "compile_s" in x] == [100]  # the first update: the replay holds 100 seed rows
    # auto: a short run stays eager, a long one compiles; a run recorded before compile= resumes eagerly
    train_expert(tmp_path / "auto", _tiny(steps=120))
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["expert"]["compile"] == "false"
    saved = json.loads((tmp_path / "auto" / "config.json").read_text())
    del saved["expert"]["compile"]
    (tmp_path / "auto" / "config.json").write_text(json.dumps(saved))
    again = train_expert(tmp_path / "auto", _tiny(steps=140), resume=True)
    assert again.config.compile == "false" and again.step == 140


def test_expert_precision_auto_is_recorded_as_what_the_cpu_runs(tmp_path, monkeypatch):
    """The default precision resolves when the run starts, bf16 only on a CPU that multiplies bf16 natively, and the
    run records the result, so a resume on another machine continues in the precision it began with."""
    from mango_learn.agents import sac as sac_module

    for native, expected in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(sac_module, "native_bf16", lambda device, native=native: native)
        run = train_expert(tmp_path / expected, _tiny(steps=101, eval_every=101, checkpoint_every=101))
        assert json.loads((tmp_path / expected / "config.json").read_text())["sac"]["precision"] == expected
        assert run.sac.config.precision == expected and run.sac.critic.bf16 == native
    monkeypatch.setattr(sac_module, "native_bf16", lambda device: True)
    resumed = train_expert(tmp_path / "fp32", _tiny(steps=102, eval_every=101, checkpoint_every=101), resume=True)
    assert resumed.sac.config.precision == "fp32" and not resumed.sac.critic.bf16
