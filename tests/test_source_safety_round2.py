"""Reading sources safely, round 2 (issue 32): legal-but-unusual input converts (a one-joint LeRobot robot, an
empty episodes file beside others), near-legal input is refused in one line naming the file and the problem instead
of a traceback (an empty episodes table, a PNG declaring 20000x20000 pixels, an agent controlling no joint, a record
dtype, numbers that overflow numpy, a deeply nested record), every source array's dtype is checked by
``mango_data.dtypes.check_dtype``, and every JSON and TOML Mango parses goes through ``mango_data.files``' bounded
readers. Everything runs through the CLI as a user runs it; each refusal must leave every file outside the output
byte for byte as it was."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import mango_data
from tests import helpers, robot_logs
from tests.test_source_safety import ONE_LINE_ERROR, mango, rewrite_export, small_arrays
from tests.test_user_factorization import ant_body

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (the test's inputs) by relative path, with its bytes."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def refuses(root: Path, args: list, says: str, *, out: Path | None = None, baseline_kb: int | None = None,
            margin_mb: int = 150) -> str:  # fmt: skip
    """``mango-data ARGS`` fails with exit 1 and one ``Error:`` line holding ``says`` (the file and the problem),
    no traceback, no output written, nothing under ``root`` (the inputs and their neighbours) changed, and
    (``baseline_kb`` given) a peak RSS within ``margin_mb`` of the baseline."""
    before = snapshot(root)
    cwd = root.parent / f"{root.name}.cwd"
    cwd.mkdir(exist_ok=True)
    run = mango(*args, cwd=cwd)
    assert not run.timed_out, "hung"
    assert run.returncode == 1, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr + run.stdout, run.stderr
    assert re.match(ONE_LINE_ERROR, run.stderr), run.stderr
    assert says in run.stderr, run.stderr
    if out is not None:
        assert not out.exists()
    if baseline_kb is not None:
        print(f"peak RSS {run.rss_kb / 1024:.1f} MB (baseline {baseline_kb / 1024:.1f} MB): {run.stderr.strip()}")
        assert run.rss_kb < baseline_kb + margin_mb * 1024, f"peak RSS {run.rss_kb} KB"
    assert snapshot(root) == before, "a file outside the output changed"
    return run.stderr


def learn(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mango_learn.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)  # fmt: skip


# ---- legal input that converts ----


def test_a_one_joint_lerobot_robot_converts_exactly(tmp_path):
    """LeRobot stores a shape-[1] feature as a plain float column: the state and action of a one-joint robot."""
    src = tmp_path / "in" / "one_joint"
    values = helpers.lerobot_dir(src, [6, 8, 5])
    assert pq.read_schema(src / "data/chunk-000/file-000.parquet").field("observation.state").type == pa.float32()
    out = tmp_path / "ds"
    run = mango("convert", src, "--out", out, cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    assert "19 rows, 3 episodes, 1 agent, " in run.stdout, run.stdout
    ds = mango_data.open(str(out))
    np.testing.assert_array_equal(ds.array("data/state"), values["state"])
    np.testing.assert_array_equal(ds.array("data/action"), values["action"])
    np.testing.assert_array_equal(ds.array("data/agents/0/obs"), values["state"])
    np.testing.assert_array_equal(ds.episode_ends, values["ends"])
    assert [a.name for a in ds.agents] == ["one_joint"] and ds.agents[0].obs_names == ("joint_0",)
    assert mango_data.validate(str(out)).ok


def test_an_empty_episodes_file_beside_others_converts(tmp_path):
    """An episodes file with its columns but no rows, beside one that holds the episodes, adds no episode."""
    src = tmp_path / "in" / "lr"
    values = helpers.lerobot_dir(src, [7], state_dim=3, action_dim=2, episodes_files=2)
    assert pq.read_metadata(src / "meta/episodes/chunk-000/file-001.parquet").num_rows == 0
    run = mango("convert", src, "--out", tmp_path / "ds", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    np.testing.assert_array_equal(mango_data.open(str(tmp_path / "ds")).array("data/state"), values["state"])


# ---- near-legal input: one line naming the file and the problem ----


def test_an_episodes_table_without_rows_is_refused(tmp_path):
    src = tmp_path / "in" / "lr"
    helpers.lerobot_dir(src, [6, 8, 5])
    episodes = src / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(episodes).slice(0, 0), episodes)
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            "meta/episodes/chunk-000/file-000.parquet: holds no episodes (its columns but no rows); info.json's "
            "total_episodes says 3", out=tmp_path / "ds")  # fmt: skip


@pytest.mark.parametrize("side", [20000, 10000])  # past Pillow's error, and inside its warning (which went to stderr)
def test_a_compressed_image_declaring_a_huge_frame_is_refused(tmp_path, side):
    root = tmp_path / "in"
    root.mkdir()
    log = robot_logs.ros2_log(root / "bomb.mcap", compressed_data=robot_logs.png_declaring(side, side))
    mapping = root / "map.toml"
    mapping.write_text(robot_logs.ROS2_MAPPING.format(by="topic"))
    err = refuses(root, ["convert", log.path, "--mapping", mapping, "--out", tmp_path / "ds"],
                  f"its compressed image declares {side}x{side} pixels, more than the 67,108,864 Mango decodes",
                  out=tmp_path / "ds")  # fmt: skip
    assert "bomb.mcap: the message on /overhead/image/compressed at log time" in err
    assert len(log.path.read_bytes()) < 64 << 10


def test_an_agent_that_controls_no_joint_is_refused(tmp_path, antmaze_npz):
    root = tmp_path / "in"
    root.mkdir()
    src = shutil.copy(antmaze_npz, root / antmaze_npz.name)
    body = root / "mine.toml"
    body.write_text(ant_body() + """
