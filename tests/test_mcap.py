"""MCAP export (Foxglove-readable) and import: exact round trips, robot logs through a mapping, bad input."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

import mango_data
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.curation.export import export_mcap
from mango_data.errors import MangoError
from mango_data.sources.mango_mcap import read_mango_mcap
from mango_data.sources.mcap import read_mapped_mcap
from tests import helpers


def mango(*args):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


@pytest.fixture(scope="module")
def manip(tmp_path_factory):
    root = tmp_path_factory.mktemp("mcap-manip")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [5, 7, 4])
    convert_entities([str(src)], root / "ds", EntityOptions(image_size=8, workers=1))
    return root / "ds"


def test_export_is_foxglove_readable(manip, tmp_path):
    out = tmp_path / "a.mcap"
    r = mango("export", manip, "--out", out, "--rate", "20")
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert {"/state", "/action", "/goal", "/reward", "/episode", "/agent_0/obs", "/agent_1/action",
                "/agent_1/goal", "/agent_0/image", "/images/head_camera_global"} <= set(topics)  # fmt: skip
        schemas = summary.schemas
        images = {"/agent_0/image", "/agent_1/image", "/images/head_camera_global"}
        assert all(c.message_encoding == "json" and schemas[c.schema_id].encoding == "jsonschema"
                   for t, c in topics.items() if t not in images)  # fmt: skip
        for t in images:  # Foxglove's own schema, from foxglove-schemas-protobuf
            assert topics[t].message_encoding == "protobuf" and schemas[topics[t].schema_id].encoding == "protobuf"
            assert schemas[topics[t].schema_id].name == "foxglove.RawImage"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["mango"]["manifest"])["content_sha256"] == mango_data.open(str(manip)).content_sha256
        times = [m.log_time for _, c, m in reader.iter_messages(topics=["/state"])]
    t0 = int(meta["mango"]["start_time_ns"])
    assert abs(t0 / 1e9 - time.time()) < 600  # default: now, not 1970
    assert [t - t0 for t in times[:3]] == [0, 50_000_000, 100_000_000]  # row r at r / 20 Hz


def test_export_import_round_trips_exactly(manip, tmp_path):
    export_mcap(mango_data.open(str(manip)), tmp_path / "a.mcap")
    r = mango("convert", tmp_path / "a.mcap", "--out", tmp_path / "back")
    assert r.returncode == 0, r.stderr
    a, b = mango_data.open(str(manip)), mango_data.open(str(tmp_path / "back"))
    assert a.content_sha256 == b.content_sha256  # every array and the params identical
    for name in a.array_names:
        np.testing.assert_array_equal(a.array(name), b.array(name))
    assert mango_data.validate(b.root).ok


def test_exporting_some_episodes(tmp_path):
    from mango_data.convert.joint import ConvertOptions, convert

    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [10, 20, 15, 12])
    convert(src, tmp_path / "ds", ConvertOptions("4x2"))
    ds = mango_data.open(str(tmp_path / "ds"))
    info = export_mcap(ds, tmp_path / "some.mcap", episodes=[3, 1])
    assert info["rows"] == 20 + 12 and info["episodes"] == 2
    base, arrays, ends = read_mango_mcap(tmp_path / "some.mcap")
    np.testing.assert_array_equal(ends, [20, 32])
    np.testing.assert_array_equal(arrays["data/state"][:20], ds.array("data/state")[10:30])
    assert base["params"]["derived_from"]["episodes"] == [1, 3]
    mango("convert", tmp_path / "some.mcap", "--out", tmp_path / "back")
    assert mango_data.validate(str(tmp_path / "back")).ok
    with pytest.raises(MangoError, match=r"has episodes 0\.\.3"):
        export_mcap(ds, tmp_path / "x.mcap", episodes=[9])
    with pytest.raises(MangoError, match="already exists"):
        export_mcap(ds, tmp_path / "some.mcap")


@pytest.mark.parametrize("by", ["topic", "gap", "file"])
def test_robot_logs_through_a_mapping(by, tmp_path):
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by=by))
    if by == "file":
        logs = [helpers.robot_log_mcap(tmp_path / f"ep{e}.mcap", episodes=1, seed=e) for e in range(2)]
    else:
        logs = [helpers.robot_log_mcap(tmp_path / "log.mcap", episodes=2, gap=1.0, markers=by == "topic")]
    r = mango("convert", *logs, "--mapping", mapping, "--out", tmp_path / "ds")
    assert r.returncode == 0, r.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    assert ds.manifest["kind"] == "multi-entity" and [a.name for a in ds.agents] == ["left", "right"]
    assert ds.num_episodes == 2 and len(ds.agents[0].obs_columns) == 6 and len(ds.agents[1].obs_columns) == 3
    lengths = np.diff(ds.episode_ends, prepend=0)
    assert all(27 <= n <= 31 for n in lengths)  # ~3 s at 10 Hz, from when every stream has spoken
    assert mango_data.validate(ds.root).ok
    # zero-order hold: each row holds the latest message at or before its tick
    src = read_mapped_mcap([logs[0]], mapping) if by != "file" else read_mapped_mcap(logs[:1], mapping)
    left_pos = src.obs[0][:, :3]
    assert np.all(np.abs(np.diff(left_pos[: lengths[0]], axis=0)) < 0.2)  # smooth, not garbage
    assert ds.array("data/agents/1/action")[0, 1] == 0.0 and ds.array("data/agents/1/action")[-2, 1] == float(
        1 if by != "file" else 0)  # the command's second field is the episode index (per file: 0)


def test_bad_mcap_inputs_are_one_line(manip, tmp_path):
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic"))
    log = helpers.robot_log_mcap(tmp_path / "log.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    garbage = tmp_path / "junk.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    no_right = helpers.robot_log_mcap(tmp_path / "noright.mcap", skip_topic="/right/command")
    bad_map = tmp_path / "bad.toml"
    bad_map.write_text("rate = -1\n[[agents]]\nobservation = []\naction = []\n")
    cases = [
        ([cut, "--mapping", mapping], "not a readable MCAP file"),
        ([garbage, "--mapping", mapping], "not a readable MCAP file"),
        ([no_right, "--mapping", mapping], "topic /right/command named in"),
        ([log, "--mapping", bad_map], "must be a list of"),
        ([log], "was not exported by Mango"),
    ]
    for args, message in cases:
        r = mango("convert", *args, "--out", tmp_path / "out")
        assert r.returncode == 1 and message in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "out").exists()
    export_mcap(mango_data.open(str(manip)), tmp_path / "a.mcap")
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "a-cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    r = mango("convert", tmp_path / "a-cut.mcap", "--out", tmp_path / "out")
    assert r.returncode == 1 and "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_unaligned_streams(tmp_path):
    import json as _json

    from mcap.writer import Writer

    path = tmp_path / "late.mcap"
    with open(path, "wb") as f:  # the right arm only starts talking after the left one stopped
        w = Writer(f)
        w.start()
        sid = w.register_schema("json", "jsonschema", b"{}")
        chans = {t: w.register_channel(t, "json", sid) for t in ("/left/joint_states", "/right/joint_states",
                                                                   "/left/command", "/right/command")}  # fmt: skip
        for i in range(20):
            for topic, offset in (("/left/joint_states", 0.0), ("/left/command", 0.0),
                                  ("/right/joint_states", 10.0), ("/right/command", 10.0)):  # fmt: skip
                t = int((offset + i * 0.1) * 1e9)
                body = {"position": [0.0] * 3, "velocity": [0.0] * 3} if "joint" in topic else {"data": [0.0, 0.0]}
                w.add_message(chans[topic], log_time=t, data=_json.dumps(body).encode(), publish_time=t)
        w.finish()
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="file"))
    with pytest.raises(MangoError, match="not aligned"):
        read_mapped_mcap([path], mapping)


def test_unknown_encodings_are_refused_by_name(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/JointState", "ros1msg", b"float64[] position")
        ch = w.register_channel("/left/joint_states", "ros1", sid)
        w.add_message(ch, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
        w.finish()
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="file"))
    with pytest.raises(MangoError, match=r"ros1\.mcap: channel /left/joint_states is 'ros1'-encoded; Mango reads json"):
        read_mapped_mcap([path], mapping)
