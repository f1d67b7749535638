"""The manipulation loop against the real ManiSkill3 simulator, through the CLI as users run it: ``mango-data collect``
of a Mango two-arm task with its planner (RoboFactory's layout, success, the same bytes for any --workers, an exact
replay), conversion, a short fit on the agents' camera images, and ``mango-learn eval --demos`` closed loop (the
same result for any --workers, the RESULT.json schema, one-line errors). Skipped without mani_skill or Vulkan; fails
instead where MANGO_MANISKILL is set (CI)."""

import json
from types import SimpleNamespace

import gymnasium
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

import mango_data
from mango_data.cli import cli as data_cli
from mango_data.errors import MangoError
from mango_data.sim import maniskill_collect
from mango_data.sim.maniskill_record import to_numpy
from mango_learn.cli import cli as learn_cli
from tests.helpers import require_maniskill_simulator

require_maniskill_simulator()

pytestmark = [pytest.mark.maniskill, pytest.mark.filterwarnings("ignore::DeprecationWarning:mani_skill")]

ENV = "MangoLiftBarrier-v1"
UIDS = ["panda-0", "panda-1"]
CAMERAS = ["head_camera_agent0", "head_camera_agent1", "head_camera_global"]
SIZE = 32


def _ok(cli, args):
    r = CliRunner().invoke(cli, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


def _error(cli, args) -> str:
    r = CliRunner().invoke(cli, [str(a) for a in args])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    lines = [x for x in r.output.splitlines() if x.startswith("Error:")]
    assert len(lines) == 1, r.output
    return lines[0]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("closed-loop")
    common = ["--camera-size", f"{SIZE}x{SIZE}", "-q"]
    out = _ok(data_cli, ["collect", ENV, "--episodes", 2, "--out", root / "train.h5", *common])
    assert "2 of 2 attempts succeeded, 100 %" in out
    _ok(data_cli, ["collect", ENV, "--episodes", 2, "--out", root / "train-w2.h5", "--workers", 2, *common])
    _ok(data_cli, ["collect", ENV, "--episodes", 1, "--seed", 500, "--only-success", "--out", root / "held.h5",
                   *common])  # fmt: skip
    return root


def test_collect_writes_robofactorys_layout_and_succeeds(demos):
    meta = json.loads((demos / "train.json").read_text())
    info = meta["env_info"]
    assert info["env_id"] == ENV and info["max_episode_steps"] == 500
    assert info["env_kwargs"] == {"robot_uids": ["panda", "panda"], "obs_mode": "rgb", "control_mode": "pd_joint_pos",
                                  "sim_backend": "cpu", "sensor_configs": {"width": SIZE, "height": SIZE}}  # fmt: skip
    assert meta["source_type"] == "motionplanning" and "2 of 2 attempts succeeded" in meta["source_desc"]
    with h5py.File(demos / "train.h5") as f:
        assert sorted(f) == ["traj_0", "traj_1"]
        for n, e in enumerate(meta["episodes"]):
            assert e["episode_id"] == n and e["episode_seed"] == n and e["success"] is True
            assert e["reset_kwargs"] == {"options": {"reconfigure": True}, "seed": n}
            assert e["control_mode"] == {uid: "pd_joint_pos" for uid in UIDS}
            g = f[f"traj_{n}"]
            t = e["elapsed_steps"]
            assert 50 <= t <= 250
            for uid in UIDS:
                a = g[f"actions/{uid}"]
                assert a.shape == (t, 8) and a.dtype == np.float64  # as RoboFactory's planner writes them
                assert np.all(np.abs(a[:, 7]) <= 1)
                assert g[f"obs/agent/{uid}/qpos"].shape == (t + 1, 9)
            assert sorted(g["obs/sensor_data"]) == CAMERAS
            for cam in CAMERAS:
                rgb = g[f"obs/sensor_data/{cam}/rgb"]
                assert rgb.shape == (t + 1, SIZE, SIZE, 3) and rgb.dtype == np.uint8 and rgb.compression == "gzip"
            success = g["success"][...]
            assert success[-1] and not success[0]  # the planner ends in success, and it starts unsolved
            assert g["terminated"][...].tolist() == success.tolist()  # ManiSkill terminates on success


def test_collect_gives_the_same_bytes_with_any_number_of_workers(demos):
    assert (demos / "train.h5").read_bytes() == (demos / "train-w2.h5").read_bytes()
    a, b = (json.loads((demos / f"{n}.json").read_text()) for n in ("train", "train-w2"))
    assert a == b


def test_replaying_a_demo_reproduces_it_exactly(demos):
    """A fresh env made from the .json's env_kwargs, reset with an episode's reset_kwargs, stepped with its actions."""
    from mango_data.sim.maniskill_tasks import register

    register()
    meta = json.loads((demos / "train.json").read_text())
    kwargs = {**meta["env_info"]["env_kwargs"], "obs_mode": "state_dict"}
    kwargs["robot_uids"] = tuple(kwargs["robot_uids"])
    kwargs.pop("sensor_configs")
    env = gymnasium.make(ENV, max_episode_steps=meta["env_info"]["max_episode_steps"], **kwargs)
    try:
        e = meta["episodes"][1]
        with h5py.File(demos / "train.h5") as f:
            g = f["traj_1"]
            actions = {uid: g[f"actions/{uid}"][...] for uid in UIDS}
            qpos = g["obs/agent/panda-1/qpos"][...]
        obs, _ = env.reset(**e["reset_kwargs"])
        got = [to_numpy(obs["agent"]["panda-1"]["qpos"])]
        for t in range(e["elapsed_steps"]):
            obs, *_ = env.step({uid: actions[uid][t].astype(np.float32) for uid in UIDS})
            got.append(to_numpy(obs["agent"]["panda-1"]["qpos"]))
        np.testing.assert_array_equal(np.stack(got), qpos)
    finally:
        env.close()


def test_convert_fit_and_evaluate_closed_loop(demos, tmp_path):
    ds = tmp_path / "lift"
    _ok(data_cli, ["convert", demos / "train.h5", "--out", ds, "--image-size", SIZE, "-q"])
    m = mango_data.open(str(ds)).manifest
    assert [a["camera"] for a in m["agents"]] == CAMERAS[:2] and m["params"]["global_cameras"] == CAMERAS[2:]
    run = tmp_path / "run"
    _ok(learn_cli, ["fit", "gcmbc", ds, "--out", run, "--steps", 5, "--batch-size", 16, "-q"])
    config = json.loads((run / "config.json").read_text())
    assert config["dataset"]["image_size"] == SIZE  # the agents see their cameras
    results = []
    for workers in (1, 2):
        out = tmp_path / f"result-w{workers}.json"
        text = _ok(learn_cli, ["eval", run, "--demos", demos / "held.h5", "--episodes", 1, "--max-steps", 4,
                               "--workers", workers, "--out", out, "-q"])  # fmt: skip
        assert f"overall success 0.000 on {ENV}" in text
        results.append(json.loads(out.read_text()))
    r = results[0]
    assert r["env"] == ENV and r["algo"] == "gcmbc" and r["step"] == 5 and r["episodes_per_task"] == 1
    assert [t["task_id"] for t in r["tasks"]] == [1] and r["tasks"][0]["episodes"] == 1
    assert r["episodes"] == [{"demo": 0, "seed": 500, "success": False, "length": 4, "goals": 1,
                              "goals_reached": 0, "scene_matches_demo": True}]  # fmt: skip
    assert r["goal_stages"] is None and r["goals_reached"] == 0.0 and r["scenes_matching_demos"] == 1.0
    assert "warning" not in text
    assert r["demos"]["path"] == str((demos / "held.h5").resolve()) and len(r["demos"]["sha256"]) == 64
    assert r["dataset"]["content_sha256"] == m["content_sha256"] and r["overall_success"] == 0.0
    assert (run / "eval-step-5.json").is_file()
    assert {k: v for k, v in results[1].items() if k != "wall_s"} == {k: v for k, v in r.items() if k != "wall_s"}

    staged = tmp_path / "staged.json"
    text = _ok(learn_cli, ["eval", run, "--demos", demos / "held.h5", "--episodes", 1, "--max-steps", 4,
                           "--goal-stages", "success", "--out", staged, "-q"])  # fmt: skip
    assert "goal stages reached 0.000 (fraction of the 5 per episode" in text
    s = json.loads(staged.read_text())
    assert s["goal_stages"] == {"anchor": "success", "fractions": [0.2, 0.4, 0.6, 0.8, 1.0]}
    assert s["episodes"][0]["goals"] == 5 and "goal stages, one after another" in s["protocol"]
    assert json.loads((run / "eval-step-5-goal-stages.json").read_text()) == s  # beside the run's own result
    assert json.loads((run / "eval-step-5.json").read_text())["goal_stages"] is None
    # A reset that does not reproduce its demonstration's scene (here: another seed in its .json) is reported.
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "held.h5").write_bytes((demos / "held.h5").read_bytes())
    meta = json.loads((demos / "held.json").read_text())
    meta["episodes"][0]["reset_kwargs"]["seed"] = 501
    (moved / "held.json").write_text(json.dumps(meta))
    text = _ok(learn_cli, ["eval", run, "--demos", moved / "held.h5", "--episodes", 1, "--max-steps", 1,
                           "--out", tmp_path / "moved.json", "-q"])  # fmt: skip
    assert "warning: 100% of the resets did not show their demonstration's first frame" in text
    m = json.loads((tmp_path / "moved.json").read_text())
    assert m["scenes_matching_demos"] == 0.0 and m["episodes"][0]["scene_matches_demo"] is False
    assert "fractions must increase" in _error(learn_cli, ["eval", run, "--demos", demos / "held.h5",
                                                           "--goal-stages", "0.5,0.2"])  # fmt: skip

    assert "--demos FILE.h5" in _error(learn_cli, ["eval", run])
    assert "only for locomotion" in _error(learn_cli, ["eval", run, "--demos", demos / "held.h5", "--video",
                                                        tmp_path / "v"])  # fmt: skip
    other = tmp_path / "other"
    other.mkdir()
    for suffix in (".h5", ".json"):
        data = (demos / f"held{suffix}").read_bytes()
        (other / f"held{suffix}").write_bytes(data.replace(ENV.encode(), b"MangoPlaceFood-v1") if suffix == ".json"
                                              else data)  # fmt: skip
    line = _error(learn_cli, ["eval", run, "--demos", other / "held.h5", "--episodes", 1])
    assert "recorded in MangoPlaceFood-v1, not MangoLiftBarrier-v1" in line
    assert "fewer than --episodes 3" in _error(learn_cli, ["eval", run, "--demos", demos / "held.h5", "--episodes", 3])


