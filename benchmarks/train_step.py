"""Benchmark of mango-learn's training step and sampler on antmaze-sized Mango datasets, against a matmul-FLOP limit.

What is measured:

- The datasets: an OGBench-format antmaze source of 1000 episodes of 1001 rows by default, built the way
  ``benchmarks/convert.py`` builds it (its ``source_file``: a small block of real simulated episodes, tiled), converted
  with ``mango_data.convert.joint.convert`` into one Mango dataset per factorization (2x4 and 4x2 by default).
  Everything is cached in the work directory, so reruns skip building.
- Gradient steps/s, for every algorithm of ``mango_learn.agents.AGENTS`` x factorization x precision (fp32, bf16):
  a run made by ``training.loop.start`` (batch 1024, default networks: hidden 512,512,512), warmed up with 3 steps
  of ``mango_learn.training.loop.train``, then ``--steps`` more steps of ``train`` itself (its total raised with
  ``dataclasses.replace``), so the timed loop is exactly the one users run: sampling, the loss, backward, Adam, target
  updates and the metrics line at the last step. The time stops when ``train`` reports the last step, before it writes
  the final checkpoint (a 1M-step run writes one every 100k steps); ``wall_with_checkpoint_s`` includes it.
- The limit (``limit_steps_per_s``): this device's measured matmul rate (``torch.bmm`` of [2, 1024, 512] x
  [2, 512, 512], fp32 and bf16, best of 3 rounds) over the matmul FLOPs of one gradient step. The FLOPs are counted
  from the networks' layer sizes and the evaluations each loss makes (``EVALUATIONS``, read from the agent files):
  2·M·B·in·out for the forward pass of every stacked Linear layer of M members on B rows, once more for the weight
  gradient when the network is trained, and once more for the input gradient where a gradient flows through it (so
  3x forward for a trained network, 1x for one evaluated without gradient), plus ICRL's B x B logits ``bmm``
  (forward and both input gradients). The CTDE and offline-MARL agents (hiql-ctde, gcivl-ctde, gcomiga, gcomar:
  ``flops_source`` says so) take their count from ``torch.utils.flop_counter`` on one real step instead (OMAR's CQL
  and CEM samples make a hand count fragile). ``flops_counted`` is ``torch.utils.flop_counter`` on one real step, as
  a check;
  ``flops_per_step_3x_all`` is the cruder 3x-forward-of-everything count. ``ratio_to_limit = measured / limit``.
- The sampler: batches/s and ms per batch of ``Sampler.sample(1024, hierarchical=...)`` (IHIQL's sampler config),
  2000 timed calls after 50 warm-up calls, on each dataset, with and without HIQL's subgoals; eager, and compiled
  (``Sampler.batch_from`` under ``torch.compile``: the batch as the compiled step builds it). Two limits:
  ``gather_limit_ms``, one ``index_select`` of the batch's bytes as 1024 long rows, and ``row_gather_limit_ms``,
  plain ``index_select`` calls of as many random rows of each table as the batch reads (``row_gather_limit``).

``reference`` holds OGBench's numbers on this CPU and the goals. One JSON object goes to stdout; progress goes to
stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import nn

BATCH = 1024
WARMUP_STEPS = 3
SAMPLER_CALLS = 2000
SAMPLER_WARMUP = 50
MATMUL_SHAPE = (2, 1024, 512, 512)  # [members, rows, in] x [members, in, out]
PRECISIONS = ("fp32", "bf16")
FACTORIZATIONS = ("2x4", "4x2")
REFERENCE = {
    "ogbench_jax_single_agent_steps_per_s": {"hiql": [2.1, 3.3], "gcbc": 55.0},
    "ogbench_numpy_hgcdataset_hiql_batch_1024_of_1m_rows_ms": 1.28,
    "goal": {"ihiql_2x4_steps_per_s": 3.0, "multi_agent_batch_ms": 0.43},
}


def log(message: str) -> None:
    print(f"[bench train_step] {message}", file=sys.stderr, flush=True)


def convert_benchmark() -> ModuleType:
    """``benchmarks/convert.py`` as a module (for its ``source_file``)."""
    path = Path(__file__).resolve().with_name("convert.py")
    spec = importlib.util.spec_from_file_location("mango_bench_convert", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def mango_dataset(workdir: Path, source: Path, factorization: str, tag: str) -> Path:
    """The source converted with ``factorization`` (cached; ``convert`` renames a finished output into place)."""
    import mango_data
    from mango_data.convert.joint import ConvertOptions, convert

    out = workdir / f"mango-{tag}-{factorization}"
    if out.exists():
        try:
            mango_data.open(str(out))
            log(f"reusing dataset {out}")
            return out
        except Exception as error:  # a stale or foreign directory: rebuild it
            log(f"rebuilding {out} ({error})")
    log(f"converting {source.name} with factorization {factorization} into {out}")
    start = time.perf_counter()
    convert(source, out, ConvertOptions(factorization=factorization, force=True))
    log(f"converted in {time.perf_counter() - start:.1f}s")
    return out


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --- the FLOP limit ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of one of the agent's networks on all its members and B rows, in one gradient step."""

    net: str  # attribute of the agent
    trained: bool  # the network's weights get gradients from this evaluation
    input_grad: bool = False  # a gradient flows back into its input (so even the first layer's dX is computed)
    what: str = ""


