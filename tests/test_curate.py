"""Curation (split, merge, subsample, filter), pictures, lock files and fsspec URLs."""

import os
import subprocess
import sys

import numpy as np
import pytest

import mango_data
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.curation.curate import episode_rows, filter_episodes, merge, split, subsample
from mango_data.errors import MangoError
from tests import helpers


def mango(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


@pytest.fixture(scope="module")
def uneven(tmp_path_factory):
    """A joint-control dataset with episodes of different lengths (so row accounting is not trivial)."""
    from mango_data.convert.joint import ConvertOptions, convert

    root = tmp_path_factory.mktemp("uneven")
    src = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [30, 45, 12, 60, 25, 33, 40, 18])
    out = root / "ds"
    convert(src, out, ConvertOptions("2x4", seed=4))
    return out


def test_split_accounts_for_every_row_and_remaps_goals(uneven, tmp_path):
    parent = mango_data.open(str(uneven))
    parts = split(str(uneven), [0.75, 0.25], tmp_path / "parts", seed=1, names=["train", "val"])
    assert [m["episodes"] for m in parts] == [6, 2] and sum(m["rows"] for m in parts) == parent.num_rows
    ends, lengths = parent.episode_ends, np.diff(parent.episode_ends, prepend=0)
    state = parent.array("data/state")
    seen = []
    for m, name in zip(parts, ["train", "val"], strict=True):
        part = mango_data.open(str(tmp_path / "parts" / name))
        assert mango_data.validate(part.root).ok
        assert m["params"]["derived_from"]["parents"] == [{"name": parent.manifest["name"],
                                                           "content_sha256": parent.content_sha256,
                                                           "dataset": parent.manifest["dataset"],
                                                           "recipe": parent.manifest["recipe"]}]  # fmt: skip
        # every episode of the part is one of the parent's, rows unchanged
        pstate = part.array("data/state")
        starts = np.concatenate([[0], part.episode_ends[:-1]])
        for lo, hi in zip(starts, part.episode_ends, strict=True):
            e = [k for k in range(len(ends)) if lengths[k] == hi - lo and np.array_equal(
                state[ends[k] - lengths[k] : ends[k]], pstate[lo:hi])]  # fmt: skip
            assert len(e) == 1
            seen.append(e[0])
        gi = part.array("data/goal_index")
        np.testing.assert_array_equal(part.array("data/goal"), pstate[gi])
    assert sorted(seen) == list(range(parent.num_episodes))  # the parts partition the episodes


def test_goals_inside_the_part_keep_their_row(uneven, tmp_path):
    parent = mango_data.open(str(uneven))
    m = subsample(str(uneven), tmp_path / "sub", episodes=3, seed=5)
    sub = mango_data.open(str(tmp_path / "sub"))
    kept = np.sort(np.random.default_rng(5).choice(parent.num_episodes, 3, replace=False))
    rows, new_ends = episode_rows(parent.episode_ends, kept)
    np.testing.assert_array_equal(sub.episode_ends, new_ends)
    old_gi = parent.array("data/goal_index")[rows]
    new_gi = sub.array("data/goal_index")
    inside = np.isin(old_gi, rows)
    assert inside.any() and (~inside).any()  # both kinds occur: future goals stay, random ones are redrawn
    np.testing.assert_array_equal(rows[new_gi[inside]], old_gi[inside])  # the same goal state, at its new row
    assert m["params"]["derived_from"]["operation"] == "subsample" and mango_data.validate(sub.root).ok


