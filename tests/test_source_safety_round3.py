"""Reading sources safely, round 3 (issue 32, items 1, 4 and 5): every declared size is checked against the bytes
present before anything is allocated (``mango_data.sizes``), names that arrive inside foreign data go through the
one name checker (``files.component``), ``--start-time`` keeps nanoseconds, unusual but legal data converts, and
the libraries' own exceptions become one line at each reader's edge. Everything runs through the CLI as a user runs
it: one ``Error:`` line naming the input, no traceback, the child's peak RSS (``wait4``) bounded, and every file
outside the output byte for byte as it was."""

from __future__ import annotations

import functools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mango_data
from tests import helpers
from tests import test_source_safety_round2 as round2
from tests.test_source_safety import mango

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

NS = 1_000_000_000
BOMB_ROWS = 20_000_000  # rows a size-lying file declares: 20M rows of the read columns are 0.7-0.9 GB
RSS_MARGIN_MB = 150  # peak RSS a refusal may take over `mango-data --version` (pyarrow's and zarr's imports)


@pytest.fixture(scope="module")
def baseline_kb(tmp_path_factory) -> int:
    """Peak RSS of ``mango-data --version``: the cost of starting Python and importing Mango."""
    return mango("--version", cwd=tmp_path_factory.mktemp("baseline")).rss_kb


refuses = functools.partial(round2.refuses, margin_mb=RSS_MARGIN_MB)


# ---- declared sizes: checked against the bytes present before anything is allocated ----


def _set(table, column: str, values):
    return table.set_column(table.schema.get_field_index(column), column, values)


def lerobot_rows_bomb(root: Path, rows: int = BOMB_ROWS) -> Path:
    """A LeRobot v3 directory (``helpers.lerobot_dir``'s layout) whose data file, episodes and info.json all agree on
    one episode of ``rows`` frames, written by pyarrow as constant columns: a parquet file of a few hundred KB whose
    footer declares ``rows`` rows (the issue's case: 134M rows in 52 KB). The columns are zeros (calloc'd pages, so
    writing it costs this process little), and ``index`` is no ``arange``: Mango read it all to find that out."""
    helpers.lerobot_dir(root, [6, 8, 5])
    f32, i64 = pa.array(np.zeros(rows, np.float32)), pa.array(np.zeros(rows, np.int64))
    table = pa.table({"observation.state": f32, "action": f32, "timestamp": f32, "frame_index": i64,
                      "episode_index": i64, "index": i64, "task_index": i64})  # fmt: skip
    pq.write_table(table, root / "data/chunk-000/file-000.parquet", row_group_size=rows, compression="zstd")
    episodes = root / "meta/episodes/chunk-000/file-000.parquet"
    e = pq.read_table(episodes).slice(0, 1)
    e = _set(_set(e, "length", pa.array([rows], pa.int64())), "dataset_to_index", pa.array([rows], pa.int64()))
    pq.write_table(e, episodes)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_frames"], info["total_episodes"] = rows, 1
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


def built_in_a_child(builder: str, root: Path) -> Path:
    """``builder(root)`` (a function of this module) run in a child process, so that this process, whose resident
    set a spawned ``mango-data`` starts from, does not grow by what writing the input took; returns ``root``."""
    script = f"import pathlib, sys\nimport tests.test_source_safety_round3 as t\nt.{builder}(pathlib.Path(sys.argv[1]))"
    run = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).parents[1])  # fmt: skip
    assert run.returncode == 0, run.stderr
    return root


def test_a_lerobot_data_file_declaring_more_rows_than_its_bytes_hold_is_refused(tmp_path, baseline_kb):
    src = built_in_a_child("lerobot_rows_bomb", tmp_path / "in" / "lr")
    data = src / "data/chunk-000/file-000.parquet"
    assert pq.read_metadata(data).num_rows == BOMB_ROWS and data.stat().st_size < 1 << 20
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            f"lr/data/chunk-000/file-000.parquet: 20,000,000 rows of 'index', 'episode_index', 'frame_index', "
            f"'observation.state', 'action' declares 960,000,000 bytes, more than its {data.stat().st_size:,} bytes "
            "can hold (1032:1, deflate's ceiling); refusing to allocate them", out=tmp_path / "ds",
            baseline_kb=baseline_kb)  # fmt: skip


