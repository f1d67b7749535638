"""Mango's training step beside OGBench's own JAX agents, timed in one run: ``python -m benchmarks train --ogbench DIR``
(or ``python -m benchmarks.side_by_side --ogbench DIR``).

What is timed, per size (batch, hidden widths) and algorithm pair (OGBench GCBC/GCIVL/HIQL/CRL beside Mango
GCMBC/IGCIVL/IHIQL/ICRL):

- Mango: one gradient step of the loop users run, sampling included (``Sampler.sample`` + ``train.gradient_step``
  eager, or ``training.compiled.CompiledStep``, the whole step as one compiled graph), on an antmaze-shaped Mango
  dataset under each factorization: ``1x8`` (one agent seeing the whole ant: OGBench's problem), ``2x4``, ``4x2``.
- OGBench: its agent's jitted ``update(batch)`` (networks from the checkout's ``impls/agents``, the widths set to the
  size's) on a fixed batch of the same shapes (29-d observations and goals, 8-d actions), in a separate process with
  the JAX interpreter (``--jax-python``). Its sampler is not in the time (it is numpy, outside the jitted update).
- Both sides get the same cores (``os.sched_setaffinity`` to the first ``--threads`` CPUs) and thread count
  (``torch.set_num_threads``; XLA's CPU client sized by the affinity). They never run at the same time: rounds
  alternate OGBench's configurations and Mango's, the JAX process is stopped (SIGSTOP) while Mango is timed, and
  each figure is the median over ``--rounds`` rounds of the mean step time of about ``--seconds`` of steps (at least
  3). Compilation (XLA's and inductor's) is paid before the first round and reported (``ready_s``).

Ratios are Mango's time over OGBench's one-agent time of the same size and algorithm (< 1: Mango is faster). Without
``--ogbench`` only Mango's figures are printed. Each row also has the step's matmul FLOPs (``gflop_per_step``, by
layer sizes as ``benchmarks/train_step.py`` counts them) and the rate each side reaches with them
(``mango_gflop_per_s``; ``ogbench_gflop_per_s`` with the 1x8 step's count, OGBench's problem, where 1x8 was
timed): agents multiply the FLOPs, so a ratio alone does not say whether a side is fast per FLOP. One JSON object
goes to stdout, progress to stderr.

The harness checks itself. After the interleaved rounds of an algorithm, every configuration is timed again alone,
in a fresh process (``--solo``: a new JAX worker with only that configuration, or a new Mango process with only that
step), and its median is compared with the harness's. While the rounds run, the other processes' work on the pinned
CPUs is read from ``/proc/stat`` (all work there less this process's and the JAX worker's own), and before every
timed round, on either side and alone, a fixed matmul is timed (the speed probe, ``benchmarks/trust.py``): a
virtual machine's own speed can move with its host's load while nothing in the guest is busy. Where a figure and
its solo figure differ by more than ``TOLERANCE`` (10 %), or other processes took more than ``TOLERANCE`` of
the pinned CPUs, the run says so (naming the probe beside a figure and beside its solo figure), marks its JSON
``"trusted": false`` and writes no table (``--table FILE``: a Markdown table of the rows, written only when
trusted). Every row names the CPU (model and ISA) and the thread count.
``--threads 1,2`` runs each thread count in a fresh process of its own and merges their rows.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from benchmarks.trust import SpeedProbe

# This file is also the OGBench worker's script (``--jax-worker``), run by the JAX interpreter, where neither torch
# nor Mango's packages are importable: only the standard library at the top, the rest inside functions.

PAIRS = {"gcbc": "gcmbc", "gcivl": "igcivl", "hiql": "ihiql", "crl": "icrl"}  # OGBench agent → Mango algorithm
SIZES = {"small": (256, (256, 256)), "large": (1024, (512, 512, 512))}
OBS_DIM, ACTION_DIM = 29, 8  # antmaze's observation and action widths


def log(message: str) -> None:
    print(f"[bench side_by_side] {message}", file=sys.stderr, flush=True)


def pin(threads: int) -> None:
    """This process (and what it starts) on the first ``threads`` CPUs it may use."""
    cpus = sorted(os.sched_getaffinity(0))[:threads]
    os.sched_setaffinity(0, cpus)


# ----------------------------------------------------------------------------------------------- the OGBench side


def jax_worker(args: argparse.Namespace) -> None:
    """Line protocol on stdin/stdout: build and jit every configuration of ``--configs``, reply ``ready`` with the
    compile times; then per ``round`` line, time each configuration and reply with its mean ms per step."""
    pin(args.threads)
    sys.path.insert(0, str(Path(args.ogbench) / "impls"))
    import jax
    import numpy as np
    from agents import agents

    def batch_of(size: int, rng: np.random.Generator) -> dict:
        def obs() -> np.ndarray:
            return rng.normal(size=(size, OBS_DIM)).astype(np.float32)

        return {"observations": obs(), "next_observations": obs(), "value_goals": obs(), "actor_goals": obs(),
                "low_actor_goals": obs(), "high_actor_goals": obs(), "high_actor_targets": obs(),
                "actions": rng.uniform(-1, 1, size=(size, ACTION_DIM)).astype(np.float32),
                "rewards": -(rng.uniform(size=size) > 0.1).astype(np.float32),
                "masks": (rng.uniform(size=size) > 0.1).astype(np.float32)}  # fmt: skip

    built = {}
    ready = {}
    for key in json.loads(args.configs):
        name, size = key.split("/")
        batch_size, hidden = SIZES[size]
        agent_cls = agents[name]
        config = __import__(f"agents.{name}", fromlist=["get_config"]).get_config()
        config["batch_size"] = batch_size
        config["actor_hidden_dims"] = hidden
        config["value_hidden_dims"] = hidden
        batch = jax.device_put(batch_of(batch_size, np.random.default_rng(0)))
        agent = agent_cls.create(0, batch["observations"], batch["actions"], config)
        start = time.perf_counter()
        agent, info = agent.update(batch)
        jax.block_until_ready(info)
        ready[key] = round(time.perf_counter() - start, 2)
        start = time.perf_counter()
        agent, info = agent.update(batch)
        jax.block_until_ready(info)
        steps = max(3, math.ceil(args.seconds / (time.perf_counter() - start)))
        built[key] = [agent, batch, steps]
    print(json.dumps({"ready": ready, "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}),
          flush=True)  # fmt: skip
    for line in sys.stdin:
        if line.strip() != "round":
            break
        out = {}
        for key, slot in built.items():
            agent, batch, steps = slot
            agent, info = agent.update(batch)
            jax.block_until_ready(info)
            start = time.perf_counter()
            for _ in range(steps):
                agent, info = agent.update(batch)
            jax.block_until_ready(info)
            out[key] = (time.perf_counter() - start) / steps * 1e3
            slot[0] = agent
        print(json.dumps(out), flush=True)


class JaxSide:
    def __init__(self, args: argparse.Namespace, configs: list[str]) -> None:
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        cmd = [args.jax_python, __file__, "--jax-worker", "--ogbench", str(args.ogbench), "--threads",
               str(args.threads), "--seconds", str(args.seconds), "--configs", json.dumps(configs)]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.info = self._read()
        self.proc.send_signal(signal.SIGSTOP)  # until its first round

    def _read(self) -> dict:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"the OGBench worker ended (exit {self.proc.wait()}); see its stderr above")
        return json.loads(line)

    def round(self) -> dict[str, float]:
        """One timed round; between rounds the worker is stopped (SIGSTOP): XLA's idle thread pool would
        otherwise keep spinning on the cores while Mango is timed (measured: Mango's steps 1.8x slower)."""
        assert self.proc.stdin is not None
        self.proc.send_signal(signal.SIGCONT)
        self.proc.stdin.write("round\n")
        self.proc.stdin.flush()
        out = self._read()
        self.proc.send_signal(signal.SIGSTOP)
        return out

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.send_signal(signal.SIGCONT)
        self.proc.stdin.close()
        self.proc.wait()


# ------------------------------------------------------------------------------------------------- the Mango side


class MangoConfig:
    """One timed Mango configuration: a run of ``algo`` on ``dataset`` at ``size``, eager or compiled."""

    def __init__(self, algo: str, factorization: str, size: str, precision: str, compiled: bool, dataset: Path,
                 scratch: Path, samplers: dict, seconds: float) -> None:  # fmt: skip
        from mango_learn.config import TrainConfig
        from mango_learn.training.compiled import CompiledStep
        from mango_learn.training.loop import start

        self.key = f"{algo}/{factorization}/{size}/{precision}/{'compiled' if compiled else 'eager'}"
        batch_size, hidden = SIZES[size]
        config = TrainConfig(steps=10**9, batch_size=batch_size, device="cpu", precision=precision)
        out = scratch / self.key.replace("/", "-")
        self.run = start(algo, str(dataset), out, config, {"hidden": ",".join(map(str, hidden))}, force=True)
        # Configurations of one algorithm on one dataset share one sampler (its tables are ~0.3 GB at 1M rows).
        shared = (str(dataset), json.dumps(self.run.config.sampler.to_json(), sort_keys=True))
        self.run.sampler = samplers.setdefault(shared, self.run.sampler)
        self.precision = precision
        from benchmarks import train_step

        # Matmul FLOPs of one step, by layer sizes (the same count as benchmarks/train_step.py); a 1x8 step is
        # OGBench's one-agent problem, so its count is OGBench's step's too.
        self.flops = (train_step.step_flops(algo, self.run.agent, batch_size) or {}).get("flops_per_step")
        self.step = (CompiledStep(self.run.agent, self.run.optimizers, self.run.sampler, batch_size, precision)
                     if compiled else None)  # fmt: skip
        start_time = time.perf_counter()
        self.steps(1)
        self.ready_s = round(time.perf_counter() - start_time, 2)  # compilation (or inductor's cache) included
        self.n = max(3, math.ceil(seconds / (self.time(1) / 1e3)))  # steps per round

    def steps(self, n: int) -> None:
        import torch

        from mango_learn.training.loop import gradient_step

        run, kind = self.run, type(self.run.agent)
        if self.step is not None:
            for _ in range(n):
                loss, _ = self.step()
            float(loss)
            return
        autocast = (torch.autocast("cpu", dtype=torch.bfloat16) if self.precision == "bf16"
                    else contextlib.nullcontext())  # fmt: skip
        for _ in range(n):
            batch = run.sampler.sample(run.config.train.batch_size, kind.hierarchical, kind.global_views)
            loss, _ = gradient_step(run.agent, run.optimizers, batch, autocast)
        float(loss)

    def time(self, n: int) -> float:
        """Mean ms per step of ``n`` steps, after one untimed step."""
        self.steps(1)
        start = time.perf_counter()
        self.steps(n)
        return (time.perf_counter() - start) / n * 1e3


def cpu_name() -> str:
    from benchmarks import train_step

    return train_step.cpu_name()


def cpu_isa() -> str:
    """The vector ISA torch's kernels use on this CPU (AVX2, AVX512), with AMX where it has it."""
    import torch

    isa = torch.backends.cpu.get_cpu_capability()
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return f"{isa}+AMX" if amx is not None and amx() else isa


def solo_mango(args: argparse.Namespace) -> None:
    """``--solo KEY`` (a Mango configuration): that configuration alone in this fresh process, ``--rounds`` rounds;
    prints {"ms": [...], "probe_ms": [...]} (the speed probe before each round)."""
    pin(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    algo, factorization, size, precision, mode = args.solo.split("/")
    data = datasets(args.workdir, [factorization], args.episodes)
    config = MangoConfig(algo, factorization, size, precision, mode == "compiled", data[factorization],
                         args.workdir / "runs-solo", {}, args.seconds)  # fmt: skip
    from benchmarks.trust import SpeedProbe

    probe, ms, probe_ms = SpeedProbe(), [], []
    for _ in range(args.rounds):
        probe_ms.append(probe())
        ms.append(config.time(config.n))
    config.run.release()
    print(json.dumps({"ms": ms, "probe_ms": probe_ms}), flush=True)


def solo_figures(args: argparse.Namespace, workdir: Path, keys: list[str], probe: SpeedProbe
                 ) -> dict[str, tuple[float, list[float]]]:  # fmt: skip
    """Each key's median step time measured alone in a fresh process (``mango/…``: a new Mango process;
    ``ogbench/…``: a new JAX worker with only that configuration), with the speed probe's figures beside it (taken
    in that process before each round, or in this one while the JAX worker waits)."""
    out = {}
    for key in keys:
        side, _, config = key.partition("/")
        if side == "ogbench":
            jax_side, values, probes = JaxSide(args, [config]), [], []
            for _ in range(args.rounds):
                probes.append(probe())
                values.append(jax_side.round()[config])
            jax_side.close()
        else:
            cmd = [sys.executable, "-m", "benchmarks.side_by_side", "--solo", config, "--workdir", str(workdir),
                   "--threads", str(args.threads), "--rounds", str(args.rounds), "--seconds", str(args.seconds),
                   "--episodes", str(args.episodes)]  # fmt: skip
            done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True,
                                  cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
            reply = json.loads(done.stdout.strip().splitlines()[-1])
            values, probes = reply["ms"], reply["probe_ms"]
        out[key] = (round(statistics.median(values), 3), probes)
        log(f"alone: {key} {out[key][0]:.2f} ms (speed probe {statistics.median(probes):.2f} ms)")
    return out


def markdown_table(result: dict) -> str:
    """The rows as the Markdown table docs/performance.md publishes."""
    lines = ["| CPU | threads | OGBench (1 agent) | Mango | agents | batch, hidden | precision | mode | OGBench ms "
             "| Mango ms | ratio | GFLOP/s OGBench / Mango |", "|" + "---|" * 12]  # fmt: skip
    for r in result["rows"]:
        hidden = "×".join(map(str, r["hidden"]))
        ratio = f"{r['ratio']:.2f}×" if r["ratio"] is not None else "-"
        lines.append(f"| {r['cpu']} ({r['isa']}) | {r['threads']} | {r['ogbench'].upper()} | {r['mango'].upper()} "
                     f"| {r['factorization']} | {r['batch']}, {hidden} | {r['precision']} | {r['mode']} "
                     f"| {r['ogbench_ms'] if r['ogbench_ms'] is not None else '-'} | {r['mango_ms']} | {ratio} "
                     f"| {r['ogbench_gflop_per_s'] or '-'} / {r['mango_gflop_per_s'] or '-'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def datasets(workdir: Path, factorizations: list[str], episodes: int) -> dict[str, Path]:
    """Antmaze-shaped Mango datasets (benchmarks/convert.py's source: real simulated episodes, tiled), cached."""
    from benchmarks import train_step

    source = train_step.convert_benchmark().source_file(workdir, episodes, 1001)
    return {f: train_step.mango_dataset(workdir, source, f, f"{episodes}x1001") for f in factorizations}


# ------------------------------------------------------------------------------------------------------- the run


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.side_by_side", description=__doc__.splitlines()[0])
    p.add_argument("--ogbench", type=Path, help="OGBench checkout (with impls/); without it, Mango's figures only")
    p.add_argument("--jax-python", default=os.environ.get("MANGO_JAX_PYTHON", "python"),
                   help="a Python with jax, flax, optax, distrax, ml_collections [$MANGO_JAX_PYTHON]")  # fmt: skip
    p.add_argument("--workdir", type=Path, help="data and scratch runs, cached [default: a new temporary directory]")
    p.add_argument("--algos", default="hiql,gcbc,gcivl,crl", help="OGBench agents (their Mango pairs are timed)")
    p.add_argument("--factorizations", default="1x8,2x4,4x2")
    p.add_argument("--sizes", default="small,large")
    p.add_argument("--precisions", default="fp32,bf16", help="Mango's; bf16 is timed at the large size only")
    p.add_argument("--modes", default="eager,compiled")
    p.add_argument("--threads", default="2", help="thread count, or several (1,2): each in a fresh process")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=0.6, help="time per configuration per round (at least 3 steps)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes of 1001 rows in the Mango datasets")
    p.add_argument("--no-self-check", action="store_true",
                   help="skip timing each configuration alone (the run is then never trusted)")  # fmt: skip
    p.add_argument("--table", type=Path, help="write the rows as a Markdown table here, only if the run is trusted")
    p.add_argument("--configs", help=argparse.SUPPRESS)
    p.add_argument("--solo", help=argparse.SUPPRESS)
    p.add_argument("--jax-worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    try:
        args.thread_counts = [int(t) for t in str(args.threads).split(",") if t.strip()]
    except ValueError:
        p.error(f"--threads {args.threads!r}: expected a count or counts like 1,2")
    if not args.thread_counts or min(args.thread_counts) < 1:
        p.error(f"--threads {args.threads!r}: expected counts of at least 1")
    args.threads = args.thread_counts[0]
    return args


PER_THREAD_COUNT = ("load", "speed_probe", "all_rounds_ms", "solo_ms")  # a merged run's figures kept per thread count


def several_thread_counts(args: argparse.Namespace, argv: list[str]) -> dict:
    """Every thread count of ``--threads`` in a fresh process of its own (``--threads N``), rows merged."""
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-side-by-side-"))
    parts = []
    for n in args.thread_counts:
        rest = [a for i, a in enumerate(argv) if a != "--threads" and (i == 0 or argv[i - 1] != "--threads")
                and not a.startswith("--threads=") and a != "--table" and (i == 0 or argv[i - 1] != "--table")]
        cmd = [sys.executable, "-m", "benchmarks.side_by_side", *rest, "--threads", str(n), "--workdir", str(workdir)]
        log(f"threads {n}: {' '.join(cmd[3:])}")
        done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True,
                              cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
        parts.append(json.loads(done.stdout))
    merged = {**parts[0], "threads": args.thread_counts, "rows": [r for part in parts for r in part["rows"]],
              "trusted": all(part["trusted"] for part in parts), "untrusted_because":
              [f"threads {part['threads']}: {why}" for part in parts for why in part["untrusted_because"]],
              "by_threads": {str(part["threads"]): {k: part[k] for k in PER_THREAD_COUNT}
                             for part in parts}}  # fmt: skip
    for key in PER_THREAD_COUNT:
        merged.pop(key, None)
    return merged


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.jax_worker:
        return jax_worker(args)
    if args.solo:
        return solo_mango(args)
    result = several_thread_counts(args, argv) if len(args.thread_counts) > 1 else harness(args)
    finish(args, result)


def finish(args: argparse.Namespace, result: dict) -> None:
    """Print the JSON; say why a run is not trusted, or write its table."""
    if not result["trusted"]:
        for why in result["untrusted_because"]:
            log(f"NOT TRUSTED: {why}")
        log("the machine was not quiet or a figure does not reproduce alone: no table written")
    elif args.table:
        args.table.write_text(markdown_table(result))
        log(f"table written to {args.table}")
    print(json.dumps(result, indent=1))


def harness(args: argparse.Namespace) -> dict:
    pin(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from benchmarks.trust import PROBE_SHAPE, LoadWatch, SpeedProbe, self_check, spread

    torch.set_num_threads(args.threads)
    algos, sizes = args.algos.split(","), args.sizes.split(",")
    unknown = [a for a in algos if a not in PAIRS] + [s for s in sizes if s not in SIZES]
    if unknown:
        raise SystemExit(f"unknown --algos/--sizes {', '.join(unknown)}; known: {', '.join([*PAIRS, *SIZES])}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-side-by-side-"))
    workdir.mkdir(parents=True, exist_ok=True)
    data = datasets(workdir, args.factorizations.split(","), args.episodes)
    scratch = workdir / "runs"
    times: dict[str, list[float]] = {}
    ready: dict[str, float] = {}
    flops: dict[str, int | None] = {}
    probes: dict[str, list[float]] = {}  # the speed probe before each of a key's rounds
    solo: dict[str, float] = {}
    solo_probes: dict[str, list[float]] = {}
    ogbench_info = []
    watch, probe = LoadWatch(), SpeedProbe()
    loadavg_before = Path("/proc/loadavg").read_text().split()[:3]
    for algo in algos:  # one algorithm at a time: its configurations alive together, rounds interleaved
        jax_side = None
        if args.ogbench:
            jax_side = JaxSide(args, [f"{algo}/{size}" for size in sizes])
            log(f"OGBench {algo} ready: {jax_side.info}")
            ogbench_info.append(jax_side.info)
            watch.pids = [jax_side.proc.pid]
        mango, samplers = [], {}
        for size in sizes:
            for factorization in data:
                for precision in args.precisions.split(","):
                    if precision == "bf16" and size != "large":
                        continue
                    for mode in args.modes.split(","):
                        config = MangoConfig(PAIRS[algo], factorization, size, precision, mode == "compiled",
                                             data[factorization], scratch, samplers, args.seconds)  # fmt: skip
                        log(f"Mango {config.key} ready in {config.ready_s} s ({config.n} steps per round)")
                        mango.append(config)
                        ready[config.key] = config.ready_s
                        flops[config.key] = config.flops
        for r in range(args.rounds):
            with watch:
                if jax_side is not None:
                    before = probe()  # the JAX worker is stopped while the probe runs
                    for key, ms in jax_side.round().items():
                        times.setdefault(f"ogbench/{key}", []).append(ms)
                        probes.setdefault(f"ogbench/{key}", []).append(before)
                for config in mango:
                    probes.setdefault(f"mango/{config.key}", []).append(probe())
                    times.setdefault(f"mango/{config.key}", []).append(config.time(config.n))
            log(f"{algo}: round {r + 1}/{args.rounds} done (other processes: {watch.share:.1%} of the CPUs so far)")
        if jax_side is not None:
            jax_side.close()
        keys = [f"mango/{config.key}" for config in mango]
        for config in mango:
            config.run.release()
        del mango, samplers
        if not args.no_self_check:
            keys += [f"ogbench/{algo}/{size}" for size in sizes] if args.ogbench else []
            for key, (ms, key_probes) in solo_figures(args, workdir, keys, probe).items():
                solo[key], solo_probes[key] = ms, key_probes
    median = {key: round(statistics.median(v), 3) for key, v in times.items()}
    isa, cpu, rows = cpu_isa(), cpu_name(), []
    for key in (k.removeprefix("mango/") for k in times if k.startswith("mango/")):
        algo, factorization, size, precision, mode = key.split("/")
        ogbench_algo = next(a for a, m in PAIRS.items() if m == algo)
        reference = median.get(f"ogbench/{ogbench_algo}/{size}")
        ms = median[f"mango/{key}"]
        # OGBench's one agent computes the 1x8 problem: its FLOPs are the 1x8 step's, where one was timed
        one_agent = next((n for k, n in flops.items() if n and k.split("/")[:3] == [algo, "1x8", size]), None)
        rows.append({"cpu": cpu, "isa": isa, "threads": args.threads,
                     "ogbench": ogbench_algo, "mango": algo, "factorization": factorization, "size": size,
                     "batch": SIZES[size][0], "hidden": SIZES[size][1], "precision": precision, "mode": mode,
                     "mango_ms": ms, "ogbench_ms": reference, "ready_s": ready[key],
                     "ratio": round(ms / reference, 3) if reference else None,
                     "gflop_per_step": round(flops[key] / 1e9, 3) if flops[key] else None,
                     "mango_gflop_per_s": round(flops[key] / ms / 1e6, 1) if flops[key] else None,
                     "ogbench_gflop_per_s": round(one_agent / reference / 1e6, 1) if one_agent and reference
                     else None,
                     "mango_alone_ms": solo.get(f"mango/{key}"),
                     "ogbench_alone_ms": solo.get(f"ogbench/{ogbench_algo}/{size}")})  # fmt: skip
        log(f"{key}: {ms:.2f} ms" + (f" vs OGBench {reference:.2f} ms: {ms / reference:.2f}×" if reference
                                            else ""))  # fmt: skip
    probe_medians = {key: (round(statistics.median(probes[key]), 3), round(statistics.median(solo_probes[key]), 3))
                     for key in solo_probes}  # fmt: skip
    published_probes, published_solo_probes = rounded(probes), rounded(solo_probes)
    # the spread of the figures the JSON publishes, so that a reader recomputes the same number from them
    every_probe = [ms for values in (*published_probes.values(), *published_solo_probes.values()) for ms in values]
    untrusted = self_check(median, solo, watch.share, not args.no_self_check, probe_medians, loadavg_before)
    return {"benchmark": "side_by_side", "threads": args.threads, "rounds": args.rounds,
            "seconds_per_round": args.seconds, "torch": torch.__version__, "cpu": cpu, "isa": isa,
            "ogbench": ogbench_info or None, "rows": rows, "trusted": not untrusted, "untrusted_because": untrusted,
            "load": {"other_processes_share": round(watch.share, 4), "loadavg_before": loadavg_before,
                     "loadavg_after": Path("/proc/loadavg").read_text().split()[:3]},
            "speed_probe": {"matmul": list(PROBE_SHAPE), "spread": round(spread(every_probe), 4),
                            "ms_before_rounds": published_probes, "ms_before_solo_rounds": published_solo_probes},
            "solo_ms": solo, "all_rounds_ms": rounded(times)}  # fmt: skip


def rounded(figures: dict[str, list[float]]) -> dict[str, list[float]]:
    """Each key's figures to the µs (ms with 3 decimals), as the JSON keeps them."""
    return {key: [round(ms, 3) for ms in values] for key, values in figures.items()}


if __name__ == "__main__":
    main()
