"""The sampler: valid rows only, goal distributions, subgoals, rewards and masks, stored goals, agent views."""

import numpy as np
import pytest
import torch

import mango_data
from mango_data.errors import MangoError
from mango_learn.sampler import Sampler, SamplerConfig

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def ds(antmaze_2x4):
    return mango_data.open(str(antmaze_2x4))


def _rows(sampler: Sampler, batch) -> np.ndarray:
    """Recover each batch row's dataset row from its global state (rows are unique in simulator data)."""
    state = sampler.global_state.numpy()
    lookup = {s.tobytes(): i for i, s in enumerate(state)}
    return np.array([lookup[s.tobytes()] for s in batch.state.numpy()])


def test_batch_matches_the_dataset(ds):
    s = Sampler(ds, SamplerConfig(), CPU, seed=0)
    b = s.sample(256, hierarchical=True, global_views=True)
    rows = _rows(s, b)
    state, action = ds.array("data/state"), ds.array("data/action")
    valid = ds.array("data/valid")
    assert valid[rows].all()  # never the last row of an episode
    np.testing.assert_array_equal(b.next_state.numpy(), state[rows + 1])
    assert s.action_scale is None and np.abs(action).max() <= 1.0  # OGBench's actions are learned as they are
    np.testing.assert_array_equal(b.joint_action.numpy(), action[rows])
    for k, agent in enumerate(ds.agents):
        np.testing.assert_array_equal(b.obs[k].numpy(), state[rows][:, list(agent.obs_columns)])
        np.testing.assert_array_equal(b.next_obs[k].numpy(), state[rows + 1][:, list(agent.obs_columns)])
        np.testing.assert_array_equal(b.action[k].numpy(), action[rows][:, list(agent.action_columns)])
        np.testing.assert_array_equal(b.value_goal[k].numpy(), b.value_goal_state.numpy()[:, list(agent.obs_columns)])
    np.testing.assert_array_equal(s.layout.joint_action(b.action).numpy(), action[rows])


def _goal_rows(s: Sampler, goal_states: torch.Tensor) -> np.ndarray:
    state = s.global_state.numpy()
    lookup = {g.tobytes(): i for i, g in enumerate(state)}
    return np.array([lookup[g.tobytes()] for g in goal_states.numpy()])


def test_value_goal_mix_rewards_and_masks(ds):
    s = Sampler(ds, SamplerConfig(discount=0.9), CPU, seed=1)
    b = s.sample(4000, global_views=True)
    rows, goals = _rows(s, b), _goal_rows(s, b.value_goal_state)
    ends = ds.episode_ends
    last = np.repeat(ends - 1, np.diff(ends, prepend=0))[rows]
    cur = goals == rows
    future = (goals > rows) & (goals <= last)
    assert abs(cur.mean() - 0.2) < 0.03
    assert 0.5 <= future.mean() <= 0.5 + 0.3 * 0.25  # traj goals, plus random goals that land ahead in the episode
    np.testing.assert_array_equal(b.reward.numpy(), np.where(cur, 0.0, -1.0))
    np.testing.assert_array_equal(b.mask.numpy(), np.where(cur, 0.0, 1.0))
    offsets = (goals - rows)[future & (last - rows > 45)]  # far from the episode's end: barely capped
    assert 7.0 < offsets.mean() < 13.0  # Geometric(0.1): mean 10


def test_actor_goals_and_hiql_targets(ds):
    cfg = SamplerConfig(actor_p_traj=1.0, actor_p_rand=0.0, subgoal_steps=7)
    s = Sampler(ds, cfg, CPU, seed=2)
    b = s.sample(2000, hierarchical=True, global_views=True)
    rows = _rows(s, b)
    ends = ds.episode_ends
    last = np.repeat(ends - 1, np.diff(ends, prepend=0))[rows]
    actor = _goal_rows(s, b.actor_goal_state)
    assert np.all((actor > rows) & (actor <= last))
    gaps = actor - rows
    assert abs(np.median(gaps) - np.median(last - rows) / 2) < 6  # uniform over the rest of the episode
    state = ds.array("data/state")
    expected_low = np.minimum(rows + 7, last)
    for k, agent in enumerate(ds.agents):
        np.testing.assert_array_equal(b.low_goal[k].numpy(), state[expected_low][:, list(agent.obs_columns)])
    target = _goal_rows(s, b.high_target_state)
    np.testing.assert_array_equal(target, np.minimum(rows + 7, actor))

    s = Sampler(ds, SamplerConfig(actor_p_traj=0.0, actor_p_rand=1.0, subgoal_steps=7), CPU, seed=2)
    b = s.sample(2000, hierarchical=True, global_views=True)
    rows = _rows(s, b)
    last = np.repeat(ends - 1, np.diff(ends, prepend=0))[rows]
    np.testing.assert_array_equal(_goal_rows(s, b.high_target_state), np.minimum(rows + 7, last))
    assert len(np.unique(_goal_rows(s, b.actor_goal_state))) > 300  # random rows from all over the dataset


def test_stored_goals(ds):
    s = Sampler(ds, SamplerConfig(goals="stored"), CPU, seed=3)
    b = s.sample(500, global_views=True)
    rows = _rows(s, b)
    stored = ds.array("data/goal_index")[rows]
    np.testing.assert_array_equal(_goal_rows(s, b.value_goal_state), stored)
    np.testing.assert_array_equal(_goal_rows(s, b.actor_goal_state), stored)
    np.testing.assert_array_equal(b.reward.numpy(), ds.array("data/reward")[rows])
    np.testing.assert_array_equal(b.mask.numpy(), (stored != rows).astype(np.float32))


def test_seeded_and_vectorized(ds):
    a = Sampler(ds, SamplerConfig(), CPU, seed=5).sample(64, True)
    b = Sampler(ds, SamplerConfig(), CPU, seed=5).sample(64, True)
    c = Sampler(ds, SamplerConfig(), CPU, seed=6).sample(64, True)
    assert torch.equal(a.obs, b.obs) and torch.equal(a.high_target, b.high_target)
    assert not torch.equal(a.obs, c.obs)


def test_bad_sampler_settings(ds):
    with pytest.raises(MangoError, match="must each lie in"):
        Sampler(ds, SamplerConfig(actor_p_traj=0.7, actor_p_rand=0.7), CPU, seed=0)
    with pytest.raises(MangoError, match="subgoal_steps"):
        Sampler(ds, SamplerConfig(subgoal_steps=0), CPU, seed=0)
