"""The contract every registered algorithm meets: shapes, finite losses, learning, save/load, exact resume."""

import json
import math

import numpy as np
import pytest
import torch

import mango_data
import mango_learn
from mango_learn.agents import AGENTS, ONLINE_AGENTS
from mango_learn.config import TrainConfig
from mango_learn.training.compiled import AVX2_COMPILE_MAX_WORK, CompiledStep, compile_gains, resolve_compile
from mango_learn.training.loop import gradient_step, resume, save_checkpoint, start, train

SMALL = {"hidden": "32,32"}
TRAIN = dict(batch_size=32, log_every=3, checkpoint_every=4, seed=3)


@pytest.mark.parametrize("algo", sorted(AGENTS))
@pytest.mark.parametrize("dataset", ["antmaze_2x4", "antmaze_4x2"])
def test_losses_shapes_and_learning(algo, dataset, request, tmp_path):
    path = request.getfixturevalue(dataset)
    ds = mango_data.open(str(path))
    run = start(algo, str(path), tmp_path / "run", TrainConfig(steps=8, **TRAIN), SMALL)
    n, do, da = len(ds.agents), run.sampler.dims.obs_dim, run.sampler.dims.action_dim
    kind = type(run.agent)
    batch = run.sampler.sample(32, kind.hierarchical, kind.global_views)
    assert batch.obs.shape == (n, 32, do) and batch.action.shape == (n, 32, da) and batch.reward.shape == (32,)
    loss, metrics = run.agent.total_loss(batch)
    assert loss.ndim == 0 and math.isfinite(float(loss.detach()))
    assert metrics and all(math.isfinite(float(v.detach())) for v in metrics.values())
    updates = list(run.agent.updates(batch))
    groups = run.agent.optimizer_groups()
    assert [g for g, _, _ in updates] == list(groups)  # every optimizer group is stepped, each once
    owned = [id(p) for params in groups.values() for p in params]
    assert len(owned) == len(set(owned)) and set(owned) == {id(p) for p in run.agent.trainable_parameters()}
    assert all(u.ndim == 0 and math.isfinite(float(u.detach())) for _, u, _ in updates)
    before = {k: v.clone() for k, v in run.agent.state_dict().items()}
    train(run)
    assert run.step == 8
    changed = [k for k, v in run.agent.state_dict().items() if not torch.equal(v, before[k])]
    assert changed, "no parameter moved"
    has_targets = any(k.startswith("target_") for k in before)
    assert has_targets or not any(k.startswith("target_") for k in changed)
    if has_targets:  # soft updates moved the targets
        assert any(k.startswith("target_") for k in changed)
    run.agent.eval()
    with torch.no_grad():
        action = run.agent.act(batch.obs, batch.value_goal)
    assert action.shape == (n, 32, da) and float(action.abs().max()) <= 1.0
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [3, 6, 8]  # every log_every steps, and the last step
    assert all(math.isfinite(v) for x in lines for v in x.values())


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_save_load_gives_the_same_actions(algo, antmaze_2x4, tmp_path):
    run = mango_learn.fit(algo, str(antmaze_2x4), tmp_path / "run", steps=5, sets=SMALL, **TRAIN)
    policy = mango_learn.load_policy(tmp_path / "run")
    ds = mango_data.open(str(antmaze_2x4))
    state, goal = ds.array("data/state")[:16], ds.array("data/goal")[:16]
    joint = policy.act_from_state(state, goal)
    assert joint.shape == (16, 8) and joint.dtype == np.float32
    run.agent.eval()
    with torch.no_grad():
        local = run.agent.act(
            run.sampler.layout.local(torch.from_numpy(state)), run.sampler.layout.local(torch.from_numpy(goal))
        )
        expected = run.sampler.layout.joint_action(local).numpy()
    np.testing.assert_array_equal(joint, expected)
    # per-agent inputs, in each agent's own columns, give the same joint action
    obs = [state[:, list(a.obs_columns)] for a in ds.agents]
    goals = [goal[:, list(a.obs_columns)] for a in ds.agents]
    np.testing.assert_array_equal(policy.act(obs, goals), joint)
    one_step = policy.act([o[0] for o in obs], [g[0] for g in goals])  # a batch of one: other matmul kernels
    np.testing.assert_allclose(one_step, joint[0], rtol=1e-5, atol=1e-6)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 5 and ckpt["algo"] == algo


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_resume_equals_an_uninterrupted_run(algo, antmaze_2x4, tmp_path):
    straight = mango_learn.fit(algo, str(antmaze_2x4), tmp_path / "a", steps=10, sets=SMALL, **TRAIN)
    mango_learn.fit(algo, str(antmaze_2x4), tmp_path / "b", steps=6, sets=SMALL, **TRAIN)
    resumed = mango_learn.fit(algo, "", tmp_path / "b", steps=10, resume_run=True)
    assert resumed.step == 10
    a, b = straight.agent.state_dict(), resumed.agent.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "a" / "metrics.jsonl").read_text() == (tmp_path / "b" / "metrics.jsonl").read_text()
    assert straight.optimizers.keys() == resumed.optimizers.keys()
    for group in straight.optimizers:
        sa, sb = straight.optimizers[group].state_dict()["state"], resumed.optimizers[group].state_dict()["state"]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)
    assert sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir()) == [
        "step-00000004.pt",
        "step-00000008.pt",
    ]


