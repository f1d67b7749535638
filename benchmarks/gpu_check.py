"""GPU check (``benchmarks/gpu_check.sh`` runs it): every algorithm's losses and one gradient step on the GPU against
the CPU on the same batch and parameters, then gradient steps/s on the GPU with the data resident there.

- Data: an OGBench-layout antmaze file (values drawn at random, layout exact: ``tests/helpers.uneven_episodes``),
  ``--episodes`` × 1001 rows, converted under 2x4 — speed does not depend on the values, and no simulator is needed.
- Correctness: a small agent (hidden 64, batch 64) built on the CPU and copied to the GPU; one CPU batch, copied;
  ``total_loss`` on both and then one ``gradient_step`` on both; the largest relative differences of the losses and of
  the updated parameters (TF32 off). GCOMAR draws its CQL/CEM noise from the device's generator, so only its
  deterministic parts can agree: its losses are compared with a loose tolerance.
- Speed: ``training.loop`` itself (sampling on the GPU, the loss, backward, Adam, targets) at batch 1024 with
  OGBench's 3×512 networks, fp32 and bf16, eager, and for IHIQL and GCMBC with ``compile``: the whole step as one
  graph (``mango_learn.training.compiled``, CUDA graphs); every algorithm's compiled step is first checked against
  eager steps on the device.

One JSON object on stdout (or ``--out``); progress on stderr.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch


def log(message: str) -> None:
    print(f"[gpu check] {message}", file=sys.stderr, flush=True)


def to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, torch.Generator):
        return torch.Generator(device=device).manual_seed(0)
    if dataclasses.is_dataclass(batch):
        return dataclasses.replace(batch, **{f.name: to_device(getattr(batch, f.name), device)
                                             for f in dataclasses.fields(batch)})  # fmt: skip
    return batch


def max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| over max |b| (elementwise ratios blow up on entries near 0)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / (b.abs().max() + 1e-12)) if a.numel() else 0.0


def dataset(workdir: Path, episodes: int) -> Path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mango_data.convert.joint import ConvertOptions, convert
    from tests.helpers import uneven_episodes

    out = workdir / f"random-{episodes}x1001-2x4"
    if not out.exists():
        src = uneven_episodes(workdir / f"random-{episodes}x1001.npz", [1001] * episodes)
        convert(src, out, ConvertOptions("2x4"))
    return out


def correctness(algo: str, data: Path, workdir: Path, device: torch.device) -> dict[str, Any]:
    from mango_learn.config import TrainConfig
    from mango_learn.training.loop import gradient_step, start

    run = start(algo, str(data), workdir / f"check-{algo}", TrainConfig(steps=1, batch_size=64, device="cpu"),
                {"hidden": "64,64"}, force=True)  # fmt: skip
    kind = type(run.agent)
    batch = run.sampler.sample(64, kind.hierarchical, kind.global_views)
    gpu_agent = copy.deepcopy(run.agent).to(device)
    gpu_batch = to_device(batch, device)
    loss_cpu, metrics_cpu = run.agent.total_loss(batch)
    loss_gpu, metrics_gpu = gpu_agent.total_loss(gpu_batch)
    loss_diff = max(max_rel(metrics_gpu[k], metrics_cpu[k]) for k in metrics_cpu)
    optimizers = {g: torch.optim.Adam(p, lr=run.optimizers[g].param_groups[0]["lr"])
                  for g, p in gpu_agent.optimizer_groups().items()}  # fmt: skip
    gradient_step(run.agent, run.optimizers, batch)
    gradient_step(gpu_agent, optimizers, gpu_batch)
    cpu_state, gpu_state = run.agent.state_dict(), gpu_agent.state_dict()
    param_diff = max(max_rel(gpu_state[k], cpu_state[k]) for k in cpu_state if cpu_state[k].is_floating_point())
    stochastic = algo == "gcomar"
    tolerance = 0.5 if stochastic else 1e-3
    ok = math.isfinite(float(loss_gpu)) and loss_diff < tolerance and (stochastic or param_diff < 1e-2)
    return {"algo": algo, "loss_cpu": float(loss_cpu), "loss_gpu": float(loss_gpu), "max_rel_diff_losses": loss_diff,
            "max_rel_diff_params_after_step": param_diff, "tolerance": tolerance, "ok": bool(ok)}  # fmt: skip


def compiled_check(algo: str, data: Path, workdir: Path, device: torch.device) -> dict[str, Any]:
    """Three compiled steps (``training.compiled``: one graph, CUDA graphs on the GPU) against three eager ones
    from the same seed on the device: the largest relative difference of the parameters."""
    from mango_learn.config import TrainConfig
    from mango_learn.training.compiled import CompiledStep
    from mango_learn.training.loop import gradient_step, start

    config = TrainConfig(steps=3, batch_size=64, device=device.type, compile="false", seed=1)
    runs = [start(algo, str(data), workdir / f"compiled-{algo}-{k}", config, {"hidden": "64,64"}, force=True)
            for k in range(2)]  # fmt: skip
    kind = type(runs[0].agent)
    for _ in range(3):
        gradient_step(runs[0].agent, runs[0].optimizers, runs[0].sampler.sample(64, kind.hierarchical,
                                                                                 kind.global_views))  # fmt: skip
    step = CompiledStep(runs[1].agent, runs[1].optimizers, runs[1].sampler, 64)
    for _ in range(3):
        step()
    eager, compiled = runs[0].agent.state_dict(), runs[1].agent.state_dict()
    diff = max(float(((compiled[k] - eager[k]).abs() / (eager[k].abs() + 1e-3)).max()) for k in eager)
    for run in runs:
        run.release()
    return {"algo": algo, "compiled_vs_eager_max_rel_diff": diff, "compile_s": round(step.compile_seconds or 0, 1),
            "ok": diff < 1e-3}  # fmt: skip


def speed(algo: str, data: Path, workdir: Path, device: torch.device, precision: str, compiled: bool,
          steps: int) -> dict[str, Any]:  # fmt: skip
    from mango_learn.config import TrainConfig
    from mango_learn.training.loop import start, train

    config = TrainConfig(steps=5, batch_size=1024, device=device.type, precision=precision, compile=compiled,
                         log_every=10**9, checkpoint_every=10**9)  # fmt: skip
    run = start(algo, str(data), workdir / f"speed-{algo}", config, {"hidden": "512,512,512"}, force=True)
    train(run)  # warm-up (and compilation)
    torch.cuda.synchronize() if device.type == "cuda" else None
    run.config = dataclasses.replace(run.config, train=dataclasses.replace(run.config.train, steps=5 + steps))
    start_s = time.perf_counter()
    train(run)
    torch.cuda.synchronize() if device.type == "cuda" else None
    rate = steps / (time.perf_counter() - start_s)
    log(f"{algo} {precision}{' compiled' if compiled else ''}: {rate:.1f} steps/s")
    return {"algo": algo, "precision": precision, "compile": compiled, "steps_per_s": round(rate, 2)}


def main(argv: list[str] | None = None) -> None:
    from mango_learn.agents import AGENTS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-gpu-check"))
    p.add_argument("--episodes", type=int, default=100, help="dataset episodes of 1001 rows")
    p.add_argument("--steps", type=int, default=200, help="timed steps per algorithm")
    p.add_argument("--algos", default=",".join(AGENTS))
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("gpu check: no CUDA device (torch.cuda.is_available() is false)")
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    args.workdir.mkdir(parents=True, exist_ok=True)
    data = dataset(args.workdir, args.episodes)
    algos = args.algos.split(",")
    result: dict[str, Any] = {"benchmark": "gpu_check", "device": str(device), "torch": torch.__version__,
                              "gpu": torch.cuda.get_device_name() if device.type == "cuda" else None,
                              "checks": [], "speed": []}  # fmt: skip
    for algo in algos:
        result["checks"].append(correctness(algo, data, args.workdir, device))
        log(json.dumps(result["checks"][-1]))
    for algo in algos:
        for precision in ("fp32", "bf16"):
            result["speed"].append(speed(algo, data, args.workdir, device, precision, False, args.steps))
    for algo in algos:  # the compiled paths: every one against eager steps on the device
        result["checks"].append(compiled_check(algo, data, args.workdir, device))
        log(json.dumps(result["checks"][-1]))
    for algo in [a for a in ("ihiql", "gcmbc") if a in algos]:  # and the speed of two (compiling takes time)
        for precision in ("fp32", "bf16"):
            result["speed"].append(speed(algo, data, args.workdir, device, precision, True, args.steps))
    ihiql = [s["steps_per_s"] for s in result["speed"] if s["algo"] == "ihiql"]
    result["goal"] = {"ihiql_2x4_steps_per_s": 1000, "best_ihiql": max(ihiql) if ihiql else None}
    result["all_checks_ok"] = all(c["ok"] for c in result["checks"])
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