@pytest.mark.parametrize(("env", "image_size"), [("MangoPlaceFood-v1", SIZE), ("TwoRobotStackCube-v1", 0)])
def test_the_other_tasks_close_the_loop_from_the_command_line(env, image_size, tmp_path):
    """collect → convert → fit → eval (with and without goal stages) for the other two tasks. TwoRobotStackCube-v1
    (ManiSkill's own) has one global camera and none per arm, so its runs see proprioception only."""
    # one demonstration (the planners' succeed) both to train on and, here only, as the held-out goal: the test is
    # of the loop, not of generalization
    _ok(data_cli, ["collect", env, "--episodes", 1, "--only-success", "--out", tmp_path / "train.h5", "--camera-size",
                   f"{SIZE}x{SIZE}", "-q"])  # fmt: skip
    _ok(data_cli, ["convert", tmp_path / "train.h5", "--out", tmp_path / "ds", "--image-size", SIZE, "-q"])
    _ok(learn_cli, ["fit", "gcmbc", tmp_path / "ds", "--out", tmp_path / "run", "--steps", 3, "--batch-size", 8, "-q"])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["dataset"]["image_size"] == image_size
    for stages in ([], ["--goal-stages", "success"]):
        out = tmp_path / f"result{len(stages)}.json"
        text = _ok(learn_cli, ["eval", tmp_path / "run", "--demos", tmp_path / "train.h5", "--episodes", 1,
                               "--max-steps", 3, "--out", out, "-q", *stages])  # fmt: skip
        assert f"overall success 0.000 on {env}" in text
        result = json.loads(out.read_text())
        assert result["env"] == env and result["episodes"][0]["length"] == 3
        assert result["episodes"][0]["goals"] == (5 if stages else 1)


