"""Mango's two-arm ManiSkill tasks (MangoLiftBarrier-v1, MangoPlaceFood-v1) and the scripted planners (those two and
TwoRobotStackCube-v1) against the real simulator: registration, agents, action spaces, cameras, RoboFactory's
randomization ranges and success predicates, determinism, and each planner succeeding on fixed seeds. Skipped without
mani_skill, or when SAPIEN cannot render (no Vulkan driver)."""

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from mango_data.sim import maniskill_tasks as tasks
from mango_data.sim.maniskill_planners import PLANNERS
from tests.helpers import require_maniskill_simulator

require_maniskill_simulator()

pytestmark = [pytest.mark.maniskill, pytest.mark.filterwarnings("ignore::DeprecationWarning:mani_skill")]

UIDS = ["panda-0", "panda-1"]
PANDA_LOW = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, -1.0]
PANDA_HIGH = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 1.0]
RENDER_ERRORS = ("vk", "vulkan", "render")  # what SAPIEN says when it has no usable Vulkan device


def _make(env_id, **kwargs):
    torch.set_num_threads(1)
    tasks.register()
    kwargs.setdefault("obs_mode", "state_dict")
    if env_id == "TwoRobotStackCube-v1":
        kwargs.update(robot_uids=("panda", "panda"), control_mode="pd_joint_pos")
    try:
        return gym.make(env_id, sim_backend="cpu", **kwargs)
    except RuntimeError as exc:
        if any(word in str(exc).lower() for word in RENDER_ERRORS):
            pytest.skip(f"SAPIEN cannot render here: {exc}")
        raise


@pytest.fixture(scope="module")
def lift():
    env = _make(tasks.LIFT_BARRIER_ID)
    yield env
    env.close()


@pytest.fixture(scope="module")
def food():
    env = _make(tasks.PLACE_FOOD_ID)
    yield env
    env.close()


def _p(actor):
    return actor.pose.p[0].numpy().astype(np.float64)


def _q(actor):
    return actor.pose.q[0].numpy().astype(np.float64)