def evaluations(algo: str, agent: nn.Module) -> list[Evaluation] | None:
    """Every network evaluation ``agent.total_loss`` makes, from the agent files (``mango_learn/agents``); None for
    the algorithms whose FLOPs are taken from ``torch.utils.flop_counter`` instead (``counted_flops``)."""
    e = Evaluation
    if algo == "gcmbc":
        return [e("actor", True, what="actor_loss: π(o, g_a)")]
    if algo == "icrl":
        return [
            e("phi", True, what="critic_loss: φ(o, a)"),
            e("psi", True, what="critic_loss: ψ(g_v)"),
            e("actor", True, what="actor_loss: π(o, g_a)"),
            e("phi", False, True, "actor_loss: frozen φ(o, a_π), gradient to a_π"),
            e("psi", False, what="actor_loss: frozen ψ(g_a), no gradient at all"),
        ]
    if algo == "igcivl":
        return [
            e("target_value", False, what="value_loss: V'(o', g_v)"),
            e("target_value", False, what="value_loss: V'(o, g_v)"),
            e("value", True, what="value_loss: V(o, g_v)"),
            e("value", False, what="actor_loss: V(o, g_a)"),
            e("value", False, what="actor_loss: V(o', g_a)"),
            e("actor", True, what="actor_loss: π(o, g_a)"),
        ]
    if algo == "ihiql":
        rep_grad = bool(agent.config.low_actor_rep_grad)  # type: ignore[attr-defined]
        return [
            e("goal_rep", True, what="value_loss: φ(o, g_v), trained through V (reused, detached, for V')"),
            e("goal_rep", False, what="value_loss: φ(o', g_v) for V'"),
            e("target_value", False, what="value_loss: V'(o', φ)"),
            e("target_value", False, what="value_loss: V'(o, φ)"),
            e("value", True, True, "value_loss: V(o, φ), gradient into φ"),
            e("goal_rep", False, what="low_actor_loss: φ(o, w), for the advantage and the actor's input"),
            e("goal_rep", False, what="low_actor_loss: mean_value φ(o', w)"),
            e("value", False, what="low_actor_loss: mean_value V(o', φ)"),
            e("value", False, what="low_actor_loss: V(o, φ(o, w))"),
            *([e("goal_rep", True, what="low_actor_loss: φ(o, w) again, with gradient")] if rep_grad else []),
            e("low_actor", True, rep_grad, "low_actor_loss: π_l(o, φ)"),
            e("goal_rep", False, what="high_actor_loss: mean_value φ(t, g_a)"),
            e("value", False, what="high_actor_loss: mean_value V(t, φ)"),
            e("goal_rep", False, what="high_actor_loss: mean_value φ(o, g_a)"),
            e("value", False, what="high_actor_loss: mean_value V(o, φ)"),
            e("goal_rep", False, what="high_actor_loss: target φ(o, t)"),
            e("high_actor", True, what="high_actor_loss: π_h(o, g_a)"),
        ]
    return None