class GoalSeeker:
    """A policy for ``run_manipulation`` that commands each arm to its goal's joint positions (``pd_joint_pos``:
    the action is the joint targets; the gripper open or closed as the goal's fingers are) and records its goals."""

    def __init__(self) -> None:
        self.agents = [{"name": u, "action_columns": list(range(8 * k, 8 * k + 8))} for k, u in enumerate(UIDS)]
        self.config = {"dataset": {"agents": self.agents}}
        self.layout = SimpleNamespace(dims=SimpleNamespace(image_size=0))
        self.given: list[np.ndarray] = []  # per call: the goals of the first episode, agents side by side

    def act(self, obs, goal, obs_images=None, goal_images=None) -> np.ndarray:
        self.given.append(np.concatenate([g[0] for g in goal]))
        joint = np.zeros((len(obs[0]), 16), np.float32)
        for k, a in enumerate(self.agents):
            gripper = np.where(goal[k][:, 7:8] > 0.035, 1.0, -1.0)
            joint[:, a["action_columns"]] = np.concatenate([goal[k][:, :7], gripper], axis=1)
        return joint


def test_goal_stages_are_fed_one_after_another_and_reached(demos):
    """A policy that drives the arms to its goal's joint positions reaches each of the five stages in turn: it is
    given stage 1's goal, then stage 2's, …, in the demonstration's order, each until the arms got there."""
    from mango_data.relabel import GoalStages
    from mango_learn.evaluation.manipulation import demo_goals, run_manipulation

    held = demos / "held.h5"
    (goal,), _ = demo_goals(held, tuple(UIDS), (None, None), 0, 1, GoalStages())
    stage_goals = [np.concatenate(f.obs) for f in goal.frames]
    for workers in (1, 2):
        seeker = GoalSeeker()
        (result,) = run_manipulation(seeker, ENV, held, episodes=1, workers=workers, goal_stages=GoalStages())
        assert (result.goals, result.goals_reached) == (5, 5)
        runs = [g for i, g in enumerate(seeker.given) if i == 0 or not np.array_equal(g, seeker.given[i - 1])]
        assert len(runs) == 5 and all(np.array_equal(a, b) for a, b in zip(runs, stage_goals, strict=True))
        assert len(seeker.given) == result.length
    single = GoalSeeker()
    (result,) = run_manipulation(single, ENV, held, episodes=1)
    assert (result.goals, result.goals_reached) == (1, 1)  # the success frame alone, reached
    assert all(np.array_equal(g, stage_goals[-1]) for g in single.given)


