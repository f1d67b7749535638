"""validate --deep: a dataset edited by hand (one value of one array changed with zarr, the manifest kept) is caught
with one line naming the array, its shard and its first bad row; clean datasets pass."""

import hashlib
import json
import re
import shutil

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

import mango_data
from mango_data.cli import cli
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.format import spec as fmt
from mango_data.relabel import GoalStages, RewardSpec
from tests import helpers

SHARD = "shards/shard-00001.zarr"


@pytest.fixture(scope="module")
def joint(tmp_path_factory):
    """Joint control, 2x4, 2,000 rows in 3 shards (shard 1 starts at row 700)."""
    root = tmp_path_factory.mktemp("deep-joint")
    src = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [100] * 20)
    convert(src, root / "ds", ConvertOptions("2x4", shard_rows=700))
    return root / "ds"


@pytest.fixture(scope="module")
def entity(tmp_path_factory):
    """Multi-entity: two robots with cameras, a global camera, goal stages, per-agent distance rewards; 126 rows in
    3 shards (shard 1 starts at row 42)."""
    root = tmp_path_factory.mktemp("deep-entity")
    h5 = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [20] * 6)
    options = EntityOptions(image_size=8, shard_rows=50, goal_stages=GoalStages.parse("success"),
                            reward=RewardSpec("distance", threshold=2.0))  # fmt: skip
    convert_entities([h5], root / "ds", options)
    return root / "ds"


def _edited(original, tmp_path, name, index, value):
    ds = tmp_path / "ds"
    shutil.copytree(original, ds)
    zarr.open_group(str(ds / SHARD), mode="r+")[name][index] = value
    return ds


def _one_problem(ds) -> str:
    report = mango_data.validate(str(ds), deep=True)
    assert len(report.problems) == 1, report.problems
    assert "\n" not in report.problems[0]
    return report.problems[0]


def test_clean_datasets_pass(joint, entity, tmp_path):
    from mango_data.curation.curate import subsample

    for ds in (joint, entity):
        report = mango_data.validate(str(ds), deep=True)
        assert report.ok, report.problems
        assert report.arrays_checked == 3 * len(mango_data.open(str(ds)).array_names)
    subsample(str(joint), tmp_path / "sub", episodes=7)  # curated: goals remapped, not the recorded draw
    assert mango_data.validate(str(tmp_path / "sub"), deep=True).ok


@pytest.mark.parametrize(
    ("name", "index", "value", "row", "reason"),
    [
        ("data/state", (150, 3), 9.0, 850, "differs from data/"),
        ("data/action", (150, 2), 0.5, 850, "differs from data/agents/0/action there"),
        ("data/goal", (150, 3), 9.0, 850, r"is not data/state\[goal_index\] \(row \d+\)"),
        ("data/goal_index", (150,), 7, 850, r"is 7, whose state is not data/goal row 850"),
        ("data/reward", (150,), 5.0, 850, r"is 5\.0, the index reward of its goal \(row \d+\) is -?[01]\.0"),
        ("data/valid", (150,), False, 850, "is false, but row 850 is not the last of its episode"),
        ("data/valid", (199,), True, 899, "is true, but row 899 is the last of its episode"),
        ("meta/episode_ends", (1,), 250, 8, r"is 950 \(dataset row\), but data/valid ends it at row 900"),
        ("meta/episode_ends", (1,), 50, 8, "is 50, not after the previous end 100"),
        ("data/agents/0/obs", (150, 1), 3.0, 850, r"is not data/state\[850, agent front's columns\]"),
        ("data/agents/1/action", (150, 1), 3.0, 850, r"is not data/action\[850, agent back's columns\]"),
        ("data/agents/1/goal", (150, 1), 3.0, 850, r"is not data/goal\[850, agent back's columns\]"),
    ],
)
def test_an_edited_value_is_named_with_its_first_bad_row(joint, tmp_path, name, index, value, row, reason):
    ds = _edited(joint, tmp_path, name, index, value)
    local = index[0]
    assert re.match(rf"^{ds}/{SHARD}/{name}: edited: first bad row {row} \(row {local} of the shard\): {reason}.*; "
                    "its checksum does not match the manifest$", _one_problem(ds))  # fmt: skip
    assert not mango_data.validate(str(ds)).ok  # the plain validate knows something is wrong, not where


