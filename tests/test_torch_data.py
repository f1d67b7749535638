"""`mango_data.torch`: transitions and windows of a Mango dataset as PyTorch datasets, map-style and streamed shard by
shard, with stored or relabeled goals, under DataLoaders with and without workers."""

from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import mango_data
from mango_data.errors import MangoError
from mango_data.relabel import GoalSampling
from mango_data.torch import ShardStream, TransitionDataset, WindowDataset
from tests import helpers


@pytest.fixture(scope="module")
def three_shards(sim_root, antmaze_npz):
    """The simulated antmaze file (6 episodes x 61 rows) under 2x4 in 3 shards of 2 episodes."""
    from mango_data.convert.joint import ConvertOptions, convert

    out = sim_root / "antmaze-2x4-three-shards"
    if not out.exists():
        convert(antmaze_npz, out, ConvertOptions("2x4", shard_rows=130))
    return out


@pytest.fixture(scope="module")
def manipulation(tmp_path_factory):
    """A two-arm multi-entity dataset (per-agent rewards [T, N]) without images."""
    from mango_data.convert.entities import EntityOptions, convert_entities

    root = tmp_path_factory.mktemp("manip-torch")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [12, 15, 10], height=8, width=8)
    convert_entities([str(src)], root / "ds", EntityOptions(image_size=0, workers=1))
    return root / "ds"


def _arrays(path):
    ds = mango_data.open(str(path))
    names = [n for n in ds.array_names if not n.endswith("/image") and not n.startswith("data/images/")]
    return ds, {name: ds.array(name) for name in names}


def _stored_sampling(ds):
    return GoalSampling(**ds.manifest["params"]["goals"]), ds.manifest["params"]["seed"]


def test_transitions_per_agent_hold_the_datasets_values(antmaze_2x4):
    ds, a = _arrays(antmaze_2x4)
    rows = TransitionDataset(ds)
    valid = np.flatnonzero(a["data/valid"])
    assert len(rows) == len(valid) == ds.num_rows - ds.num_episodes
    ends = ds.episode_ends
    for j in (0, 1, 59, 60, len(rows) - 1):
        item, i = rows[j], int(valid[j])
        assert int(item["row"]) == i and bool(item["valid"])
        assert int(item["episode"]) == int(np.searchsorted(ends, i, side="right"))
        assert int(item["goal_row"]) == a["data/goal_index"][i]
        assert item["reward"].shape == () and float(item["reward"]) == a["data/reward"][i]
        assert len(item["obs"]) == len(ds.agents) == 2
        for k in range(len(ds.agents)):
            assert item["obs"][k].dtype == torch.float32
            np.testing.assert_array_equal(item["obs"][k].numpy(), a[f"data/agents/{k}/obs"][i])
            np.testing.assert_array_equal(item["action"][k].numpy(), a[f"data/agents/{k}/action"][i])
            np.testing.assert_array_equal(item["goal"][k].numpy(), a[f"data/agents/{k}/goal"][i])
            np.testing.assert_array_equal(item["next_obs"][k].numpy(), a[f"data/agents/{k}/obs"][i + 1])


def test_joint_transitions_of_every_row(antmaze_2x4):
    ds, a = _arrays(antmaze_2x4)
    rows = TransitionDataset(str(antmaze_2x4), view="joint", valid_only=False)
    assert len(rows) == ds.num_rows
    last = int(ds.episode_ends[0]) - 1  # an episode's last row: no successor, next_state is the row itself
    for i in (0, last, last + 1):
        item = rows[i]
        assert set(item) == {"state", "action", "goal", "next_state", "reward", "valid", "row", "goal_row", "episode"}
        np.testing.assert_array_equal(item["state"].numpy(), a["data/state"][i])
        np.testing.assert_array_equal(item["action"].numpy(), a["data/action"][i])
        np.testing.assert_array_equal(item["goal"].numpy(), a["data/goal"][i])
        np.testing.assert_array_equal(item["next_state"].numpy(), a["data/state"][i if i == last else i + 1])
        assert bool(item["valid"]) == (i != last)


def test_relabeling_with_the_converters_draw_gives_back_the_stored_goals(antmaze_2x4):
    ds, a = _arrays(antmaze_2x4)
    sampling, seed = _stored_sampling(ds)
    rows = TransitionDataset(ds, relabel=sampling, seed=seed, valid_only=False)
    np.testing.assert_array_equal(rows.rows.goal_row, a["data/goal_index"])
    np.testing.assert_array_equal(rows.rows.reward, a["data/reward"])
    np.testing.assert_array_equal(rows[5]["goal"][1].numpy(), a["data/agents/1/goal"][5])


