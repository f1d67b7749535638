"""Robot logs in ROS 2 CDR and protobuf (written by mcap-ros2-support's and mcap-protobuf-support's own writers)
imported through a mapping, cameras included; bad logs refused in one line; the export's real log times."""

import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

import mango_data
from mango_data.curation.export import export_mcap
from mango_data.errors import MangoError
from mango_data.sources.mcap import read_mapped_mcap
from tests import helpers
from tests import robot_logs as logs
from tests.robot_logs import NS


def mango(*args):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def refused(r, message: str) -> None:
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and message in errors[0], r.stderr


@pytest.mark.parametrize("by", ["topic", "gap"])
def test_a_ros2_log_converts_exactly(tmp_path, by):
    log = logs.ros2_log(tmp_path / "log.mcap", episodes=2, compressed="PNG")
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.ROS2_MAPPING.format(by=by))
    r = mango("convert", log.path, "--mapping", mapping, "--out", tmp_path / "ds", "--image-size", "8")
    assert r.returncode == 0, r.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    assert mango_data.validate(ds.root).ok and ds.num_episodes == 2
    assert ds.agents[0].camera == "wrist" and ds.manifest["params"]["global_cameras"] == ["overhead"]
    topics = ["/arm/joint_states", "/arm/command", "/arm/wrist/image_raw", "/overhead/image/compressed"]
    lo = 0
    for e, hi in enumerate(ds.episode_ends.tolist()):
        clock = logs.clock(log, e, 10.0, topics, log.episodes[e + 1] if e + 1 < len(log.episodes) else None)
        assert len(clock) == hi - lo
        np.testing.assert_array_equal(ds.array("data/agents/0/obs")[lo:hi],
                                      logs.hold(log.values["/arm/joint_states"], clock).astype(np.float32))
        np.testing.assert_array_equal(ds.array("data/agents/0/action")[lo:hi],
                                      logs.hold(log.values["/arm/command"], clock).astype(np.float32))
        # 6x8 frames at --image-size 8 are resized, so compare with the same resize of what was written
        from mango_data.images import resize_frames

        for name, topic in (("data/agents/0/image", "/arm/wrist/image_raw"),
                            ("data/images/overhead", "/overhead/image/compressed")):  # fmt: skip
            want = resize_frames(logs.hold(log.frames[topic], clock), 8)  # raw with row padding, PNG: exact
            np.testing.assert_array_equal(ds.array(name)[lo:hi], want)
        lo = hi


def test_camera_frames_land_unchanged_at_their_size(tmp_path):
    """One episode per file (by = "file"): each episode's frames come from its own file, held on its clock."""
    files = [logs.ros2_log(tmp_path / f"ep{e}.mcap", episodes=1, seconds=2.0 + e, size=(8, 8), pad=0, seed=1000 * e)
             for e in range(2)]  # fmt: skip
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.ROS2_MAPPING.format(by="file"))
    src = read_mapped_mcap([log.path for log in files], mapping)
    assert [(c.name, c.agent, c.height, c.width) for c in src.cameras] == [("wrist", 0, 8, 8), ("overhead", None, 8, 8)]
    for e, log in enumerate(files):
        clock = logs.clock(log, 0, 10.0, list(log.values) + list(log.frames))
        assert len(clock) == np.diff(src.episode_ends, prepend=0)[e]
        for name, topic in (("wrist", "/arm/wrist/image_raw"), ("overhead", "/overhead/image/compressed")):
            np.testing.assert_array_equal(src.frames.read(name, e), logs.hold(log.frames[topic], clock))


@pytest.mark.parametrize("chunked", [True, False])
def test_a_log_out_of_time_order_reads_as_in_order(tmp_path, chunked):
    """Messages written out of log-time order, in small chunks or unchunked (no index: the file is streamed, never
    held), give what the ordered log gives."""
    from mcap.writer import CompressionType, IndexType

    log = logs.ros2_log(tmp_path / "log.mcap", episodes=1)
    with open(log.path, "rb") as f:
        records = list(make_reader(f).iter_messages(log_time_order=True))
    order = np.random.default_rng(0).permutation(len(records))
    with open(tmp_path / "shuffled.mcap", "wb") as f:
        w = Writer(f, chunk_size=2048, compression=CompressionType.NONE, use_chunking=chunked,
                   index_types=IndexType.ALL if chunked else IndexType.NONE)  # fmt: skip
        w.start()
        ids = {}
        for schema, channel, _ in records:
            if channel.topic not in ids:
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, w.register_schema(
                    schema.name, schema.encoding, schema.data))  # fmt: skip
        for i in order:
            _, channel, m = records[i]
            w.add_message(ids[channel.topic], log_time=m.log_time, data=m.data, publish_time=m.publish_time)
        w.finish()
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.ROS2_MAPPING.format(by="file"))
    a, b = read_mapped_mcap([log.path], mapping), read_mapped_mcap([tmp_path / "shuffled.mcap"], mapping)
    for x, y in ((a.obs, b.obs), (a.actions, b.actions)):
        np.testing.assert_array_equal(np.concatenate(x, axis=1), np.concatenate(y, axis=1))
    for camera in ("wrist", "overhead"):
        np.testing.assert_array_equal(a.frames.read(camera, 0), b.frames.read(camera, 0))


