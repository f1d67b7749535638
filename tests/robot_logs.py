"""Robot logs in MCAP as real loggers write them, by those encodings' own writers: ROS 2 CDR
(``mcap_ros2.writer``, ``ros2msg`` schemas as rosbag2 records them) and protobuf (``mcap_protobuf.writer`` with
Foxglove's schemas). Every value written is returned, so tests can check the import exactly."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NS = 1_000_000_000
SEP = "=" * 80

# The ROS 2 message definitions (rosidl .msg text), dependencies after a separator and a "MSG: pkg/Type" line,
# as rosbag2's MCAP storage writes them.
TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
DEPS_HEADER = f"{SEP}\nMSG: std_msgs/Header\n{HEADER}{SEP}\nMSG: builtin_interfaces/Time\n{TIME}"
JOINT_STATE = ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
               + DEPS_HEADER)  # fmt: skip
FLOAT64_MULTI_ARRAY = (f"MultiArrayLayout layout\nfloat64[] data\n{SEP}\nMSG: std_msgs/MultiArrayLayout\n"
                       f"MultiArrayDimension[] dim\nuint32 data_offset\n{SEP}\nMSG: std_msgs/MultiArrayDimension\n"
                       "string label\nuint32 size\nuint32 stride\n")  # fmt: skip
IMAGE = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
         "uint8[] data\n" + DEPS_HEADER)  # fmt: skip
COMPRESSED_IMAGE = "std_msgs/Header header\nstring format\nuint8[] data\n" + DEPS_HEADER
EMPTY = ""
ROS2 = {"sensor_msgs/msg/JointState": JOINT_STATE, "std_msgs/msg/Float64MultiArray": FLOAT64_MULTI_ARRAY,
        "sensor_msgs/msg/Image": IMAGE, "sensor_msgs/msg/CompressedImage": COMPRESSED_IMAGE,
        "std_msgs/msg/Empty": EMPTY}  # fmt: skip


@dataclass
class Log:
    path: Path
    values: dict[str, list[tuple[int, np.ndarray]]] = field(default_factory=dict)  # topic -> (log time, numbers)
    frames: dict[str, list[tuple[int, np.ndarray]]] = field(default_factory=dict)  # topic -> (log time, RGB)
    episodes: list[int] = field(default_factory=list)  # each episode's first log time


def frame(h: int, w: int, seed: int) -> np.ndarray:
    """An RGB frame, smooth enough for JPEG, different for every seed."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([128 + 90 * np.sin(0.4 * x + 0.3 * y + 0.7 * seed + c) for c in range(3)],
                    axis=-1).round().astype(np.uint8)  # fmt: skip


def encode(img: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt, **({"quality": 95, "subsampling": 0} if fmt == "JPEG" else {}))
    return buf.getvalue()


