"""Benchmark of the checksum verification `mango-learn fit` does while it loads a dataset (issue 15: "hash while
reading, and keep the overhead <= 10 % of load time").

What is measured:

- The dataset: an antmaze-layout OGBench file of ``--rows`` rows (random values in OGBench's exact layout: 29
  observation columns, 8 actions, ``--episode-rows`` rows per episode; values do not change the cost of reading),
  converted with ``mango_data.convert.joint.convert`` under ``--factorization``. Both are cached in the work directory.
- The load (``verify_s`` / ``plain_s``): ``Dataset.array(name, verify=...)`` of every array the learner's sampler
  reads (``mango_learn.sampler.SAMPLER_ARRAYS``), on a freshly opened dataset, with verification on (what ``fit`` does:
  each shard's decoded bytes and the whole logical array hashed against the manifest, in a second thread a block
  behind the decoder) and off. The two alternate within every round, the order swapped each round, after one
  warm-up read of each, so that the page cache and the CPU's clock treat them alike; medians over ``--rounds``.
- ``sampler_s``: building the learner's ``Sampler`` (verification on, as ``fit``), for scale.

``overhead = verify_s / plain_s - 1`` (median over rounds); the goal is ``overhead <= 0.10``. The hashing runs in a
second thread, so the wall-time overhead depends on a free core; ``cpu_overhead`` (process CPU time, all threads)
is the work verification adds whatever the machine's load, and ``sha256_gb_per_s`` this CPU's single-thread rate.
One JSON object goes to stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

LIMIT = 0.10  # verification may add at most this fraction to the load time


def log(message: str) -> None:
    print(f"[bench verify_load] {message}", file=sys.stderr, flush=True)


def source_file(workdir: Path, rows: int, episode_rows: int, seed: int = 0) -> Path:
    """An antmaze-layout OGBench ``.npz`` of ``rows`` rows (cached)."""
    path = workdir / f"antmaze-random-{rows}x{episode_rows}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng(seed)
    rows -= rows % episode_rows
    obs = rng.normal(size=(rows, 29)).astype(np.float32)
    terminals = np.zeros(rows, dtype=bool)
    terminals[episode_rows - 1 :: episode_rows] = True
    actions = rng.uniform(-1, 1, size=(rows, 8)).astype(np.float32)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, observations=obs, actions=actions, terminals=terminals, qpos=obs[:, :15], qvel=obs[:, 15:])
    os.replace(tmp, path)
    return path


def dataset(workdir: Path, rows: int, episode_rows: int, factorization: str) -> Path:
    import mango_data
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.errors import MangoError

    out = workdir / f"mango-{rows}x{episode_rows}-{factorization}"
    try:
        mango_data.open(str(out))
        return out
    except MangoError:
        pass
    src = source_file(workdir, rows, episode_rows)
    log(f"converting {src.name} ({rows:,} rows) with {factorization} into {out}")
    start = time.perf_counter()
    convert(src, out, ConvertOptions(factorization=factorization, force=True))
    log(f"converted in {time.perf_counter() - start:.1f}s")
    return out


def load(path: Path, verify: bool) -> tuple[float, float, int]:
    """Wall seconds and CPU seconds (all threads) to read every array the sampler reads, and the bytes read."""
    import mango_data
    from mango_learn.sampler import SAMPLER_ARRAYS

    start, cpu = time.perf_counter(), time.process_time()
    ds = mango_data.open(str(path))
    ds.check_identity()
    nbytes = sum(ds.array(name, verify=verify).nbytes for name in SAMPLER_ARRAYS)
    return time.perf_counter() - start, time.process_time() - cpu, nbytes


def sampler_load(path: Path) -> float:
    import torch

    import mango_data
    from mango_learn.sampler import Sampler, SamplerConfig

    start = time.perf_counter()
    ds = mango_data.open(str(path))
    ds.check_identity()
    Sampler(ds, SamplerConfig(), torch.device("cpu"), seed=0)
    return time.perf_counter() - start


def sha256_rate(nbytes: int = 64 << 20) -> float:
    """This CPU's single-thread SHA-256 rate (bytes/s), best of 3: what one verification pass costs."""
    import hashlib

    data = np.random.default_rng(0).integers(0, 256, nbytes, dtype=np.uint8)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        hashlib.sha256(data.data).digest()
        best = min(best, time.perf_counter() - start)
    return nbytes / best


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, help="Where the dataset is made and cached [default: a temporary dir].")
    p.add_argument("--rows", type=int, default=2_000_000, help="Rows of the dataset [default: 2,000,000].")
    p.add_argument("--episode-rows", type=int, default=1000, help="Rows per episode [default: 1000].")
    p.add_argument("--factorization", default="2x4", help="Factorization it is converted with [default: 2x4].")
    p.add_argument("--rounds", type=int, default=7, help="Timed rounds, each one load of each kind [default: 7].")
    p.add_argument("--quick", action="store_true", help="A smoke run: 100,000 rows, 3 rounds.")
    args = p.parse_args(argv)
    if args.quick:
        args.rows, args.rounds = min(args.rows, 100_000), min(args.rounds, 3)
    if args.rows < args.episode_rows or args.episode_rows < 2 or args.rounds < 1:
        p.error("need --rows >= --episode-rows >= 2 and --rounds >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-verify-"))
    workdir.mkdir(parents=True, exist_ok=True)
    path = dataset(workdir, args.rows, args.episode_rows, args.factorization)
    load(path, True)  # warm-up: page cache, imports, first calls
    load(path, False)
    times: dict[bool, list[float]] = {True: [], False: []}
    cpu: dict[bool, list[float]] = {True: [], False: []}
    nbytes = 0
    for r in range(args.rounds):
        for verify in ((True, False) if r % 2 == 0 else (False, True)):
            seconds, cpu_seconds, nbytes = load(path, verify)
            times[verify].append(seconds)
            cpu[verify].append(cpu_seconds)
        log(f"round {r + 1}/{args.rounds}: verify {times[True][-1]:.3f}s, plain {times[False][-1]:.3f}s")
    sampler = [sampler_load(path) for _ in range(min(args.rounds, 3))]
    verify_s, plain_s = statistics.median(times[True]), statistics.median(times[False])
    import mango_data

    ds = mango_data.open(str(path))
    result: dict[str, Any] = {
        "benchmark": "verify_load",
        "dataset": str(path),
        "rows": ds.num_rows,
        "shards": len(ds.shards),
        "bytes": nbytes,
        "rounds": args.rounds,
        "verify_s": [round(t, 4) for t in times[True]],
        "plain_s": [round(t, 4) for t in times[False]],
        "verify_median_s": round(verify_s, 4),
        "plain_median_s": round(plain_s, 4),
        "ratio": round(verify_s / plain_s, 4),
        "overhead": round(verify_s / plain_s - 1, 4),
        "limit": LIMIT,
        "ok": verify_s / plain_s - 1 <= LIMIT,
        "plain_gb_per_s": round(nbytes / plain_s / 1e9, 3),
        "verify_cpu_median_s": round(statistics.median(cpu[True]), 4),
        "plain_cpu_median_s": round(statistics.median(cpu[False]), 4),
        "cpu_overhead": round(statistics.median(cpu[True]) / statistics.median(cpu[False]) - 1, 4),
        "sha256_gb_per_s": round(sha256_rate() / 1e9, 3),
        "sampler_median_s": round(statistics.median(sampler), 4),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
