"""Benchmark of `mango-data convert` on an antmaze-sized OGBench file, against the cost of just reading it.

What is measured:

- The source: an OGBench-format ``.npz`` (``observations`` float32 [T, 29], ``actions`` float32 [T, 8], ``terminals``
  bool [T], ``qpos`` float32 [T, 15], ``qvel`` float32 [T, 14], written with ``np.savez_compressed``), 1000 episodes of
  1001 rows by default, the size of OGBench's antmaze navigate files. To keep the data realistic without simulating a
  million steps, a small block of real episodes is simulated with ``mango_data.sim.examples.make_example`` and tiled
  (whole episodes, so ``terminals`` stay correct) up to the requested number of episodes. Both files are cached in the
  work directory, so reruns skip building.
- The limit (``limit_s``): the wall time of ``np.load`` decompressing every array of the file plus writing each one
  raw (``np.save``, no fsync) to a temporary directory. No converter can read the source and write its bytes faster
  than this by much, so ``ratio_to_limit = wall_s / limit_s`` says how close the converter is to the floor.
- The conversion: ``mango-data convert FILE --factorization 2x4 --out OUT --force --workers W`` as a child process,
  for W = 1 and 2. For each: wall seconds, rows/s, the child's own peak RSS (``VmHWM``, read by the child as it
  exits), the peak RSS over the source file's bytes and over the decoded bytes of the arrays the converter reads
  (observations, actions, terminals), and the output's size.

With ``--repeat N`` the limit and the conversions are measured in N interleaved rounds; times are medians, peak RSS
the largest. ``limit_with_output_s`` is a second floor: decompressing the source plus writing the converter's own
(larger) output arrays raw.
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


def simulated_block(workdir: Path, episodes: int, episode_rows: int) -> Path:
    """A small file of real simulated episodes (cached)."""
    from mango_data.sim.examples import make_example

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
    from mango_data.sim.npz import save_ogbench_npz

    save_ogbench_npz(path, arrays)
    log(f"wrote {path} ({path.stat().st_size / MB:.0f} MiB) in {time.perf_counter() - start:.1f}s")
    return path


@dataclass(frozen=True)
class Limit:
    load_s: float  # np.load decompressing every array of the source
    write_s: float  # writing those arrays raw
    decoded_bytes: int  # of the arrays the converter reads
    rows: int
    episodes: int

    @property
    def seconds(self) -> float:
        return self.load_s + self.write_s


def measure_limit(source: Path, scratch: Path) -> Limit:
    """Decompress every array of ``source`` and write each raw; time both parts."""
    out = Path(tempfile.mkdtemp(prefix="limit-", dir=scratch))
    try:
        load_s = write_s = 0.0
        decoded = 0
        with np.load(source, allow_pickle=False) as npz:
            for key in npz.files:
                start = time.perf_counter()
                array = npz[key]
                load_s += time.perf_counter() - start
                start = time.perf_counter()
                np.save(out / f"{key}.npy", array)
                write_s += time.perf_counter() - start
                if key in CONVERTER_KEYS:
                    decoded += array.nbytes
                if key == "terminals":
                    rows, episodes = int(array.shape[0]), int(array.sum())
                del array
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return Limit(load_s, write_s, decoded, rows, episodes)


def measure_output_write(dataset: Path, scratch: Path) -> tuple[float, int]:
    """Seconds to write the converted dataset's arrays raw (what any converter must at least write), and their
    bytes. The arrays are read first, untimed."""
    import mango_data

    ds = mango_data.open(str(dataset))
    arrays = {name: ds.array(name) for name in ds.array_names}
    out = Path(tempfile.mkdtemp(prefix="output-raw-", dir=scratch))
    try:
        start = time.perf_counter()
        for i, array in enumerate(arrays.values()):
            np.save(out / f"{i}.npy", array)
        seconds = time.perf_counter() - start
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return seconds, sum(a.nbytes for a in arrays.values())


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


# The child's own peak RSS. Neither ``os.wait4``'s ``ru_maxrss`` nor the child's ``getrusage`` will do: Linux keeps
# the high-water mark of the memory a process had before ``exec`` (here: this benchmark's, with the source it just
# loaded), so a small child reports the parent's size. ``VmHWM`` in ``/proc/self/status`` is the peak of the
# process's memory since its ``exec``, read by the child itself as it exits.
LAUNCHER = """
import atexit, sys
report = sys.argv.pop(1)
def peak():
    with open("/proc/self/status") as status, open(report, "w") as out:
        out.write(next(line.split()[1] for line in status if line.startswith("VmHWM:")))
