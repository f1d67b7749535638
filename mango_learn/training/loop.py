"""Training: a run started or resumed, the training loop, its checkpoints and exact resume
(``mango_learn.training.fitting`` puts them together as ``mango-learn fit``).

A run directory (``mango_learn.run_files``) holds ``config.json`` (the resolved config, the dataset's name and
``content_sha256``), ``metrics.jsonl`` (one JSON object per logged step), ``checkpoint.pt`` (the latest: parameters,
optimizer and RNG states; ``torch.load(weights_only=True)``) and ``checkpoints/step-N.pt`` every ``checkpoint_every``
steps. On CPU a resumed run equals an uninterrupted one bit for bit: the batch generator's state is part of the
checkpoint. The loop evaluates every ``eval_every`` steps with the evaluator it is given (it knows no simulator).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

import mango_data
from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_learn import run_files
from mango_learn import threads as torch_threads
from mango_learn.agents.base import Agent
from mango_learn.config import RunConfig, TrainConfig, build_config, get_agent_class, open_dataset, saved_config
from mango_learn.nets import native_bf16
from mango_learn.run_files import (
    CHECKPOINT,
    CLI_TERMS,
    CONFIG,
    METRICS,
    MetricsLog,
    RunLock,
    Terms,
    atomic_save,
    run_dir,
    write_json,
)
from mango_learn.sampler import Sampler
from mango_learn.training.compiled import CompiledStep, resolve_compile
from mango_learn.version import __version__

Progress = Callable[[int, int, dict[str, float]], None]  # (step, total steps, latest metrics)


@dataclass
class Run:
    path: Path
    config: RunConfig
    agent: Agent
    sampler: Sampler
    optimizers: dict[str, torch.optim.Optimizer]  # one Adam per optimizer group of the agent
    step: int
    dataset: dict  # {path, name, content_sha256}
    lock: RunLock | None = None  # the run directory's lock, held from start/resume until release()

    def release(self) -> None:
        """Let another process write this run directory."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None


Evaluator = Callable[[Run], dict[str, float]]  # scores of the run's current networks, e.g. {"eval/overall_success": …}


def resolve_device(name: str, terms: Terms = CLI_TERMS) -> torch.device:
    """``train.device`` (auto, cpu or cuda; checked where it entered) as a torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise MangoError(f"{terms.value('device', 'cuda')}: no CUDA device is available (torch.cuda.is_available() "
                         "is false)")  # fmt: skip
    return torch.device(name)


def _build(algo: str, ds: mango_data.Dataset, cfg: RunConfig, out: Path, terms: Terms = CLI_TERMS) -> Run:
    device = resolve_device(cfg.train.device, terms)
    # resolved by start and recorded: a resume keeps the run's own (a run recorded before threads existed: auto)
    torch.set_num_threads(cfg.train.threads or torch_threads.choose().threads)
    torch.manual_seed(cfg.train.seed)
    agent_cls = get_agent_class(algo)
    sampler = Sampler(ds, cfg.sampler, device, seed=cfg.train.seed + 1, global_views=agent_cls.global_views)
    agent = agent_cls(cfg.agent, sampler.dims).to(device)
    optimizers = {
        group: adam(params, cfg.agent.lr, device)
        for group, params in agent.optimizer_groups().items()
    }
    info = {
        "path": ds.root if "://" in ds.root else str(Path(ds.root).resolve()),
        "name": ds.manifest["name"],
        "content_sha256": ds.content_sha256,
        "env": (ds.manifest.get("dataset") or {}).get("env"),
        "factorization": ds.manifest["params"]["factorization"],
        "agents": ds.manifest["agents"],
        "state_dim": sampler.dims.state_dim,
        "joint_action_dim": sampler.dims.joint_action_dim,
        "image_size": sampler.dims.image_size,
        "image_fit": ds.manifest["params"].get("image_fit"),  # how its frames were made square (None: stretch)
        "global_cameras": sampler.global_cameras,
        "action_scale": sampler.action_scale.to_json() if sampler.action_scale is not None else None,
    }
    return Run(out, cfg, agent, sampler, optimizers, 0, info)


def adam(params: list[torch.nn.Parameter], lr: float, device: torch.device) -> torch.optim.Adam:
    """A plain Adam over ``params``: PyTorch's fused kernel on a CPU (one pass over each parameter's state: 5x
    faster than the foreach update at 1.5 M parameters on an AVX2 core), the foreach one elsewhere."""
    if device.type == "cpu":
        return torch.optim.Adam(params, lr=lr, fused=True)
    return torch.optim.Adam(params, lr=lr, foreach=True)


def start(
    algo: str,
    dataset: str,
    out: str | Path,
    train: TrainConfig,
    sets: dict[str, str] | None = None,
    force: bool = False,
    terms: Terms = CLI_TERMS,
) -> Run:
    """A new run at ``out``, locked until the run is released (``fit`` does). An existing run there is refused, or
    with ``force`` replaced (``mango_learn.run_files.new_run``: only a marked run holding only run files); anything
    else that is not an empty directory is refused, and nothing in it is touched. ``terms``: how errors name the
    caller's settings (the command's flags or ``fit``'s arguments)."""
    agent_cls = get_agent_class(algo)
    out = run_dir(out, terms.name("out"))
    with run_files.new_run(out, force, terms) as claim:
        ds = open_dataset(dataset)
        cfg = build_config(algo, agent_cls, ds.manifest, sets or {}, train)
        cfg.train = replace(cfg.train, threads=torch_threads.choose(cfg.train.threads).threads)
        run = _build(algo, ds, cfg, out, terms)
        widest = max(getattr(cfg.agent, "hidden", ()) or (0,))
        work = cfg.train.batch_size * sum(p.numel() for p in run.agent.trainable_parameters())
        cfg.train = replace(cfg.train, compile=resolve_compile(cfg.train.compile, cfg.train.steps, widest,
                                                               run.sampler.device.type, work))  # fmt: skip
        claim.clear()
        write_json(out / CONFIG, {**run_files.marker("fit"), "mango_learn": __version__, "dataset": run.dataset,
                                  **cfg.to_json()})  # fmt: skip
    run.lock = claim.lock
    return run