def linear_layers(module: nn.Module) -> list[tuple[int, int, int]]:
    """(members, in, out) of every stacked Linear layer, in forward order."""
    from mango_learn.nets import StackedLinear

    return [tuple(m.weight.shape) for m in module.modules() if isinstance(m, StackedLinear)]  # type: ignore[misc]


def evaluation_flops(layers: list[tuple[int, int, int]], ev: Evaluation, rows: int) -> tuple[int, int]:
    """(forward, forward + backward) matmul FLOPs of one evaluation."""
    forward = total = 0
    for i, (members, fan_in, fan_out) in enumerate(layers):
        f = 2 * members * rows * fan_in * fan_out
        forward += f
        total += f
        if ev.trained:
            total += f  # dW
        if ev.input_grad or (ev.trained and i > 0):
            total += f  # dX
    return forward, total


def step_flops(algo: str, agent: nn.Module, rows: int) -> dict[str, Any] | None:
    """Matmul FLOPs of one gradient step of ``agent`` on batches of ``rows``; None where they are not hand-counted."""
    forward = total = 0
    counted = evaluations(algo, agent)
    if counted is None:
        return None
    for ev in counted:
        f, t = evaluation_flops(linear_layers(agent.get_submodule(ev.net)), ev, rows)
        forward += f
        total += t
    if algo == "icrl":  # the [M, B, d] x [M, d, B] logits: forward, and gradients into φ and ψ
        phi = agent.get_submodule("phi")
        members, _, latent = linear_layers(phi)[-1]
        f = 2 * members * rows * rows * latent
        forward += f
        total += 3 * f
    return {"flops_per_step": total, "flops_per_step_3x_all": 3 * forward, "forward_flops": forward,
            "flops_source": "layer sizes"}  # fmt: skip


def counted_flops(run: Any) -> int:
    """``torch.utils.flop_counter``'s count of one real loss + backward (a check of ``step_flops``)."""
    from torch.utils.flop_counter import FlopCounterMode

    kind = type(run.agent)
    batch = run.sampler.sample(run.config.train.batch_size, kind.hierarchical, kind.global_views)
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = run.agent.total_loss(batch)
        loss.backward()
    run.agent.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def matmul_rate(dtype: torch.dtype, device: torch.device, rounds: int = 3, seconds: float = 1.0) -> dict[str, Any]:
    """GFLOP/s of ``torch.bmm`` on MATMUL_SHAPE: best (and all) of ``rounds`` rounds of about ``seconds`` each."""
    m, b, k, n = MATMUL_SHAPE
    x = torch.randn(m, b, k, device=device).to(dtype)
    w = torch.randn(m, k, n, device=device).to(dtype)
    flops = 2 * m * b * k * n
    for _ in range(5):
        torch.bmm(x, w)
    synchronize(device)
    rates = []
    for _ in range(rounds):
        calls = 0
        start = time.perf_counter()
        while True:
            for _ in range(10):
                torch.bmm(x, w)
            calls += 10
            synchronize(device)
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        rates.append(flops * calls / elapsed / 1e9)
    return {"gflop_per_s": round(max(rates), 1), "gflop_per_s_all": [round(r, 1) for r in rates]}


# --- training steps ---------------------------------------------------------------------------------------------


