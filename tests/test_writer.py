"""The one dataset writer (``mango_data.format.writer.DatasetWriter``): the life its docstring shows, and output size
bounded by the data (issue 32: 2,000 narrow agents once wrote gigabytes of padding)."""

import os
import subprocess
import sys

import numpy as np
import pytest

import mango_data
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats
from mango_data.format.writer import ArraySpec, DatasetWriter, RowBlock, agent_views, interrupted_shards
from mango_data.relabel import GoalSampling, RewardSpec, goal_reward, relabel_rows
from tests import helpers


def mango(*args):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def _files_bytes(root) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def _data_bytes(manifest: dict) -> int:
    """What the dataset's arrays hold, decoded: rows x row width x itemsize, summed."""
    return sum(int(np.prod(a["shape"])) * np.dtype(a["dtype"]).itemsize for a in manifest["arrays"].values())


def _write(out, ends, state, action, force=False, resume=False, on_shard=None, shard_rows=fmt.DEFAULT_SHARD_ROWS):
    """A one-agent joint-control dataset, written the way the writer's docstring shows."""
    n, d = state.shape
    goal_index = relabel_rows(ends, GoalSampling(), 0)
    reward = goal_reward(np.arange(n, dtype=np.int64), goal_index, RewardSpec(), state)
    valid = np.ones(n, bool)
    valid[ends - 1] = False
    agents = [{"name": "a", "joints": [], "obs_columns": list(range(d)), "obs_names": [f"x{i}" for i in range(d)],
               "action_columns": list(range(action.shape[1]))}]  # fmt: skip
    f32 = np.dtype(np.float32)
    arrays = {
        "data/state": ArraySpec(f32, (d,), lambda b: b.state),
        "data/action": ArraySpec(f32, (action.shape[1],), lambda b: b.action),
        "data/valid": ArraySpec(np.dtype(bool), (), lambda b: valid[b.lo : b.hi]),
        "data/goal_index": ArraySpec(np.dtype(np.int64), (), lambda b: goal_index[b.lo : b.hi]),
        "data/goal": ArraySpec(f32, (d,), lambda b: b.goal),
        "data/reward": ArraySpec(f32, (), lambda b: reward[b.lo : b.hi]),
        **agent_views(0, agents[0]["obs_columns"], agents[0]["action_columns"]),
    }
    params = {"factorization": "1x1", "neighbour_depth": 0, "layout": "test", "seed": 0,
              "goals": GoalSampling().to_json(), "reward": RewardSpec().to_json()}  # fmt: skip
    with DatasetWriter.open(out, force=force, resume=resume, on_shard=on_shard) as w:
        w.begin("joint-control", ends, arrays, params, agents, [], shard_rows=shard_rows)
        w.append(lambda lo, hi: RowBlock(state[lo:hi], action[lo:hi], state[goal_index[lo:hi]], lo, hi), workers=2)
        stats = derived_stats(state, action, goal_index, reward, agents)
        return w.close(stats, dataset={"name": "test", "split": "train", "env": None})


