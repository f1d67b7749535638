"""Benchmark of `mango-data convert` on an antmaze-sized OGBench file, against the cost of just reading it.

What is measured:

- The source: an OGBench-format ``.npz`` (``observations`` float32 [T, 29], ``actions`` float32 [T, 8], ``terminals``
  bool [T], ``qpos`` float32 [T, 15], ``qvel`` float32 [T, 14], written with ``np.savez_compressed``), 1000 episodes of
  1001 rows by default, the size of OGBench's antmaze navigate files. To keep the data realistic without simulating a
  million steps, a small block of real episodes is simulated with ``mango_data.examples.make_example`` and tiled
  (whole episodes, so ``terminals`` stay correct) up to the requested number of episodes. Both files are cached in the
  work directory, so reruns skip building.
- The limit (``limit_s``): the wall time of ``np.load`` decompressing every array of the file plus writing each one
  raw (``np.save``, no fsync) to a temporary directory. No converter can read the source and write its bytes faster
  than this by much, so ``ratio_to_limit = wall_s / limit_s`` says how close the converter is to the floor.
- The conversion: ``mango-data convert FILE --factorization 2x4 --out OUT --force --workers W`` as a child process,
  for W = 1 and 2. For each: wall seconds, rows/s, the child's own peak RSS (``ru_maxrss`` from ``os.wait4``), the
  peak RSS over the source file's bytes and over the decoded bytes of the arrays the converter reads (observations,
  actions, terminals), and the output's size.

With ``--repeat N`` every measurement is taken N times: times are the best (smallest) of the N, peak RSS the largest.
One JSON object goes to stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATASET = "antmaze-medium-navigate-v0"
BLOCK_EPISODES = 20  # episodes actually simulated; the big file repeats them
FACTORIZATION = "2x4"
WORKERS = (1, 2)
GOAL = {"ratio_to_limit": 1.5, "peak_rss_over_source_bytes": 2.0}
CONVERTER_KEYS = ("observations", "actions", "terminals")  # what the converter decodes
MB = 1 << 20


def log(message: str) -> None:
    print(f"[bench convert] {message}", file=sys.stderr, flush=True)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` to a temporary name beside ``path``, then rename, so a cache file is never partial."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def simulated_block(workdir: Path, episodes: int, episode_rows: int) -> Path:
    """A small file of real simulated episodes (cached)."""
    from mango_data.examples import make_example

    path = workdir / f"block-{episodes}x{episode_rows}.npz"
    if path.exists():
        log(f"reusing simulated block {path}")
        return path
    log(f"simulating {episodes} x {episode_rows} rows of {DATASET} into {path}")
    start = time.perf_counter()
    make_example(DATASET, path, episodes=episodes, episode_rows=episode_rows, seed=0, force=True)
    log(f"simulated in {time.perf_counter() - start:.1f}s")
    return path


def source_file(workdir: Path, episodes: int, episode_rows: int) -> Path:
    """The benchmark's source: the simulated block's episodes repeated to ``episodes`` episodes (cached)."""
    path = workdir / f"tiled-{episodes}x{episode_rows}" / f"{DATASET}.npz"
    if path.exists():
        log(f"reusing source {path}")
        return path
    block = simulated_block(workdir, min(BLOCK_EPISODES, episodes), episode_rows)
    log(f"tiling {block.name} to {episodes} episodes")
    start = time.perf_counter()
    with np.load(block) as npz:
        small = {k: npz[k] for k in npz.files}
    rows = episodes * episode_rows
    reps = -(-rows // small["terminals"].shape[0])
    arrays = {k: np.concatenate([v] * reps)[:rows] for k, v in small.items()}  # whole episodes: rows is a multiple
    terminals = arrays["terminals"]
    assert int(terminals.sum()) == episodes and terminals[-1] and terminals[episode_rows - 1 :: episode_rows].all()
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_savez(path, arrays)
    log(f"wrote {path} ({path.stat().st_size / MB:.0f} MiB) in {time.perf_counter() - start:.1f}s")
    return path


@dataclass(frozen=True)
class Limit:
    seconds: float
    decoded_bytes: int  # of the arrays the converter reads
    rows: int
    episodes: int


def measure_limit(source: Path, scratch: Path) -> Limit:
    """Decompress every array of ``source`` and write each raw; time the whole."""
    out = Path(tempfile.mkdtemp(prefix="limit-", dir=scratch))
    try:
        start = time.perf_counter()
        decoded = 0
        with np.load(source, allow_pickle=False) as npz:
            for key in npz.files:
                array = npz[key]
                np.save(out / f"{key}.npy", array)
                if key in CONVERTER_KEYS:
                    decoded += array.nbytes
                if key == "terminals":
                    rows, episodes = int(array.shape[0]), int(array.sum())
                del array
        seconds = time.perf_counter() - start
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return Limit(seconds, decoded, rows, episodes)


def mango_data_command() -> list[str]:
    """The ``mango-data`` script of this interpreter's environment (else the one on PATH)."""
    beside = Path(sys.executable).with_name("mango-data")
    found = str(beside) if beside.exists() else shutil.which("mango-data")
    if found is None:
        sys.exit("mango-data is not installed (pip install -e .)")
    return [found]


