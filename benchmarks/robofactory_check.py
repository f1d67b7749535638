"""RoboFactory's own ``LiftBarrier-rf`` through Mango's closed-loop env adapter, on a machine with a RoboFactory
checkout (not in CI: RoboFactory is not on PyPI and its assets are a Hugging Face download).

    python benchmarks/robofactory_check.py --robofactory /path/to/RoboFactory --workdir /tmp/rf-check > rf.json

The checkout's ``robofactory`` package is copied into ``--workdir`` (nothing is written into the checkout), with
placeholder assets where its HF assets would be: ManiSkill's own ``table.glb`` for the table and a box for the
barrier mesh (so the scene builds; its physics and looks are not RoboFactory's). Then, with the copy importable in
this process and in spawned workers:

1. **Unseeded resets** (RoboFactory's behaviour): ``gym.make("LiftBarrier-rf")`` and three ``reset(seed=3)``; the
   barrier's x after each (different each time: the scene builder draws from NumPy's global generator).
2. **Mango's adapter**: the ``env_kwargs`` RoboFactory's planner records (``planner/run.py``: its machine's
   ``config`` path, obs/control/render/reward modes, shader packs) through ``checked_env_kwargs`` (the path becomes
   ``scene="table"``), a two-worker ``RolloutPool`` reset with seeds 7 and 8, then 8 and 7: each seed's camera
   frames must be the same in either worker and after any history, and the two seeds' must differ.
3. A few steps holding the arms still: every arm's proprioception and camera frame come back, ``success`` false.

One JSON object goes to stdout; progress to stderr. Exit status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

UIDS = ("panda-0", "panda-1")
CAMERAS = ("head_camera_agent0", "head_camera_agent1")
# What RoboFactory's planner passes to gym.make and RecordEpisodeMA writes to the .json (planner/run.py), at 32×32.
RECORDED = {
    "config": "/home/someone/RoboFactory/robofactory/configs/table/lift_barrier.yaml",
    "obs_mode": "rgb",
    "control_mode": "pd_joint_pos",
    "render_mode": "rgb_array",
    "reward_mode": "dense",
    "sensor_configs": {"shader_pack": "default", "width": 32, "height": 32},
    "human_render_camera_configs": {"shader_pack": "default"},
    "viewer_camera_configs": {"shader_pack": "default"},
    "sim_backend": "cpu",
    "robot_uids": ["panda", "panda"],
}


def log(message: str) -> None:
    print(f"[robofactory_check] {message}", file=sys.stderr, flush=True)


def install_copy(checkout: Path, workdir: Path) -> Path:
    """The checkout's package copied to ``workdir`` with placeholder assets; the directory to put on the path."""
    import mani_skill
    import trimesh

    source = checkout / "robofactory"
    if not (source / "__init__.py").is_file() or not (source / "tasks" / "lift_barrier.py").is_file():
        raise SystemExit(f"--robofactory {checkout}: not a RoboFactory checkout (no robofactory/tasks/lift_barrier.py)")
    if workdir.exists() and any(workdir.iterdir()):
        raise SystemExit(f"--workdir {workdir}: exists and is not empty; choose a new directory")
    root = workdir / "path"
    shutil.copytree(source, root / "robofactory", ignore=shutil.ignore_patterns("policy", "assets", "*.pyc"))
    assets = root / "robofactory" / "assets"
    table = Path(mani_skill.__file__).parent / "utils" / "scene_builder" / "table" / "assets" / "table.glb"
    (assets / "scenes" / "table").mkdir(parents=True)
    shutil.copy(table, assets / "scenes" / "table" / "table.glb")
    barrier = assets / "objects" / "steel_barrier_annotated"
    barrier.mkdir(parents=True)
    trimesh.creation.box(extents=[0.5, 0.1, 0.3]).export(barrier / "textured.obj")
    (barrier / "model_data.json").write_text("{}")
    return root


def commit(checkout: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return out.stdout.strip() or None


def unseeded_resets() -> list[float]:
    import gymnasium as gym
    import robofactory  # noqa: F401  (registers the *-rf envs)

    env = gym.make("LiftBarrier-rf", obs_mode="state_dict", control_mode="pd_joint_pos", sim_backend="cpu",
                   scene="table", robot_uids=("panda", "panda"))  # fmt: skip
    try:
        xs = []
        for _ in range(3):
            env.reset(seed=3)
            xs.append(round(float(env.unwrapped.barrier.pose.p[0, 0]), 4))
        return xs
    finally:
        env.close()


def adapter_checks() -> dict:
    from mango_data.sim.maniskill_rollout import RolloutPool, RolloutSpec, checked_env_kwargs

    kwargs = checked_env_kwargs("LiftBarrier-rf", RECORDED, "recorded.json")
    spec = RolloutSpec("LiftBarrier-rf", kwargs, 500, UIDS, CAMERAS, 16)
    with RolloutPool(spec, 2) as pool:
        first = pool.run({0: ("reset", {"seed": 7}), 1: ("reset", {"seed": 8})})
        again = pool.run({0: ("reset", {"seed": 8}), 1: ("reset", {"seed": 7})})
        hold = {s: ("step", {u: np.concatenate([v.proprio[k][:7], [1.0]]) for k, u in enumerate(UIDS)})
                for s, v in again.items()}  # fmt: skip
        stepped = [pool.run(hold) for _ in range(3)][-1]

    def same(a, b) -> bool:
        return all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))

    return {
        "env_kwargs_passed": {k: list(v) if isinstance(v, tuple) else v for k, v in kwargs.items()},
        "seed_7_same_in_both_workers": same(first[0], again[1]),
        "seed_8_same_in_both_workers": same(first[1], again[0]),
        "seeds_7_and_8_differ": not same(first[0], first[1]),
        "proprio_widths": [len(p) for p in stepped[0].proprio],
        "frame_shapes": [list(i.shape) for i in stepped[0].images],
        "success_after_holding": bool(stepped[0].success or stepped[1].success),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robofactory", required=True, type=Path, help="a RoboFactory git checkout")
    parser.add_argument("--workdir", required=True, type=Path, help="a new (or empty) directory for the copy")
    args = parser.parse_args()
    start = time.perf_counter()
    path = install_copy(args.robofactory.resolve(), args.workdir.resolve())
    sys.path.insert(0, str(path))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(path), os.environ.get("PYTHONPATH", "")])  # the workers too
    log(f"RoboFactory copied to {path} with placeholder assets")
    xs = unseeded_resets()
    log(f"unseeded reset(seed=3) ×3: barrier x {xs}")
    checks = adapter_checks()
    ok = (len(set(xs)) > 1 and checks["seed_7_same_in_both_workers"] and checks["seed_8_same_in_both_workers"]
          and checks["seeds_7_and_8_differ"] and "config" not in checks["env_kwargs_passed"]
          and checks["env_kwargs_passed"].get("scene") == "table" and not checks["success_after_holding"])  # fmt: skip
    result = {"robofactory_commit": commit(args.robofactory), "env": "LiftBarrier-rf",
              "unseeded_reset_seed_3_barrier_x": xs, **checks, "ok": ok,
              "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip
    print(json.dumps(result, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