def _yaw_quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def test_import_does_not_import_maniskill():
    code = (
        "import sys, mango_data, mango_data.sim, mango_data.sim.maniskill_tasks, mango_data.sim.maniskill_planners\n"
        "assert 'mani_skill' not in sys.modules and 'sapien' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_register_is_idempotent():
    from mani_skill.utils.registration import REGISTERED_ENVS

    tasks.register()
    first = {i: REGISTERED_ENVS[i] for i in tasks.ENV_IDS}
    tasks.register()
    assert {i: REGISTERED_ENVS[i] for i in tasks.ENV_IDS} == first
    for env_id in tasks.ENV_IDS:
        assert gym.spec(env_id).max_episode_steps == 500 and REGISTERED_ENVS[env_id].max_episode_steps == 500
    assert set(PLANNERS) == {"MangoLiftBarrier-v1", "MangoPlaceFood-v1", "TwoRobotStackCube-v1"}


@pytest.mark.parametrize("which", ["lift", "food"])
def test_agents_action_space_frequencies(which, request):
    env = request.getfixturevalue(which)
    u = env.unwrapped
    assert list(env.action_space.keys()) == UIDS and list(u.agent.agents_dict) == UIDS
    for uid in UIDS:
        box = env.action_space[uid]
        assert box.shape == (8,) and box.dtype == np.float32
        np.testing.assert_allclose(box.low, PANDA_LOW, atol=1e-4)
        np.testing.assert_allclose(box.high, PANDA_HIGH, atol=1e-4)
    assert u.control_mode == {uid: "pd_joint_pos" for uid in UIDS}
    assert (u.sim_freq, u.control_freq) == (100, 20)
    env.reset(seed=0)
    qpos = tasks.LIFT_BARRIER_QPOS if which == "lift" else tasks.PLACE_FOOD_QPOS
    for agent, p, yaw in zip(u.agent.agents, tasks.BASE_POSITIONS, tasks.BASE_YAWS, strict=True):
        np.testing.assert_allclose(agent.robot.get_qpos()[0].numpy(), qpos, atol=1e-6)
        np.testing.assert_allclose(agent.robot.pose.p[0].numpy(), p, atol=1e-6)
        np.testing.assert_allclose(agent.robot.pose.q[0].numpy(), _yaw_quat(yaw), atol=1e-6)
    hold = {
        uid: np.append(a.robot.get_qpos()[0, :7].numpy(), 1.0).astype(np.float32)
        for uid, a in zip(UIDS, u.agent.agents, strict=True)
    }
    obs, _, _, _, info = env.step(hold)
    assert obs["extra"] == {} and sorted(obs["agent"]) == UIDS and obs["agent"]["panda-0"]["qpos"].shape == (1, 9)
    assert sorted(info) == ["elapsed_steps", "success"]


@pytest.mark.parametrize(("env_id", "near"), [(tasks.LIFT_BARRIER_ID, 0.01), (tasks.PLACE_FOOD_ID, 0.1)])
def test_cameras_default_and_override(env_id, near):
    env = _make(env_id, obs_mode="state")
    try:
        sensors = env.unwrapped._sensors
        assert list(sensors) == list(tasks.CAMERA_NAMES)
        for cam in sensors.values():
            c = cam.config
            assert (c.width, c.height, c.near, c.far) == (320, 240, near, 10)
            assert c.fov == pytest.approx(math.pi / 2)
        glob = sensors["head_camera_global"].config.pose
        np.testing.assert_allclose(glob.p[0].numpy(), [0.538897, 0.0328311, 0.7419], atol=1e-6)
    finally:
        env.close()
    env = _make(env_id, obs_mode="rgb", sensor_configs=dict(width=64, height=64))
    try:
        obs, _ = env.reset(seed=0)
        assert sorted(obs["sensor_data"]) == sorted(tasks.CAMERA_NAMES)
        for name in tasks.CAMERA_NAMES:
            rgb = obs["sensor_data"][name]["rgb"]
            assert tuple(rgb.shape) == (1, 64, 64, 3) and rgb.dtype == torch.uint8 and int(rgb.max()) > 0
    finally:
        env.close()


def test_lift_barrier_randomization_and_determinism(lift):
    u = lift.unwrapped
    xs, ys = [], []
    for seed in range(8):
        lift.reset(seed=seed)
        p, q = _p(u.barrier), _q(u.barrier)
        assert -0.15 <= p[0] < 0.15 and -0.025 <= p[1] < 0.025 and p[2] == pytest.approx(0.007, abs=1e-7)
        np.testing.assert_allclose(q, _yaw_quat(tasks.BARRIER_YAW), atol=1e-6)
        xs.append(p[0])
        ys.append(p[1])
    assert np.ptp(xs) > 0.05 and np.ptp(ys) > 0.005  # actually randomized
    lift.reset(seed=3)
    first = _p(u.barrier)
    lift.reset(seed=5)
    lift.reset(seed=3)
    np.testing.assert_array_equal(_p(u.barrier), first)
    assert first[0] == pytest.approx(xs[3]) and first[1] == pytest.approx(ys[3])


def test_place_food_randomization_and_determinism(food):
    u = food.unwrapped
    xs = []
    for seed in range(8):
        food.reset(seed=seed)
        pot, lid, meat = _p(u.pot), _p(u.lid), _p(u.food)
        assert -0.15 <= pot[0] < 0.15 and pot[1] == pytest.approx(0.05) and pot[2] == pytest.approx(0.08)
        np.testing.assert_allclose(lid, [pot[0], pot[1], tasks.POT_TOP], atol=1e-6)
        np.testing.assert_allclose(meat, [pot[0], pot[1] - 0.25, tasks.FOOD_HALF[2]], atol=1e-6)
        np.testing.assert_allclose(_q(u.food), _yaw_quat(tasks.FOOD_YAW), atol=1e-6)
        xs.append(pot[0])
    assert np.ptp(xs) > 0.05
    food.reset(seed=2)
    first = (_p(u.pot), _p(u.food))
    food.reset(seed=2)
    np.testing.assert_array_equal(_p(u.pot), first[0])
    np.testing.assert_array_equal(_p(u.food), first[1])


def test_lift_barrier_success_predicate(lift):
    import sapien

    u = lift.unwrapped
    lift.reset(seed=0)
    assert not bool(u.evaluate()["success"][0])
    for z, expected in ((0.149, False), (0.151, True), (0.3, True)):
        u.barrier.set_pose(sapien.Pose([0.0, 0.0, z]))
        assert bool(u.evaluate()["success"][0]) is expected


def test_place_food_success_predicate(food):
    import sapien

    u = food.unwrapped
    food.reset(seed=1)
    assert not bool(u.evaluate()["success"][0])
    pot = _p(u.pot)
    cases = (((0.05, 0.05, 0.03), True), ((0.0, 0.099, 0.099), True), ((0.0, 0.101, 0.03), False))
    cases += (((0.0, 0.0, 0.101), False), ((0.08, -0.08, 0.03), False))
    for (dx, dy, z), expected in cases:
        u.food.set_pose(sapien.Pose([pot[0] + dx, pot[1] + dy, z]))
        assert bool(u.evaluate()["success"][0]) is expected, (dx, dy, z)


def _run(env, env_id, seed):
    env.reset(seed=seed)
    actions, info = [], {}
    for action in PLANNERS[env_id](env):
        assert list(action) == UIDS
        for uid, a in action.items():
            assert a.shape == (8,) and a.dtype == np.float32 and a[7] in (-1.0, 1.0)
            assert env.action_space[uid].contains(a)
        actions.append(action)
        _, _, _, truncated, info = env.step(action)
        assert not bool(truncated)
    return actions, bool(info["success"][0])


@pytest.mark.parametrize(
    ("env_id", "seeds", "most"),
    [(tasks.LIFT_BARRIER_ID, (0, 7), 250), (tasks.PLACE_FOOD_ID, (0, 9), 250), ("TwoRobotStackCube-v1", (0, 4), 100)],
)
def test_planner_succeeds(env_id, seeds, most):
    env = _make(env_id, obs_mode="state")
    try:
        for seed in seeds:
            actions, success = _run(env, env_id, seed)
            assert success, (env_id, seed)
            assert 50 <= len(actions) <= most
    finally:
        env.close()


def test_planner_is_deterministic(lift):
    first, _ = _run(lift, tasks.LIFT_BARRIER_ID, 11)
    again, _ = _run(lift, tasks.LIFT_BARRIER_ID, 11)
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        for uid in UIDS:
            np.testing.assert_array_equal(a[uid], b[uid])