def test_the_docstring_life_of_a_dataset(tmp_path):
    """open, begin, append, close: a dataset whose arrays are the rows given, in the shards planned; the staging is
    gone; ``--force`` is checked by the writer. (Every converter and curation command writes through the same object,
    so their tests validate what it writes.)"""
    rng = np.random.default_rng(0)
    state, action = rng.normal(size=(30, 4)).astype(np.float32), rng.normal(size=(30, 2)).astype(np.float32)
    ends = np.array([10, 25, 30], np.int64)
    manifest = _write(tmp_path / "ds", ends, state, action, shard_rows=15)
    ds = mango_data.open(str(tmp_path / "ds"))
    assert ds.content_sha256 == manifest["content_sha256"] and [s.rows for s in ds.shards] == [10, 15, 5]
    np.testing.assert_array_equal(ds.array("data/state"), state)
    np.testing.assert_array_equal(ds.array("data/agents/0/action"), action)
    np.testing.assert_array_equal(ds.array("data/goal"), state[ds.array("data/goal_index")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    with pytest.raises(MangoError, match="already exists and is not empty; pass --force"):
        _write(tmp_path / "ds", ends, state, action)
    again = _write(tmp_path / "ds", ends, state, action, force=True, shard_rows=100)  # other shards, same content
    assert again["content_sha256"] == manifest["content_sha256"] and len(again["shards"]) == 1


def test_an_interrupted_writer_is_resumed_to_the_same_bytes(tmp_path):
    rng = np.random.default_rng(1)
    state, action = rng.normal(size=(40, 3)).astype(np.float32), rng.normal(size=(40, 2)).astype(np.float32)
    ends = np.array([10, 20, 30, 40], np.int64)

    class Stop(BaseException):
        pass

    def stop(index, event):
        if index == 1:
            raise Stop

    with pytest.raises(Stop):
        _write(tmp_path / "ds", ends, state, action, on_shard=stop, shard_rows=10)
    staging, finished = interrupted_shards(tmp_path / "ds")
    assert (staging.name, finished) == (".ds.partial", 2)
    events = []
    resumed = _write(tmp_path / "ds", ends, state, action, resume=True, shard_rows=10,
                     on_shard=lambda i, e: events.append(e))  # fmt: skip
    assert events == ["reused", "reused", "written", "written"] and not staging.exists()
    fresh = _write(tmp_path / "fresh", ends, state, action, shard_rows=10)
    assert resumed["content_sha256"] == fresh["content_sha256"]
    for p in sorted((tmp_path / "fresh").rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            assert (tmp_path / "ds" / p.relative_to(tmp_path / "fresh")).read_bytes() == p.read_bytes(), p


@pytest.mark.slow
def test_two_thousand_narrow_agents_write_about_their_data_not_gigabytes(tmp_path):
    """Issue 32: an MCAP mapping with 2,000 agents on the same two topics (written with the real ``mcap`` writer)
    made every narrow array a full 65,536-row chunk: 2.6 GB for 264 KB of mapping. Now a shard of fewer rows than a
    chunk holds is one chunk of exactly its rows, and the files stay a small multiple of the data (measured: 29.6 MB
    of files, 3.6 times the 8.2 MB of decoded arrays, of which most is zarr metadata for 6,007 arrays)."""
    log = helpers.robot_log_mcap(tmp_path / "log.mcap", episodes=2)
    agents = 2000
    lines = ['rate = 10.0', '[episodes]', 'by = "topic"', 'topic = "/episode_start"']
    for k in range(agents):
        lines += ["[[agents]]", f'name = "a{k}"',
                  'observation = [{ topic = "/left/joint_states", field = "position" }]',
                  'action = [{ topic = "/left/command", field = "data" }]']  # fmt: skip
    mapping = tmp_path / "map.toml"
    mapping.write_text("\n".join(lines) + "\n")
    r = mango("convert", log, "--mapping", mapping, "--out", tmp_path / "ds")
    assert r.returncode == 0, r.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    assert len(ds.agents) == agents and ds.num_rows < 100
    data, written = _data_bytes(ds.manifest), _files_bytes(tmp_path / "ds")
    assert written < 5 * data, (written, data)  # was about 300 times the data (65,536 / 60 rows, less metadata)


def test_a_narrow_short_shard_is_one_exact_chunk_and_a_long_one_keeps_its_layout(tmp_path):
    """Rows under a chunk: one chunk of exactly those rows (no padding); the 65,536-row layout is unchanged above."""
    import zarr

    rng = np.random.default_rng(2)
    for n, chunks in ((37, (37, 3)), (70_000, (65_536, 3))):
        state, action = rng.normal(size=(n, 3)).astype(np.float32), rng.normal(size=(n, 1)).astype(np.float32)
        _write(tmp_path / f"n{n}", np.array([n], np.int64), state, action)
        z = zarr.open_array(str(tmp_path / f"n{n}" / "shards/shard-00000.zarr/data/agents/0/obs"), mode="r")
        assert z.chunks == chunks and z.shape == (n, 3)
        data = _data_bytes(mango_data.open(str(tmp_path / f"n{n}")).manifest)
        assert _files_bytes(tmp_path / f"n{n}") < 2 * data + 64_000