def png_declaring(width: int, height: int) -> bytes:
    """A PNG whose header (IHDR, its CRC right) declares ``width`` x ``height`` RGB pixels, followed by a few bytes
    of image data: what a decompression bomb looks like to a reader that trusts the header."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _schedule(episodes: int, seconds: float, gap: float, streams: dict[str, float], t0: float = 100.0):
    """(log time ns, topic, episode, index) of every message, in time order; each topic at its rate, offset a
    little so streams interleave."""
    out = []
    for e in range(episodes):
        start = t0 + e * (seconds + gap)
        for i, (topic, hz) in enumerate(streams.items()):
            for j in range(int(seconds * hz)):
                out.append((round((start + j / hz + 0.0013 * (i + 1)) * NS), topic, e, j))
    return sorted(out), [round((t0 + e * (seconds + gap)) * NS) for e in range(episodes)]


def ros2_log(path: Path, episodes: int = 2, seconds: float = 2.0, gap: float = 1.0, size: tuple[int, int] = (6, 8),
             compressed: str = "PNG", pad: int = 4, markers: bool = True, seed: int = 0,
             compressed_data: bytes | None = None) -> Log:  # fmt: skip
    """Two topics per arm for one arm (JointState 50 Hz, Float64MultiArray 20 Hz), a wrist camera (Image rgb8 with
    ``pad`` bytes of row padding, 15 Hz), an overhead camera (CompressedImage, ``compressed``, 5 Hz) and an Empty on
    ``/episode_start`` at each episode's start, through ``mcap_ros2.writer.Writer``. ``compressed_data``: the
    overhead camera's every message carries these bytes instead (a hostile image)."""
    from mcap_ros2.writer import Writer

    h, w = size
    log = Log(path)
    streams = {"/arm/joint_states": 50.0, "/arm/command": 20.0, "/arm/wrist/image_raw": 15.0,
               "/overhead/image/compressed": 5.0}  # fmt: skip
    schedule, log.episodes = _schedule(episodes, seconds, gap, streams)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {name: writer.register_msgdef(name, text) for name, text in ROS2.items()}
        if markers:
            for t in log.episodes:
                writer.write_message("/episode_start", schemas["std_msgs/msg/Empty"], {}, log_time=t)
        for seq, (t, topic, e, j) in enumerate(schedule):
            header = {"stamp": {"sec": t // NS, "nanosec": t % NS}, "frame_id": topic}
            if topic == "/arm/joint_states":
                pos = [0.125 * j + e, -0.5 * j, 3.0 + e]
                vel = [float(j % 7), 0.25 * e, -1.0]
                msg = {"header": header, "name": ["a", "b", "c"], "position": pos, "velocity": vel, "effort": []}
                log.values.setdefault(topic, []).append((t, np.asarray(pos + vel)))
                schema = schemas["sensor_msgs/msg/JointState"]
            elif topic == "/arm/command":
                data = [0.5 * j, float(e)]
                msg = {"layout": {"dim": [{"label": "x", "size": 2, "stride": 2}], "data_offset": 0}, "data": data}
                log.values.setdefault(topic, []).append((t, np.asarray(data)))
                schema = schemas["std_msgs/msg/Float64MultiArray"]
            else:
                img = frame(h, w, seq + seed)
                log.frames.setdefault(topic, []).append((t, img))
                if topic.endswith("image_raw"):
                    rows = np.zeros((h, w * 3 + pad), np.uint8)
                    rows[:, : w * 3] = img.reshape(h, w * 3)
                    rows[:, w * 3 :] = 255  # padding a reader must drop
                    msg = {"header": header, "height": h, "width": w, "encoding": "rgb8", "is_bigendian": 0,
                           "step": w * 3 + pad, "data": rows.tobytes()}  # fmt: skip
                    schema = schemas["sensor_msgs/msg/Image"]
                else:
                    data = encode(img, compressed) if compressed_data is None else compressed_data
                    msg = {"header": header, "format": compressed.lower(), "data": data}
                    schema = schemas["sensor_msgs/msg/CompressedImage"]
            writer.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=seq)
        writer.finish()
    return log


ROS2_MAPPING = """rate = 10.0
[episodes]
by = "{by}"
topic = "/episode_start"
gap = 0.5
[[agents]]
name = "arm"
observation = [{{ topic = "/arm/joint_states", field = "position" }},
               {{ topic = "/arm/joint_states", field = "velocity" }}]
action = [{{ topic = "/arm/command", field = "data" }}]
camera = {{ name = "wrist", topic = "/arm/wrist/image_raw" }}
[[cameras]]
name = "overhead"
topic = "/overhead/image/compressed"
"""


def protobuf_log(path: Path, episodes: int = 2, seconds: float = 2.0, gap: float = 1.0,
                 size: tuple[int, int] = (8, 8)) -> Log:  # fmt: skip
    """Two arms as ``foxglove.JointStates`` (one message per arm, 40 Hz: joints[].position and .velocity), the left
    arm's camera as ``foxglove.RawImage`` (bgr8, 10 Hz) and a global camera as ``foxglove.CompressedImage`` (JPEG,
    10 Hz), through ``mcap_protobuf.writer.Writer``; episodes apart by ``gap`` s of silence."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer

    h, w = size
    log = Log(path)
    streams = {"/left/joints": 40.0, "/right/joints": 40.0, "/left/camera": 10.0, "/scene/jpeg": 10.0}
    schedule, log.episodes = _schedule(episodes, seconds, gap, streams)
    with open(path, "wb") as f:
        writer = Writer(f)
        for seq, (t, topic, e, j) in enumerate(schedule):
            if topic.endswith("joints"):
                msg = JointStates()
                msg.timestamp.seconds, msg.timestamp.nanos = t // NS, t % NS
                k = 2 if topic.startswith("/right") else 3
                for d in range(k):
                    msg.joints.add(name=f"j{d}", position=0.25 * j + d + 10 * e, velocity=-0.5 * d)
                log.values.setdefault(topic, []).append(
                    (t, np.asarray([0.25 * j + d + 10 * e for d in range(k)] + [-0.5 * d for d in range(k)])))
            else:
                img = frame(h, w, seq)
                log.frames.setdefault(topic, []).append((t, img))
                if topic == "/left/camera":
                    msg = RawImage(frame_id="left", width=w, height=h, encoding="bgr8", step=w * 3,
                                   data=img[:, :, ::-1].tobytes())  # fmt: skip
                else:
                    msg = CompressedImage(frame_id="scene", format="jpeg", data=encode(img, "JPEG"))
                msg.timestamp.seconds, msg.timestamp.nanos = t // NS, t % NS
            writer.write_message(topic, msg, log_time=t, publish_time=t, sequence=seq)
        writer.finish()
    return log


PROTOBUF_MAPPING = """rate = 8.0
[episodes]
by = "gap"
gap = 0.5
[[agents]]
name = "left"
observation = [{ topic = "/left/joints", field = "joints.position" }]
action = [{ topic = "/left/joints", field = "joints.velocity" }]
camera = { name = "left_camera", topic = "/left/camera" }
[[agents]]
name = "right"
observation = [{ topic = "/right/joints", field = "joints.position" },
               { topic = "/right/joints", field = "joints.1.velocity" }]
action = [{ topic = "/right/joints", field = "joints.0.position" }]
[[cameras]]
name = "scene"
topic = "/scene/jpeg"
"""


def hold(messages: list[tuple[int, np.ndarray]], clock: np.ndarray) -> np.ndarray:
    """The latest message at or before each tick (what the import's common clock must give), computed here on its
    own."""
    times = [t for t, _ in messages]
    out = []
    for tick in clock:
        i = max(k for k, t in enumerate(times) if t <= tick)
        out.append(messages[i][1])
    return np.stack(out)


def clock(log: Log, episode: int, rate: float, topics: list[str], next_start: int | None = None) -> np.ndarray:
    """The common clock of one episode: from when every topic has spoken to when the first one stops."""
    inside = {topic: [t for t, _ in (log.values.get(topic) or log.frames[topic])
                      if t >= log.episodes[episode] and (next_start is None or t < next_start)] for topic in topics}
    start, stop = max(v[0] for v in inside.values()), min(v[-1] for v in inside.values())
    ticks = int((stop - start) * rate // NS) + 1
    return start + np.arange(ticks, dtype=np.int64) * round(NS / rate)