def test_a_protobuf_log_converts_exactly(tmp_path):
    log = logs.protobuf_log(tmp_path / "log.mcap", episodes=3)
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.PROTOBUF_MAPPING)
    r = mango("convert", log.path, "--mapping", mapping, "--out", tmp_path / "ds", "--image-size", "8")
    assert r.returncode == 0, r.stderr
    ds = mango_data.open(str(tmp_path / "ds"))
    assert mango_data.validate(ds.root).ok and ds.num_episodes == 3  # split by the 1 s silences
    assert [a.name for a in ds.agents] == ["left", "right"] and ds.agents[0].camera == "left_camera"
    lo = 0
    for e, hi in enumerate(ds.episode_ends.tolist()):
        clock = logs.clock(log, e, 8.0, list(log.values) + list(log.frames),
                           log.episodes[e + 1] if e + 1 < len(log.episodes) else None)  # fmt: skip
        assert len(clock) == hi - lo
        left = logs.hold(log.values["/left/joints"], clock)  # joints.position (3), then joints.velocity (3)
        right = logs.hold(log.values["/right/joints"], clock)  # position (2), velocity (2)
        np.testing.assert_array_equal(ds.array("data/agents/0/obs")[lo:hi], left[:, :3].astype(np.float32))
        np.testing.assert_array_equal(ds.array("data/agents/0/action")[lo:hi], left[:, 3:].astype(np.float32))
        np.testing.assert_array_equal(ds.array("data/agents/1/obs")[lo:hi],
                                      right[:, [0, 1, 3]].astype(np.float32))  # joints.position, joints.1.velocity
        np.testing.assert_array_equal(ds.array("data/agents/1/action")[lo:hi], right[:, :1].astype(np.float32))
        np.testing.assert_array_equal(ds.array("data/agents/0/image")[lo:hi],
                                      logs.hold(log.frames["/left/camera"], clock))  # bgr8 turned to RGB, exact
        jpeg = ds.array("data/images/scene")[lo:hi].astype(np.int16)
        error = np.abs(jpeg - logs.hold(log.frames["/scene/jpeg"], clock))
        assert error.max() <= 16 and error.mean() < 3  # JPEG: within its loss
        written = np.stack([f for _, f in log.frames["/scene/jpeg"]]).astype(np.int16)
        nearest = [int(np.abs(written - row).mean(axis=(1, 2, 3)).argmin()) for row in jpeg]
        held = [max(k for k, (t, _) in enumerate(log.frames["/scene/jpeg"]) if t <= tick) for tick in clock]
        assert nearest == held  # each row is the frame held at its tick, not a neighbour
        lo = hi


def _raw_log(path, topic, encoding, schema_name, schema_encoding, schema_data, messages):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema_name, schema_encoding, schema_data)
        ch = w.register_channel(topic, encoding, sid)
        for t, data in messages:
            w.add_message(ch, log_time=t, data=data, publish_time=t)
        w.finish()
    return path


def _cdr(schema_name: str, text: str, msg: dict) -> bytes:
    from mcap_ros2._dynamic import serialize_dynamic

    return serialize_dynamic(schema_name, text)[schema_name](msg)


JOINTS_MAPPING = """rate = 10.0
[[agents]]
observation = [{ topic = "/j", field = "position" }]
action = [{ topic = "/j", field = "velocity" }]
"""
CAMERA_MAPPING = JOINTS_MAPPING + '[[cameras]]\nname = "cam"\ntopic = "/cam"\n'