def test_merge_round_trips_a_split(uneven, tmp_path):
    split(str(uneven), [0.5, 0.5], tmp_path / "p", seed=2)
    m = merge([str(tmp_path / "p" / "part-0"), str(tmp_path / "p" / "part-1")], tmp_path / "m")
    merged, a = mango_data.open(str(tmp_path / "m")), mango_data.open(str(tmp_path / "p" / "part-0"))
    assert m["rows"] == mango_data.open(str(uneven)).num_rows and mango_data.validate(merged.root).ok
    np.testing.assert_array_equal(merged.array("data/goal_index")[: a.num_rows], a.array("data/goal_index"))
    b = mango_data.open(str(tmp_path / "p" / "part-1"))
    tail = merged.array("data/goal_index")[a.num_rows :]
    np.testing.assert_array_equal(tail, b.array("data/goal_index") + a.num_rows)
    other = tmp_path / "other"
    from mango_data.convert.joint import ConvertOptions, convert

    convert(helpers.uneven_episodes(tmp_path / "x.npz", [20, 20]), other, ConvertOptions("4x2"))
    with pytest.raises(MangoError, match="agents differ"):
        merge([str(tmp_path / "m"), str(other)], tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_filter_manipulation_episodes(tmp_path):
    src = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", [4, 9, 6])
    with __import__("h5py").File(src, "a") as f:
        f["traj_2/success"][...] = False  # the third demo never succeeds
    convert_entities([str(src)], tmp_path / "ds", EntityOptions(image_size=8, workers=1))
    m = filter_episodes(str(tmp_path / "ds"), tmp_path / "ok", success_only=True)
    assert m["episodes"] == 2 and m["rows"] == 5 + 10
    m = filter_episodes(str(tmp_path / "ds"), tmp_path / "long", min_length=7)
    assert m["episodes"] == 2 and m["rows"] == 10 + 7
    long = mango_data.open(str(tmp_path / "long"))
    assert long.array("data/agents/0/image").shape == (17, 8, 8, 3) and mango_data.validate(long.root).ok
    with pytest.raises(MangoError, match="give --success-only and/or --min-length L"):
        filter_episodes(str(tmp_path / "long"), tmp_path / "x")


def test_curation_errors_and_existing_outputs(uneven, tmp_path):
    for fractions, message in (([0.5], "two or more"), ([0.7, 0.7], "summing to 1"),
                               ([1.0, 0.0], r"--fractions entry: must be in \(0, 1\], got 0.0"),
                               ([float("nan"), 1.0], "--fractions entry: must be a finite number")):
        with pytest.raises(MangoError, match=message):
            split(str(uneven), fractions, tmp_path / "p")
    with pytest.raises(MangoError, match="exactly one of --episodes N and --fraction F"):
        subsample(str(uneven), tmp_path / "s")
    with pytest.raises(MangoError, match="cannot keep 99"):
        subsample(str(uneven), tmp_path / "s", episodes=99)
    with pytest.raises(MangoError, match="has no data/success"):
        filter_episodes(str(uneven), tmp_path / "f", success_only=True)
    with pytest.raises(MangoError, match="holds no episode"):
        filter_episodes(str(uneven), tmp_path / "f", min_length=1000)
    assert not (tmp_path / "f").exists() and not (tmp_path / "s").exists()
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    p = mango("subsample", uneven, "--episodes", "2", "--out", tmp_path / "taken", "--force")
    assert p.returncode == 1 and "not a Mango dataset" in p.stderr and "Traceback" not in p.stderr
    assert (tmp_path / "taken" / "notes.txt").read_text() == "mine"  # never deleted


def test_cli_split_lock_verify_and_tampering(uneven, tmp_path):
    p = mango("split", uneven, "--fractions", "0.9,0.1", "--names", "train,val", "--seed", "3", "--out",
              tmp_path / "parts")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("wrote") == 2 and (tmp_path / "parts" / "val" / "manifest.json").exists()
    train = tmp_path / "parts" / "train"
    p = mango("lock", train)
    assert p.returncode == 0 and p.stdout.startswith("[[dataset]]")
    lock = tmp_path / "mango.lock"
    lock.write_text(p.stdout + mango("lock", tmp_path / "parts" / "val").stdout)  # appended, still valid TOML
    assert mango("verify", train, "--lock", lock).returncode == 0
    p = mango("verify", tmp_path / "parts" / "val", "--lock", lock, "--name", "train")
    assert p.returncode == 1 and "differs from" in p.stderr
    # edit a chunk of the train part in place: the manifest still carries the pinned hash, the arrays do not
    import zarr

    g = zarr.open_group(str(train / "shards" / "shard-00000.zarr"), mode="r+")
    g["data/action"][0, 0] = 0.123
    p = mango("verify", train, "--lock", lock)
    assert p.returncode == 1 and "does not validate" in p.stderr and "Traceback" not in p.stderr


def test_fsspec_urls_for_curation_and_reading(uneven, tmp_path):
    url = f"file://{tmp_path}/remote"
    m = subsample(str(uneven), f"{url}/sub", episodes=4, seed=1)
    assert mango_data.validate(f"{url}/sub").ok and mango_data.open(f"{url}/sub").num_episodes == 4
    parts = split(f"{url}/sub", [0.5, 0.5], "memory://mango-test/parts", seed=0)
    assert [x["episodes"] for x in parts] == [2, 2]
    assert mango_data.validate("memory://mango-test/parts/part-1").ok
    assert mango_data.open("memory://mango-test/parts/part-0").content_sha256 == parts[0]["content_sha256"]
    assert m["params"]["derived_from"]["operation"] == "subsample"


def test_plots(uneven, tmp_path):
    from mango_data.curation.plots import plot

    ds = mango_data.open(str(uneven))
    assert plot(ds, tmp_path / "cov.png") == "coverage"
    assert plot(ds, tmp_path / "act.png", kind="actions") == "actions"
    from PIL import Image

    assert Image.open(tmp_path / "cov.png").size[0] > 300
    with pytest.raises(MangoError, match="has no camera images"):
        plot(ds, tmp_path / "f.png", kind="frames")
    with pytest.raises(MangoError, match="name it"):
        plot(ds, tmp_path / "cov.jpg")
    src = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", [5, 6])
    convert_entities([str(src)], tmp_path / "manip", EntityOptions(image_size=8, workers=1))
    p = mango("plot", tmp_path / "manip", "--out", tmp_path / "frames.png")
    assert p.returncode == 0 and "(frames)" in p.stdout and (tmp_path / "frames.png").exists()


def test_a_subset_is_checked_against_the_whole_arrays_but_keeps_only_its_rows(tmp_path, monkeypatch):
    """A subset's rows are verified (issue 32): each array is read once, every shard in order, hashed against the
    whole array's checksum that content_sha256 covers (the shards' own checksums are not covered), and only the
    rows of the episodes asked for are kept."""
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.curation.curate import select
    from mango_data.format.reader import Dataset

    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [30, 30, 30, 30, 30, 30])
    convert(src, tmp_path / "ds", ConvertOptions("2x4", shard_rows=60))
    ds = mango_data.open(str(tmp_path / "ds"))
    assert len(ds.shards) == 3
    expected = mango_data.open(str(tmp_path / "ds")).array("data/state")[60:120]
    read: list[tuple[str, str]] = []
    original = Dataset.group

    class Recording:
        def __init__(self, group, path):
            self.group, self.path = group, path

        def __getitem__(self, name):
            read.append((self.path, name))
            return self.group[name]

    monkeypatch.setattr(Dataset, "group", lambda self, shard: Recording(original(self, shard), shard.path))
    arrays, _ = select(ds, np.array([2, 3]), seed=0)  # both episodes live in the middle shard
    np.testing.assert_array_equal(arrays["data/state"], expected)
    assert sorted(read) == sorted({(s.path, n) for s in ds.shards for n in ds.array_names})  # each opened once
    assert ds.episodes_array("data/state", np.array([3, 2]), verify=False).tobytes() == np.concatenate(
        [expected[30:], expected[:30]]).tobytes()  # unverified: only the chunks of the episodes' rows


