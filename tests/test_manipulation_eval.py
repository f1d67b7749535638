"""The closed-loop evaluation's inputs, without the simulator: goals taken from held-out demonstrations written exactly
in RoboFactory's layout (the success frame's proprioception and camera frames, resized by the converter's function),
the episodes' reset kwargs and their one-line errors, and the env arguments a .json may pass (modes and camera sizes,
never a path: RoboFactory's machine-specific config path becomes its scene's name)."""

import json
import re

import h5py
import numpy as np
import pytest

from mango_data.errors import MangoError
from mango_data.images import resize_frames
from mango_data.relabel import GoalStages
from mango_data.sim.maniskill_rollout import checked_env_kwargs
from mango_data.sources.maniskill import read_resets
from mango_learn.evaluation.manipulation import STAGE_TOLERANCE, DemoGoal, GoalClock, GoalFrame, demo_goals
from tests import helpers

UIDS = ("panda-0", "panda-1")
CAMERAS = ("head_camera_agent0", "head_camera_agent1")


def test_goals_are_each_demo_success_frame(tmp_path):
    path = helpers.maniskill_h5(tmp_path / "held.h5", [6, 9])  # success from step t-3 on: first at obs row t-2
    goals, info = demo_goals(path, UIDS, CAMERAS, 8, episodes=2)
    assert {k: v for k, v in info.items() if k != "qpos"} == {
        "env_id": "LiftBarrier-rf", "env_kwargs": {"obs_mode": "rgb", "control_mode": "pd_joint_pos"},
        "max_episode_steps": 500}  # fmt: skip
    with h5py.File(path) as f:
        for n, (g, t) in enumerate(zip(goals, (6, 9), strict=True)):
            first = int(np.flatnonzero(f[f"traj_{n}/success"][...])[0]) + 1  # success[s] is about observation s+1
            assert first == t - 2 and g.length == first and g.episode == n
            assert g.reset == {"seed": n, "options": {}}
            assert len(g.frames) == 1 and g.frames[0].step == first
            for k, uid in enumerate(UIDS):
                want = np.concatenate([f[f"traj_{n}/obs/agent/{uid}/qpos"][first],
                                       f[f"traj_{n}/obs/agent/{uid}/qvel"][first]])  # fmt: skip
                np.testing.assert_array_equal(g.frames[0].obs[k], want)
                frame = f[f"traj_{n}/obs/sensor_data/{CAMERAS[k]}/rgb"][first : first + 1]
                np.testing.assert_array_equal(g.frames[0].images[k], resize_frames(frame, 8)[0])
    state_only, _ = demo_goals(path, UIDS, (None, None), 0, episodes=1)
    assert state_only[0].frames[0].images is None


def test_goal_stages_are_each_demo_frames_on_the_way_to_its_success(tmp_path):
    path = helpers.maniskill_h5(tmp_path / "held.h5", [6, 11])
    stages = GoalStages("success", (0.0, 0.5, 1.0))
    goals, info = demo_goals(path, UIDS, CAMERAS, 8, episodes=2, stages=stages)
    with h5py.File(path) as f:
        width = f["traj_0/obs/agent/panda-0/qpos"].shape[1]
        assert [c.tolist() for c in info["qpos"]] == [list(range(width))] * 2  # qpos first, then qvel
        for n, g in enumerate(goals):
            first = int(np.flatnonzero(f[f"traj_{n}/success"][...])[0]) + 1
            assert [fr.step for fr in g.frames] == [0, round(first / 2), first] and g.length == first
            for fr in g.frames:
                for k, uid in enumerate(UIDS):
                    want = np.concatenate([f[f"traj_{n}/obs/agent/{uid}/qpos"][fr.step],
                                           f[f"traj_{n}/obs/agent/{uid}/qvel"][fr.step]])  # fmt: skip
                    np.testing.assert_array_equal(fr.obs[k], want)
                    frame = f[f"traj_{n}/obs/sensor_data/{CAMERAS[k]}/rgb"][fr.step : fr.step + 1]
                    np.testing.assert_array_equal(fr.images[k], resize_frames(frame, 8)[0])