def test_resume_after_a_crash_drops_metrics_past_the_checkpoint(antmaze_2x4, tmp_path):
    mango_learn.fit("gcmbc", str(antmaze_2x4), tmp_path / "a", steps=10, sets=SMALL, **TRAIN)
    mango_learn.fit("gcmbc", str(antmaze_2x4), tmp_path / "b", steps=6, sets=SMALL, **TRAIN)
    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:  # a step logged after the last checkpoint, then a crash
        f.write(json.dumps({"step": 7, "loss": 1.0}) + "\n")
    mango_learn.fit("gcmbc", "", tmp_path / "b", steps=10, resume_run=True)
    assert (tmp_path / "a" / "metrics.jsonl").read_text() == (tmp_path / "b" / "metrics.jsonl").read_text()


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_bf16_autocast_trains(algo, antmaze_2x4, tmp_path):
    run = mango_learn.fit(algo, str(antmaze_2x4), tmp_path / "run", steps=3, sets=SMALL, precision="bf16",
                          batch_size=32)  # fmt: skip
    line = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    assert line["step"] == 3 and math.isfinite(line["loss"])
    assert all(p.dtype == torch.float32 for p in run.agent.parameters())  # autocast keeps fp32 master weights


def test_resume_reads_the_dataset_by_absolute_path(antmaze_2x4, tmp_path, monkeypatch):
    monkeypatch.chdir(antmaze_2x4.parent)
    mango_learn.fit("gcmbc", antmaze_2x4.name, tmp_path / "run", steps=2, sets=SMALL, **TRAIN)
    monkeypatch.chdir(tmp_path)
    assert resume(tmp_path / "run", 3).step == 2


COMPILABLE = sorted(AGENTS)  # every algorithm's step is one graph (GCOMAR's noise drawn outside it)


def _steps(run, n, compiled=None):
    """``n`` gradient steps, eager or through ``compiled``; the metrics of each as floats."""
    kind = type(run.agent)
    out = []
    for _ in range(n):
        if compiled is None:
            batch = run.sampler.sample(TRAIN["batch_size"], kind.hierarchical, kind.global_views)
            loss, metrics = gradient_step(run.agent, run.optimizers, batch)
        else:
            loss, metrics = compiled()
        out.append({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in metrics.items()}})
    return out


@pytest.mark.parametrize("algo", COMPILABLE)
def test_the_compiled_step_is_the_eager_step(algo, antmaze_2x4, tmp_path):
    """One traced graph (fullgraph: sampling, every loss and its gradient, clipping, Adam, target updates) gives
    the eager trainer's metrics, parameters and Adam state within rounding, over steps that move the targets.
    ``aot_eager`` runs the traced graph with eager kernels (seconds); inductor's code is checked below."""
    runs = [start(algo, str(antmaze_2x4), tmp_path / name, TrainConfig(steps=4, **TRAIN), SMALL)
            for name in ("eager", "compiled")]  # fmt: skip
    eager = _steps(runs[0], 4)
    step = CompiledStep(runs[1].agent, runs[1].optimizers, runs[1].sampler, TRAIN["batch_size"], backend="aot_eager")
    compiled = _steps(runs[1], 4, step)
    assert [m.keys() for m in compiled] == [m.keys() for m in eager]
    for e, c in zip(eager, compiled, strict=True):
        assert c == pytest.approx(e, rel=1e-4, abs=1e-5)
    a, b = runs[0].agent.state_dict(), runs[1].agent.state_dict()
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=key)
    for group, optimizer in runs[0].optimizers.items():
        ours = runs[1].optimizers[group].state_dict()["state"]
        theirs = optimizer.state_dict()["state"]
        assert ours.keys() == theirs.keys()
        for k, state in theirs.items():
            assert ours[k].keys() == state.keys() and float(ours[k]["step"]) == float(state["step"]) == 4.0
            torch.testing.assert_close(ours[k]["exp_avg_sq"], state["exp_avg_sq"], rtol=1e-4, atol=1e-9)