def time_training(algo: str, dataset: Path, factorization: str, precision: str, steps: int, scratch: Path,
                  check_flops: bool) -> dict[str, Any]:  # fmt: skip
    """Steps/s of ``train`` for one algorithm, dataset and precision (see the module docstring)."""
    from mango_learn.config import TrainConfig
    from mango_learn.training.loop import start, train

    out = Path(tempfile.mkdtemp(prefix=f"run-{algo}-{factorization}-{precision}-", dir=scratch))
    try:
        tc = TrainConfig(steps=WARMUP_STEPS, batch_size=BATCH, log_every=10**9, checkpoint_every=10**9,
                         precision=precision)  # type: ignore[arg-type]  # fmt: skip
        run = start(algo, str(dataset), out, tc, sets={})
        train(run)  # warm-up
        total = WARMUP_STEPS + steps
        run.config.train = replace(run.config.train, steps=total)
        last_step_at: list[float] = []

        def progress(step: int, of: int, _: dict[str, float]) -> None:
            if step == of:  # called before the final checkpoint is written
                synchronize(run.sampler.device)
                last_step_at.append(time.perf_counter())

        begin = time.perf_counter()
        train(run, progress)
        end = time.perf_counter()
        assert run.step == total and last_step_at
        wall = last_step_at[0] - begin
        result: dict[str, Any] = {
            "algo": algo,
            "factorization": factorization,
            "precision": precision,
            "n_agents": run.sampler.dims.n_agents,
            "obs_dim": run.sampler.dims.obs_dim,
            "action_dim": run.sampler.dims.action_dim,
            "parameters": sum(p.numel() for p in run.agent.trainable_parameters()),
            "steps": steps,
            "wall_s": round(wall, 3),
            "wall_with_checkpoint_s": round(end - begin, 3),
            "steps_per_s": round(steps / wall, 3),
        }
        by_layers = step_flops(algo, run.agent, BATCH)
        if by_layers is None:  # the staged offline-MARL agents: CEM and CQL samples make hand counts fragile
            result["flops_per_step"] = result["flops_counted"] = counted_flops(run)
            result["flops_source"] = "torch.utils.flop_counter"
        else:
            result.update(by_layers)
            if check_flops:
                result["flops_counted"] = counted_flops(run)
        return result
    finally:
        shutil.rmtree(out, ignore_errors=True)
        gc.collect()


# --- the sampler ------------------------------------------------------------------------------------------------


def batch_bytes(batch: Any) -> int:
    """Bytes of every tensor a batch holds (its fields, nested dataclasses included)."""
    if isinstance(batch, torch.Tensor):
        return batch.numel() * batch.element_size()
    if dataclasses.is_dataclass(batch):
        return sum(batch_bytes(getattr(batch, f.name)) for f in dataclasses.fields(batch))
    return 0


def _timed_gathers(plans: list[tuple[torch.Tensor, torch.Tensor]], calls: int) -> float:
    """Seconds per call of ``index_select(table, 0, index[c])`` for every (table, index [calls + 10, rows]) in
    ``plans``: call c reads its own rows, so a call never finds the rows the previous one left in the caches (a
    batch of 1024 rows is about 1 MB, which the caches hold: repeating one index measured cache, not memory)."""
    device = plans[0][0].device
    for c in range(10):
        for table, index in plans:
            torch.index_select(table, 0, index[calls + c])
    synchronize(device)
    start = time.perf_counter()
    for c in range(calls):
        for table, index in plans:
            torch.index_select(table, 0, index[c])
    synchronize(device)
    return (time.perf_counter() - start) / calls


