"""`mango-data collect`: OGBench's three collection procedures in the real simulator, OGBench's file format,
determinism across seeds and workers, the oracle's goal changes, and bad requests."""

from __future__ import annotations

import numpy as np
import ogbench
import pytest
from click.testing import CliRunner

from mango_data.cli import cli
from mango_data.errors import MangoError
from mango_data.sim.actor import ExpertActor
from mango_data.sim.collect import EXPLORE_INTERVAL, _Collector, collect, make_spec
from tests.helpers import untrained_expert


def _arrays(path):
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def test_ant_navigate_file_is_ogbench_format(tmp_path):
    expert = untrained_expert(tmp_path / "expert.pt")
    spec = make_spec("antmaze-medium-v0", "navigate", 3, expert=str(expert), episode_steps=41, val_episodes=1)
    result = collect(spec, tmp_path / "ant.npz")
    data, val = _arrays(tmp_path / "ant.npz"), _arrays(tmp_path / "ant-val.npz")
    assert set(data) == {"observations", "actions", "terminals", "qpos", "qvel"}
    assert {k: (v.shape, v.dtype.name) for k, v in data.items()} == {
        "observations": ((123, 29), "float32"), "actions": ((123, 8), "float32"), "terminals": ((123,), "bool"),
        "qpos": ((123, 15), "float32"), "qvel": ((123, 14), "float32")}  # fmt: skip
    assert np.flatnonzero(data["terminals"]).tolist() == [40, 81, 122] and len(val["terminals"]) == 41
    # OGBench's generator stores the state before each action: ob = [qpos, qvel] of the same row.
    np.testing.assert_array_equal(data["observations"], np.concatenate([data["qpos"], data["qvel"]], axis=1))
    assert np.abs(data["actions"]).max() <= 1.0 and result.rows == 123
    loaded = ogbench.utils.load_dataset(str(tmp_path / "ant.npz"), compact_dataset=True)
    assert loaded["valids"].sum() == 120