def test_many_compiled_steps_live_in_one_process(antmaze_2x4, tmp_path):
    """Dynamo allows 8 compilations per code object; each CompiledStep has its own, so a sweep or a benchmark can
    hold more runs than that in one process (and each keeps its own graph)."""
    steps = []
    for k in range(10):
        run = start("gcmbc", str(antmaze_2x4), tmp_path / str(k), TrainConfig(steps=2, **TRAIN), SMALL)
        steps.append(CompiledStep(run.agent, run.optimizers, run.sampler, 32, backend="aot_eager"))
        steps[-1]()
        run.release()
    assert all(math.isfinite(float(step()[0])) for step in steps)  # every one still runs (sharing: 9th fails)


def test_a_compiled_run_resumes_exactly_and_continues_eagerly(antmaze_2x4, tmp_path):
    """Checkpoints of a compiled run are an eager run's: compiled 2 + 2 steps equal 4 uninterrupted bit for bit,
    and the same checkpoint resumes in eager mode."""
    config = TrainConfig(steps=4, **TRAIN)
    whole = start("ihiql", str(antmaze_2x4), tmp_path / "whole", config, SMALL)
    _steps(whole, 4, CompiledStep(whole.agent, whole.optimizers, whole.sampler, 32, backend="aot_eager"))
    half = start("ihiql", str(antmaze_2x4), tmp_path / "half", config, SMALL)
    _steps(half, 2, CompiledStep(half.agent, half.optimizers, half.sampler, 32, backend="aot_eager"))
    half.step = 2
    save_checkpoint(half)
    half.release()
    again = resume(tmp_path / "half")
    _steps(again, 2, CompiledStep(again.agent, again.optimizers, again.sampler, 32, backend="aot_eager"))
    for key, value in whole.agent.state_dict().items():
        assert torch.equal(again.agent.state_dict()[key], value), key
    again.release()
    eager = resume(tmp_path / "half")
    _steps(eager, 2)
    for key, value in whole.agent.state_dict().items():
        torch.testing.assert_close(eager.agent.state_dict()[key], value, rtol=1e-4, atol=1e-6)


def test_train_compile_runs_inductors_code_like_eager(antmaze_2x4, tmp_path):
    """``train.compile`` through ``mango-learn fit``'s loop: inductor's C++ kernels give eager's parameters within
    float rounding, and the checkpoint loads as a policy."""
    runs = {}
    for compiled in (False, True):
        config = TrainConfig(steps=3, compile=compiled, **TRAIN)
        run = start("igcivl", str(antmaze_2x4), tmp_path / str(compiled), config, SMALL)
        train(run)
        runs[compiled] = run
    eager, compiled = runs[False].agent.state_dict(), runs[True].agent.state_dict()
    assert eager.keys() == compiled.keys()
    for key in eager:
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-4, atol=1e-5)
    policy = mango_learn.load_policy(tmp_path / "True")
    assert policy.step == 3
    lines = [json.loads(x) for x in (tmp_path / "True" / "metrics.jsonl").read_text().splitlines()]
    assert lines[0]["step"] == 1 and lines[0]["compile_s"] > 0  # what compiling cost is on record
    assert [x["step"] for x in lines[1:]] == [3]