def test_goal_indices_are_the_recorded_draw(joint, tmp_path):
    """A manifest claiming another seed (its content hash made to match) passes every other check: the goals are
    not that seed's draw."""
    ds = tmp_path / "ds"
    shutil.copytree(joint, ds)
    path = ds / "manifest.json"
    m = json.loads(path.read_text())
    m["params"]["seed"] = 5
    m["content_sha256"] = fmt.manifest_content_sha256(m)
    path.write_text(json.dumps(m))
    assert mango_data.validate(str(ds)).ok
    assert re.match(rf"^{ds}/shards/shard-00000.zarr/data/goal_index: first bad row \d+: is \d+, the recorded draw "
                    r"\(seed 5\) gives \d+$", _one_problem(ds))  # fmt: skip


@pytest.mark.parametrize(
    ("name", "index", "value", "row", "reason"),
    [
        ("data/state", (10, 3), 9.0, 52, "differs from data/agents/0/obs there"),
        ("data/reward", (10, 1), 5.0, 52, r"is \[-1\.0, 5\.0\], the distance reward of its goal \(row \d+\) is "),
        ("data/success", (5,), True, 47, "makes row 47 the first success of episode 2; its goal stages say 60"),
        ("data/success", (18,), False, 60, "makes row 61 the first success of episode 2; its goal stages say 60"),
        ("data/stage_goal_index", (3, 2), 44, 45, r"is \[46, 49, 44, 56, 60\], the goal stages of its episode are "),
        ("data/agents/1/goal", (4, 0), 1.0, 46, r"is not data/goal\[46, agent panda-1's columns\]"),
    ],
)
def test_multi_entity_edits(entity, tmp_path, name, index, value, row, reason):
    ds = _edited(entity, tmp_path, name, index, value)
    assert re.match(rf"^{ds}/{SHARD}/{name}: edited: first bad row {row} \(row {index[0]} of the shard\): {reason}",
                    _one_problem(ds))  # fmt: skip


def test_an_edited_image_is_named_without_a_row(entity, tmp_path):
    ds = _edited(entity, tmp_path, "data/agents/1/image", (10, 1, 1, 0), 7)
    assert _one_problem(ds) == (f"{ds}/{SHARD}/data/agents/1/image: edited: its checksum does not match the manifest; "
                                "no other array repeats these values, so the bad row is not known")


def test_an_edit_with_the_manifest_made_to_match_is_still_located(joint, tmp_path):
    """Checksums rewritten to fit the edited goal: only the cross-check can tell, and it names the row."""
    ds = _edited(joint, tmp_path, "data/goal", (20, 0), 4.0)
    path = ds / "manifest.json"
    m = json.loads(path.read_text())
    shard = zarr.open_group(str(ds / SHARD), mode="r")
    m["shards"][1]["arrays"]["data/goal"]["sha256"] = hashlib.sha256(shard["data/goal"][:].data).hexdigest()
    full = mango_data.open(str(ds)).array("data/goal", verify=False)
    m["arrays"]["data/goal"]["sha256"] = hashlib.sha256(np.ascontiguousarray(full).data).hexdigest()
    m["content_sha256"] = fmt.manifest_content_sha256(m)
    path.write_text(json.dumps(m))
    assert _one_problem(ds).startswith(f"{ds}/{SHARD}/data/goal: first bad row 720 (row 20 of the shard): is not "
                                       "data/state[goal_index]")  # fmt: skip


def test_a_chunk_that_does_not_decode_is_located(joint, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(joint, ds)
    chunk = next(p for p in sorted((ds / SHARD / "data" / "action" / "c").rglob("*")) if p.is_file())
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    problem = _one_problem(ds)
    assert problem.startswith(f"{ds}/{SHARD}/data/action: rows 0..699 of the shard cannot be decoded"), problem


def test_cli_validate_deep(joint, tmp_path):
    r = CliRunner().invoke(cli, ["validate", "--deep", str(joint)])
    assert r.exit_code == 0 and r.output.startswith(f"ok: {joint} (39 arrays checked)")
    ds = _edited(joint, tmp_path, "data/reward", (3,), 0.5)
    r = CliRunner().invoke(cli, ["validate", "--deep", str(ds)])
    assert r.exit_code == 1
    assert r.output.splitlines() == [f"invalid: {_one_problem(ds)}"]
    assert "first bad row 703" in r.output
