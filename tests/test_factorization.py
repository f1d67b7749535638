import gymnasium
import ogbench  # noqa: F401  (registers the envs)
import pytest

from mango_data.errors import MangoError
from mango_data.factorization import factorization_names, load_factorization

ACTION_COLUMNS = {  # from the issue / MaMuJoCo's act_ids
    "2x4": [[2, 3, 4, 5], [6, 7, 0, 1]],
    "2x4d": [[2, 3, 0, 1], [4, 5, 6, 7]],
    "4x2": [[2, 3], [4, 5], [6, 7], [0, 1]],
}
ANTMAZE_SHARED = [0, 1, 2, 3, 4, 5, 6, 15, 16, 17, 18, 19, 20]
ANTSOCCER_SHARED = [0, 1, 2, 3, 4, 5, 6, 22, 23, 24, 25, 26, 27, 15, 16, 17, 36, 37, 38, 39, 40, 41]


def test_known_names():
    assert factorization_names() == ["2x4", "2x4d", "4x2", "1x8", "2x1", "1x2"]


def test_pointmaze_2x1():
    fact = load_factorization("2x1")
    agents = fact.agent_columns(fact.layout_for_width(2, "p.npz"))
    assert [list(a.obs_columns) for a in agents] == [[0, 1], [0, 1]]
    assert [list(a.action_columns) for a in agents] == [[0], [1]]
    with pytest.raises(MangoError, match="expected 2 \\(pointmaze\\)"):
        fact.layout_for_width(29, "a.npz")


@pytest.mark.parametrize("name", ["2x4", "2x4d", "4x2"])
def test_action_columns_match_mamujoco_and_cover_every_actuator_once(name):
    fact = load_factorization(name)
    agents = fact.agent_columns(fact.layout_for_width(29, "x"))
    assert [list(a.action_columns) for a in agents] == ACTION_COLUMNS[name]
    assert sorted(c for a in agents for c in a.action_columns) == list(range(8))


@pytest.mark.parametrize(
    ("name", "width", "expected"),
    [
        (
            "2x4",
            29,
            [[*ANTMAZE_SHARED, 7, 8, 9, 10, 21, 22, 23, 24], [*ANTMAZE_SHARED, 11, 12, 13, 14, 25, 26, 27, 28]],
        ),
        (
            "2x4d",
            29,
            [[*ANTMAZE_SHARED, 7, 8, 13, 14, 21, 22, 27, 28], [*ANTMAZE_SHARED, 9, 10, 11, 12, 23, 24, 25, 26]],
        ),
        ("4x2", 29, [[*ANTMAZE_SHARED, 7 + 2 * i, 8 + 2 * i, 21 + 2 * i, 22 + 2 * i] for i in range(4)]),
        (
            "2x4",
            42,
            [[*ANTSOCCER_SHARED, 7, 8, 9, 10, 28, 29, 30, 31], [*ANTSOCCER_SHARED, 11, 12, 13, 14, 32, 33, 34, 35]],
        ),
        (
            "2x4d",
            42,
            [[*ANTSOCCER_SHARED, 7, 8, 13, 14, 28, 29, 34, 35], [*ANTSOCCER_SHARED, 9, 10, 11, 12, 30, 31, 32, 33]],
        ),
        ("4x2", 42, [[*ANTSOCCER_SHARED, 7 + 2 * i, 8 + 2 * i, 28 + 2 * i, 29 + 2 * i] for i in range(4)]),
    ],
)
def test_obs_columns(name, width, expected):
    fact = load_factorization(name)
    agents = fact.agent_columns(fact.layout_for_width(width, "x"))
    assert [list(a.obs_columns) for a in agents] == expected
    assert all(len(a.obs_names) == len(a.obs_columns) for a in agents)
    own = {c for a in agents for c in a.obs_columns if c not in (ANTMAZE_SHARED if width == 29 else ANTSOCCER_SHARED)}
    per_agent = [set(a.obs_columns) - set(ANTMAZE_SHARED if width == 29 else ANTSOCCER_SHARED) for a in agents]
    assert sum(len(s) for s in per_agent) == len(own) == 16  # no agent sees another agent's joints


@pytest.mark.parametrize(("env_id", "width"), [("antmaze-medium-v0", 29), ("antsoccer-arena-v0", 42)])
def test_joint_addresses_and_actuator_order_match_the_simulator(env_id, width):
    env = gymnasium.make(env_id)
    model = env.unwrapped.model
    import mujoco

    fact = load_factorization("2x4")
    layout = fact.layout_for_width(width, env_id)
    assert layout.nq == model.nq and layout.width == model.nq + model.nv
    for j in fact.joints:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j.name)
        assert (model.jnt_qposadr[jid], model.jnt_dofadr[jid]) == (j.qpos, j.dof)
    ant_actuators = [
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0]) for a in range(model.nu)
    ]
    assert ant_actuators == list(fact.actuators)
    if width == 42:
        ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "ball_root")
        assert model.jnt_qposadr[ball] == 15 and model.jnt_dofadr[ball] == 14
        assert layout.goal_xy == (15, 16)
    env.close()


def test_neighbour_depth_adds_angles_on_the_mamujoco_graph():
    leg1 = load_factorization("4x2", neighbour_depth=1).agent_columns(load_factorization("4x2").layouts[0])[0]
    assert list(leg1.obs_columns[-3:]) == [9, 11, 13]  # hip_2, hip_3, hip_4 (one edge through the torso)
    assert leg1.obs_names[-3:] == ("hip_2.angle", "hip_3.angle", "hip_4.angle")
    leg1_d2 = load_factorization("4x2", neighbour_depth=2).agent_columns(load_factorization("4x2").layouts[0])[0]
    assert list(leg1_d2.obs_columns[17:]) == [9, 10, 11, 12, 13, 14]
    front = load_factorization("2x4", neighbour_depth=1).agent_columns(load_factorization("2x4").layouts[0])[0]
    assert list(front.obs_columns[21:]) == [11, 13]


def test_unknown_factorization_and_width_errors():
    known = r"known: 2x4, 2x4d, 4x2, 1x8, 2x1, 1x2, or FILE\.toml:NAME"
    with pytest.raises(MangoError, match=rf"unknown factorization '3x3'; {known}"):
        load_factorization("3x3")
    with pytest.raises(
        MangoError, match=r"f\.npz: observations have 30 columns.*expected 29 \(antmaze\), 42 \(antsoccer\)"
    ):
        load_factorization("2x4").layout_for_width(30, "f.npz")
    with pytest.raises(MangoError, match="neighbour depth"):
        load_factorization("2x4", neighbour_depth=-1)


def test_the_single_agent_bridges_see_everything_and_act_in_the_envs_order():
    ant = load_factorization("1x8")
    (whole,) = ant.agent_columns(ant.layout_for_width(29, "x"))
    assert sorted(whole.obs_columns) == list(range(29))  # a permutation of OGBench's antmaze observation
    assert list(whole.action_columns) == list(range(8))  # the env's own action order
    (soccer,) = ant.agent_columns(ant.layout_for_width(42, "x"))
    assert list(soccer.obs_columns[:22]) == ANTSOCCER_SHARED and len(soccer.obs_columns) == 38
    point = load_factorization("1x2")
    (both,) = point.agent_columns(point.layout_for_width(2, "x"))
    assert list(both.obs_columns) == [0, 1] and list(both.action_columns) == [0, 1]
    assert ant.shipped and ant.definition is None
