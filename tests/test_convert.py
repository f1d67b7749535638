import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

import mango_data
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.errors import MangoError
from mango_data.factorization import load_factorization
from mango_data.format import spec as fmt
from mango_data.relabel import GoalSampling, RewardSpec
from tests.helpers import load_arrays, uneven_episodes, write_npz


def _convert(src, out, **kw):
    return convert(src, out, ConvertOptions(**{"factorization": "2x4", **kw}))


def _all_arrays(path) -> dict[str, np.ndarray]:
    ds = mango_data.open(str(path))
    return {name: ds.array(name) for name in ds.array_names}


@pytest.mark.parametrize("name", ["2x4", "2x4d", "4x2"])
def test_arrays_match_the_source_exactly(antmaze_npz, tmp_path, name):
    src = load_arrays(antmaze_npz)
    manifest = _convert(antmaze_npz, tmp_path / "ds", factorization=name)
    ds = mango_data.open(str(tmp_path / "ds"))
    obs, act = src["observations"], src["actions"]
    n = len(obs)
    assert ds.num_rows == manifest["rows"] == n == 6 * 61 and ds.num_episodes == 6
    np.testing.assert_array_equal(ds.array("data/state"), obs)
    np.testing.assert_array_equal(ds.array("data/action"), act)
    np.testing.assert_array_equal(ds.episode_ends, np.flatnonzero(src["terminals"]) + 1)
    valid = ds.array("data/valid")
    assert valid.dtype == bool and np.array_equal(~valid, src["terminals"])
    gi = ds.array("data/goal_index")
    np.testing.assert_array_equal(ds.array("data/goal"), obs[gi])
    np.testing.assert_array_equal(ds.array("data/reward"), np.where(gi == np.arange(n), 0.0, -1.0).astype(np.float32))
    fact = load_factorization(name)
    agents = fact.agent_columns(fact.layout_for_width(29, "x"))
    assert len(ds.agents) == len(agents)
    joint = np.zeros_like(act)
    for k, a in enumerate(agents):
        assert ds.agents[k].obs_columns == a.obs_columns
        np.testing.assert_array_equal(ds.array(f"data/agents/{k}/obs"), obs[:, list(a.obs_columns)])
        np.testing.assert_array_equal(ds.array(f"data/agents/{k}/goal"), obs[gi][:, list(a.obs_columns)])
        agent_action = ds.array(f"data/agents/{k}/action")
        np.testing.assert_array_equal(agent_action, act[:, list(a.action_columns)])
        joint[:, list(a.action_columns)] = agent_action
    np.testing.assert_array_equal(joint, act)  # the agents' actions reassemble the joint action
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_goal_indices_follow_the_sampling(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "traj", goals=GoalSampling(0.0, 1.0, 0.0))
    ds = mango_data.open(str(tmp_path / "traj"))
    gi, ends = ds.array("data/goal_index"), ds.episode_ends
    last = np.repeat(ends - 1, np.diff(ends, prepend=0))
    rows = np.arange(ds.num_rows)
    assert np.all((gi > rows) | (rows == last)) and np.all(gi <= last)
    assert (ds.array("data/reward") == 0).sum() == ds.num_episodes  # only the last rows reach their own goal


def test_episode_layout_in_the_shards(antmaze_npz, tmp_path):
    manifest = _convert(antmaze_npz, tmp_path / "ds", shard_rows=130)
    assert [s["rows"] for s in manifest["shards"]] == [122, 122, 122]
    assert [s["row_offset"] for s in manifest["shards"]] == [0, 122, 244]
    g = zarr.open_group(str(tmp_path / "ds" / "shards" / "shard-00001.zarr"), mode="r")
    assert g["meta/episode_ends"][:].tolist() == [61, 122]  # shard-local
    assert g["data/goal_index"][:].max() >= 122 or g["data/goal_index"][:].min() < 122  # dataset-global
    state = g["data/state"]
    assert state.shape == (122, 29) and state.chunks[1] == 29 and state.shards is not None
    assert g.attrs["row_offset"] == 122
    def inner(name: str) -> list[str]:  # the codecs of a sharded array's inner chunks (episode_ends: not sharded)
        codecs = g[name].metadata.codecs
        return [c.to_dict()["name"] for c in (codecs if name.startswith("meta/") else codecs[0].codecs)]

    # float signals are only checksummed (zstd does not shrink them); integers, booleans and rewards are compressed
    for name in ("data/state", "data/action", "data/goal", "data/agents/0/obs", "data/agents/1/goal"):
        assert inner(name) == ["bytes", "crc32c"], name
    for name in ("data/valid", "data/goal_index", "data/reward", "meta/episode_ends"):
        assert inner(name) == ["bytes", "zstd"], name
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_chunks_are_about_two_megabytes(tmp_path):
    lengths = [1001] * 80
    src = uneven_episodes(tmp_path / "big.npz", lengths)
    _convert(src, tmp_path / "ds")
    g = zarr.open_group(str(tmp_path / "ds" / "shards" / "shard-00000.zarr"), mode="r")
    for name in ("data/state", "data/goal", "data/agents/0/obs"):
        a = g[name]
        chunk_bytes = a.chunks[0] * a.chunks[1] * 4
        assert 1 << 20 <= chunk_bytes <= 4 << 20, (name, a.chunks)
        assert a.shards[0] == fmt.BLOCK_ROWS  # one zarr shard file per block of rows