def disk_usage(root: Path) -> tuple[int, int]:
    """(apparent bytes, allocated bytes) of every file under ``root``."""
    apparent = allocated = 0
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            st = os.lstat(os.path.join(dirpath, name))
            apparent += st.st_size
            allocated += st.st_blocks * 512
    return apparent, allocated


@dataclass(frozen=True)
class ChildRun:
    seconds: float
    peak_rss_bytes: int


def run_child(argv: list[str], log_path: Path) -> ChildRun:
    """Run ``argv``; return its wall time and its own peak RSS (from ``os.wait4``, not this process's children)."""
    with open(log_path, "wb") as out:
        start = time.perf_counter()
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here; tell Popen so it does not wait again
    if proc.returncode != 0:
        sys.stderr.write(log_path.read_text(errors="replace"))
        sys.exit(f"{' '.join(argv)} failed with status {proc.returncode}")
    return ChildRun(seconds, usage.ru_maxrss * 1024)  # ru_maxrss is in KiB on Linux


def measure_convert(source: Path, workdir: Path, workers: int, repeat: int, limit: Limit, source_bytes: int) -> dict:
    out = workdir / f"out-w{workers}"
    argv = [
        *mango_data_command(),
        "convert",
        str(source),
        "--factorization",
        FACTORIZATION,
        "--out",
        str(out),
        "--force",
        "--workers",
        str(workers),
    ]
    runs = []
    for i in range(repeat):
        shutil.rmtree(out, ignore_errors=True)  # so --force has nothing to delete inside the timed run
        run = run_child(argv, workdir / f"convert-w{workers}.log")
        log(f"workers={workers} run {i + 1}/{repeat}: {run.seconds:.2f}s, peak RSS {run.peak_rss_bytes / MB:.0f} MiB")
        runs.append(run)
    wall = min(r.seconds for r in runs)
    peak = max(r.peak_rss_bytes for r in runs)
    apparent, allocated = disk_usage(out)
    return {
        "workers": workers,
        "command": " ".join(argv[1:]),
        "wall_s": round(wall, 3),
        "wall_s_all": [round(r.seconds, 3) for r in runs],
        "rows_per_s": round(limit.rows / wall),
        "peak_rss_mb": round(peak / MB, 1),
        "ratio_to_limit": round(wall / limit.seconds, 3),
        "peak_rss_over_source_bytes": round(peak / source_bytes, 3),
        "peak_rss_over_decoded_bytes": round(peak / limit.decoded_bytes, 3),
        "output_bytes": apparent,
        "output_disk_bytes": allocated,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000, help="episodes in the source file (default 1000)")
    parser.add_argument("--episode-rows", type=int, default=1001, help="rows per episode (default 1001)")
    parser.add_argument("--workdir", type=Path, help="where files are built and cached (default: a new temp dir)")
    parser.add_argument("--repeat", type=int, default=1, help="take the best of this many runs (default 1)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.episode_rows < 2 or args.repeat < 1:
        parser.error("need --episodes >= 1, --episode-rows >= 2 and --repeat >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-convert-"))
    workdir.mkdir(parents=True, exist_ok=True)
    log(f"work directory {workdir}")
    source = source_file(workdir, args.episodes, args.episode_rows)
    source_bytes = source.stat().st_size

    limits = []
    for i in range(args.repeat):
        limits.append(measure_limit(source, workdir))
        log(f"limit run {i + 1}/{args.repeat}: {limits[-1].seconds:.2f}s")
    limit = min(limits, key=lambda x: x.seconds)

    runs = [measure_convert(source, workdir, w, args.repeat, limit, source_bytes) for w in WORKERS]
    result = {
        "benchmark": "convert",
        "source": str(source),
        "rows": limit.rows,
        "episodes": limit.episodes,
        "source_file_bytes": source_bytes,
        "source_decoded_bytes": limit.decoded_bytes,
        "limit_s": round(limit.seconds, 3),
        "limit_s_all": [round(x.seconds, 3) for x in limits],
        "cpus": os.cpu_count(),
        "runs": runs,
        "goal": GOAL,
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