[factorizations.idle]
agents = [
    { name = "all", joints = ["hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"] },
    { name = "idle", joints = [] },
]
""")
    refuses(root, ["convert", src, "--factorization", f"{body}:idle", "--out", tmp_path / "ds"],
            "mine.toml: factorizations.idle.agents[1].joints: agent 'idle' controls no joint; every agent controls "
            "at least one", out=tmp_path / "ds")  # fmt: skip


def test_a_slower_clock_than_int64_nanoseconds_hold_is_refused(tmp_path):
    root = tmp_path / "in"
    log = helpers.robot_log_mcap(root / "log.mcap")
    mapping = root / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic").replace("rate = 10.0", "rate = 1e-12"))
    refuses(root, ["convert", log, "--mapping", mapping, "--out", tmp_path / "ds"],
            "map.toml: 'rate' (Hz of the common clock): 1e-12 Hz is a tick of more than 11.6 days; must be at least "
            "1e-06", out=tmp_path / "ds")  # fmt: skip


@pytest.fixture
def small_dataset(tmp_path):
    from mango_data.convert.joint import ConvertOptions, convert

    src = helpers.uneven_episodes(tmp_path / "src" / "antmaze-medium-navigate-v0.npz", [20, 30])
    convert(src, tmp_path / "in" / "ds", ConvertOptions("2x4"))
    return tmp_path / "in" / "ds"


@pytest.mark.parametrize("value", ["1000000000000000000000000000000", "1e30", "true"])
def test_a_manifest_row_offset_beyond_int64_is_refused(small_dataset, tmp_path, value):
    manifest = small_dataset / "manifest.json"
    text = manifest.read_text()
    assert text.count('"row_offset": 0') == 1
    manifest.write_text(text.replace('"row_offset": 0', f'"row_offset": {value}'))
    says = "ds/manifest.json: malformed manifest: shards[0].row_offset is not a count (an integer in [0, 2**40])"
    for command in (["inspect"], ["lock"], ["subsample", "--fraction", "0.5", "--out", tmp_path / "sub"]):
        refuses(tmp_path / "in", [*command, small_dataset], says)
    before = snapshot(tmp_path / "in")
    run = mango("validate", small_dataset, cwd=tmp_path)
    assert run.returncode == 1 and "Traceback" not in run.stderr + run.stdout, run
    assert says in run.stdout + run.stderr, run
    assert snapshot(tmp_path / "in") == before


def test_a_batch_too_large_to_allocate_is_refused_before_anything_is_written(small_dataset, tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "run"
    for args, says in ((["--batch-size", "100000000"], "Error: batch_size: must be in [1, 1e+06], got 100000000"),
                       (["--set", "batch_size=100000000"],
                        "Error: --set train.batch_size=100000000: must be in [1, 1e+06], got 100000000")):  # fmt: skip
        r = learn("fit", "gcmbc", small_dataset, "--out", out, "--steps", 2, *args, cwd=tmp_path)
        assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout, r.stderr
        assert r.stderr.strip().splitlines() == [says], r.stderr
        assert not out.exists()
    r = learn("fit", "gcmbc", small_dataset, "--out", out, "--batch-size", "1e8", cwd=tmp_path)  # click's usage error
    assert r.returncode == 2 and "Traceback" not in r.stderr and "'--batch-size': '1e8' is not an integer" in r.stderr
    assert not out.exists()


def _interrupted(root: Path) -> tuple[Path, Path]:
    """An OGBench-layout file and the staging directory a conversion of it interrupted after its first shard left
    (run in a child process, so the interruption cannot leak into this one)."""
    src = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [100] * 20)
    script = f"""