def resume(out: str | Path, steps: int | None = None, algo: str | None = None, terms: Terms = CLI_TERMS) -> Run:
    """Reopen the run at ``out`` from its latest checkpoint, optionally with a new total of ``steps`` (a count,
    checked where it entered: ``fit`` or the command line)."""
    out = run_dir(out, terms.name("out"))
    if not files.exists(out / CONFIG) and os.path.isdir(out):
        raise MangoError(f"{out}: no run to resume (no {CONFIG})")
    if not os.path.isdir(out):
        raise MangoError(f"{out}: no run to resume (no such directory)")
    lock = RunLock(out, terms)
    try:
        saved = run_files.read_config(out)
        saved_algo, cfg, record = saved_config(out, saved)
        if algo is not None and algo != saved_algo:
            raise MangoError(f"{out}: holds a {saved_algo} run, not {algo}")
        algo = saved_algo
        ds = open_dataset(record["path"])
        if ds.content_sha256 != record["content_sha256"]:
            raise MangoError(f"{ds.root}: content_sha256 {ds.content_sha256[:12]}… differs from the one {out} was "
                             f"trained on ({record['content_sha256'][:12]}…)")  # fmt: skip
        if steps is not None:
            cfg.train = replace(cfg.train, steps=steps)
        run = _build(algo, ds, cfg, out, terms)
        ckpt_path = out / CHECKPOINT
        if files.exists(ckpt_path):
            ckpt = run_files.load_checkpoint(ckpt_path, run.sampler.device,
                                             ("step", "agent", "optimizers", "sampler_rng"))  # fmt: skip
            try:
                run.agent.load_state_dict(ckpt["agent"])
                for group, optimizer in run.optimizers.items():
                    optimizer.load_state_dict(ckpt["optimizers"][group])
                run.sampler.generator.set_state(ckpt["sampler_rng"].cpu() if run.sampler.device.type == "cpu"
                                                else ckpt["sampler_rng"])  # fmt: skip
                run.step = numbers.integer(ckpt["step"], f"{ckpt_path}: step", 0)
            except (RuntimeError, KeyError, ValueError, TypeError, AttributeError) as exc:
                raise MangoError(f"{ckpt_path}: does not fit the run's {algo} networks ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None  # fmt: skip
        run_files.truncate_metrics(out / METRICS, run.step)
        if steps is not None:
            write_json(out / CONFIG, {**saved, **run_files.marker("fit"), "train": asdict(cfg.train)})
    except BaseException:
        lock.release()
        raise
    run.lock = lock
    return run


def train(run: Run, progress: Progress | None = None, evaluator: Evaluator | None = None) -> dict[str, float]:
    """Train ``run`` up to ``run.config.train.steps``; returns the last logged metrics. Every ``eval_every`` steps
    (and at the last) ``evaluator(run)`` scores the current networks and its scores are logged; it must leave the
    training state as it found it (``mango_learn.training.fitting.evaluate_in_simulator`` does)."""
    tc = run.config.train
    if tc.eval_every and evaluator is None:
        raise MangoError(f"train.eval_every {tc.eval_every}: give the training loop an evaluator "
                         "(mango_learn.fit evaluates in the simulator)")  # fmt: skip
    agent, sampler, optimizers = run.agent, run.sampler, run.optimizers
    autocast = (
        torch.autocast(device_type=sampler.device.type, dtype=torch.bfloat16)
        if tc.precision == "bf16"
        else contextlib.nullcontext()
    )
    kind = type(agent)
    last: dict[str, float] = {}
    agent.train()
    compiled = CompiledStep(agent, optimizers, sampler, tc.batch_size, tc.precision) if tc.compile == "true" else None
    with MetricsLog(run.path / METRICS) as log:
        while run.step < tc.steps:
            if compiled is not None:
                first = compiled.compile_seconds is None
                loss, metrics = compiled()
                if first:  # what compiling cost (or loading inductor's cache), once per process
                    log.write({"step": run.step + 1, "compile_s": round(compiled.compile_seconds or 0.0, 2)})
            else:
                batch = sampler.sample(tc.batch_size, kind.hierarchical, kind.global_views)
                loss, metrics = gradient_step(agent, optimizers, batch, autocast)
            run.step += 1
            final = run.step == tc.steps
            if run.step % tc.log_every == 0 or final:
                last = {k: float(v.detach()) for k, v in metrics.items()}
                log.write({"step": run.step, "loss": float(loss.detach()), **last})
            if tc.eval_every and (run.step % tc.eval_every == 0 or final):
                scores = evaluator(run)
                last = {**last, **scores}
                log.write({"step": run.step, **scores})
            if progress is not None and (run.step % 10 == 0 or final):
                progress(run.step, tc.steps, last)
            if run.step % tc.checkpoint_every == 0 or final:
                save_checkpoint(run, periodic=run.step % tc.checkpoint_every == 0)
    return last


def gradient_step(
    agent: Agent, optimizers: dict[str, torch.optim.Optimizer], batch: Any, autocast: Any = None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One gradient step: every update the agent yields, minimized in order by its group's optimizer, then the
    agent's target updates. Returns the summed loss and all metrics."""
    autocast = autocast if autocast is not None else contextlib.nullcontext()
    with autocast:
        batch = agent.encode(batch)
    updates = agent.updates(batch)
    total: torch.Tensor | None = None
    metrics: dict[str, torch.Tensor] = {}
    while True:
        with autocast:
            item = next(updates, None)
        if item is None:
            break
        group, loss, info = item
        optimizer = optimizers[group]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        agent.clip_gradients(group, [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None])
        optimizer.step()
        total = loss.detach() if total is None else total + loss.detach()
        metrics.update(info)
    agent.after_step()
    assert total is not None, "an agent's updates() yielded nothing"
    return total, metrics


def save_checkpoint(run: Run, periodic: bool = False) -> None:
    state = {
        "step": run.step,
        "algo": run.config.algo,
        "agent": run.agent.state_dict(),
        "optimizers": {group: opt.state_dict() for group, opt in run.optimizers.items()},
        "sampler_rng": run.sampler.generator.get_state(),
    }
    atomic_save(state, run.path / CHECKPOINT)
    if periodic:
        path = run_files.periodic_checkpoint(run.path, run.step)
        files.make_dirs(path.parent)
        atomic_save(state, path)


def describe(run: Run) -> str:
    """What is about to be trained, with the dataset recipe's overrides that took effect spelled out (none: no
    second line)."""
    c = run.config
    overrides = ", ".join(f"{k}={v}" for k, v in c.overrides.items())
    agents = run.sampler.dims.n_agents
    return (
        f"{c.algo} on {run.dataset['name']} ({agents} agent{'s' * (agents != 1)}, {run.sampler.n_rows:,} rows) "
        f"on {run.sampler.device}, {c.train.precision}{', compiled step' if c.train.compile == 'true' else ''}, "
        f"step {run.step} → {c.train.steps:,}, batch {c.train.batch_size}, "
        f"{c.train.threads} torch thread{'s' * (c.train.threads != 1)}"
        + (f"\noverrides from the dataset's recipe: {overrides}" if overrides else "")
        + ("\nnote: bf16 is emulated here (a CPU without AMX or AVX512-BF16): fp32 trains faster on this machine"
           if c.train.precision == "bf16" and not native_bf16(run.sampler.device) else "")
    )