atexit.register(peak)
from mango_data.cli import main
sys.argv[0] = "mango-data"
main()
"""


def run_child(argv: list[str], log_path: Path) -> ChildRun:
    """Run ``mango-data argv`` in a fresh interpreter; return its wall time and its own peak RSS (``VmHWM``)."""
    report = log_path.with_suffix(".peak")
    report.unlink(missing_ok=True)
    command = [sys.executable, "-c", LAUNCHER, str(report), *argv]
    with open(log_path, "wb") as out:
        start = time.perf_counter()
        proc = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.stderr.write(log_path.read_text(errors="replace"))
        sys.exit(f"mango-data {' '.join(argv)} failed with status {proc.returncode}")
    return ChildRun(seconds, int(report.read_text()) * 1024)  # VmHWM is in kB


def convert_argv(source: Path, out: Path, workers: int) -> list[str]:
    return ["convert", str(source), "--factorization", FACTORIZATION, "--out", str(out), "--force",
            "--workers", str(workers)]  # fmt: skip


def median(values: list[float]) -> float:
    return float(np.median(values))


def summarize_runs(workers: int, runs: list[ChildRun], limit_s: float, limit_output_s: float, rows: int,
                   source_bytes: int, decoded_bytes: int, out: Path) -> dict:  # fmt: skip
    wall = median([r.seconds for r in runs])
    peak = max(r.peak_rss_bytes for r in runs)
    apparent, allocated = disk_usage(out)
    return {
        "workers": workers,
        "wall_s": round(wall, 3),
        "wall_s_all": [round(r.seconds, 3) for r in runs],
        "rows_per_s": round(rows / wall),
        "peak_rss_mb": round(peak / MB, 1),
        "ratio_to_limit": round(wall / limit_s, 3),
        "ratio_to_limit_with_output": round(wall / limit_output_s, 3),
        "peak_rss_over_source_bytes": round(peak / source_bytes, 3),
        "peak_rss_over_decoded_bytes": round(peak / decoded_bytes, 3),
        "output_bytes": apparent,
        "output_disk_bytes": allocated,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000, help="episodes in the source file (default 1000)")
    parser.add_argument("--episode-rows", type=int, default=1001, help="rows per episode (default 1001)")
    parser.add_argument("--workdir", type=Path, help="where files are built and cached (default: a new temp dir)")
    parser.add_argument(
        "--repeat", type=int, default=1, help="rounds of measurements; medians are reported (default 1)"
    )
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

    # Interleave the limit and the conversions, so that a noisy machine affects all of them alike; report medians.
    limits: list[Limit] = []
    runs: dict[int, list[ChildRun]] = {w: [] for w in WORKERS}
    for i in range(args.repeat):
        limits.append(measure_limit(source, workdir))
        log(f"round {i + 1}/{args.repeat}: limit {limits[-1].seconds:.2f}s")
        for w in WORKERS:
            out = workdir / f"out-w{w}"
            shutil.rmtree(out, ignore_errors=True)  # so --force has nothing to delete inside the timed run
            runs[w].append(run_child(convert_argv(source, out, w), workdir / f"convert-w{w}.log"))
            log(f"  workers={w}: {runs[w][-1].seconds:.2f}s, peak RSS {runs[w][-1].peak_rss_bytes / MB:.0f} MiB")
    output_write_s, output_bytes = measure_output_write(workdir / f"out-w{WORKERS[0]}", workdir)
    limit = limits[0]
    load_s = median([x.load_s for x in limits])
    limit_s = median([x.seconds for x in limits])
    limit_output_s = load_s + output_write_s
    result = {
        "benchmark": "convert",
        "source": str(source),
        "rows": limit.rows,
        "episodes": limit.episodes,
        "source_file_bytes": source_bytes,
        "source_decoded_bytes": limit.decoded_bytes,
        "output_decoded_bytes": output_bytes,
        "limit": "np.load of every source array + writing them raw (median of the rounds)",
        "limit_s": round(limit_s, 3),
        "limit_s_all": [round(x.seconds, 3) for x in limits],
        "limit_with_output": "np.load of the source + writing the converted arrays raw",
        "limit_with_output_s": round(limit_output_s, 3),
        "cpus": os.cpu_count(),
        "runs": [
            summarize_runs(
                w,
                runs[w],
                limit_s,
                limit_output_s,
                limit.rows,
                source_bytes,
                limit.decoded_bytes,
                workdir / f"out-w{w}",
            )
            for w in WORKERS
        ],
        "goal": GOAL,
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