import sys
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.format.staging import Staging
done = Staging.done
def stop(self, index, entry):
    done(self, index, entry)
    raise KeyboardInterrupt
Staging.done = stop
try:
    convert({str(src)!r}, {str(root / "ds")!r}, ConvertOptions("2x4", shard_rows=500))
except KeyboardInterrupt:
    sys.exit(0)
sys.exit(3)
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=Path(__file__).parents[1], timeout=300)
    assert (root / ".ds.partial" / "done" / "shard-00000.json").exists()
    return src, root / ".ds.partial"


def test_a_deeply_nested_conversion_record_is_refused_by_resume(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    src, staging = _interrupted(root)
    (staging / "conversion.json").write_text('{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")  # RecursionError
    args = ["convert", src, "-f", "2x4", "--shard-rows", 500, "--out", root / "ds", "--resume"]
    refuses(root, args, ".ds.partial/conversion.json: nested more than 64 levels deep; the interrupted "
                        "conversion's record is unusable: run without --resume to start over")  # fmt: skip
    (staging / "conversion.json").write_text('{"a": ' + "[" * 70 + "]" * 70 + "}")  # parses, too deep
    refuses(root, args, ".ds.partial/conversion.json: nested more than 64 levels deep")


def test_a_deeply_nested_shard_record_makes_resume_write_the_shard_again(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    src, staging = _interrupted(root)
    (staging / "done" / "shard-00000.json").write_text("[" * 100_000 + "]" * 100_000)
    run = mango("convert", src, "-f", "2x4", "--shard-rows", 500, "--out", root / "ds", "--resume", cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    assert "resumed: 0 of 4 shard(s) reused" in run.stdout, run.stdout
    ref = mango("convert", src, "-f", "2x4", "--shard-rows", 500, "--out", tmp_path / "ref", cwd=tmp_path)
    assert ref.returncode == 0, ref.stderr
    assert (mango_data.open(str(root / "ds")).content_sha256 == mango_data.open(str(tmp_path / "ref")).content_sha256)


# ---- dtypes: one allow-list (mango_data.dtypes), every reader ----


def _npz(root: Path, **dtypes) -> Path:
    a = small_arrays()
    for key, dtype in dtypes.items():
        a[key] = a[key].astype(dtype)
    return helpers.write_npz(root / "antmaze-medium-navigate-v0.npz", **a)


def _h5(root: Path, key: str, make) -> Path:
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 5])
    with h5py.File(src, "r+") as f:
        for g in ("traj_0", "traj_1"):
            x = f[f"{g}/{key}"][...]
            del f[f"{g}/{key}"]
            f.create_dataset(f"{g}/{key}", data=make(x))
    return src


def _dp_zarr(root: Path, key: str, data) -> list[Path]:
    """RoboFactory's zarr files with agent 0's ``key`` rewritten by zarr itself (``data`` a function of the old
    values), or, ``data`` a dtype descriptor, its ``.zarray`` declaring that dtype over the same bytes."""
    import zarr
    from numcodecs import Blosc

    zarrs = helpers.robofactory_zarr(root, [4, 5])
    if callable(data):
        g = zarr.open_group(str(zarrs[0]), mode="a", zarr_format=2)
        old = g[key][...]
        del g[key]
        g.create_array(key, data=data(old), chunks=(100, *old.shape[1:]),
                       compressors=Blosc(cname="zstd", clevel=3, shuffle=1))  # fmt: skip
    else:
        meta = zarrs[0] / key / ".zarray"
        m = json.loads(meta.read_text())
        m["dtype"], m["fill_value"] = data, None
        meta.write_text(json.dumps(m))
    return zarrs


def _lerobot(root: Path, file: str, column: str, make) -> Path:
    src = root / "lr"
    helpers.lerobot_dir(src, [6, 8, 5], state_dim=2, action_dim=2)
    path = src / file
    t = pq.read_table(path)
    pq.write_table(t.set_column(t.schema.get_field_index(column), column, make(t.column(column))), path)
    return src


def _mcap_export(root: Path, edit) -> Path:
    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_data.curation.export import export_mcap

    h5 = helpers.maniskill_h5(root.parent / "src" / "LiftBarrier-rf.h5", [4, 5])
    convert_entities([str(h5)], root.parent / "src" / "ds", EntityOptions(image_size=8, workers=1))
    export_mcap(mango_data.open(str(root.parent / "src" / "ds")), root.parent / "src" / "ds.mcap")
    root.mkdir(exist_ok=True)
    return rewrite_export(root.parent / "src" / "ds.mcap", root / "ds.mcap", message=edit)


def _strings(topic: str):
    def edit(t, payload):
        if t == topic:
            payload["data"] = [str(x) for x in payload["data"]]
    return edit


DTYPES = {
    "npz complex observations": (lambda r: [_npz(r, observations=np.complex64), "-f", "2x4"],
                                 "antmaze-medium-navigate-v0.npz: 'observations' holds complex numbers (dtype "
                                 "complex64); Mango reads bool, integer or float values there"),
    "npz string terminals": (lambda r: [_npz(r, terminals="U5"), "-f", "2x4"],
                             "antmaze-medium-navigate-v0.npz: 'terminals' holds strings (dtype <U5)"),
    "npz datetime actions": (lambda r: [_npz(r, actions="M8[s]"), "-f", "2x4"],
                             "antmaze-medium-navigate-v0.npz: 'actions' holds datetimes (dtype datetime64[s])"),
    "h5 complex actions": (lambda r: [_h5(r, "actions/panda-1", lambda x: x.astype(np.complex128))],
                           "LiftBarrier-rf.h5 traj_0: 'actions/panda-1' holds complex numbers (dtype complex128)"),
    "h5 record qpos": (lambda r: [_h5(r, "obs/agent/panda-0/qpos", lambda x: x.astype([("q", "<f4")]))],
                       "LiftBarrier-rf.h5 traj_0: 'obs/agent/panda-0/qpos' holds records (dtype [('q', '<f4')])"),
    "h5 string success": (lambda r: [_h5(r, "success", lambda x: np.array(["yes"] * len(x), dtype=object).astype(
        h5py.string_dtype()))], "LiftBarrier-rf.h5 traj_0: 'success' holds Python objects (dtype object)"),
    "h5 uint16 frames": (lambda r: [_h5(r, "obs/sensor_data/head_camera_global/rgb", lambda x: x.astype(np.uint16))],
                         "'obs/sensor_data/head_camera_global/rgb' holds 16-bit integers (dtype uint16); Mango reads "
                         "uint8 pixels there"),
    "dp zarr record state": (lambda r: _dp_zarr(r, "data/state", [["x", "<f4"]]),
                             "LiftBarrier-rf_Agent0_2.zarr: 'data/state' holds records (dtype [('x', '<f4')]); "
                             "Mango reads bool, integer or float values there"),
    "dp zarr complex action": (lambda r: _dp_zarr(r, "data/action", lambda x: x.astype(np.complex64)),
                               "LiftBarrier-rf_Agent0_2.zarr: 'data/action' holds complex numbers (dtype complex64)"),
    "dp zarr float episode ends": (lambda r: _dp_zarr(r, "meta/episode_ends", lambda x: x.astype(np.float64)),
                                   "LiftBarrier-rf_Agent0_2.zarr: 'meta/episode_ends' holds floats (dtype "
                                   "float64); Mango reads integers there"),
    "lerobot string action": (lambda r: [_lerobot(r, "data/chunk-000/file-000.parquet", "action",
                                                  lambda c: pa.FixedSizeListArray.from_arrays(pa.array(
                                                      [str(x) for x in c.combine_chunks().flatten().to_pylist()]), 2))],
                              "data/chunk-000/file-000.parquet: 'action' holds string values (arrow type); Mango "
                              "reads bool, integer or float values there"),
    "lerobot float lengths": (lambda r: [_lerobot(r, "meta/episodes/chunk-000/file-000.parquet", "length",
                                                  lambda c: pa.array([x + 0.5 for x in c.to_pylist()]))],
                              "meta/episodes/chunk-000/file-000.parquet: 'length' holds floats (arrow type double); "
                              "Mango reads integers there"),
    "lerobot timestamp state": (lambda r: [_lerobot(r, "data/chunk-000/file-000.parquet", "observation.state",
                                                    lambda c: pa.FixedSizeListArray.from_arrays(pa.array(
                                                        np.zeros(2 * len(c), "M8[ms]")), 2))],
                                "'observation.state' holds datetimes (arrow type timestamp[ms])"),
    "mcap export string state": (lambda r: [_mcap_export(r, _strings("/state"))],
                                 "ds.mcap: '/state' holds strings (dtype <U"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(DTYPES))
def test_a_source_array_of_a_dtype_its_role_does_not_allow_is_refused(tmp_path, case):
    make, says = DTYPES[case]
    root = tmp_path / "in"
    root.mkdir()
    args = make(root)
    refuses(root, ["convert", *args, "--out", tmp_path / "ds"], says, out=tmp_path / "ds")


# ---- JSON and TOML: one bounded reader ----


def test_json_and_toml_are_parsed_only_by_the_bounded_readers():
    """Every JSON and TOML text mango_data and mango_learn parse goes through ``mango_data.files`` (size and depth
    limits, one-line errors), records Mango wrote itself included."""
    root = Path(__file__).parents[1]
    direct = re.compile(r"\bjson\.loads?\(|\btomllib\.loads?\(|\btoml\.loads?\(")
    found = [f"{p.relative_to(root)}:{n}" for package in ("mango_data", "mango_learn")
             for p in sorted((root / package).rglob("*.py")) if p != root / "mango_data" / "files.py"
             for n, line in enumerate(p.read_text().splitlines(), 1) if direct.search(line)]  # fmt: skip
    assert not found, f"parsed outside mango_data.files: {found}"


def test_a_deeply_nested_metrics_record_is_one_line_on_resume(small_dataset, tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "run"
    r = learn("fit", "gcmbc", small_dataset, "--out", out, "--steps", 2, "--batch-size", 8, "--hidden", "8",
              "--log-every", 1, "--checkpoint-every", 1, "--quiet", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    metrics = out / "metrics.jsonl"
    metrics.write_text("[" * 100_000 + "]" * 100_000 + "\n" + metrics.read_text())
    r = learn("fit", "gcmbc", "--resume", "--out", out, "--steps", 3, "--quiet", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.stderr.strip().splitlines() == [f"Error: {metrics}:1: not a metrics record"], r.stderr