def test_only_success_gives_up_with_one_line_and_writes_nothing(tmp_path, monkeypatch):
    def hold(env):  # never solves: the arms keep their reset pose for three steps
        base = env.unwrapped
        for _ in range(3):
            yield {uid: np.append(to_numpy(a.robot.get_qpos())[:7], 1.0).astype(np.float32)
                   for uid, a in zip(UIDS, base.agent.agents, strict=True)}  # fmt: skip

    from mango_data.sim import maniskill_planners

    monkeypatch.setitem(maniskill_planners.PLANNERS, ENV, hold)
    spec = maniskill_collect.make_manipulation_spec(ENV, 1, seed=0, camera_size=(16, 16), only_success=True,
                                                    max_attempts=2)  # fmt: skip
    out = tmp_path / "none.h5"
    with pytest.raises(MangoError, match=r"only 0 of 2 attempts succeeded \(seeds 0 to 1\).*nothing written"):
        maniskill_collect.collect_manipulation(spec, out)
    assert [p.name for p in tmp_path.iterdir() if p.name != "home"] == []  # home: the tests' HOME (ManiSkill's cache)


def test_collect_refuses_bad_arguments_in_one_line(tmp_path):
    (tmp_path / "taken.h5").write_bytes(b"x")
    cases = [
        (["--episodes", 1, "--out", tmp_path / "a.npz"], "must be an .h5 file"),
        (["--episodes", 1, "--out", tmp_path / "taken.h5"], "already exists; pass --force"),
        (["--episodes", 1, "--out", tmp_path / "a.h5", "--camera-size", "4x4"], "each side must be 8 to 4096"),
        (["--episodes", 1, "--out", tmp_path / "a.h5", "--camera-size", "big"], "expected WIDTHxHEIGHT"),
        (["--episodes", 3, "--out", tmp_path / "a.h5", "--only-success", "--max-attempts", 2], "at least --episodes"),
        (["--episodes", 1, "--out", tmp_path / "a.h5", "--expert", "w.pt"], "--expert: not an option for the"),
    ]
    for args, message in cases:
        assert message in _error(data_cli, ["collect", ENV, *args])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.h5"]
    assert "unknown maze environment" in _error(data_cli, ["collect", "MangoNoSuch-v1", "--kind", "navigate",
                                                            "--episodes", 1, "--out", tmp_path / "b.npz"])  # fmt: skip