def _goal(steps: list[int], positions: list[float]) -> DemoGoal:
    """A demonstration goal for one one-joint arm: qpos ‖ qvel per stage."""
    frames = tuple(GoalFrame(t, (np.array([q, 9.0], np.float32),), None) for t, q in zip(steps, positions, strict=True))
    return DemoGoal(0, {"seed": 0}, frames, steps[-1])


def test_a_goal_stage_is_left_when_reached_or_after_twice_its_demonstration_time():
    clock = GoalClock(_goal([10, 15, 30], [0.0, 1.0, 2.0]), (np.array([0]),))
    arm = lambda q: (np.array([q, -5.0], np.float32),)  # noqa: E731  (velocities never count)
    clock.update(arm(STAGE_TOLERANCE * 1.1), 1)
    assert clock.stage == 0 and clock.reached == set()
    clock.update(arm(-STAGE_TOLERANCE * 0.9), 2)  # within the tolerance: reached, next stage
    assert clock.stage == 1 and clock.reached == {0} and clock.since == 2
    for step in range(3, 12):  # stage 1 took the demonstration 5 steps: given up after 10
        clock.update(arm(0.0), step)
        assert clock.stage == 1
    clock.update(arm(0.0), 12)
    assert clock.stage == 2 and clock.reached == {0}
    for step in range(13, 200):  # the last stage stays the goal; reaching it counts once
        clock.update(arm(2.0 if step > 100 else 0.0), step)
    assert clock.stage == 2 and clock.reached == {0, 2} and clock.goal.obs[0][0] == 2.0


def test_demos_that_never_succeed_are_skipped_and_too_few_is_one_line(tmp_path):
    path = helpers.maniskill_h5(tmp_path / "held.h5", [5, 5, 5])
    with h5py.File(path, "r+") as f:
        f["traj_0/success"][...] = False
    goals, _ = demo_goals(path, UIDS, CAMERAS, 0, episodes=2)
    assert [g.episode for g in goals] == [1, 2]
    staged, _ = demo_goals(path, UIDS, CAMERAS, 0, episodes=2, stages=GoalStages())
    assert [g.episode for g in staged] == [1, 2] and [len(g.frames) for g in staged] == [5, 5]
    with pytest.raises(MangoError, match=r"held\.h5: has 2 successful demonstration\(s\), fewer than --episodes 3"):
        demo_goals(path, UIDS, CAMERAS, 0, episodes=3)
    with pytest.raises(MangoError, match=r"its agents panda-0, panda-1 are not the run's \(a, b\)"):
        demo_goals(path, ("a", "b"), CAMERAS, 0, episodes=1)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m.pop("env_info"), "no env_info.env_id"),
    (lambda m: m["env_info"].update(env_kwargs=[1]), "env_kwargs is not an object"),
    (lambda m: m["env_info"].update(max_episode_steps=0), "max_episode_steps is 0"),
    (lambda m: m["episodes"][1]["reset_kwargs"].update(seed=-1), r"episodes\[1\]\.reset_kwargs\.seed is -1"),
    (lambda m: m["episodes"][0]["reset_kwargs"].update(seed="7"), r"episodes\[0\]\.reset_kwargs\.seed is '7'"),
    (lambda m: m["episodes"][0]["reset_kwargs"].update(options=[]), r"options is not an object"),
    (lambda m: m.update(episodes={}), "'episodes' is not a list"),
])  # fmt: skip
def test_bad_reset_kwargs_are_one_line_naming_the_json(tmp_path, edit, message):
    path = helpers.maniskill_h5(tmp_path / "held.h5", [4, 4])
    meta = json.loads(path.with_suffix(".json").read_text())
    edit(meta)
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(MangoError, match=message) as err:
        read_resets(path)
    assert str(err.value).startswith(str(path.with_suffix(".json"))) and "\n" not in str(err.value)