@pytest.mark.parametrize(("algo", "steps", "setting", "hidden", "recorded"), [
    ("ihiql", 5_000, "auto", "32,32", "true"),  # long enough to pay for compiling
    ("ihiql", 4_999, "auto", "32,32", "false"),
    ("gcmbc", 5_000, "auto", "511,511", "true"),  # the widest compiled (a step small enough for any CPU)
    ("ihiql", 1_000_000, "auto", "512,512,512", "false"),  # OGBench's networks: no gain measured
    ("gcomar", 5_000, "auto", "32,32", "true"),  # its losses' noise is drawn outside the graph
    ("igcivl", 10, "true", "512", "true"),
    ("igcivl", 1_000_000, "false", "32,32", "false"),
])  # fmt: skip
def test_compile_auto_is_resolved_when_the_run_starts(algo, steps, setting, hidden, recorded, antmaze_2x4, tmp_path):
    """What ``train.compile`` did is in config.json, so a resumed run keeps it (whatever --steps it gets). These
    steps are small enough (batch × parameters) to compile on any CPU (``compile_gains``)."""
    config = TrainConfig(steps=steps, compile=setting, **TRAIN)
    run = start(algo, str(antmaze_2x4), tmp_path / "run", config, {"hidden": hidden})
    run.release()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["compile"] == recorded
    again = resume(tmp_path / "run", steps + 1)
    again.release()
    assert again.config.train.compile == recorded


def test_a_cpu_step_is_compiled_with_mangos_inductor_options(monkeypatch):
    """On a CPU inductor gets CPU_INDUCTOR_OPTIONS (results kept in memory, not recomputed in every LayerNorm pass);
    every option names a setting this torch's inductor has; other backends and CUDA get none of them."""
    import torch._inductor.config as inductor_config

    from mango_learn.training import compiled as compiled_module

    for name, value in compiled_module.CPU_INDUCTOR_OPTIONS.items():
        assert isinstance(getattr(inductor_config, name), int) and value >= 1, name
    calls = []
    monkeypatch.setattr(compiled_module.torch, "compile", lambda fn, **kwargs: calls.append(kwargs) or fn)
    compiled_module.compile_function(len, "cpu")
    compiled_module.compile_function(len, "cpu", "aot_eager")
    compiled_module.compile_function(len, "cuda", cuda_graphs=True)
    compiled_module.compile_function(len, "cuda")
    assert [c.get("options") for c in calls] == [compiled_module.CPU_INDUCTOR_OPTIONS, None, None, None]
    assert [c.get("mode") for c in calls] == [None, None, "reduce-overhead", None]
    assert [c.get("backend", "inductor") for c in calls] == ["inductor", "aot_eager", "inductor", "inductor"]
    assert all(c["fullgraph"] and c["dynamic"] is False for c in calls)


def test_compile_auto_compiles_only_where_it_is_measured_to_gain(monkeypatch, antmaze_2x4, tmp_path):
    """An AVX2-only CPU compiles steps up to the largest measured to gain (batch × parameters up to
    AVX2_COMPILE_MAX_WORK; larger ones are bound by their matmuls); AVX-512 and CUDA compile any step of narrow
    networks."""
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    assert resolve_compile("auto", 10_000, 256, "cpu", AVX2_COMPILE_MAX_WORK) == "true"
    assert resolve_compile("auto", 10_000, 256, "cpu", AVX2_COMPILE_MAX_WORK + 1) == "false"
    assert resolve_compile("auto", 10_000, 256, "cuda", 10**12) == "true"
    assert resolve_compile("true", 10, 512, "cpu", 10**12) == "true"
    assert not compile_gains("cpu", 0)
    # through start(), 2x4 at (256, 2×256): GCMBC (42 M) and IHIQL (205 M) compile, ICRL (465 M) does not
    for algo, recorded in (("gcmbc", "true"), ("ihiql", "true"), ("icrl", "false")):
        config = TrainConfig(steps=10_000, batch_size=256, compile="auto", seed=0)
        run = start(algo, str(antmaze_2x4), tmp_path / algo, config, {"hidden": "256,256"})
        run.release()
        assert json.loads((tmp_path / algo / "config.json").read_text())["train"]["compile"] == recorded, algo
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert resolve_compile("auto", 10_000, 256, "cpu", 10**12) == "true"
    assert resolve_compile("auto", 10_000, 512, "cpu", 10**12) == "false"


# The online learners (``ONLINE_AGENTS``: SAC, the ant expert's) meet the same contract on transitions of their own
# environment, the real online-ant-xy-v0 (``mango_learn.expert``), stepped with uniform random actions.
def _online_setup(algo, seed=0):
    from mango_learn.expert.ant import DirectionalAnt, env_rng
    from mango_learn.expert.training import Replay

    agent_cls = ONLINE_AGENTS[algo]
    torch.manual_seed(seed)
    agent = agent_cls(agent_cls.Config(hidden=(32, 32), precision="fp32"), obs_dim=29, action_dim=8)
    env, actions = DirectionalAnt(env_rng(seed, 0, 0)), np.random.default_rng(seed)
    replay, obs = Replay(64, 29, 8), env.reset()
    for _ in range(64):
        action = actions.uniform(-1, 1, 8)
        nxt, reward, terminated, truncated = env.step(action)
        replay.add(obs[None].astype(np.float32), action[None].astype(np.float32), np.float32([reward]),
                   np.float32([0.0 if terminated else 1.0]), nxt[None].astype(np.float32))  # fmt: skip
        obs = env.reset() if terminated or truncated else nxt
    optimizer = torch.optim.Adam(agent.trainable_parameters(), lr=agent.config.lr, foreach=True)
    return agent, optimizer, replay, torch.Generator().manual_seed(seed)


