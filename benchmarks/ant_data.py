"""Is the collected ant data realistic? antmaze-medium navigate / stitch / explore made with `mango-data collect` and
the shipped expert, as OGBench made its datasets, with the statistics that tell: how often the expert reaches its
goals, how fast it moves, how much of the maze it covers; plus a coverage picture of each.

Navigate defaults to OGBench's size (1000 episodes × 1001 steps); stitch and explore default to smaller samples
(OGBench: 5000 × 201 and 10000 × 501) since their statistics settle quickly. One JSON object on stdout.

    MUJOCO_GL=egl python benchmarks/ant_data.py --workdir /tmp/mango-ant-data --workers 2 \
        > benchmarks/results/ant_data.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ENV = "antmaze-medium-v0"
DT = 0.1  # seconds per step


def log(message: str) -> None:
    print(f"[ant data] {message}", file=sys.stderr, flush=True)


def npz_path(workdir: Path, kind: str, episodes: int) -> Path:
    return workdir / f"antmaze-medium-{kind}-{episodes}" / f"antmaze-medium-{kind}-v0.npz"


def collect_kind(workdir: Path, kind: str, episodes: int, workers: int) -> tuple[Path, dict]:
    from mango_data.sim.collect import collect, make_spec

    out = npz_path(workdir, kind, episodes)
    record = out.with_suffix(".json")
    if record.exists():
        return out, json.loads(record.read_text())
    out.parent.mkdir(parents=True, exist_ok=True)
    spec = make_spec(ENV, kind, episodes, val_episodes=0)
    log(f"collecting {kind}: {episodes} episodes × {spec.episode_steps} steps with {workers} workers")
    result = collect(spec, out, workers=workers, force=True)
    info = {"kind": kind, "episodes": episodes, "episode_steps": spec.episode_steps, "noise": spec.noise,
            "rows": result.rows, "wall_s": round(result.wall_s, 1), "rows_per_s": round(result.rows / result.wall_s),
            "goals_reached": result.goals_reached, "episodes_at_goal": result.episodes_at_goal,
            "episodes_in_goal_cell": result.episodes_in_goal_cell,
            "workers": workers}  # fmt: skip
    record.write_text(json.dumps(info))
    return out, info


def statistics(path: Path, info: dict) -> dict:
    """Goal reaching, speed and coverage from the file itself."""
    import gymnasium
    import ogbench  # noqa: F401

    with np.load(path) as f:
        qpos = f["qpos"]
    steps = info["episode_steps"]
    xy = qpos[:, :2].reshape(info["episodes"], steps, 2)
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=-1) / DT
    maze = gymnasium.make(ENV).unwrapped
    free = {tuple(int(v) for v in ij) for ij in np.argwhere(maze.maze_map == 0)}
    visited = {maze.xy_to_ij(p) for p in qpos[:: max(1, len(qpos) // 200_000), :2]}
    fell = float(np.mean(qpos[:, 2] < 0.3))  # torso height: the ant is upright at ≈ 0.55–0.75
    out = {
        **info,
        "mean_speed_m_per_s": round(float(speed.mean()), 3),
        "cells_visited": f"{len(visited & free)}/{len(free)}",
        "fraction_rows_torso_below_0.3m": round(fell, 4),
        "mean_displacement_per_episode_m": round(float(np.linalg.norm(xy[:, -1] - xy[:, 0], axis=-1).mean()), 2),
    }
    if info["kind"] == "navigate":
        out["goals_reached_per_1000_steps"] = round(1000 * info["goals_reached"] / info["rows"], 2)
    if info["kind"] == "stitch":
        out["episodes_ending_within_0.5m_of_goal"] = round(info["episodes_at_goal"] / info["episodes"], 3)
        out["episodes_ending_in_the_goal_cell"] = round(info["episodes_in_goal_cell"] / info["episodes"], 3)
    return out


def coverage_picture(workdir: Path, path: Path, kind: str, out_png: Path) -> None:
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.curation.plots import plot
    from mango_data.format.reader import open_dataset

    converted = workdir / f"antmaze-medium-{kind}-2x4"
    if not converted.exists():
        convert(path, converted, ConvertOptions("2x4"))
    plot(open_dataset(converted), out_png, kind="coverage")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-ant-data"))
    p.add_argument("--navigate", type=int, default=1000, help="navigate episodes (1001 steps)")
    p.add_argument("--stitch", type=int, default=1000, help="stitch episodes (201 steps)")
    p.add_argument("--explore", type=int, default=200, help="explore episodes (501 steps)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--pictures", type=Path, help="write coverage-antmaze-medium-<kind>-expert.png here")
    args = p.parse_args(argv)
    result: dict = {"benchmark": "ant_data", "env": ENV, "kinds": {}}
    for kind in ("navigate", "stitch", "explore"):
        path, info = collect_kind(args.workdir, kind, getattr(args, kind), args.workers)
        result["kinds"][kind] = statistics(path, info)
        log(json.dumps(result["kinds"][kind]))
        if args.pictures:
            coverage_picture(args.workdir, path, kind, args.pictures / f"coverage-antmaze-medium-{kind}-expert.png")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
