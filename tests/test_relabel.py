import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mango_data.errors import MangoError
from mango_data.relabel import GoalSampling, RewardSpec, episode_last_rows, goal_reward, sample_goals


def _structure(lengths):
    ends = np.cumsum(lengths)
    return ends, episode_last_rows(ends), int(ends[-1])


def test_episode_last_rows():
    assert episode_last_rows(np.array([3, 4, 8])).tolist() == [2, 2, 2, 3, 7, 7, 7, 7]


@pytest.mark.parametrize(
    "kwargs", [dict(p_cur=0.5, p_traj=0.5, p_rand=0.5), dict(p_cur=-0.1, p_traj=0.8, p_rand=0.3), dict(discount=1.0)]
)
def test_bad_sampling_is_refused(kwargs):
    with pytest.raises(MangoError):
        GoalSampling(**kwargs)


def test_current_goals():
    _, last, n = _structure([10, 20])
    rows = np.arange(n)
    g = sample_goals(rows, last, n, GoalSampling(1.0, 0.0, 0.0), np.random.default_rng(0))
    assert np.array_equal(g, rows)


@pytest.mark.parametrize("geometric", [True, False])
def test_future_goals_stay_in_the_episode_and_ahead(geometric):
    _ends, last, n = _structure([50, 1, 300, 7])
    rows = np.arange(n)
    g = sample_goals(rows, last, n, GoalSampling(0.0, 1.0, 0.0, geometric, 0.9), np.random.default_rng(1))
    assert np.all(g <= last)
    assert np.all((g > rows) | (rows == last))
    assert np.all(g[rows == last] == rows[rows == last])


def test_geometric_offsets_have_the_discounted_mean():
    n = 200_000
    rows = np.zeros(n, dtype=np.int64)
    last = np.full(n, 10**9)
    g = sample_goals(rows, last, 10**9 + 1, GoalSampling(0.0, 1.0, 0.0, True, 0.99), np.random.default_rng(2))
    assert g.min() == 1
    assert abs(g.mean() - 100.0) < 1.5  # Geometric(0.01) has mean 100, std ~99.5 -> s.e. 0.22
    assert abs((g == 1).mean() - 0.01) < 0.002


def test_uniform_offsets_cover_the_rest_of_the_episode():
    n = 100_000
    rows = np.full(n, 10, dtype=np.int64)
    last = np.full(n, 14, dtype=np.int64)
    g = sample_goals(rows, last, 15, GoalSampling(0.0, 1.0, 0.0, False), np.random.default_rng(3))
    counts = np.bincount(g, minlength=15)
    assert counts[:11].sum() == 0
    assert np.allclose(counts[11:] / n, 0.25, atol=0.01)


def test_mix_proportions_and_seeding():
    _ends, last, n = _structure([100_000])
    rows = np.arange(n)
    s = GoalSampling()
    g = sample_goals(rows, last, n, s, np.random.default_rng(4))
    assert abs((g == rows).mean() - 0.2) < 0.01
    assert abs((g > rows).mean() - (0.5 + 0.3 * 0.5)) < 0.01  # traj, plus random goals that happen to lie ahead
    assert np.array_equal(g, sample_goals(rows, last, n, s, np.random.default_rng(4)))
    assert not np.array_equal(g, sample_goals(rows, last, n, s, np.random.default_rng(5)))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=12), st.integers(0, 2**31), st.booleans())
def test_goals_are_rows_and_future_goals_stay_in_their_episode(lengths, seed, geometric):
    _ends, last, n = _structure(lengths)
    rows = np.arange(n)
    g = sample_goals(rows, last, n, GoalSampling(0.2, 0.5, 0.3, geometric, 0.95), np.random.default_rng(seed))
    assert g.dtype == np.int64 and g.shape == (n,)
    assert g.min() >= 0 and g.max() < n
    future = sample_goals(rows, last, n, GoalSampling(0.0, 1.0, 0.0, geometric, 0.95), np.random.default_rng(seed))
    assert np.all((future > rows) | (rows == last)) and np.all(future >= rows) and np.all(future <= last)


def test_index_reward():
    rows = np.arange(5)
    r = goal_reward(rows, np.array([0, 3, 2, 0, 4]), RewardSpec())
    assert r.dtype == np.float32 and r.tolist() == [0, -1, 0, -1, 0]
    r = goal_reward(rows, np.array([0, 3, 2, 0, 4]), RewardSpec(hit=1.0, miss=0.0))
    assert r.tolist() == [1, 0, 1, 0, 1]


def test_distance_reward():
    state = np.array([[0, 0, 9], [0.3, 0.3, -9], [2, 0, 0]], dtype=np.float32)
    spec = RewardSpec("distance", threshold=0.5, columns=(0, 1))
    r = goal_reward(np.arange(3), np.array([1, 0, 0]), spec, state)
    assert r.tolist() == [0, 0, -1]  # |(0.3, 0.3)| = 0.42 <= 0.5; the third column is ignored
    with pytest.raises(MangoError, match="unknown reward kind"):
        RewardSpec("dense")  # type: ignore[arg-type]