def test_relabeling_is_deterministic_for_a_seed(antmaze_2x4):
    sampling = GoalSampling(0.1, 0.6, 0.3)
    one, two = (TransitionDataset(antmaze_2x4, relabel=sampling, seed=7) for _ in range(2))
    other = TransitionDataset(antmaze_2x4, relabel=sampling, seed=8)
    first = one.rows.goal_row.copy()
    np.testing.assert_array_equal(first, two.rows.goal_row)
    assert not np.array_equal(first, other.rows.goal_row)
    one.set_epoch(1)
    assert not np.array_equal(first, one.rows.goal_row)
    one.set_epoch(0)
    np.testing.assert_array_equal(first, one.rows.goal_row)
    hit = one.rows.goal_row == np.arange(len(first))  # the index reward: hit (0) exactly where the goal is the row
    np.testing.assert_array_equal(one.rows.reward, np.where(hit, 0.0, -1.0).astype(np.float32))


def test_windows_stay_inside_their_episode(antmaze_2x4):
    ds, a = _arrays(antmaze_2x4)
    ends = ds.episode_ends
    horizon, before, after = 8, 2, 7
    windows = WindowDataset(ds, horizon, pad_before=before, pad_after=after)
    assert len(windows) == ds.num_episodes * (61 - horizon + before + after + 1)
    starts = np.concatenate([[0], ends[:-1]])
    for j in range(len(windows)):
        w = windows[j]
        rows, pad = w["rows"].numpy(), w["pad"].numpy()
        e = int(w["episode"])
        lo, hi = starts[e], ends[e]
        assert rows.shape == (horizon,) and ((rows >= lo) & (rows < hi)).all()
        assert (np.diff(rows) >= 0).all() and (np.diff(rows)[~(pad[1:] | pad[:-1])] == 1).all()
        real = np.flatnonzero(~pad)  # positions inside the episode: consecutive rows; the padding repeats the edges
        assert real.size and (np.diff(rows[real]) == 1).all() and real[0] <= before and horizon - 1 - real[-1] <= after
        assert (rows[: real[0]] == lo).all() and (rows[real[-1] + 1 :] == hi - 1).all()
        np.testing.assert_array_equal(w["valid"].numpy(), rows != hi - 1)
    first, last = windows[0], windows[len(windows) // ds.num_episodes - 1]
    assert first["pad"].tolist() == [True, True] + [False] * 6 and first["rows"].tolist() == [0, 0, 0, 1, 2, 3, 4, 5]
    assert last["pad"].tolist() == [False] + [True] * 7 and last["rows"].tolist() == [60] * 8
    for k in range(2):
        shown = [0, 0, 0, 1, 2, 3, 4, 5]
        np.testing.assert_array_equal(first["obs"][k].numpy(), a[f"data/agents/{k}/obs"][shown])
        np.testing.assert_array_equal(first["action"][k].numpy(), a[f"data/agents/{k}/action"][shown])
        np.testing.assert_array_equal(first["goal"][k].numpy(), a[f"data/agents/{k}/goal"][0])
    joint = WindowDataset(ds, horizon, view="joint")
    assert len(joint) == ds.num_episodes * (61 - horizon + 1) and not joint[3]["pad"].any()
    np.testing.assert_array_equal(joint[3]["state"].numpy(), a["data/state"][3:11])
    assert len(WindowDataset(ds, 62)) == 0 and len(WindowDataset(ds, 62, pad_after=1)) == ds.num_episodes


def _spawn(workers: int) -> dict:
    """Workers start by spawn: forking a pytest process that already runs torch (and, earlier in the suite, Ray or
    ManiSkill) threads can leave a child waiting forever on a lock held by a thread that fork did not copy."""
    return {"multiprocessing_context": "spawn"} if workers else {}


def _rows_of(loader):
    return [int(r) for batch in loader for r in batch["row"]]


def test_map_style_gives_the_same_rows_with_two_workers(antmaze_2x4):
    rows = TransitionDataset(antmaze_2x4, relabel=GoalSampling(), seed=3)
    batches = {}
    for workers in (0, 2):
        loader = DataLoader(rows, batch_size=50, shuffle=True, num_workers=workers, **_spawn(workers),
                            generator=torch.Generator().manual_seed(0))  # fmt: skip
        seen = [(int(r), int(g), tuple(o.tolist())) for b in loader
                for r, g, o in zip(b["row"], b["goal_row"], b["obs"][0], strict=True)]  # fmt: skip
        batches[workers] = Counter(seen)
    assert batches[0] == batches[2] and sum(batches[0].values()) == len(rows)
    windows = WindowDataset(antmaze_2x4, 4, view="joint")
    by_workers = [sorted(tuple(r) for b in DataLoader(windows, batch_size=64, num_workers=w, **_spawn(w))
                         for r in b["rows"].tolist()) for w in (0, 2)]  # fmt: skip
    assert by_workers[0] == by_workers[1] and len(by_workers[0]) == len(windows)


def test_the_stream_gives_every_row_once_per_epoch_with_workers(three_shards):
    ds, a = _arrays(three_shards)
    assert len(ds.shards) == 3
    valid = np.flatnonzero(a["data/valid"]).tolist()
    stream = ShardStream(ds, seed=5)
    orders = {}
    for workers in (0, 2):
        seen = _rows_of(DataLoader(stream, batch_size=32, num_workers=workers, **_spawn(workers)))
        assert len(seen) == len(valid) and sorted(seen) == valid, workers
        orders[workers] = seen
    assert _rows_of(DataLoader(stream, batch_size=32)) == orders[0]  # deterministic for the seed
    assert orders[0] != sorted(orders[0])  # shuffled
    stream.set_epoch(1)
    epoch1 = _rows_of(DataLoader(stream, batch_size=32, num_workers=2, **_spawn(2)))
    assert sorted(epoch1) == valid and epoch1 != orders[2]
    in_order = ShardStream(ds, shuffle=False)
    assert _rows_of(DataLoader(in_order, batch_size=32)) == valid
    assert in_order.shard_order() == [0, 1, 2]


def test_the_stream_yields_what_the_map_style_dataset_holds(three_shards):
    mapped = TransitionDataset(three_shards, view="joint")
    by_row = {int(mapped[j]["row"]): mapped[j] for j in range(len(mapped))}
    count = 0
    for item in ShardStream(three_shards, view="joint", seed=1):
        expected = by_row[int(item["row"])]
        assert item.keys() == expected.keys()
        for key in item:
            assert torch.equal(item[key], expected[key]), key
        count += 1
    assert count == len(mapped)
    windows = Counter(tuple(w["rows"].tolist()) for w in ShardStream(three_shards, horizon=5, pad_after=2))
    mapped_windows = WindowDataset(three_shards, 5, pad_after=2)
    assert windows == Counter(tuple(mapped_windows[j]["rows"].tolist()) for j in range(len(mapped_windows)))


def test_the_stream_relabels_within_each_shard(three_shards):
    ds = mango_data.open(str(three_shards))
    sampling = GoalSampling(0.2, 0.3, 0.5)
    draws = [[(int(x["row"]), int(x["goal_row"]), float(x["reward"]))
              for x in ShardStream(ds, relabel=sampling, seed=2)] for _ in range(2)]  # fmt: skip
    assert draws[0] == draws[1]
    shard_of = np.repeat(np.arange(3), [s.rows for s in ds.shards])
    assert all(shard_of[row] == shard_of[goal] for row, goal, _ in draws[0])
    assert all(reward == (0.0 if row == goal else -1.0) for row, goal, reward in draws[0])
    assert any(row != goal for row, goal, _ in draws[0])
    stream = ShardStream(ds, relabel=sampling, seed=2)
    stream.set_epoch(3)
    assert sorted((r, g) for r, g, _ in draws[0]) != sorted((int(x["row"]), int(x["goal_row"])) for x in stream)


def test_multi_entity_rewards_are_per_agent(manipulation):
    ds = mango_data.open(str(manipulation))
    n = len(ds.agents)
    sampling, seed = _stored_sampling(ds)
    relabeled = TransitionDataset(ds, relabel=sampling, seed=seed)
    stored = TransitionDataset(ds)
    for j in (0, len(stored) - 1):
        assert stored[j]["reward"].shape == (n,)
        assert torch.equal(stored[j]["reward"], relabeled[j]["reward"])
        assert torch.equal(stored[j]["goal"][1], relabeled[j]["goal"][1])
    batch = next(iter(DataLoader(ShardStream(ds, relabel=sampling), batch_size=8)))
    assert batch["reward"].shape == (8, n) and batch["obs"][0].shape == (8, len(ds.agents[0].obs_columns))


def test_a_damaged_shard_is_refused_by_the_stream(three_shards, tmp_path):
    import shutil

    import zarr

    copy = tmp_path / "ds"
    shutil.copytree(three_shards, copy)
    stream = ShardStream(copy, shuffle=False)  # made while intact: the shards' checksums are proven once, here
    state = zarr.open_array(str(copy / "shards" / "shard-00001.zarr" / "data" / "state"), mode="r+")
    state[0, 0] = 1e6
    items = iter(stream)
    next(items)  # shard 0 is intact
    with pytest.raises(MangoError, match=r"shard-00001\.zarr/data/state: checksum mismatch"):
        list(items)
    with pytest.raises(MangoError, match=r"shard-00001\.zarr/data/state: checksum mismatch"):
        ShardStream(copy, shuffle=False)  # damaged before: refused when made, before any item


@pytest.mark.parametrize(("make", "message"), [
    (lambda p: TransitionDataset(p, view="global"), "view: expected 'agents' or 'joint'"),
    (lambda p: TransitionDataset(p, relabel={"p_cur": 1.0}), "relabel: expected a mango_data.relabel.GoalSampling"),
    (lambda p: TransitionDataset(p, seed=-1), "seed"),
    (lambda p: WindowDataset(p, 0), "horizon"),
    (lambda p: WindowDataset(p, 4, pad_before=4), "pad_before"),
    (lambda p: ShardStream(p, horizon=3, pad_after=-1), "pad_after"),
    (lambda p: TransitionDataset(p / "missing"), "missing"),
])  # fmt: skip
def test_bad_arguments_are_refused(antmaze_2x4, make, message):
    with pytest.raises(MangoError, match=message):
        make(antmaze_2x4)