def test_same_content_hash_for_any_workers_and_shard_rows(antmaze_npz, tmp_path):
    a = _convert(antmaze_npz, tmp_path / "a", workers=1)
    b = _convert(antmaze_npz, tmp_path / "b", workers=3, shard_rows=61)
    c = _convert(antmaze_npz, tmp_path / "c", workers=2, shard_rows=200)
    assert len(a["shards"]) == 1 and len(b["shards"]) == 6 and len(c["shards"]) == 2
    assert a["content_sha256"] == b["content_sha256"] == c["content_sha256"]
    assert a["arrays"] == b["arrays"] == c["arrays"] and a["stats"] == b["stats"]
    arrays_a, arrays_b = _all_arrays(tmp_path / "a"), _all_arrays(tmp_path / "b")
    for name in arrays_a:
        assert arrays_a[name].tobytes() == arrays_b[name].tobytes(), name
    # the same command twice writes byte-identical shard files
    _convert(antmaze_npz, tmp_path / "a2", workers=2)
    for f in (tmp_path / "a").rglob("*"):
        if f.is_file() and f.name != "manifest.json":
            assert f.read_bytes() == (tmp_path / "a2" / f.relative_to(tmp_path / "a")).read_bytes(), f


def test_parameters_change_the_hash(antmaze_npz, tmp_path):
    base = _convert(antmaze_npz, tmp_path / "a")["content_sha256"]
    assert _convert(antmaze_npz, tmp_path / "b", seed=1)["content_sha256"] != base
    assert _convert(antmaze_npz, tmp_path / "c", reward=RewardSpec(miss=-2.0))["content_sha256"] != base
    assert _convert(antmaze_npz, tmp_path / "d", factorization="4x2")["content_sha256"] != base


def test_antsoccer_with_distance_reward(antsoccer_npz, tmp_path):
    _convert(antsoccer_npz, tmp_path / "ds", factorization="4x2", reward=RewardSpec("distance", threshold=0.5))
    ds = mango_data.open(str(tmp_path / "ds"))
    assert ds.manifest["params"]["layout"] == "antsoccer"
    assert ds.manifest["params"]["reward"]["columns"] == [15, 16]
    assert ds.manifest["dataset"] == {
        "name": "antsoccer-arena-navigate-v0",
        "split": "train",
        "env": "antsoccer-arena-v0",
    }
    state, gi = ds.array("data/state"), ds.array("data/goal_index")
    near = np.linalg.norm(state[:, 15:17].astype(np.float64) - state[gi][:, 15:17], axis=1) <= 0.5
    np.testing.assert_array_equal(ds.array("data/reward"), np.where(near, 0.0, -1.0).astype(np.float32))
    assert ds.array("data/agents/3/obs").shape == (ds.num_rows, 26)
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_any_episode_lengths(tmp_path):
    src = uneven_episodes(tmp_path / "u.npz", [5, 1, 17, 3, 2])
    manifest = _convert(src, tmp_path / "ds", shard_rows=17, workers=2)
    assert [s["episodes"] for s in manifest["shards"]] == [2, 1, 2]
    ds = mango_data.open(str(tmp_path / "ds"))
    assert ds.episode_ends.tolist() == [5, 6, 23, 26, 28]
    assert ds.episode(1)["data/valid"].tolist() == [False]
    np.testing.assert_array_equal(ds.episode(2)["data/state"], load_arrays(src)["observations"][6:23])
    assert mango_data.validate(str(tmp_path / "ds")).ok
    with pytest.raises(MangoError, match=r"episode 2 has 17 rows, more than --shard-rows 16"):
        _convert(src, tmp_path / "ds2", shard_rows=16)
    assert not (tmp_path / "ds2").exists()