def gather_limit(nbytes: int, rows: int, device: torch.device, calls: int = 200) -> float:
    """Seconds of one ``index_select`` of ``nbytes`` (BATCH random rows of a float32 table as wide as needed) from a
    table of ``rows`` rows: the memory-gather floor of drawing a batch of that size, with no relabeling, were its
    bytes BATCH long rows."""
    width = max(1, nbytes // (4 * BATCH))
    table = torch.randn(rows, width, device=device)
    return _timed_gathers([(table, torch.randint(rows, (calls + 10, BATCH), device=device))], calls)


def row_gather_limit(sampler: Any, hierarchical: bool, calls: int = 200) -> float:
    """Seconds of the plain gathers a batch of BATCH rows needs, with random row indices drawn in advance and no
    relabeling: one ``index_select`` per table the sampler reads, of as many rows as it reads there (the valid-row
    and episode-end lookups, the actions twice, and the agents' local columns at every row group: row, next row, two
    goals and, ``hierarchical``, HIQL's two subgoals). ``gather_limit`` moves the same bytes as BATCH long rows; a
    batch is R × BATCH short ones from a table of ``sampler.n_rows`` rows, each a random access of its own."""
    groups = 6 if hierarchical else 4
    device = sampler.valid_rows.device
    reads = [(sampler.valid_rows, BATCH), (sampler.valid_last, BATCH), (sampler.action_table, BATCH),
             (sampler.global_action, BATCH), (sampler.local_table, groups * BATCH)]  # fmt: skip
    plans = [(table, torch.randint(table.shape[0], (calls + 10, rows), device=device)) for table, rows in reads]
    return _timed_gathers(plans, calls)


def time_sampler(dataset: Path, factorization: str, device: torch.device) -> list[dict[str, Any]]:
    """Batches/s of ``Sampler.sample(BATCH, hierarchical)`` with IHIQL's sampler config, for both values."""
    import mango_data
    from mango_learn.agents import AGENTS
    from mango_learn.config import TrainConfig, build_config
    from mango_learn.sampler import Sampler

    ds = mango_data.open(str(dataset))
    config = build_config("ihiql", AGENTS["ihiql"], ds.manifest, {}, TrainConfig()).sampler
    sampler = Sampler(ds, config, device, seed=0)
    results = []
    for hierarchical in (True, False):
        # Eager (Sampler.sample, what the eager trainer calls) and compiled (Sampler.batch_from under torch.compile:
        # how the compiled step builds its batch, fused into one graph; here on its own, so its outputs are kept).
        compiled = torch.compile(sampler.batch_from, fullgraph=True, dynamic=False)
        draws = {"eager": lambda h=hierarchical: sampler.sample(BATCH, h),
                 "compiled": lambda h=hierarchical, c=compiled: c(sampler.uniforms(BATCH), h)}  # fmt: skip
        limit_s = gather_limit(batch_bytes(sampler.sample(BATCH, hierarchical)), sampler.n_rows, device)
        rows_limit_s = row_gather_limit(sampler, hierarchical)
        for mode, draw in draws.items():
            for _ in range(SAMPLER_WARMUP):
                draw()
            synchronize(device)
            start = time.perf_counter()
            for _ in range(SAMPLER_CALLS):
                draw()
            synchronize(device)
            seconds = time.perf_counter() - start
            results.append({
                "factorization": factorization,
                "n_agents": sampler.dims.n_agents,
                "rows": sampler.n_rows,
                "hierarchical": hierarchical,
                "mode": mode,
                "calls": SAMPLER_CALLS,
                "batches_per_s": round(SAMPLER_CALLS / seconds, 1),
                "ms_per_batch": round(1e3 * seconds / SAMPLER_CALLS, 4),
                "gather_limit_ms": round(1e3 * limit_s, 4),
                "row_gather_limit_ms": round(1e3 * rows_limit_s, 4),
            })  # fmt: skip
            log(f"sampler {factorization} {mode} hierarchical={hierarchical}: "
                f"{results[-1]['ms_per_batch']:.3f} ms/batch (gather limit {1e3 * limit_s:.3f} ms, "
                f"the same rows' plain gathers {1e3 * rows_limit_s:.3f} ms)")  # fmt: skip
    return results


# --- main -------------------------------------------------------------------------------------------------------


def comma_list(allowed: tuple[str, ...] | None = None) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        items = [x.strip() for x in text.split(",") if x.strip()]
        bad = [x for x in items if allowed is not None and x not in allowed]
        if not items or bad:
            raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(allowed or ('names',))}")
        return items

    return parse


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from mango_learn.agents import AGENTS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, help="where files are built and cached (default: a new temp dir)")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes in the source file (default 1000)")
    parser.add_argument("--episode-rows", type=int, default=1001, help="rows per episode (default 1001)")
    parser.add_argument("--steps", type=int, default=20, help="timed gradient steps per run (default 20)")
    parser.add_argument("--algos", type=comma_list(tuple(AGENTS)), default=list(AGENTS),
                        help=f"comma list of algorithms (default {','.join(AGENTS)})")  # fmt: skip
    parser.add_argument("--precisions", type=comma_list(PRECISIONS), default=list(PRECISIONS),
                        help="comma list of precisions (default fp32,bf16)")  # fmt: skip
    parser.add_argument("--factorizations", type=comma_list(), default=list(FACTORIZATIONS),
                        help="comma list of factorizations (default 2x4,4x2)")  # fmt: skip
    parser.add_argument("--sampler-only", action="store_true", help="time the sampler only, no training")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.episode_rows < 2 or args.steps < 1:
        parser.error("need --episodes >= 1, --episode-rows >= 2 and --steps >= 1")
    return args