def test_hostile_datasets_are_refused_before_reading(uneven, tmp_path):
    import json as _json
    import shutil as _shutil

    # a shard that is a symlink to a dataset elsewhere
    ds = tmp_path / "linked"
    _shutil.copytree(uneven, ds)
    elsewhere = tmp_path / "elsewhere"
    _shutil.move(str(ds / "shards" / "shard-00000.zarr"), elsewhere)
    (ds / "shards" / "shard-00000.zarr").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(MangoError, match="leads outside the dataset"):
        mango_data.open(str(ds)).array("data/state")
    report = mango_data.validate(str(ds))
    assert not report.ok and "leads outside the dataset" in report.problems[0]
    # zarr metadata declaring an absurd size (manifest edited to agree) that a manifest may still declare (at most
    # 2**40 rows): refused before allocating
    big = tmp_path / "big"
    _shutil.copytree(uneven, big)
    group_meta = big / "shards" / "shard-00000.zarr" / "zarr.json"  # consolidated: the shapes readers see
    meta = _json.loads(group_meta.read_text())
    meta["consolidated_metadata"]["metadata"]["data/state"]["shape"][0] = 10**12
    group_meta.write_text(_json.dumps(meta))
    m = _json.loads((big / "manifest.json").read_text())
    m["shards"][0]["arrays"]["data/state"]["shape"][0] = 10**12
    (big / "manifest.json").write_text(_json.dumps(m))
    with pytest.raises(MangoError, match="more than this machine's memory"):
        mango_data.open(str(big)).array("data/state")
    # stored shape and manifest disagree
    m["shards"][0]["arrays"]["data/state"]["shape"][0] = 5
    (big / "manifest.json").write_text(_json.dumps(m))
    with pytest.raises(MangoError, match="differs from the manifest's"):
        mango_data.open(str(big)).array("data/state")