def test_val_file_and_stats(antmaze_npz, tmp_path):
    val = tmp_path / "antmaze-medium-navigate-v0-val.npz"
    shutil.copyfile(antmaze_npz, val)
    m = _convert(val, tmp_path / "ds")
    assert m["dataset"] == {"name": "antmaze-medium-navigate-v0", "split": "val", "env": "antmaze-medium-v0"}
    obs = load_arrays(antmaze_npz)["observations"].astype(np.float64)
    np.testing.assert_allclose(m["stats"]["data/state"]["mean"], obs.mean(0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(m["stats"]["data/state"]["std"], obs.std(0), rtol=1e-6, atol=1e-9)
    assert m["stats"]["data/state"]["max"] == obs.max(0).tolist()
    assert m["source"][0]["name"] == val.name and m["source"][0]["bytes"] == val.stat().st_size


def test_fsspec_url(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "ds")
    ds = mango_data.open(f"file://{tmp_path / 'ds'}")
    np.testing.assert_array_equal(ds.array("data/state"), load_arrays(antmaze_npz)["observations"])
    assert mango_data.validate(f"file://{tmp_path / 'ds'}").ok


# ---- validate catches damage ----


def test_validate_catches_a_flipped_byte_in_a_chunk(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "ds", shard_rows=130)
    chunk = next((tmp_path / "ds" / "shards" / "shard-00001.zarr" / "data" / "state" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 3] ^= 0x01
    chunk.write_bytes(bytes(raw))
    report = mango_data.validate(str(tmp_path / "ds"))
    assert not report.ok
    assert any("shard-00001.zarr/data/state" in p for p in report.problems), report.problems


def test_validate_catches_edited_values(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "ds")
    g = zarr.open_group(str(tmp_path / "ds" / "shards" / "shard-00000.zarr"), mode="r+")
    g["data/action"][5, 2] = 0.123
    report = mango_data.validate(str(tmp_path / "ds"))
    assert any("data/action: checksum mismatch" in p for p in report.problems), report.problems


def test_validate_catches_manifest_edits(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "ds")
    path = tmp_path / "ds" / "manifest.json"
    m = json.loads(path.read_text())
    m["params"]["seed"] = 7
    path.write_text(json.dumps(m))
    assert any("content_sha256" in p for p in mango_data.validate(str(tmp_path / "ds")).problems)
    m["shards"][0]["path"] = "../../etc"
    path.write_text(json.dumps(m))
    with pytest.raises(MangoError, match=r"shard path '../../etc'"):
        mango_data.open(str(tmp_path / "ds"))
    path.write_text("{not json")
    assert "not valid JSON" in mango_data.validate(str(tmp_path / "ds")).problems[0]


# ---- bad input: one error, nothing written ----


def _assert_nothing_written(out: Path):
    assert not out.exists()
    assert not out.parent.exists() or not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def _bad_files(tmp_path: Path, good: Path) -> dict[str, tuple[Path, str]]:
    src = load_arrays(good)
    raw = good.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "garbage.npz").write_bytes(b"this is not a zip file" * 10)
    nan_obs = src["observations"].copy()
    nan_obs[17, 3] = np.nan
    inf_act = src["actions"].copy()
    inf_act[40, 0] = np.inf
    open_end = src["terminals"].copy()
    open_end[-1] = False
    return {
        "truncated": (tmp_path / "truncated.npz", "not a readable .npz file"),
        "garbage": (tmp_path / "garbage.npz", "not a readable .npz file"),
        "missing": (
            write_npz(tmp_path / "missing.npz", observations=src["observations"], actions=src["actions"]),
            "missing key\\(s\\) terminals",
        ),
        "length": (
            write_npz(
                tmp_path / "length.npz",
                observations=src["observations"],
                actions=src["actions"][:-3],
                terminals=src["terminals"],
            ),
            "length mismatch: 'observations' has 366 rows but 'actions' has 363",
        ),
        "nan": (
            write_npz(tmp_path / "nan.npz", observations=nan_obs, actions=src["actions"], terminals=src["terminals"]),
            "'observations' holds NaN or inf \\(first at row 17\\)",
        ),
        "inf": (
            write_npz(
                tmp_path / "inf.npz", observations=src["observations"], actions=inf_act, terminals=src["terminals"]
            ),
            "'actions' holds NaN or inf \\(first at row 40\\)",
        ),
        "width": (
            write_npz(
                tmp_path / "width.npz",
                observations=src["observations"][:, :28],  # 27 is the gymnasium_ant layout (Ant-v5 without x, y)
                actions=src["actions"],
                terminals=src["terminals"],
            ),
            "observations have 28 columns.*expected 29 \\(antmaze\\), 42 \\(antsoccer\\), 27 \\(gymnasium_ant\\)",
        ),
        "actions": (
            write_npz(
                tmp_path / "actions.npz",
                observations=src["observations"],
                actions=src["actions"][:, :6],
                terminals=src["terminals"],
            ),
            "actions have 6 columns but factorization '2x4' controls 8",
        ),
        "open_end": (
            write_npz(
                tmp_path / "open.npz", observations=src["observations"], actions=src["actions"], terminals=open_end
            ),
            "the last row is not terminal",
        ),
        "shape": (
            write_npz(
                tmp_path / "shape.npz",
                observations=src["observations"][:, :, None],
                actions=src["actions"],
                terminals=src["terminals"],
            ),
            "'observations' has shape \\(366, 29, 1\\)",
        ),
        "absent": (tmp_path / "nope.npz", "no such file"),
    }


@pytest.mark.parametrize(
    "case",
    ["truncated", "garbage", "missing", "length", "nan", "inf", "width", "actions", "open_end", "shape", "absent"],
)
def test_bad_input_is_one_error_and_nothing_written(antmaze_npz, tmp_path, case):
    path, message = _bad_files(tmp_path, antmaze_npz)[case]
    out = tmp_path / "out" / "ds"
    with pytest.raises(MangoError, match=message) as err:
        _convert(path, out)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    _assert_nothing_written(out)


def test_unknown_factorization(antmaze_npz, tmp_path):
    with pytest.raises(MangoError, match="unknown factorization '2x2'"):
        _convert(antmaze_npz, tmp_path / "ds", factorization="2x2")
    _assert_nothing_written(tmp_path / "ds")


def test_existing_output_is_refused_and_force_replaces_only_mango_datasets(antmaze_npz, tmp_path):
    out = tmp_path / "ds"
    first = _convert(antmaze_npz, out)
    with pytest.raises(MangoError, match="already exists and is not empty; pass --force"):
        _convert(antmaze_npz, out, seed=3)
    second = _convert(antmaze_npz, out, seed=3, force=True)
    assert second["content_sha256"] != first["content_sha256"]
    assert mango_data.open(str(out)).content_sha256 == second["content_sha256"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary or replaced copies left

    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    with pytest.raises(MangoError, match=r"not a Mango dataset.*refusing to replace it, even with --force"):
        _convert(antmaze_npz, precious, force=True)
    assert (precious / "thesis.tex").read_text() == "years of work"
    (tmp_path / "file").write_text("x")
    with pytest.raises(MangoError, match="exists and is not a directory"):
        _convert(antmaze_npz, tmp_path / "file")
    empty = tmp_path / "empty"
    empty.mkdir()
    _convert(antmaze_npz, empty)
    assert mango_data.validate(str(empty)).ok


def test_failure_midway_leaves_nothing(antmaze_npz, tmp_path, monkeypatch):
    import mango_data.convert.joint as conv

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(conv, "derived_stats", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        _convert(antmaze_npz, tmp_path / "ds")
    _assert_nothing_written(tmp_path / "ds")


def test_write_to_an_fsspec_url(antmaze_npz, tmp_path):
    import fsspec

    url = "memory://mango-test/ds"
    try:
        a = _convert(antmaze_npz, url, shard_rows=130)
        ds = mango_data.open(url)
        assert ds.content_sha256 == a["content_sha256"] and len(ds.shards) == 3
        np.testing.assert_array_equal(ds.array("data/state"), load_arrays(antmaze_npz)["observations"])
        assert mango_data.validate(url).ok
        with pytest.raises(MangoError, match="already exists and is not empty; pass --force"):
            _convert(antmaze_npz, url)
        b = _convert(antmaze_npz, url, seed=5, force=True)
        assert mango_data.open(url).content_sha256 == b["content_sha256"] and len(mango_data.open(url).shards) == 1
        assert not fsspec.filesystem("memory").exists("/mango-test/ds/shards/shard-00002.zarr")
        fsspec.filesystem("memory").pipe("/mango-test/other/notes.txt", b"keep me")
        with pytest.raises(MangoError, match="not a Mango dataset"):
            _convert(antmaze_npz, "memory://mango-test/other", force=True)
        assert fsspec.filesystem("memory").cat("/mango-test/other/notes.txt") == b"keep me"
    finally:
        fsspec.filesystem("memory").rm("/mango-test", recursive=True)


def test_validate_names_a_missing_shard_once(antmaze_npz, tmp_path):
    _convert(antmaze_npz, tmp_path / "ds", shard_rows=130)
    shutil.rmtree(tmp_path / "ds" / "shards" / "shard-00002.zarr")
    problems = mango_data.validate(str(tmp_path / "ds")).problems
    assert len(problems) == 1 and "shard-00002.zarr: shard is missing" in problems[0]


def test_two_conversions_to_one_out_one_wins(tmp_path):
    """Both start before either has written anything; exactly one publishes, the other fails in one line (at once,
    finding the staging directory locked, or at the end, finding --out taken) and leaves the winner's dataset
    alone."""
    import os
    import subprocess
    import sys

    src = uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [400] * 30)
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "mango_data.cli", "convert", str(src), "-f", "2x4", "--out", str(out)]
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    procs = [subprocess.Popen([*cmd, "--seed", str(seed)], stderr=subprocess.PIPE, text=True, env=env)
             for seed in (1, 2)]  # fmt: skip
    results = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 1], results
    loser = next(err for rc, err in results if rc == 1)
    assert "Traceback" not in loser and len(loser.strip().splitlines()) == 1
    assert any(m in loser for m in ("another conversion to it is running", "another writer finished first",
                                    "already exists")), loser  # fmt: skip
    assert mango_data.validate(str(out)).ok
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.")]  # no temporary directory left


def test_publish_never_replaces_what_appeared_meanwhile(tmp_path):
    from mango_data.format.publish import publish

    other = tmp_path / "out"
    other.mkdir()
    (other / "theirs.txt").write_text("keep me")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    (tmp / "manifest.json").write_text("{}")
    with pytest.raises(MangoError, match="another writer finished first"):
        publish(tmp, other)
    with pytest.raises(MangoError, match=r"out: not a Mango dataset \(no manifest.json\); refusing to replace it"):
        publish(tmp, other, replace=True)
    assert (other / "theirs.txt").read_text() == "keep me" and (tmp / "manifest.json").exists()


def _flip_in_member(path: Path, member: str, at: int) -> None:
    """Flip one byte ``at`` bytes into ``member``'s data in the archive (its directory entry stays as it was)."""
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    raw = bytearray(path.read_bytes())
    lengths = raw[info.header_offset + 26 : info.header_offset + 30]  # the local header's name and extra lengths
    start = info.header_offset + 30 + int.from_bytes(lengths[:2], "little") + int.from_bytes(lengths[2:], "little")
    raw[start + at] ^= 0x40
    path.write_bytes(bytes(raw))


def test_a_flipped_byte_in_a_stored_member_fails_its_crc(antmaze_npz, tmp_path):
    """np.savez (not _compressed) stores members raw: only the zip's CRC-32 notices a changed value."""
    src = load_arrays(antmaze_npz)
    path = tmp_path / "stored.npz"
    np.savez(path, observations=src["observations"], actions=src["actions"], terminals=src["terminals"])
    _flip_in_member(path, "observations.npy", 4000)
    out = tmp_path / "out" / "ds"
    with pytest.raises(MangoError, match=r"stored.npz: 'observations' fails its CRC-32 check") as err:
        _convert(path, out)
    assert "\n" not in str(err.value)
    _assert_nothing_written(out)


def test_inflate_gives_numpys_arrays_stored_or_deflated(antmaze_npz, tmp_path, monkeypatch):
    """The reader's own inflate (ISA-L, else zlib) gives exactly what np.load gives, for both zip methods."""
    from mango_data.sources import ogbench

    src = load_arrays(antmaze_npz)
    stored = tmp_path / "stored.npz"
    np.savez(stored, **src)
    for path in (antmaze_npz, stored):
        for lib in (ogbench.inflate_lib, __import__("zlib")):
            monkeypatch.setattr(ogbench, "inflate_lib", lib)
            got = ogbench.load_npz(path)
            assert np.array_equal(got.observations, src["observations"].astype(np.float32))
            assert np.array_equal(got.actions, src["actions"].astype(np.float32))
            assert np.array_equal(got.episode_ends, np.flatnonzero(src["terminals"]) + 1)


def test_inflate_reads_the_archive_in_tiny_pieces(antmaze_npz, monkeypatch):
    """Reading the compressed bytes a few at a time (so many inflate calls take input and give nothing back yet) is
    not mistaken for a truncated member, with either inflater."""
    from mango_data.sources import ogbench

    src = load_arrays(antmaze_npz)
    monkeypatch.setattr(ogbench, "RAW_BYTES", 5)
    for lib in (ogbench.inflate_lib, __import__("zlib")):
        monkeypatch.setattr(ogbench, "inflate_lib", lib)
        got = ogbench.load_npz(antmaze_npz)
        assert np.array_equal(got.observations, src["observations"].astype(np.float32))
        assert np.array_equal(got.episode_ends, np.flatnonzero(src["terminals"]) + 1)