def lerobot_episodes_bomb(src: Path) -> Path:
    """A LeRobot v3 directory whose episodes file holds ``BOMB_ROWS`` rows of zeros in a few hundred KB."""
    helpers.lerobot_dir(src, [6, 8, 5])
    zeros = pa.array(np.zeros(BOMB_ROWS, np.int64))
    pq.write_table(pa.table({c: zeros for c in ("episode_index", "length", "dataset_from_index", "dataset_to_index",
                                                "data/chunk_index", "data/file_index")}),
                   src / "meta/episodes/chunk-000/file-000.parquet", row_group_size=BOMB_ROWS,
                   compression="zstd")  # fmt: skip
    return src


def test_a_lerobot_episodes_file_declaring_more_rows_than_its_bytes_hold_is_refused(tmp_path, baseline_kb):
    src = built_in_a_child("lerobot_episodes_bomb", tmp_path / "in" / "lr")
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            "lr/meta/episodes/chunk-000/file-000.parquet: 20,000,000 rows of 'episode_index', 'length', "
            "'dataset_from_index', 'dataset_to_index', 'data/chunk_index', 'data/file_index' declares 960,000,000 "
            "bytes", out=tmp_path / "ds", baseline_kb=baseline_kb)  # fmt: skip


def dp_zarr_rows_bomb(root: Path, rows: int = 10_000_000) -> list[Path]:
    """RoboFactory's two DP zarr stores (``helpers.robofactory_zarr``, 2x2 frames) with every array rewritten by
    zarr at ``rows`` rows of ones in chunks of a million rows, and episode ends [rows/2, rows]: every shape agrees,
    every chunk exists and each chunk's Blosc header honestly declares its bytes, but Blosc's zstd stores 32 MB of
    ones in ~8 KB, so 0.9 GB are declared over ~0.3 MB."""
    import zarr
    from numcodecs import Blosc

    zarrs = helpers.robofactory_zarr(root, [4, 5], height=2, width=2)
    blosc = Blosc(cname="zstd", clevel=3, shuffle=1)
    step = 1_000_000
    for z in zarrs:
        g = zarr.open_group(str(z), mode="a", zarr_format=2)
        for key in ("data/head_camera", "data/state", "data/action", "data/tcp_action"):
            shape, dtype = g[key].shape[1:], g[key].dtype
            del g[key]
            big = g.create_array(key, shape=(rows, *shape), dtype=dtype, chunks=(step, *shape), compressors=blosc)
            ones = np.ones((step, *shape), dtype)  # not the fill value, so zarr writes every chunk
            for i in range(0, rows, step):
                big[i : i + step] = ones
        del g["meta/episode_ends"]
        g.create_array("meta/episode_ends", data=np.array([rows // 2, rows], np.int64), compressors=blosc)
    return zarrs


def test_a_dp_zarr_whose_chunks_are_honest_but_whose_whole_is_a_bomb_is_refused(tmp_path, baseline_kb):
    root = tmp_path / "in"
    zarrs = sorted(built_in_a_child("dp_zarr_rows_bomb", root).glob("*.zarr"))
    refuses(root, ["convert", *zarrs, "--out", tmp_path / "ds"],
            "LiftBarrier-rf_Agent0_2.zarr: 'data/state' of shape (10000000, 8) declares 320,000,000 bytes, more "
            "than its ", out=tmp_path / "ds", baseline_kb=baseline_kb)  # fmt: skip


# ---- --start-time keeps nanoseconds ----


def test_an_iso_start_time_keeps_its_nanoseconds(tmp_path):
    from mcap.reader import make_reader

    from mango_data.convert.entities import EntityOptions, convert_entities

    src = helpers.maniskill_h5(tmp_path / "src" / "LiftBarrier-rf.h5", [4, 3])
    convert_entities([str(src)], tmp_path / "ds", EntityOptions(image_size=8, workers=1))
    t0 = 1767323045 * NS + 123_456_789
    logs = {}
    for form in ("2026-01-02T03:04:05.123456789Z", "2026-01-02T04:04:05,123456789+01:00", "1767323045.123456789"):
        out = tmp_path / f"{len(logs)}.mcap"
        run = mango("export", tmp_path / "ds", "--format", "mcap", "--out", out, "--start-time", form, "--rate", 4,
                    cwd=tmp_path)  # fmt: skip
        assert run.returncode == 0, run.stderr
        with open(out, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}["mango"]
            logs[form] = [m.log_time for _, _, m in reader.iter_messages(topics=["/state"])]
        assert meta["start_time_ns"] == str(t0) and meta["start_time"] == "2026-01-02T03:04:05.123456789Z", meta
    rows = int(mango_data.open(str(tmp_path / "ds")).episode_ends[-1])
    assert all(times == [t0 + r * NS // 4 for r in range(rows)] for times in logs.values()), logs
    # more places than the nanosecond: refused, not rounded
    run = mango("export", tmp_path / "ds", "--format", "mcap", "--out", tmp_path / "x.mcap",
                "--start-time", "2026-01-02T03:04:05.1234567891Z", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert "gives the time to 10 decimal places; MCAP log times keep nanoseconds (9 places)" in run.stderr
    assert not (tmp_path / "x.mcap").exists()
    # an exact microsecond is written as before
    from mango_data.curation.start_time import iso, parse_start_time

    assert iso(parse_start_time("2026-01-02T03:04:05.25Z")) == "2026-01-02T03:04:05.250000Z"


# ---- names that arrive inside foreign data: one checker (files.component for paths and agents, files.label) ----


def _lerobot_info(root: Path, edit) -> Path:
    src = root / "lr"
    helpers.lerobot_dir(src, [6, 8, 5], state_dim=2, action_dim=2)
    info = json.loads((src / "meta/info.json").read_text())
    edit(info)
    (src / "meta/info.json").write_text(json.dumps(info, indent=4))
    return src


def _robot_type(value):
    return lambda info: info.update(robot_type=value)


def _state_names(value):
    return lambda info: info["features"]["observation.state"].update(names=value)


def _mapping(root: Path, old: str, new: str) -> list:
    log = helpers.robot_log_mcap(root / "log.mcap")
    mapping = root / "map.toml"
    text = helpers.ROBOT_MAPPING.format(by="topic")
    assert old in text
    mapping.write_text(text.replace(old, new, 1))
    return [log, "--mapping", mapping]


def _env_id(root: Path, value: str) -> list:
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 5])
    meta = json.loads(src.with_suffix(".json").read_text())
    meta["env_info"]["env_id"] = value
    src.with_suffix(".json").write_text(json.dumps(meta))
    return [src]


NAMES = {
    "lerobot robot_type leaving the directory": (
        lambda r: [_lerobot_info(r, _robot_type("../../etc"))],
        "lr/meta/info.json: robot_type '../../etc' must be a single name: no '/', '\\', '..', control characters"),
    "lerobot robot_type with a terminal escape": (
        lambda r: [_lerobot_info(r, _robot_type("arm\x1b]0;owned\x07"))],
        "lr/meta/info.json: robot_type 'arm\\x1b]0;owned\\x07' must be a single name"),
    "lerobot robot_type longer than a file name": (
        lambda r: [_lerobot_info(r, _robot_type("a" * 300))],
        "lr/meta/info.json: robot_type 'aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa'... is 300 bytes long; a file name holds at "
        "most 255"),
    "lerobot state name with a newline": (
        lambda r: [_lerobot_info(r, _state_names(["shoulder", "elbow\nError: forged"]))],
        "lr/meta/info.json: state name 'elbow\\nError: forged' has control characters or surrounding spaces"),
    "lerobot state name with a C1 control": (
        lambda r: [_lerobot_info(r, _state_names(["shoulder", "elbow\x9b2J"]))],
        "lr/meta/info.json: state name 'elbow\\x9b2J' has control characters"),
    "mcap mapping topic with a newline": (
        lambda r: _mapping(r, 'topic = "/left/command"', 'topic = "/left/command\\nError: forged"'),
        "map.toml: agents[0].action[0].topic: topic '/left/command\\nError: forged' has control characters"),
    "mcap mapping field with a DEL": (
        lambda r: _mapping(r, 'field = "data"', 'field = "da\\u007fta"'),
        "map.toml: agents[0].action[0].field: field 'da\\x7fta' has control characters"),
    "mcap mapping episode topic with surrounding spaces": (
        lambda r: _mapping(r, 'topic = "/episode_start"', 'topic = " /episode_start"'),
        "map.toml: episodes.topic: topic ' /episode_start' has control characters or surrounding spaces"),
    "mcap mapping env leaving the directory": (
        lambda r: _mapping(r, "rate = 10.0", 'rate = 10.0\nenv = "../sim"'),
        "map.toml: env '../sim' must be a single name"),
    "maniskill env_id leaving the directory": (
        lambda r: _env_id(r, "../../LiftBarrier-rf"),
        "LiftBarrier-rf.json: env_info.env_id '../../LiftBarrier-rf' must be a single name"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(NAMES))
def test_a_name_inside_foreign_data_is_checked_by_the_one_checker(tmp_path, case):
    make, says = NAMES[case]
    root = tmp_path / "in"
    root.mkdir()
    refuses(root, ["convert", *make(root), "--out", tmp_path / "ds"], says, out=tmp_path / "ds")


def test_the_name_checkers_hold_one_rule():
    from mango_data import files
    from mango_data.errors import MangoError

    for ok in ("so100", "Franka Emika Panda", "bras_gauche", "ロボット"):
        assert files.component(ok, "robot_type") == ok and files.label(ok, "name") == ok
    assert files.label("/left/joint_states", "topic") == "/left/joint_states"  # a label may hold '/'
    for bad in ("", " arm", "arm\n", "a\x00b", "a\x7fb", "a\x85b", "\ud800", 5, None):
        with pytest.raises(MangoError):
            files.label(bad, "name")
        with pytest.raises(MangoError):
            files.component(bad, "name")
    for bad in ("a/b", "..", ".", "a\\b", "é" * 128):  # 256 bytes in UTF-8
        with pytest.raises(MangoError):
            files.component(bad, "name")
    with pytest.raises(MangoError, match=r"is 257 characters long, more than 256$"):
        files.label("x" * 257, "name")


# ---- real data that is unusual converts ----


def _one_joint_h5(path: Path, single_agent: bool) -> Path:
    """A ManiSkill / RoboFactory trajectory file of one-joint robots: ``qpos``/``qvel`` (T+1, 1), ``actions`` (T, 1),
    rewritten by h5py from ``helpers.maniskill_h5``'s layout."""
    import h5py

    cameras = ("base_camera",) if single_agent else ("head_camera_agent0", "head_camera_agent1")
    src = helpers.maniskill_h5(path, [4, 5], single_agent=single_agent, cameras=cameras,
                               env_id="PickCube-v1" if single_agent else "LiftBarrier-rf")  # fmt: skip
    uids = [""] if single_agent else ["/panda-0", "/panda-1"]
    keys = [key for u in uids for key in (f"actions{u}", f"obs/agent{u}/qpos", f"obs/agent{u}/qvel")]
    with h5py.File(src, "r+") as f:
        for g in ("traj_0", "traj_1"):
            for key in keys:
                x = f[f"{g}/{key}"][:, :1]
                del f[f"{g}/{key}"]
                f.create_dataset(f"{g}/{key}", data=x)
    return src


@pytest.mark.parametrize("single_agent", [False, True], ids=["two one-joint agents", "one one-joint robot"])
def test_one_joint_maniskill_robots_convert_exactly(tmp_path, single_agent):
    import h5py

    src = _one_joint_h5(tmp_path / "in" / ("PickCube-v1.h5" if single_agent else "LiftBarrier-rf.h5"), single_agent)
    run = mango("convert", src, "--out", tmp_path / "ds", cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    uids = ["agent"] if single_agent else ["panda-0", "panda-1"]
    assert [a.name for a in ds.agents] == uids
    with h5py.File(src) as f:
        for k, uid in enumerate(uids):
            u = "" if single_agent else f"/{uid}"
            trajs = [f["traj_0"], f["traj_1"]]
            obs = np.concatenate([np.hstack([t[f"obs/agent{u}/{q}"][...] for q in ("qpos", "qvel")]) for t in trajs])
            act = np.concatenate([np.vstack([t[f"actions{u}"][...], np.zeros((1, 1))]) for t in trajs])  # none last
            np.testing.assert_array_equal(ds.array(f"data/agents/{k}/obs"), obs)
            np.testing.assert_array_equal(ds.array(f"data/agents/{k}/action"), act.astype(np.float32))
            assert ds.agents[k].obs_names == (f"{uid}/qpos_0", f"{uid}/qvel_0")
    assert ds.episode_ends.tolist() == [5, 11]
    assert mango_data.validate(str(tmp_path / "ds")).ok


def _rewrite_mcap(src: Path, dst: Path, edit=None, **writer) -> Path:
    """``src`` written again by the mcap library's ``Writer`` (``writer``: its options, e.g. no index, no summary,
    no chunks), each JSON message passed through ``edit``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as o:
        w = Writer(o, **writer)
        w.start()
        sid = w.register_schema("json", "jsonschema", json.dumps({"type": "object"}).encode())
        channels: dict[str, int] = {}
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic not in channels:
                channels[channel.topic] = w.register_channel(channel.topic, "json", sid)
            data = message.data if edit is None else json.dumps(edit(json.loads(message.data))).encode()
            w.add_message(channels[channel.topic], log_time=message.log_time, data=data,
                          publish_time=message.publish_time)  # fmt: skip
        w.finish()
    return dst


def test_mcap_one_value_fields_and_logs_without_index_or_summary_convert(tmp_path):
    """A field holding one number (std_msgs/Float64's ``data``) is a one-value stream; a log written without
    chunks, index, statistics or summary (all optional in MCAP) converts to the same dataset as the indexed one."""
    from mcap.writer import CompressionType, IndexType

    root = tmp_path / "in"
    log = helpers.robot_log_mcap(root / "log.mcap")
    mapping = root / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic"))

    def first(payload: dict) -> dict:
        return {k: v[0] if isinstance(v, list) else v for k, v in payload.items()}

    scalar = _rewrite_mcap(log, root / "scalar.mcap", first)
    bare = _rewrite_mcap(log, root / "bare.mcap", use_chunking=False, use_statistics=False,
                         use_summary_offsets=False, index_types=IndexType.NONE, repeat_channels=False,
                         repeat_schemas=False, compression=CompressionType.NONE)  # fmt: skip
    outs = {}
    for name, path in (("log", log), ("scalar", scalar), ("bare", bare)):
        run = mango("convert", path, "--mapping", mapping, "--out", tmp_path / name, cwd=tmp_path)
        assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
        outs[name] = mango_data.open(str(tmp_path / name))
    assert outs["bare"].array_names == outs["log"].array_names
    for name in outs["log"].array_names:
        np.testing.assert_array_equal(outs["bare"].array(name), outs["log"].array(name))
    full, one = outs["log"], outs["scalar"]
    assert [a.obs_names for a in one.agents] == [("left/obs_0", "left/obs_1"), ("right/obs_0",)]
    # each one-value stream is the first column of the full stream's values, row for row
    np.testing.assert_array_equal(one.array("data/agents/0/obs"), full.array("data/agents/0/obs")[:, [0, 3]])
    np.testing.assert_array_equal(one.array("data/agents/1/action"), full.array("data/agents/1/action")[:, :1])


def test_unusual_lerobot_datasets_convert(tmp_path):
    """A robot_type of null (common in LeRobot's hub datasets), state names of null, one-frame episodes, an empty
    tasks table and no stats.json (Mango reads neither) are all valid LeRobot v3."""
    src = tmp_path / "in" / "lr"
    values = helpers.lerobot_dir(src, [1, 4, 1], state_dim=2, action_dim=2)
    info = json.loads((src / "meta/info.json").read_text())
    info["robot_type"] = None
    info["features"]["observation.state"]["names"] = None
    (src / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pq.read_table(src / "meta/tasks.parquet").slice(0, 0), src / "meta/tasks.parquet")
    (src / "meta/stats.json").unlink()
    run = mango("convert", src, "--out", tmp_path / "ds", cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    assert [a.name for a in ds.agents] == ["robot"] and ds.agents[0].obs_names == ("state[0]", "state[1]")
    np.testing.assert_array_equal(ds.array("data/state"), values["state"])
    assert ds.episode_ends.tolist() == [1, 5, 6]


def test_one_joint_dp_zarr_robots_convert_exactly(tmp_path):
    import zarr
    from numcodecs import Blosc

    zarrs = helpers.robofactory_zarr(tmp_path / "in", [4, 5])
    actions = []
    for z in zarrs:  # as RoboFactory's parse_pkl_to_zarr_dp.py writes a one-joint robot: (N, 1) columns
        g = zarr.open_group(str(z), mode="a", zarr_format=2)
        for key in ("data/state", "data/action", "data/tcp_action"):
            x = g[key][...][:, :1]
            del g[key]
            g.create_array(key, data=x, chunks=(100, 1), compressors=Blosc(cname="zstd", clevel=3, shuffle=1))
        actions.append(x)
    run = mango("convert", *zarrs, "--out", tmp_path / "ds", cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    for k in range(2):
        assert ds.array(f"data/agents/{k}/obs").shape[1] == 1
    assert mango_data.validate(str(tmp_path / "ds")).ok


# ---- the libraries' own exceptions: one line at the reader's edge ----


def test_a_damaged_parquet_page_header_is_one_line(tmp_path):
    """pyarrow's message for an unreadable page header spans two lines; it is folded into Mango's one."""
    src = tmp_path / "in" / "lr"
    helpers.lerobot_dir(src, [6, 8, 5], state_dim=2, action_dim=2)
    data = src / "data/chunk-000/file-000.parquet"
    md = pq.read_metadata(data)
    index = next(md.row_group(0).column(j) for j in range(md.num_columns) if md.schema.column(j).path == "index")
    at = index.dictionary_page_offset if index.dictionary_page_offset is not None else index.data_page_offset
    raw = bytearray(data.read_bytes())
    raw[at : at + 16] = b"\xff" * 16  # the column's first page header
    data.write_bytes(bytes(raw))
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            "lr/data/chunk-000/file-000.parquet: cannot be read (truncated or corrupt?): Couldn't deserialize "
            "thrift: ", out=tmp_path / "ds")  # fmt: skip


ABORTS = """
import sys
import pyarrow.parquet as pq
md = pq.ParquetFile(sys.argv[1]).metadata
for g in range(md.num_row_groups):
    for j in range(md.num_columns):
        md.row_group(g).column(j).total_uncompressed_size
"""


def test_a_parquet_footer_that_makes_pyarrow_abort_is_one_line(tmp_path):
    """One flipped bit in the footer (found by fuzzing: the first column's size statistics) makes pyarrow 26 abort
    the process when the column's metadata is read from Python (``terminate called after throwing an instance of
    'parquet::ParquetException'``); its reader raises the same problem as an OSError, and is asked first."""
    src = tmp_path / "in" / "lr"
    helpers.lerobot_dir(src, [6, 8, 5], state_dim=3, action_dim=2)
    data = src / "data/chunk-000/file-000.parquet"
    raw = bytearray(data.read_bytes())
    raw[len(raw) - 1808] ^= 1
    data.write_bytes(bytes(raw))
    probe = subprocess.run([sys.executable, "-c", ABORTS, str(data)], capture_output=True, text=True, timeout=60)
    if probe.returncode >= 0:  # another pyarrow, or another writer's bytes: the bit lands elsewhere
        pytest.skip(f"pyarrow {pa.__version__} does not abort on this file (exit {probe.returncode})")
    assert "parquet::ParquetException" in probe.stderr
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            "lr/data/chunk-000/file-000.parquet: cannot be read (truncated or corrupt?): ", out=tmp_path / "ds")


def test_a_ros2_schema_rosidl_cannot_parse_is_one_line_and_nothing_else_on_stderr(tmp_path):
    """mcap_ros2's vendored rosidl parser prints its error to stderr before raising it: only Mango's line shows."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from tests import robot_logs

    root = tmp_path / "in"
    root.mkdir()
    (tmp_path / "src").mkdir()
    log = robot_logs.ros2_log(tmp_path / "src" / "log.mcap").path
    bad = root / "bad.mcap"
    with open(log, "rb") as f, open(bad, "wb") as o:
        w = Writer(o)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.id not in schemas:
                text = schema.data
                if schema.name == "sensor_msgs/msg/JointState":
                    text = text.replace(b"float64[] position", b"float64[] Position__")  # not a ROS 2 field name
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, text)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            w.add_message(channels[channel.id], log_time=message.log_time, data=message.data,
                          publish_time=message.publish_time)  # fmt: skip
        w.finish()
    mapping = root / "map.toml"
    mapping.write_text(robot_logs.ROS2_MAPPING.format(by="topic"))
    err = refuses(root, ["convert", bad, "--mapping", mapping, "--out", tmp_path / "ds"],
                  "bad.mcap: the ros2msg schema 'sensor_msgs/msg/JointState' of channel /arm/joint_states cannot be "
                  "parsed", out=tmp_path / "ds")  # fmt: skip
    assert "Error processing" not in err


# ---- fuzzing the readers added since round 1 (LeRobot, mapped robot logs): tests/fuzz's mutations ----


@pytest.fixture(scope="module")
def robot_sources(tmp_path_factory):
    from tests import robot_logs

    root = tmp_path_factory.mktemp("round3-fuzz")
    lerobot = root / "lr"
    helpers.lerobot_dir(lerobot, [6, 8, 5], state_dim=3, action_dim=2, episodes_files=2)
    logs = {"ros2": (robot_logs.ros2_log(root / "ros2.mcap").path, robot_logs.ROS2_MAPPING.format(by="topic")),
            "protobuf": (robot_logs.protobuf_log(root / "pb.mcap").path, robot_logs.PROTOBUF_MAPPING),
            "json": (helpers.robot_log_mcap(root / "json.mcap"), helpers.ROBOT_MAPPING.format(by="topic"))}  # fmt: skip
    for name, (_, mapping) in logs.items():
        (root / f"{name}.toml").write_text(mapping)
    return {"lerobot": lerobot, "logs": {k: (v[0], root / f"{k}.toml") for k, v in logs.items()}}


LEROBOT_FILES = ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                 "meta/episodes/chunk-000/file-001.parquet", "meta/info.json"]  # fmt: skip


def _fuzz_settings():
    from tests.fuzz.test_readers import FUZZ

    return FUZZ


def test_fuzzed_lerobot_directories_convert_or_are_one_line(robot_sources, tmp_path):
    from hypothesis import given
    from hypothesis import strategies as st

    from mango_data.sources.lerobot import load_lerobot
    from tests.fuzz.test_readers import clean_or_mango_error, mutate, mutations

    @_fuzz_settings()
    @given(st.sampled_from(LEROBOT_FILES), mutations())
    def case(rel, edits):
        work = tmp_path / "case"
        if work.exists():
            shutil.rmtree(work)
        shutil.copytree(robot_sources["lerobot"], work)
        (work / rel).write_bytes(mutate((work / rel).read_bytes(), edits))
        clean_or_mango_error(load_lerobot, work)

    case()


def test_fuzzed_robot_logs_import_or_are_one_line(robot_sources, tmp_path):
    from hypothesis import given
    from hypothesis import strategies as st

    from mango_data.sources.mcap import read_mapped_mcap
    from tests.fuzz.test_readers import clean_or_mango_error, mutate, mutations

    def read(path: Path, mapping: Path) -> None:
        source = read_mapped_mcap([path], mapping)
        for camera in source.cameras:  # the frames are decoded on demand: decode them all
            for episode in range(len(source.episode_ends)):
                source.frames.read(camera.name, episode)

    @_fuzz_settings()
    @given(st.sampled_from(sorted(robot_sources["logs"])), mutations())
    def case(kind, edits):
        log, mapping = robot_sources["logs"][kind]
        work = tmp_path / "case.mcap"
        work.write_bytes(mutate(log.read_bytes(), edits))
        clean_or_mango_error(read, work, mapping)

    case()


# ---- frames: an episode that could not fit in memory is refused before it is allocated ----


def _video_and_log_sources(tmp_path: Path):
    """A LeRobot dataset Mango did not make (64x64 AV1 videos, 5 frames in episode 0) and a ROS 2 log mapped with a
    6x8 wrist camera: (the LeRobot source, the MCAP source, the LeRobot camera's name)."""
    from mango_data.sources.lerobot import load_lerobot
    from mango_data.sources.mcap import read_mapped_mcap
    from tests import robot_logs

    h5 = helpers.maniskill_h5(tmp_path / "src" / "LiftBarrier-rf.h5", [4, 5], height=64, width=64)
    assert mango("convert", h5, "--out", tmp_path / "ds", "--image-size", 64, cwd=tmp_path).returncode == 0
    run = mango("export", tmp_path / "ds", "--format", "lerobot", "--out", tmp_path / "lr", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    (tmp_path / "lr/meta/mango.json").unlink()  # a LeRobot dataset Mango did not make
    lerobot = load_lerobot(tmp_path / "lr")
    log = robot_logs.ros2_log(tmp_path / "log.mcap").path
    (tmp_path / "map.toml").write_text(robot_logs.ROS2_MAPPING.format(by="topic"))
    return lerobot, read_mapped_mcap([log], tmp_path / "map.toml"), lerobot.cameras[0].name


def test_an_episode_of_frames_beyond_this_machines_memory_is_refused_before_it_is_allocated(tmp_path, monkeypatch):
    """A video codec, or an image held on every tick of a fast clock, fills an episode's frames far beyond any ratio
    of its bytes, so the bound there is this machine's memory (here pretended to be 1,000 bytes): one line naming the
    file instead of numpy's MemoryError or the OOM killer. Python API: a CLI's machine cannot be made smaller."""
    from mango_data import sizes
    from mango_data.errors import MangoError

    lerobot, mapped, camera = _video_and_log_sources(tmp_path)
    assert lerobot.frames.read(camera, 0).shape == (5, 64, 64, 3)  # as it is
    assert mapped.frames.read("wrist", 0).ndim == 4
    monkeypatch.setattr(sizes, "memory_bytes", lambda: 1000)
    with pytest.raises(MangoError, match=r"\.mp4: episode 0 of 'observation\.images\.[^']+': 5 frames of 64x64 would "
                                         r"take 61,440 bytes, more than this machine's 1,000; refusing to allocate "
                                         r"them$"):  # fmt: skip
        lerobot.frames.read(camera, 0)
    with pytest.raises(MangoError, match=r"log\.mcap: /arm/wrist/image_raw: \d+ ticks of \(6, 8, 3\) frames would take "
                                         r"[\d,]+ bytes, more than this machine's 1,000"):  # fmt: skip
        mapped.frames.read("wrist", 0)


def test_frames_are_fitted_as_they_are_decoded_so_memory_is_bounded_by_the_output(tmp_path, monkeypatch):
    """Videos and MCAP logs give each frame to the converter fitted to --image-size as it is decoded
    (``FrameReader.read_fitted``): the same bytes as fitting the whole episode afterwards, every fit, but an episode is
    never held at its source resolution, so one that fits in memory only at the output's size still converts."""
    from mango_data import sizes
    from mango_data.errors import MangoError
    from mango_data.images import resize_frames

    lerobot, mapped, camera = _video_and_log_sources(tmp_path)
    for frames, name, size in ((lerobot.frames, camera, 16), (mapped.frames, "wrist", 4)):
        whole = frames.read(name, 0)
        assert whole.shape[1:3] != (size, size)
        for fit in ("crop", "pad", "stretch"):
            fitted = frames.read_fitted(name, 0, size, fit)
            assert fitted.shape == (len(whole), size, size, 3)
            np.testing.assert_array_equal(fitted, resize_frames(whole, size, fit))
        with monkeypatch.context() as m:  # room for the fitted episode, not for the one at the source's size
            m.setattr(sizes, "memory_bytes", lambda limit=whole.nbytes - 1: limit)
            with pytest.raises(MangoError, match=r"refusing to allocate them$"):
                frames.read(name, 0)
            assert frames.read_fitted(name, 0, size, "crop").shape == (len(whole), size, size, 3)