def _joints_and(path, camera_schema=None, camera_messages=()):
    """A log of /j (JointState) and, given a schema, /cam."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        js = w.register_channel("/j", "cdr", w.register_schema("sensor_msgs/msg/JointState", "ros2msg",
                                                               logs.JOINT_STATE.encode()))  # fmt: skip
        if camera_schema is not None:
            cam = w.register_channel("/cam", "cdr", w.register_schema(camera_schema[0], "ros2msg",
                                                                      camera_schema[1].encode()))  # fmt: skip
        for i in range(20):
            t = NS + i * NS // 10
            w.add_message(js, log_time=t, publish_time=t, data=_cdr(
                "sensor_msgs/msg/JointState", logs.JOINT_STATE, {"position": [float(i)], "velocity": [0.0]}))
            if camera_schema is not None and i < len(camera_messages):
                w.add_message(cam, log_time=t, publish_time=t, data=camera_messages[i])
        w.finish()
    return path


def _image(h=4, w=4, encoding="rgb8", step=None, data=None):
    step = w * 3 if step is None else step
    data = bytes(step * h) if data is None else data
    return _cdr("sensor_msgs/msg/Image", logs.IMAGE, {"height": h, "width": w, "encoding": encoding, "step": step,
                                                     "data": data})  # fmt: skip


def test_bad_robot_logs_are_one_line_and_write_nothing(tmp_path):
    good = _cdr("sensor_msgs/msg/JointState", logs.JOINT_STATE, {"position": [1.0, 2.0], "velocity": [3.0, 4.0]})
    bomb = bytearray(good)  # position's length prefix claiming 2**32 - 1 elements
    at = bytes(good).index((2).to_bytes(4, "little"), 8)
    bomb[at : at + 4] = b"\xff\xff\xff\xff"
    joint_schema = ("sensor_msgs/msg/JointState", "ros2msg", logs.JOINT_STATE.encode())
    image = ("sensor_msgs/msg/Image", logs.IMAGE)
    png = logs.encode(logs.frame(4, 4, 0), "PNG")
    jpeg = logs.encode(logs.frame(16, 16, 0), "JPEG")
    compressed = ("sensor_msgs/msg/CompressedImage", logs.COMPRESSED_IMAGE)
    gif = _cdr(*compressed, {"format": "png", "data": b"GIF89a" + bytes(40)})
    cut_jpeg = _cdr(*compressed, {"format": "jpeg", "data": jpeg[: len(jpeg) // 2]})  # its header intact
    resized = [_cdr(*compressed, {"format": "png", "data": png if i < 5 else logs.encode(logs.frame(4, 6, i), "PNG")})
               for i in range(20)]  # fmt: skip
    cases = {
        "msgpack": (_raw_log(tmp_path / "a.mcap", "/j", "msgpack", "x", "", b"", [(1, b"\x80")]), JOINTS_MAPPING,
                    "channel /j is 'msgpack'-encoded; Mango reads json, cdr, protobuf"),
        "truncated cdr": (_raw_log(tmp_path / "b.mcap", "/j", "cdr", *joint_schema, [(5, good[: len(good) // 2])]),
                          JOINTS_MAPPING, "the message on /j at log time 5 ns cannot be decoded as cdr"),
        "length bomb": (_raw_log(tmp_path / "c.mcap", "/j", "cdr", *joint_schema, [(7, bytes(bomb))]),
                        JOINTS_MAPPING, "the message on /j at log time 7 ns cannot be decoded as cdr"),
        "cdr without ros2msg": (_raw_log(tmp_path / "d.mcap", "/j", "cdr", "sensor_msgs/msg/JointState", "ros2idl",
                                         b"module x {};", [(1, good)]), JOINTS_MAPPING, "with a 'ros2idl' schema"),
        "bad protobuf": (_raw_log(tmp_path / "e.mcap", "/j", "protobuf", "foxglove.JointStates", "protobuf",
                                  _descriptor_set(), [(9, b"\xff\xff\xff\xff")]), JOINTS_MAPPING,
                         "the message on /j at log time 9 ns cannot be decoded as protobuf"),
        "elements without a read": (_raw_log(tmp_path / "f.mcap", "/j", "cdr", "pkg/msg/Bomb", "ros2msg",
                                             f"Cell[] position\n{logs.SEP}\nMSG: pkg/Cell\nuint8[4] x\n".encode(),
                                             [(1, b"\x00\x01\x00\x00\xff\xff\xff\xff")]), JOINTS_MAPPING,
                                    "field 'position' is an array of pkg/Cell"),
        "short image": (_joints_and(tmp_path / "g.mcap", image, [_image(data=bytes(47))] * 20), CAMERA_MAPPING,
                        "a 4x4 rgb8 image of step 12 holds 48 bytes, its data 47"),
        "pixel encoding": (_joints_and(tmp_path / "h.mcap", image, [_image(encoding="bayer_rggb8")] * 20),
                           CAMERA_MAPPING, "image encoding 'bayer_rggb8' is not one Mango reads"),
        "mono16": (_joints_and(tmp_path / "i.mcap", image, [_image(encoding="mono16", step=8)] * 20),
                   CAMERA_MAPPING, "image encoding 'mono16' is not one Mango reads"),
        "step too small": (_joints_and(tmp_path / "j.mcap", image, [_image(step=5)] * 20), CAMERA_MAPPING,
                           "image step 5 is less than width 4 x 3 bytes"),
        "not an image": (_joints_and(tmp_path / "k.mcap", ("sensor_msgs/msg/JointState", logs.JOINT_STATE),
                                     [good] * 20), CAMERA_MAPPING, "is not an image"),
        "not a png": (_joints_and(tmp_path / "l.mcap", compressed, [gif] * 20), CAMERA_MAPPING,
                      "is not a readable JPEG or PNG"),
        "truncated jpeg": (_joints_and(tmp_path / "l2.mcap", compressed, [cut_jpeg] * 20), CAMERA_MAPPING,
                           "its JPEG image cannot be decoded"),
        "frames change size": (_joints_and(tmp_path / "m.mcap", compressed, resized), CAMERA_MAPPING,
                               "a camera's frames keep one size"),
        "no camera messages": (_joints_and(tmp_path / "n.mcap", image, []), CAMERA_MAPPING,
                               "topic /cam named in"),
        "missing field": (_raw_log(tmp_path / "o.mcap", "/j", "cdr", *joint_schema, [(1, good), (2, good)]),
                          JOINTS_MAPPING.replace('"velocity"', '"velocities"'), "no field 'velocities' in a message"),
        "unknown mapping key": (_raw_log(tmp_path / "p.mcap", "/j", "cdr", *joint_schema, [(1, good)]),
                                JOINTS_MAPPING + '[[cameras]]\nname = "w"\ntopic = "/w"\nfps = 3\n',
                                "cameras[0]: unknown key 'fps'"),
        "agent cameras (plural)": (tmp_path / "p.mcap", JOINTS_MAPPING.replace(
            'action =', 'cameras = [{ name = "w", topic = "/w" }]\naction ='), "agents[0]: unknown key 'cameras'"),
        "camera named twice": (tmp_path / "p.mcap", CAMERA_MAPPING + '[[cameras]]\nname = "cam"\ntopic = "/x"\n',
                               "camera 'cam' is named twice"),
        "camera escapes": (tmp_path / "p.mcap", CAMERA_MAPPING.replace('"cam"', '"../x"'),
                           "camera name '../x' must be a single name"),
    }
    for case, (log, mapping_text, message) in cases.items():
        mapping = tmp_path / "map.toml"
        mapping.write_text(mapping_text)
        r = mango("convert", log, "--mapping", mapping, "--out", tmp_path / "out")
        refused(r, message)
        assert not (tmp_path / "out").exists() and not (tmp_path / ".out.partial").exists(), case


def _descriptor_set() -> bytes:
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from mcap_protobuf.schema import build_file_descriptor_set

    return build_file_descriptor_set(JointStates).SerializeToString()


def test_field_paths_read_ros2_and_protobuf_messages_alike():
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from mcap_ros2._dynamic import generate_dynamic

    from mango_data.sources.mcap_decode import field_values

    js = JointStates()
    for d in range(3):
        js.joints.add(name=f"j{d}", position=d + 0.5, velocity=-d)
    name = "std_msgs/msg/Float64MultiArray"
    ros = generate_dynamic(name, logs.FLOAT64_MULTI_ARRAY)[name](_cdr(name, logs.FLOAT64_MULTI_ARRAY, {
        "layout": {"dim": [{"label": "a", "size": 4, "stride": 8}], "data_offset": 2}, "data": [1.5, 2.5]}))
    as_json = {"joints": [{"position": d + 0.5, "velocity": -d} for d in range(3)]}
    for msg in (js, as_json):
        assert field_values(msg, "joints.position", "w") == [0.5, 1.5, 2.5]
        assert field_values(msg, "joints.2.velocity", "w") == [-2.0]
    assert field_values(ros, "data", "w") == [1.5, 2.5]
    assert field_values(ros, "layout.dim.size", "w") == [4.0]
    assert field_values(ros, "layout.data_offset", "w") == [2.0]
    with pytest.raises(MangoError, match=r"no field 'layout.nope' in a message \(dim, data_offset\)"):
        field_values(ros, "layout.nope", "w")
    with pytest.raises(MangoError, match="is not a number or a list of numbers"):
        field_values(js, "joints.name", "w")
    with pytest.raises(MangoError, match="index 7 of a sequence of 3"):
        field_values(js, "joints.7.position", "w")


# ---- the export's log times ----


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from mango_data.convert.entities import EntityOptions, convert_entities

    root = tmp_path_factory.mktemp("robot-export")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 3])
    convert_entities([str(src)], root / "ds", EntityOptions(image_size=8, workers=1))
    return root / "ds"


def test_the_export_logs_from_its_start_time(small, tmp_path):
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    out = tmp_path / "a.mcap"
    r = mango("export", small, "--out", out, "--start-time", "2026-01-02T03:04:05Z", "--rate", "4")
    assert r.returncode == 0, r.stderr
    t0 = 1767323045 * NS
    with open(out, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["mango"]
        assert meta["start_time_ns"] == str(t0) and meta["start_time"] == "2026-01-02T03:04:05Z"
        states = [m.log_time for _, _, m in reader.iter_messages(topics=["/state"])]
        rows = int(mango_data.open(str(small)).episode_ends[-1])
        assert states == [t0 + r * NS // 4 for r in range(rows)]
        images = [(m.log_time, RawImage.FromString(m.data))
                  for _, _, m in reader.iter_messages(topics=["/agent_0/image"])]  # fmt: skip
    assert all(t == img.timestamp.seconds * NS + img.timestamp.nanos for t, img in images)
    assert images[1][1].encoding == "rgb8" and images[1][1].timestamp.nanos == 250_000_000
    np.testing.assert_array_equal(np.frombuffer(images[2][1].data, np.uint8).reshape(8, 8, 3),
                                  mango_data.open(str(small)).array("data/agents/0/image")[2])
    # the same dataset and start time: the same bytes; and back to the same dataset
    again = tmp_path / "b.mcap"
    assert mango("export", small, "--out", again, "--start-time", "1767323045", "--rate", "4").returncode == 0
    assert again.read_bytes() == out.read_bytes()
    assert mango("convert", out, "--out", tmp_path / "back").returncode == 0
    a, b = mango_data.open(str(small)), mango_data.open(str(tmp_path / "back"))
    assert a.content_sha256 == b.content_sha256
    for name in a.array_names:
        np.testing.assert_array_equal(a.array(name), b.array(name))
    info = export_mcap(a, tmp_path / "c.mcap", start_time=1767323045 * NS + 123)
    assert info["start_time_ns"] == 1767323045 * NS + 123


@pytest.mark.parametrize("value, message", [
    ("garbage", "is not an ISO-8601 time"), ("nan", "must be a finite time"), ("inf", "must be a finite time"),
    ("-1", "lies outside 1970"), ("2300-01-01", "lies outside 1970"), ("1e999999999", "lies outside 1970"),
    ("2026-13-01", "is not an ISO-8601 time"),
])  # fmt: skip
def test_a_bad_start_time_is_refused(small, tmp_path, value, message):
    r = mango("export", small, "--out", tmp_path / "a.mcap", f"--start-time={value}")
    refused(r, message)
    assert not (tmp_path / "a.mcap").exists()


def test_a_missing_library_is_named(tmp_path, small, monkeypatch):
    log = logs.ros2_log(tmp_path / "log.mcap", episodes=1)
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.ROS2_MAPPING.format(by="file"))
    monkeypatch.setitem(sys.modules, "mcap_ros2.decoder", None)  # as if mcap-ros2-support were not installed
    with pytest.raises(MangoError, match=r"needs mcap-ros2-support \(mcap_ros2\), which is not installed: pip "
                                         r"install mcap-ros2-support$"):  # fmt: skip
        read_mapped_mcap([log.path], mapping)
    monkeypatch.setitem(sys.modules, "foxglove_schemas_protobuf.RawImage_pb2", None)
    with pytest.raises(MangoError, match=r"exporting camera frames needs foxglove-schemas-protobuf"):
        export_mcap(mango_data.open(str(small)), tmp_path / "a.mcap")
    assert not (tmp_path / "a.mcap").exists()