def test_robofactorys_envs_without_its_package_are_one_line():
    from mango_data.sim.maniskill_rollout import RolloutPool, RolloutSpec

    spec = RolloutSpec("LiftBarrier-rf", {"robot_uids": ("panda", "panda")}, 500, tuple(UIDS), (None, None), 0)
    with pytest.raises(MangoError, match=r"--env LiftBarrier-rf: RoboFactory's envs need its package"):
        RolloutPool(spec, 1)


# A stand-in for RoboFactory's package: it registers LiftBarrier-rf as Mango's LiftBarrier with RoboFactory's two
# habits that matter here: it takes a ``scene`` argument, and its scene builder places the barrier from NumPy's
# global generator (``randp_scale * np.random.rand``), not from the env's seeded one.
ROBOFACTORY_STAND_IN = '''
import numpy as np
import torch
from mani_skill.utils.registration import register_env

from mango_data.sim import maniskill_tasks

SCENES = []


class LiftBarrierEnv(maniskill_tasks._define()["MangoLiftBarrier-v1"]):
    def __init__(self, *args, scene="table", **kwargs):
        SCENES.append(scene)
        super().__init__(*args, **kwargs)

    def _uniform(self, b, low, scale):
        u = torch.from_numpy(np.random.rand(b, len(low))).float()
        return torch.tensor(low, dtype=torch.float32) + torch.tensor(scale, dtype=torch.float32) * u


register_env("LiftBarrier-rf", max_episode_steps=500)(LiftBarrierEnv)
'''


def test_robofactorys_envs_reset_to_one_scene_per_seed_in_any_worker(tmp_path, monkeypatch):
    import os
    import sys

    from mango_data.sim.maniskill_rollout import RolloutPool, RolloutSpec, checked_env_kwargs

    package = tmp_path / "rf" / "robofactory"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(ROBOFACTORY_STAND_IN)
    monkeypatch.syspath_prepend(str(tmp_path / "rf"))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path / "rf"), os.environ.get("PYTHONPATH", "")]))
    recorded = {"config": "/home/someone/RoboFactory/robofactory/configs/table/lift_barrier.yaml",
                "robot_uids": ["panda", "panda"], "obs_mode": "rgb", "control_mode": "pd_joint_pos",
                "sim_backend": "cpu", "sensor_configs": {"width": 32, "height": 32}}  # fmt: skip
    spec = RolloutSpec("LiftBarrier-rf", checked_env_kwargs("LiftBarrier-rf", recorded, "held.json"), 500,
                       tuple(UIDS), tuple(CAMERAS[:2]), 16)  # fmt: skip
    np.random.seed(1234)
    caller = np.random.get_state()[1].copy()
    with RolloutPool(spec, 2) as pool:
        first = pool.run({0: ("reset", {"seed": 7}), 1: ("reset", {"seed": 8})})
        again = pool.run({0: ("reset", {"seed": 8}), 1: ("reset", {"seed": 7})})
    assert sys.modules["robofactory"].SCENES == ["table"]  # the recorded config's scene, in this process's env
    for a, b in ((first[0], again[1]), (first[1], again[0])):  # a seed's scene, whichever worker and history
        assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(first[0].images, first[1].images, strict=True))
    assert np.array_equal(np.random.get_state()[1], caller)  # the caller's generator is left as it was