def test_point_stitch_reaches_a_goal_four_cells_away(tmp_path):
    spec = make_spec("pointmaze-medium-v0", "stitch", 6, noise=0.0, val_episodes=0)
    result = collect(spec, tmp_path / "p.npz")
    assert not (tmp_path / "p-val.npz").exists()
    data = _arrays(tmp_path / "p.npz")
    assert data["observations"].shape == (6 * 201, 2)
    # Without noise the oracle's action is the unit direction toward its subgoal, and it arrives: at the centre of
    # a cell 4 moves from the start (OGBench's oracle aims at the goal cell's centre, not the noisy goal point).
    np.testing.assert_allclose(np.linalg.norm(data["actions"], axis=1), 1.0, atol=1e-3)  # d / (|d| + 1e-6)
    collector = _Collector(spec)
    maze = collector.env.unwrapped
    for episode in data["qpos"].reshape(6, 201, 2):
        start, end = maze.xy_to_ij(episode[0]), maze.xy_to_ij(episode[-1])
        assert _grid_distance(collector.maze_map, start, end) == 4
        assert np.linalg.norm(episode[-1] - maze.ij_to_xy(end)) < 0.2
    assert 0 < result.episodes_at_goal <= result.episodes_in_goal_cell == 6
    rng = np.random.default_rng(0)
    free = collector.all_cells
    for start in free[:: max(1, len(free) // 8)]:
        goal = collector._stitch_goal(start, rng)
        assert _grid_distance(collector.maze_map, start, goal) == 4


def _grid_distance(maze_map, a, b):
    """Shortest 4-neighbour path length by value iteration (independent of the collector's search)."""
    dist = np.full(maze_map.shape, np.inf)
    dist[a] = 0
    for _ in range(maze_map.size):
        padded = np.pad(dist, 1, constant_values=np.inf)
        best = np.minimum.reduce([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]]) + 1
        new = np.where(maze_map == 0, np.minimum(dist, best), np.inf)
        if np.array_equal(new, dist):
            break
        dist = new
    return dist[b]


def test_navigate_draws_a_new_goal_whenever_one_is_reached(tmp_path):
    spec = make_spec("pointmaze-medium-v0", "navigate", 2, episode_steps=1001, val_episodes=0)
    result = collect(spec, tmp_path / "nav.npz")
    assert result.goals_reached >= 4  # OGBench's point oracle reaches several goals per 1000 steps


def test_explore_follows_a_new_random_direction_every_ten_steps(tmp_path):
    spec = make_spec("pointmaze-medium-v0", "explore", 1, noise=0.0, episode_steps=60, val_episodes=0)
    collect(spec, tmp_path / "ex.npz")
    actions = _arrays(tmp_path / "ex.npz")["actions"]
    blocks = actions.reshape(60 // EXPLORE_INTERVAL, EXPLORE_INTERVAL, 2)
    assert (blocks == blocks[:, :1]).all()  # constant within a block
    assert all(not np.allclose(blocks[i, 0], blocks[i + 1, 0]) for i in range(len(blocks) - 1))


def test_same_seed_same_file_any_workers_other_seed_differs(tmp_path):
    expert = str(untrained_expert(tmp_path / "expert.pt"))
    spec = make_spec("antmaze-medium-v0", "stitch", 9, expert=expert, episode_steps=21, val_episodes=2)
    collect(spec, tmp_path / "w1.npz")
    collect(spec, tmp_path / "w2.npz", workers=2)
    a, b = _arrays(tmp_path / "w1.npz"), _arrays(tmp_path / "w2.npz")
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key
    assert _arrays(tmp_path / "w1-val.npz")["qpos"].tobytes() == _arrays(tmp_path / "w2-val.npz")["qpos"].tobytes()
    other = make_spec("antmaze-medium-v0", "stitch", 9, expert=expert, episode_steps=21, val_episodes=2, seed=1)
    collect(other, tmp_path / "s1.npz")
    assert not np.array_equal(_arrays(tmp_path / "s1.npz")["qpos"], a["qpos"])


def test_a_policy_callable_drives_the_ant(tmp_path):
    expert = untrained_expert(tmp_path / "expert.pt")
    spec = make_spec("antmaze-medium-v0", "stitch", 2, noise=0.0, expert=str(expert), episode_steps=21,
                     val_episodes=0)  # fmt: skip
    seen = []

    def still(obs):
        seen.append(obs.shape)
        return np.zeros((len(obs), 8))

    collect(spec, tmp_path / "still.npz", policy=still)
    assert set(seen) == {(1, 29)} and len(seen) == 42
    assert not _arrays(tmp_path / "still.npz")["actions"].any()
    collect(spec, tmp_path / "default.npz")  # no policy: the actor of spec.expert
    collect(spec, tmp_path / "given.npz", policy=ExpertActor(expert))
    assert _arrays(tmp_path / "default.npz")["qpos"].tobytes() == _arrays(tmp_path / "given.npz")["qpos"].tobytes()
    with pytest.raises(MangoError, match="driven by its oracle direction"):
        collect(make_spec("pointmaze-medium-v0", "stitch", 1), tmp_path / "p.npz", policy=still)


def test_bad_requests_are_one_line_errors(tmp_path):
    with pytest.raises(MangoError, match="antball"):
        make_spec("antsoccer-arena-v0", "navigate", 1)
    with pytest.raises(MangoError, match="unknown maze environment 'antmaze-huge-v0'"):
        make_spec("antmaze-huge-v0", "navigate", 1)
    with pytest.raises(MangoError, match="--kind 'wander'"):
        make_spec("pointmaze-medium-v0", "wander", 1)
    with pytest.raises(MangoError, match=r"nope\.pt: no such expert file"):
        make_spec("antmaze-medium-v0", "navigate", 1, expert=str(tmp_path / "nope.pt"))
    with pytest.raises(MangoError, match="--noise -1"):
        make_spec("pointmaze-medium-v0", "navigate", 1, noise=-1)
    runner = CliRunner()
    out = tmp_path / "x.npz"
    out.write_bytes(b"mine")
    args = ["collect", "pointmaze-medium-v0", "--kind", "navigate", "--episodes", "1"]
    r = runner.invoke(cli, [*args, "--out", str(out)])
    assert r.exit_code == 1 and "already exists" in r.output and out.read_bytes() == b"mine"
    (tmp_path / "bad.pt").write_bytes(b"\x00garbage")
    r = runner.invoke(cli, ["collect", "antmaze-medium-v0", "--kind", "stitch", "--episodes", "1",
                            "--out", str(tmp_path / "y.npz"), "--expert", str(tmp_path / "bad.pt")])  # fmt: skip
    assert r.exit_code == 1 and "bad.pt: not a Mango expert file" in r.output and "Traceback" not in r.output
    assert not list(tmp_path.glob("y*"))


def test_cli_collect_prints_a_summary(tmp_path):
    r = CliRunner().invoke(cli, ["collect", "pointmaze-medium-v0", "--kind", "navigate", "--episodes", "2",
                                 "--episode-steps", "301", "--out", str(tmp_path / "c.npz")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "2 episodes, 602 rows" in r.output and "goals reached" in r.output
    assert not (tmp_path / "c-val.npz").exists()  # 2 // 10 = 0 validation episodes
