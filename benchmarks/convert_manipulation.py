"""Benchmark of manipulation conversion (P5): RoboFactory-sized trajectory files to 64×64 multi-entity shards,
against plain gzip decoding of the same frames.

The source: a trajectory file in RoboFactory's layout (``RecordEpisodeMA``: ``traj_<n>``, two agents ``panda-0/1``,
``actions/<uid>`` (T, 8) float64, ``obs/agent/<uid>/qpos|qvel`` (T+1, 9), three 320×240 cameras
``head_camera_agent0/1`` and ``head_camera_global`` written by h5py with gzip level 5, as ManiSkill does), with frames
that compress like rendered scenes (smooth gradients, moving blocks, mild sensor noise). It is written once into the
work directory and reused.

What is timed (medians of ``--repeat`` rounds, rounds interleaved):
- the limit, ``decode_s``: ``h5py`` reading every camera frame of every trajectory (gzip decoding, what any reader of
  the file must do), with nothing else;
- ``convert_s`` for each ``--workers`` value: ``mango-data convert`` (``mango_data.convert.entities.convert_entities``)
  to ``--image-size`` 64: read, decode, resize (PIL box filter), relabel, hash, compress and write every array.
``ratio = convert_s / decode_s`` (the goal is ≤ 1.5). Whether the outputs of all worker counts share one
``content_sha256`` is checked. One JSON object goes to stdout; progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERAS = ("head_camera_agent0", "head_camera_agent1", "head_camera_global")
UIDS = ("panda-0", "panda-1")


def log(message: str) -> None:
    print(f"[bench convert_manipulation] {message}", file=sys.stderr, flush=True)


def frames_like_a_scene(rng: np.random.Generator, t: int, height: int, width: int, camera: int) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.stack([90 + 60 * xx / width + 10 * camera, 110 + 50 * yy / height, 140 - 40 * xx / width], -1)
    out = np.empty((t + 1, height, width, 3), dtype=np.uint8)
    for i in range(t + 1):
        frame = base.copy()
        for b in range(3):  # blocks (arms, objects) that move a little every step
            cx = int((0.3 + 0.2 * b) * width + 40 * np.sin(0.05 * i + b))
            cy = int((0.4 + 0.15 * b) * height + 20 * np.cos(0.04 * i + 2 * b))
            frame[max(cy - 20, 0) : cy + 20, max(cx - 25, 0) : cx + 25] = (200 - 50 * b, 60 + 60 * b, 40 + 70 * b)
        frame += rng.normal(0.0, 2.0, size=frame.shape)
        out[i] = np.clip(frame, 0, 255).astype(np.uint8)
    return out


def source_file(workdir: Path, episodes: int, steps: int, height: int, width: int) -> Path:
    import h5py

    path = workdir / f"LiftBarrier-rf-{episodes}x{steps}-{width}x{height}.h5"
    if path.exists():
        return path
    log(f"writing {path.name}: {episodes} trajectories x {steps} steps, 3 cameras {width}x{height}")
    rng = np.random.default_rng(0)
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        for n in range(episodes):
            g = f.create_group(f"traj_{n}")
            for uid in UIDS:
                g.create_dataset(f"actions/{uid}", data=rng.uniform(-1, 1, (steps, 8)))
                g.create_dataset(f"obs/agent/{uid}/qpos", data=rng.normal(size=(steps + 1, 9)).astype(np.float32))
                g.create_dataset(f"obs/agent/{uid}/qvel", data=rng.normal(size=(steps + 1, 9)).astype(np.float32))
            for c, cam in enumerate(CAMERAS):
                g.create_dataset(f"obs/sensor_data/{cam}/rgb", data=frames_like_a_scene(rng, steps, height, width, c),
                                 compression="gzip", compression_opts=5)  # fmt: skip
            success = np.zeros(steps, dtype=bool)
            success[-10:] = True
            g.create_dataset("success", data=success)
            g.create_dataset("terminated", data=success.copy())
            g.create_dataset("truncated", data=np.zeros(steps, dtype=bool))
    os.replace(tmp, path)
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": "LiftBarrier-rf", "env_kwargs": {},
                                                                  "max_episode_steps": 500},
                                                     "episodes": [{"episode_id": n} for n in range(episodes)]}))
    return path


def decode_all(path: Path) -> int:
    import h5py

    frames = 0
    with h5py.File(path, "r") as f:
        for name in f:
            for cam in CAMERAS:
                frames += f[f"{name}/obs/sensor_data/{cam}/rgb"][...].shape[0]
    return frames


def convert_once(path: Path, out: Path, workers: int, size: int) -> tuple[float, str]:
    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_data.relabel import GoalStages

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    m = convert_entities([str(path)], out, EntityOptions(image_size=size, workers=workers,
                                                         goal_stages=GoalStages.parse("success")))  # fmt: skip
    return time.perf_counter() - start, m["content_sha256"]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps", type=int, default=100, help="actions per trajectory")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--workers", default="1,2")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-manip-"))
    workdir.mkdir(parents=True, exist_ok=True)
    src = source_file(workdir, args.episodes, args.steps, 240, 320)
    workers = [int(w) for w in args.workers.split(",")]
    decode, converts, hashes = [], {w: [] for w in workers}, set()
    frames = 0
    for r in range(args.repeat):
        start = time.perf_counter()
        frames = decode_all(src)
        decode.append(time.perf_counter() - start)
        for w in workers:
            seconds, digest = convert_once(src, workdir / f"out-w{w}", w, args.image_size)
            converts[w].append(seconds)
            hashes.add(digest)
        log(f"round {r}: decode {decode[-1]:.2f}s, " + ", ".join(f"w{w} {converts[w][-1]:.2f}s" for w in workers))
    d = statistics.median(decode)
    raw = frames * 240 * 320 * 3
    result = {
        "benchmark": "convert_manipulation",
        "source": str(src),
        "source_bytes": src.stat().st_size,
        "episodes": args.episodes,
        "steps": args.steps,
        "frames": frames,
        "raw_frame_bytes": raw,
        "image_size": args.image_size,
        "cpus": os.cpu_count(),
        "limit": "h5py decoding of every camera frame (gzip), nothing else",
        "decode_s": round(d, 3),
        "decode_frames_per_s": round(frames / d, 1),
        "convert": [
            {
                "workers": w,
                "convert_s": round(statistics.median(v), 3),
                "frames_per_s": round(frames / statistics.median(v), 1),
                "ratio_to_decode": round(statistics.median(v) / d, 3),
            }
            for w, v in converts.items()
        ],
        "same_content_sha256_for_all_workers": len(hashes) == 1,
        "goal_ratio": 1.5,
        "rounds": {"decode_s": decode, **{f"convert_w{w}_s": v for w, v in converts.items()}},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