def test_the_robofactory_check_script_runs_on_a_checkout(tmp_path):
    """``benchmarks/robofactory_check.py`` on a checkout laid out as RoboFactory's (the stand-in package above as its
    ``robofactory``): its JSON and exit status; a directory that is not a checkout is refused in one line."""
    import subprocess
    import sys

    checkout = tmp_path / "RoboFactory"
    (checkout / "robofactory" / "tasks").mkdir(parents=True)
    (checkout / "robofactory" / "__init__.py").write_text(ROBOFACTORY_STAND_IN)
    (checkout / "robofactory" / "tasks" / "lift_barrier.py").write_text("")
    from pathlib import Path

    script = [sys.executable, Path(__file__).parents[1] / "benchmarks" / "robofactory_check.py", "--robofactory"]
    p = subprocess.run([*script, checkout, "--workdir", tmp_path / "work"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads(p.stdout)
    assert result["ok"] and result["env_kwargs_passed"]["scene"] == "table" and len(set(result[
        "unseeded_reset_seed_3_barrier_x"])) == 3  # fmt: skip
    assert result["proprio_widths"] == [18, 18] and result["frame_shapes"] == [[16, 16, 3]] * 2
    assert (tmp_path / "work" / "path" / "robofactory" / "assets" / "scenes" / "table" / "table.glb").is_file()
    assert not (checkout / "robofactory" / "assets").exists()  # nothing written into the checkout
    p = subprocess.run([*script, tmp_path, "--workdir", tmp_path / "w2"], capture_output=True, text=True)
    assert p.returncode == 1 and "not a RoboFactory checkout" in p.stderr and "Traceback" not in p.stderr


def test_noisy_proprioceptive_demonstrations(demos, tmp_path):
    """``--noise`` / ``--gripper-noise`` perturb the planner's commands (the noisy ones are recorded and replay
    exactly; the same bytes for any --workers); ``--no-cameras`` records proprioception only; bad values are one
    line."""
    args = ["collect", ENV, "--episodes", 2, "--no-cameras", "--noise", 0.02, "--gripper-noise", 0.3, "-q"]
    out = _ok(data_cli, [*args, "--out", tmp_path / "noisy.h5"])
    assert "2 of 2 attempts succeeded, 100 %" in out
    _ok(data_cli, [*args, "--out", tmp_path / "noisy-w2.h5", "--workers", 2])
    assert (tmp_path / "noisy.h5").read_bytes() == (tmp_path / "noisy-w2.h5").read_bytes()
    _ok(data_cli, ["collect", ENV, "--episodes", 2, "--no-cameras", "-q", "--out", tmp_path / "clean.h5"])
    meta = json.loads((tmp_path / "noisy.json").read_text())
    assert meta["env_info"]["env_kwargs"]["obs_mode"] == "state_dict" and "sensor_configs" not in meta["env_info"][
        "env_kwargs"]  # fmt: skip
    assert "noise std 0.02 rad on the joint targets and 0.3 on the gripper" in meta["source_desc"]
    with h5py.File(tmp_path / "noisy.h5") as f, h5py.File(tmp_path / "clean.h5") as c:
        assert "sensor_data" not in f["traj_0/obs"]
        a, clean = f["traj_0/actions/panda-0"][...], c["traj_0/actions/panda-0"][...]
        first = a[0, :7] - clean[0, :7]  # the same reset, so the first command differs by the noise alone
        assert 0 < np.abs(first).max() < 0.1 and np.abs(a[:, 7]).max() <= 1.0
        assert len(np.unique(np.round(a[:40, 7], 6))) > 10  # the gripper command varies while it is open
        qpos = f["traj_0/obs/agent/panda-0/qpos"][...]
        actions = {uid: f[f"traj_0/actions/{uid}"][...] for uid in UIDS}
    env = gymnasium.make(ENV, max_episode_steps=500, **{**meta["env_info"]["env_kwargs"],
                                                         "robot_uids": ("panda", "panda")})  # fmt: skip
    try:
        obs, _ = env.reset(**meta["episodes"][0]["reset_kwargs"])
        got = [to_numpy(obs["agent"]["panda-0"]["qpos"])]
        for t in range(len(actions["panda-0"])):
            obs, *_ = env.step({uid: actions[uid][t].astype(np.float32) for uid in UIDS})
            got.append(to_numpy(obs["agent"]["panda-0"]["qpos"]))
        np.testing.assert_array_equal(np.stack(got), qpos)
    finally:
        env.close()
    for flags, message in [(["--noise", 2], "--noise 2.0: a noise std must be a number in [0, 1.0] rad"),
                           (["--camera-size", "32x32"], "--camera-size: not with --no-cameras")]:  # fmt: skip
        line = _error(data_cli, ["collect", ENV, "--episodes", 1, "--no-cameras", "--out", tmp_path / "x.h5", *flags])
        assert message in line, line
    for flags, message in [(["--noise", "nan"], "Invalid value for '--noise': must be a finite number, got nan"),
                           (["--gripper-noise", -1], "Invalid value for '--gripper-noise'")]:  # fmt: skip
        r = CliRunner().invoke(data_cli, ["collect", ENV, "--episodes", 1, "--out", str(tmp_path / "x.h5"), *map(
            str, flags)])  # fmt: skip
        assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output, r.output
    line = _error(data_cli, ["collect", "antmaze-medium-v0", "--kind", "navigate", "--episodes", 1, "--no-cameras",
                             "--out", tmp_path / "a.npz"])  # fmt: skip
    assert "--no-cameras: not an option for the maze" in line
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "a.npz").exists()