def test_reset_kwargs_read_back_and_a_missing_json_is_named(tmp_path):
    path = helpers.maniskill_h5(tmp_path / "held.h5", [4, 4])
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["episodes"][1]["reset_kwargs"] = {"seed": [11], "options": {"reconfigure": True}}  # ManiSkill's [seed]
    path.with_suffix(".json").write_text(json.dumps(meta))
    resets = read_resets(path)
    assert resets.resets == ({"seed": 0, "options": {}}, {"seed": 11, "options": {"reconfigure": True}})
    path.with_suffix(".json").unlink()
    with pytest.raises(MangoError, match=r"held\.json: missing; the episodes' seeds are in the \.json beside held\.h5"):
        read_resets(path)


def test_env_kwargs_from_a_json_pass_modes_and_sizes_never_a_path():
    where = "/d/held.json"
    # What RoboFactory's planner records (planner/run.py), with the generating machine's config path.
    recorded = {"config": "/home/someone/RoboFactory/robofactory/configs/robocasa/lift_barrier.yaml",
                "obs_mode": "rgb", "control_mode": "pd_joint_pos", "render_mode": "rgb_array", "reward_mode": "dense",
                "sensor_configs": {"shader_pack": "default"}, "human_render_camera_configs": {"shader_pack": "default"},
                "viewer_camera_configs": {"shader_pack": "default"}, "sim_backend": "cpu"}  # fmt: skip
    kwargs = checked_env_kwargs("LiftBarrier-rf", recorded, where)
    assert "config" not in kwargs and kwargs["scene"] == "robocasa"  # RoboFactory reads its own robocasa config
    assert {k: v for k, v in kwargs.items() if k != "scene"} == {k: v for k, v in recorded.items() if k != "config"}
    assert checked_env_kwargs("LiftBarrier-rf", {"config": "${CONFIG_DIR}/table/lift_barrier.yaml"}, where) == {
        "scene": "table"}  # fmt: skip
    assert checked_env_kwargs("LiftBarrier-rf", {"config": "lift_barrier.yaml"}, where) == {}  # its default scene
    assert checked_env_kwargs("MangoLiftBarrier-v1", {"config": "/x/table/a.yaml"}, where) == {}  # Mango's: no scene
    mango = {"robot_uids": ["panda", "panda"], "obs_mode": "rgb", "sensor_configs": {"width": 32, "height": 32}}
    assert checked_env_kwargs("MangoLiftBarrier-v1", mango, where) == {**mango, "robot_uids": ("panda", "panda")}
    for bad, message in [
        ({"shader_dir": "/etc"}, "env_kwargs.shader_dir is not an argument Mango passes to the env"),
        ({"obs_mode": "../rgb"}, "env_kwargs.obs_mode '../rgb' must be a single name"),
        ({"scene": "/abs/scene"}, "env_kwargs.scene '/abs/scene' must be a single name"),
        ({"sensor_configs": {"shader_dir": "/x"}}, "sensor_configs.shader_dir is not a camera setting"),
        ({"sensor_configs": {"shader_pack": "../../x"}}, "sensor_configs.shader_pack '../../x' must be a single"),
        ({"sensor_configs": {"width": float("nan")}}, "sensor_configs.width is nan, not a positive number"),
        ({"sensor_configs": [1]}, "sensor_configs is not an object"),
        ({"robot_uids": "panda"}, "robot_uids is not a list of robot names"),
        ({"robot_init_qpos_noise": "0.02"}, "robot_init_qpos_noise is '0.02', not a number"),
        ({"num_envs": 4}, "num_envs is 4; closed-loop evaluation runs one env per worker"),
    ]:
        with pytest.raises(MangoError, match=re.escape(f"{where}: ") + ".*" + re.escape(message)):
            checked_env_kwargs("LiftBarrier-rf", bad, where)