def cpu_name() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def micro_header(benchmark: str, threads: int, rounds: int) -> dict:
    """The opening fields of a micro-benchmark's JSON (``narrow_matmul``, ``layer_norm_affine``): what ran, on which
    CPU and vector ISA, at how many threads, with which torch, over how many rounds; its rows follow."""
    return {"benchmark": benchmark, "cpu": cpu_name(), "isa": torch.backends.cpu.get_cpu_capability(),
            "threads": threads, "torch": torch.__version__, "rounds": rounds, "rows": []}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from mango_learn.training.loop import resolve_device

    device = resolve_device("auto")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-train-step-"))
    workdir.mkdir(parents=True, exist_ok=True)
    log(f"work directory {workdir}, device {device}, {torch.get_num_threads()} torch threads")
    source = convert_benchmark().source_file(workdir, args.episodes, args.episode_rows)
    tag = f"{args.episodes}x{args.episode_rows}"
    datasets = {f: mango_dataset(workdir, source, f, tag) for f in args.factorizations}

    rates = {}
    for precision, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        rates[precision] = matmul_rate(dtype, device)
        log(f"matmul rate {precision}: {rates[precision]['gflop_per_s']:.0f} GFLOP/s")

    sampler = [row for f, path in datasets.items() for row in time_sampler(path, f, device)]

    runs = []
    for algo in [] if args.sampler_only else args.algos:
        for factorization, path in datasets.items():
            for j, precision in enumerate(args.precisions):
                row = time_training(algo, path, factorization, precision, args.steps, workdir, check_flops=j == 0)
                rate = rates[precision]["gflop_per_s"] * 1e9
                row["limit_steps_per_s"] = round(rate / row["flops_per_step"], 3)
                row["ratio_to_limit"] = round(row["steps_per_s"] / row["limit_steps_per_s"], 4)
                row["gflop_per_s_achieved"] = round(row["steps_per_s"] * row["flops_per_step"] / 1e9, 1)
                runs.append(row)
                log(f"{algo} {factorization} {precision}: {row['steps_per_s']:.2f} steps/s "
                    f"(limit {row['limit_steps_per_s']:.2f}, ratio {row['ratio_to_limit']:.3f})")  # fmt: skip

    ihiql_2x4 = {r["precision"]: r["steps_per_s"] for r in runs if (r["algo"], r["factorization"]) == ("ihiql", "2x4")}
    hier_ms = {f"{r['factorization']} {r['mode']}": r["ms_per_batch"] for r in sampler if r["hierarchical"]}
    result = {
        "benchmark": "train_step",
        "source": str(source),
        "datasets": {f: str(p) for f, p in datasets.items()},
        "rows": args.episodes * args.episode_rows,
        "episodes": args.episodes,
        "batch_size": BATCH,
        "warmup_steps": WARMUP_STEPS,
        "device": str(device),
        "cpu": cpu_name(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "limit": f"torch.bmm {list(MATMUL_SHAPE[:3])} x {[MATMUL_SHAPE[0], *MATMUL_SHAPE[2:]]} rate / matmul FLOPs "
        "per step",
        "matmul_rate": rates,
        "runs": runs,
        "sampler": sampler,
        "reference": REFERENCE,
        "goal_check": {
            "ihiql_2x4_steps_per_s": ihiql_2x4 or None,
            "hierarchical_batch_ms": hier_ms or None,
        },
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
