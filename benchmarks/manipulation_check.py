"""The manipulation learning check (``benchmarks/learning_check.py --task lift-barrier`` or ``place-food``).

Collects ``--episodes`` demonstrations of Mango's two-arm task with its scripted planner (``mango-data collect``,
seeds 0…, cameras at ``--camera-size``, or none when ``--modes state``; ``--noise`` / ``--gripper-noise`` on the
planner's commands) and ``--final-episodes`` clean held-out ones (seeds 100000…, successful only),
converts the training file (each arm's camera resized to ``--image-size``), trains each algorithm for each seed with
images and with ``images=false`` at the same budget, and scores every run closed loop on the held-out
demonstrations' goals (``mango-learn eval --demos``; docs/evaluation.md), beside a uniformly random policy (joint
targets uniform within the Panda's limits, the gripper uniform in [-1, 1]) and a still one (each arm holds its
current joint positions, gripper open). The paper's question: does vision beat state here?
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ENVS = {"lift-barrier": "MangoLiftBarrier-v1", "place-food": "MangoPlaceFood-v1"}
HELD_OUT_SEED = 100_000  # held-out demonstrations start here; training ones at 0
PANDA_LOW = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, -1.0], np.float32)
PANDA_HIGH = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 1.0], np.float32)


def log(message: str) -> None:
    print(f"[manipulation check] {message}", file=sys.stderr, flush=True)


class Baseline:
    """A policy for ``run_manipulation`` that ignores its goal: ``random`` or ``still``."""

    def __init__(self, kind: str, agents: list[dict], seed: int) -> None:
        self.kind = kind
        self.config = {"dataset": {"agents": agents}}
        self.layout = SimpleNamespace(dims=SimpleNamespace(image_size=0))
        self.rng = np.random.default_rng(seed)
        self.width = sum(len(a["action_columns"]) for a in agents)
        self.agents = agents

    def act(self, obs, goal, obs_image=None, goal_image=None) -> np.ndarray:
        batch = len(obs[0])
        joint = np.zeros((batch, self.width), np.float32)
        for k, a in enumerate(self.agents):
            cols = a["action_columns"]
            if self.kind == "random":
                joint[:, cols] = self.rng.uniform(PANDA_LOW, PANDA_HIGH, size=(batch, len(cols)))
            else:  # still: the current arm joint positions (qpos[:7]), gripper open
                joint[:, cols] = np.concatenate([obs[k][:, :7], np.ones((batch, 1), np.float32)], axis=1)
        return joint


def demonstrations(workdir: Path, env: str, episodes: int, held_out: int, camera: int, workers: int,
                   noise: float = 0.0, gripper_noise: float = 0.0) -> tuple:  # fmt: skip
    """The training demonstrations (seeds 0…, with the planner's ``noise`` and ``gripper_noise``) and the held-out
    ones (clean, successful only); ``camera`` 0: proprioception only."""
    from mango_data.sim.maniskill_collect import collect_manipulation, make_manipulation_spec

    out = {}
    view = f"{camera}px" if camera else "state"
    for name, n, seed, only in (("train", episodes, 0, False), ("held", held_out, HELD_OUT_SEED, True)):
        noisy = name == "train" and (noise or gripper_noise)
        tag = f"-noise{noise}-grip{gripper_noise}" if noisy else ""
        path = workdir / f"{env}-{name}-{n}-{view}{tag}.h5"
        if not path.exists():
            log(f"collecting {n} {name} demonstrations of {env} ({view}{tag}, {workers} workers)")
            spec = make_manipulation_spec(env, n, seed, (camera, camera) if camera else None, only_success=only,
                                          noise=noise if noisy else 0.0,
                                          gripper_noise=gripper_noise if noisy else 0.0,
                                          cameras=bool(camera))  # fmt: skip
            result = collect_manipulation(spec, path, workers=workers)
            log(f"  {result.successes}/{result.attempts} succeeded, {result.steps} steps, {result.wall_s:.0f}s")
        meta = json.loads(path.with_suffix(".json").read_text())
        out[name] = (path, meta)
    return out["train"], out["held"]


def run(args) -> dict:
    import mango_data
    import mango_learn
    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_learn.evaluation.manipulation import run_manipulation

    env = ENVS[args.task]
    episodes = args.episodes or 100
    images = "images" in args.modes.split(",")
    camera = args.camera_size if images else 0  # state only: nothing rendered
    image_size = args.image_size if images else 0
    args.workdir.mkdir(parents=True, exist_ok=True)
    (train, train_meta), (held, _) = demonstrations(args.workdir, env, episodes, args.final_episodes, camera,
                                                    args.workers, args.noise, args.gripper_noise)  # fmt: skip
    data = args.workdir / f"{train.stem}-{image_size}px"
    if not data.exists():
        convert_entities([train], data, EntityOptions(image_size=image_size, workers=args.workers))
    agents = mango_data.open(str(data)).manifest["agents"]
    demo_success = float(np.mean([e["success"] for e in train_meta["episodes"]]))
    result: dict = {
        "benchmark": "learning_check",
        "task": args.task,
        "env": env,
        "dataset": {"episodes": episodes, "camera_size": camera, "image_size": image_size,
                    "noise": args.noise, "gripper_noise": args.gripper_noise, "demo_success_rate": demo_success,
                    "steps": sum(e["elapsed_steps"] for e in train_meta["episodes"])},
        "held_out": {"episodes": args.final_episodes, "first_seed": HELD_OUT_SEED},
        "budget": {"steps": args.steps, "batch_size": args.batch_size, "hidden": args.hidden,
                   "precision": args.precision},
        "baselines": {},
        "algos": {},
    }
    for kind in ("random", "still"):
        start = time.perf_counter()
        episodes_run = run_manipulation(Baseline(kind, agents, 0), env, held, args.final_episodes, args.workers)
        rate = float(np.mean([e.success for e in episodes_run]))
        result["baselines"][kind] = {"success": rate, "mean_length": float(np.mean([e.length for e in episodes_run])),
                                     "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip
        log(f"{kind} policy: success {rate:.3f}")
    for mode in args.modes.split(","):
        for algo in args.algos.split(","):
            runs = []
            for seed in (int(s) for s in args.seeds.split(",")):
                out = args.workdir / f"runs-{args.task}" / f"{algo}-{mode}-s{seed}"
                shutil.rmtree(out, ignore_errors=True)
                start = time.perf_counter()
                mango_learn.fit(algo, str(data), out, steps=args.steps, batch_size=args.batch_size, seed=seed,
                                sets={"hidden": args.hidden, "images": mode == "images"},
                                log_every=max(1, args.steps // 10), precision=args.precision)  # fmt: skip
                train_s = time.perf_counter() - start
                start = time.perf_counter()
                final = mango_learn.evaluate(out, demos=held, episodes=args.final_episodes, workers=args.workers)
                runs.append({"seed": seed, "train_s": round(train_s, 1),
                             "eval_s": round(time.perf_counter() - start, 1),
                             "success": final["overall_success"],
                             "mean_length": final["tasks"][0]["mean_length"],
                             "goals_reached": final["goals_reached"]})  # fmt: skip
                log(f"{algo} {mode} seed {seed}: success {final['overall_success']:.3f} (train {train_s:.0f}s)")
                if args.goal_stages:  # the same run on the same demonstrations, their goal stages one after another
                    staged = mango_learn.evaluate(out, demos=held, episodes=args.final_episodes, workers=args.workers,
                                                  goal_stages=args.goal_stages)  # fmt: skip
                    runs[-1]["multi_goal"] = {"goal_stages": args.goal_stages, "success": staged["overall_success"],
                                              "goals_reached": staged["goals_reached"],
                                              "mean_length": staged["tasks"][0]["mean_length"]}  # fmt: skip
                    log(f"  with its goal stages: success {staged['overall_success']:.3f}, stages reached "
                        f"{staged['goals_reached']:.3f}")  # fmt: skip
            rates = [r["success"] for r in runs]
            result["algos"][f"{algo}-{mode}"] = {"success_mean": float(np.mean(rates)),
                                                 "success_std": float(np.std(rates)), "runs": runs}  # fmt: skip
            if args.goal_stages:
                multi = [r["multi_goal"]["success"] for r in runs]
                result["algos"][f"{algo}-{mode}"].update(multi_goal_success_mean=float(np.mean(multi)),
                                                         multi_goal_success_std=float(np.std(multi)))  # fmt: skip
    return result