def _online_steps(agent, optimizer, replay, generator, n):
    out = []
    for _ in range(n):
        loss, metrics = agent.total_loss(replay.sample(16, generator), generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        agent.after_step()
        out.append((loss.detach(), metrics))
    return out


@pytest.mark.parametrize("algo", sorted(ONLINE_AGENTS))
def test_online_losses_shapes_and_learning(algo):
    agent, optimizer, replay, generator = _online_setup(algo)
    batch = replay.sample(16, generator)
    loss, metrics = agent.total_loss(batch, generator)
    assert loss.ndim == 0 and math.isfinite(float(loss.detach()))
    assert metrics and all(v.ndim == 0 and math.isfinite(float(v)) for v in metrics.values())
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    steps = _online_steps(agent, optimizer, replay, generator, 3)
    assert all(math.isfinite(float(loss)) for loss, _ in steps)
    changed = {k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])}
    assert any(k.startswith("actor.") for k in changed) and any(k.startswith("critic.") for k in changed)
    assert any(k.startswith("target_") for k in changed) and "log_alpha" in changed  # soft updates, temperature
    sampled, greedy = agent.act(batch.obs, generator), agent.act(batch.obs, deterministic=True)
    assert sampled.shape == greedy.shape == (16, 8) and float(sampled.abs().max()) <= 1.0
    assert torch.equal(greedy, agent.act(batch.obs, deterministic=True))


@pytest.mark.parametrize("algo", sorted(ONLINE_AGENTS))
def test_online_save_load_gives_the_same_actions(algo, tmp_path):
    from mango_learn.expert.ant import Expert
    from mango_learn.expert.training import expert_state
    from mango_learn.run_files import atomic_save, load_checkpoint

    agent, optimizer, replay, generator = _online_setup(algo)
    _online_steps(agent, optimizer, replay, generator, 2)
    atomic_save({"agent": agent.state_dict()}, tmp_path / "checkpoint.pt")
    again, *_ = _online_setup(algo, seed=1)  # other initial weights
    again.load_state_dict(load_checkpoint(tmp_path / "checkpoint.pt", "cpu", ("agent",))["agent"])
    obs = replay.sample(16, generator).obs
    assert torch.equal(again.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    # and through expert.pt, the file `mango-data collect` reads
    atomic_save(expert_state(agent, "online-ant-xy-v0", 2, 0, 0.0), tmp_path / "expert.pt")
    np.testing.assert_array_equal(Expert(tmp_path / "expert.pt").act(obs.numpy()),
                                  agent.act(obs, deterministic=True).numpy().astype(np.float64))  # fmt: skip


@pytest.mark.parametrize("algo", sorted(ONLINE_AGENTS))
def test_online_resume_equals_an_uninterrupted_run(algo, tmp_path):
    """Networks, Adam and the batch generator saved after 3 of 6 updates and loaded into a fresh learner continue
    exactly as the uninterrupted learner (``mango-learn expert train --resume`` checkpoints these, with its
    replay)."""
    from mango_learn.run_files import atomic_save, load_checkpoint

    straight = _online_setup(algo)
    _online_steps(*straight, 6)
    first = _online_setup(algo)
    _online_steps(*first, 3)
    agent, optimizer, _, generator = first
    atomic_save({"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "rng": generator.get_state()},
                tmp_path / "checkpoint.pt")  # fmt: skip
    state = load_checkpoint(tmp_path / "checkpoint.pt", "cpu", ("agent", "optimizer", "rng"))
    agent, optimizer, replay, generator = _online_setup(algo, seed=1)
    agent.load_state_dict(state["agent"])
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["rng"])
    replay.load(first[2].state())
    _online_steps(agent, optimizer, replay, generator, 3)
    a, b = straight[0].state_dict(), agent.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
