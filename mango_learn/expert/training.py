"""`mango-learn expert train`: the directional ant expert that drives OGBench's ant data collection, trained by SAC
(``mango_learn.agents.sac``) on ``online-ant-xy-v0`` the way OGBench's ``data_gen_scripts/main_sac.py`` does.

``online-ant-xy-v0`` is the ``ogbench`` package's ``online-ant-v0`` (its maze ant without the maze: 10 Hz, gear 30,
restricted joint ranges; it terminates when the torso leaves z ∈ [0.2, 1]; 1000-step time limit) seen through
OGBench's directional wrapper: the observation is the ant's state without xy (27) plus a unit direction z (2), the
reward is the torso's displacement along z, and z is redrawn every 100 steps. Mango draws z from its own seeded
generator instead of NumPy's global one (the wrapper's only difference), so a run is reproducible.

Loop (OGBench's): ``seed_steps`` uniform random actions, then one SAC update per environment step on a uniform
batch from the replay buffer (every transition is kept: 400k of them). ``envs`` copies of the environment step in
lockstep with one batched policy call; each env step still gets one update.

A run directory holds ``config.json``, ``metrics.jsonl`` (training metrics and evaluations), ``checkpoint.pt``
(networks, optimizer, replay buffer, generator: ``torch.load(weights_only=True)``) and ``expert.pt``, the small file
``mango-data collect`` loads (the actor's weights and the provenance, read by ``mango_data.sim.actor``). At every
checkpoint the running episodes are cut (as a time limit: bootstrapped) and the environments are reseeded from (seed,
env, checkpoint index), so a run resumed from a checkpoint is the same, bit for bit on CPU, as one that never stopped.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_learn import ranges, run_files
from mango_learn import threads as torch_threads
from mango_learn.agents.sac import SAC, SACConfig, Transitions, resolve_precision
from mango_learn.config import parse_value
from mango_learn.expert.ant import DirectionalAnt, env_rng, evaluate_expert
from mango_learn.run_files import CHECKPOINT, CONFIG, EXPERT, METRICS, atomic_save, truncate_metrics, write_json
from mango_learn.settings import COMPILE_MIN_STEPS, EXPERT_ENV, ExpertConfig
from mango_learn.training.compiled import CompiledSACUpdate
from mango_learn.version import __version__

COMPILE_BACKEND = "inductor"  # torch.compile's backend for compile=true (the tests trace with "aot_eager")

Progress = Callable[[int, int, dict[str, float]], None]


class Replay:
    """Every transition, preallocated as torch tensors; uniform batches from a torch generator."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int) -> None:
        self.obs = torch.zeros(capacity, obs_dim)
        self.action = torch.zeros(capacity, action_dim)
        self.reward = torch.zeros(capacity)
        self.mask = torch.zeros(capacity)
        self.next_obs = torch.zeros(capacity, obs_dim)
        self.size = 0

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, mask: np.ndarray, next_obs: np.ndarray
            ) -> None:  # fmt: skip
        n = len(obs)
        s = slice(self.size, self.size + n)
        self.obs[s] = torch.from_numpy(obs)
        self.action[s] = torch.from_numpy(action)
        self.reward[s] = torch.from_numpy(reward)
        self.mask[s] = torch.from_numpy(mask)
        self.next_obs[s] = torch.from_numpy(next_obs)
        self.size += n

    def indices(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """A batch's rows, uniform over the filled ones: the replay's only random draw."""
        return torch.randint(self.size, (batch_size,), generator=generator)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The stored tensors, whole (capacity rows), in ``Transitions``' field order."""
        return self.obs, self.action, self.reward, self.mask, self.next_obs

    @staticmethod
    def gather(stored: tuple[torch.Tensor, ...], index: torch.Tensor) -> Transitions:
        """The rows ``index`` of ``tensors()`` (``stored``; also inside the compiled update's graph)."""
        return Transitions(*(t[index] for t in stored))

    def sample(self, batch_size: int, generator: torch.Generator) -> Transitions:
        return self.gather(self.tensors(), self.indices(batch_size, generator))

    def state(self) -> dict[str, torch.Tensor]:
        n = self.size
        return {"obs": self.obs[:n], "action": self.action[:n], "reward": self.reward[:n], "mask": self.mask[:n],
                "next_obs": self.next_obs[:n]}  # fmt: skip

    def load(self, state: dict[str, torch.Tensor]) -> None:
        n = len(state["obs"])
        for key, value in state.items():
            getattr(self, key)[:n] = value
        self.size = n


@dataclass
class ExpertRun:
    path: Path
    config: ExpertConfig
    sac: SAC
    optimizer: torch.optim.Optimizer
    replay: Replay
    generator: torch.Generator
    step: int


def train_expert(
    out: str | Path,
    config: ExpertConfig | None = None,
    sac_config: SACConfig | None = None,
    resume: bool = False,
    force: bool = False,
    progress: Progress | None = None,
) -> ExpertRun:
    """Train (or resume) the expert in ``out`` until ``config.steps``; writes ``expert.pt`` at every checkpoint. The
    run directory is locked while it trains; ``force`` replaces only an expert or fit run
    (``mango_learn.run_files``)."""
    out = run_files.run_dir(out)
    if config is not None:
        ranges.check_config(config, "expert")
    if sac_config is not None:
        ranges.check_config(sac_config, "sac")
    if resume:
        if not os.path.isdir(out):
            raise MangoError(f"{out}: no expert run to resume (no such directory)")
        lock = run_files.RunLock(out)
        try:
            run = _load(out, config)
        except BaseException:
            lock.release()
            raise
    else:
        config = config or ExpertConfig()
        if config.env != EXPERT_ENV:
            raise MangoError(f"expert.env {config.env!r}: only {EXPERT_ENV} is known")
        if config.checkpoint_every % config.envs or config.eval_every % config.envs:
            raise MangoError(f"expert.envs {config.envs}: must divide expert.checkpoint_every "
                             f"({config.checkpoint_every}) and expert.eval_every ({config.eval_every})")
        with run_files.new_run(out, force) as claim:
            claim.clear()
            run = _new(out, config, sac_config or SACConfig())
        lock = claim.lock
    try:
        _train(run, progress)
    finally:
        lock.release()
    return run


def _new(out: Path, config: ExpertConfig, sac_config: SACConfig) -> ExpertRun:
    if config.compile == "auto":
        config = replace(config, compile="true" if config.steps >= COMPILE_MIN_STEPS else "false")
    config = replace(config, threads=torch_threads.choose(config.threads).threads)
    sac_config = replace(sac_config, precision=resolve_precision(sac_config.precision))  # recorded resolved
    torch.manual_seed(config.seed)
    sac = SAC(sac_config, obs_dim=29, action_dim=8)
    write_json(out / CONFIG, {**run_files.marker("expert"), "expert": asdict(config), "sac": asdict(sac_config),
                              "mango_learn": __version__})  # fmt: skip
    files.write_atomic(out / METRICS, b"")
    return _assemble(out, config, sac)


def _assemble(out: Path, config: ExpertConfig, sac: SAC) -> ExpertRun:
    optimizer = torch.optim.Adam(sac.trainable_parameters(), lr=sac.config.lr, foreach=True)
    generator = torch.Generator().manual_seed(config.seed)
    return ExpertRun(out, config, sac, optimizer, Replay(config.steps + config.envs, 29, 8), generator, 0)


def _load(out: Path, override: ExpertConfig | None) -> ExpertRun:
    if not files.exists(out / CONFIG) or not files.exists(out / CHECKPOINT):
        missing = CONFIG if not files.exists(out / CONFIG) else CHECKPOINT
        raise MangoError(f"{out}: no expert run to resume ({missing} is missing)")
    saved = run_files.read_config(out)
    where = str(out / CONFIG)
    recorded = saved.get("expert")
    if isinstance(recorded, dict) and "compile" not in recorded:  # a run from before compile=: it ran eagerly
        recorded = {**recorded, "compile": "false"}
    config = ranges.build(ExpertConfig, recorded, f"{where}: expert")
    sac_config = ranges.build(SACConfig, saved.get("sac"), f"{where}: sac")
    state = run_files.load_checkpoint(out / CHECKPOINT, "cpu", ("step", "sac", "optimizer", "generator", "replay"))
    if override is not None and override.steps != config.steps:
        config = replace(config, steps=override.steps)
        write_json(out / CONFIG, {**saved, **run_files.marker("expert"), "expert": asdict(config)})
    sac = SAC(sac_config, obs_dim=29, action_dim=8)
    run = _assemble(out, config, sac)
    try:
        sac.load_state_dict(state["sac"])
        run.optimizer.load_state_dict(state["optimizer"])
        run.generator.set_state(state["generator"])
        run.replay.load(state["replay"])
        run.step = numbers.integer(state["step"], f"{out / CHECKPOINT}: step", 0)
    except (RuntimeError, KeyError, ValueError, TypeError, AttributeError) as exc:
        raise MangoError(f"{out / CHECKPOINT}: does not fit the expert's networks ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None  # fmt: skip
    truncate_metrics(out / METRICS, run.step)
    return run


def _train(run: ExpertRun, progress: Progress | None) -> None:
    c, sac = run.config, run.sac
    torch.set_num_threads(c.threads or torch_threads.choose().threads)
    segment = run.step // c.checkpoint_every
    envs = [DirectionalAnt(env_rng(c.seed, k, segment)) for k in range(c.envs)]
    obs = np.stack([e.reset() for e in envs]).astype(np.float32)
    action_rng = torch.Generator().manual_seed(c.seed * 1_000_003 + segment)
    last: dict[str, float] = {}
    returns: list[float] = []
    episode_return = np.zeros(c.envs)
    compiled = None
    if c.compile == "true":
        compiled = CompiledSACUpdate(sac, run.optimizer, run.replay, c.batch_size, run.generator, COMPILE_BACKEND)
    start = time.perf_counter()
    with run_files.MetricsLog(run.path / METRICS) as log:
        while run.step < c.steps:
            n = min(c.envs, c.steps - run.step)
            if run.step < c.seed_steps:
                action = torch.rand(c.envs, 8, generator=action_rng) * 2 - 1
            else:
                sac.eval()
                action = sac.act(torch.from_numpy(obs), action_rng).clamp(-1, 1)
                sac.train()
            action_np = action.numpy().astype(np.float64)
            next_obs = np.empty_like(obs)
            reward = np.zeros(c.envs, np.float32)
            mask = np.ones(c.envs, np.float32)
            reset_obs = obs.copy()
            for k, env in enumerate(envs[:n]):
                nxt, r, terminated, truncated = env.step(action_np[k])
                next_obs[k], reward[k], mask[k] = nxt, r, 0.0 if terminated else 1.0
                episode_return[k] += r
                reset_obs[k] = nxt
                if terminated or truncated:
                    returns.append(float(episode_return[k]))
                    episode_return[k] = 0.0
                    reset_obs[k] = env.reset()
            run.replay.add(obs[:n], action.numpy()[:n], reward[:n], mask[:n], next_obs[:n])
            obs = reset_obs
            for _ in range(n):
                run.step += 1
                if run.replay.size >= c.seed_steps:
                    if compiled is not None:
                        first = compiled.compile_seconds is None
                        loss, metrics = compiled()
                        if first:
                            log.write({"step": run.step, "compile_s": round(compiled.compile_seconds or 0.0, 2)})
                            start += compiled.compile_seconds or 0.0  # steps_per_s leaves the compile out
                    else:
                        loss, metrics = sac.total_loss(run.replay.sample(c.batch_size, run.generator), run.generator)
                        run.optimizer.zero_grad(set_to_none=True)
                        loss.backward()
                        run.optimizer.step()
                        sac.after_step()
                    if run.step % c.log_every == 0:
                        last = {k: float(v) for k, v in metrics.items()}
                        if returns:
                            last["episode_return"] = float(np.mean(returns[-10:]))
                        last["steps_per_s"] = c.log_every / max(time.perf_counter() - start, 1e-9)
                        start = time.perf_counter()
                        log.write({"step": run.step, **last})
                if run.step % c.eval_every == 0 or run.step == c.steps:
                    scores = evaluate_expert(sac, c.eval_episodes, seed=run.step)
                    last.update(scores)
                    log.write({"step": run.step, **scores})
                if progress is not None and (run.step % 100 == 0 or run.step == c.steps):
                    progress(run.step, c.steps, last)
            if run.step % c.checkpoint_every < c.envs or run.step == c.steps:
                save(run, last)
                segment = run.step // c.checkpoint_every
                for k, env in enumerate(envs):  # cut the episodes so a resumed run is the same run
                    env.reseed(env_rng(c.seed, k, segment))
                obs = np.stack([e.reset() for e in envs]).astype(np.float32)
                episode_return[:] = 0.0
                action_rng.manual_seed(c.seed * 1_000_003 + segment)


def save(run: ExpertRun, last: dict[str, float]) -> None:
    state = {
        "step": run.step,
        "sac": run.sac.state_dict(),
        "optimizer": run.optimizer.state_dict(),
        "generator": run.generator.get_state(),
        "replay": run.replay.state(),
    }
    atomic_save(state, run.path / CHECKPOINT)
    expert = expert_state(run.sac, run.config.env, run.step, run.config.seed,
                          float(last.get("eval/speed", float("nan"))))  # fmt: skip
    atomic_save(expert, run.path / EXPERT)


def expert_state(sac: SAC, env: str, step: int, seed: int, eval_speed: float) -> dict[str, Any]:
    """What ``expert.pt`` holds: the actor's weights, its shape, and where it came from."""
    return {
        "actor": {k: v.clone() for k, v in sac.actor.state_dict().items()},
        "hidden": list(sac.config.hidden),
        "obs_dim": sac.obs_dim,
        "action_dim": sac.action_dim,
        "env": env,
        "step": step,
        "seed": seed,
        "eval_speed": eval_speed,
        "mango_learn": __version__,
    }


def parse_config(sets: dict[str, str], base: ExpertConfig) -> tuple[ExpertConfig, SACConfig]:
    """``--set key=value`` for any ExpertConfig or SACConfig field."""
    expert, sac = asdict(base), asdict(SACConfig())
    for key, raw in sets.items():
        target = expert if key in expert else sac if key in sac else None
        if target is None:
            raise MangoError(f"--set {key}: unknown field; known: {', '.join([*expert, *sac])}")
        target[key] = parse_value(key, raw, ranges.hints(ExpertConfig if target is expert else SACConfig)[key])
    return ExpertConfig(**expert), SACConfig(**sac)
