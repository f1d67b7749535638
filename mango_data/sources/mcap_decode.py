"""Decoding the messages of an MCAP robot log, by each channel's ``message_encoding``, with the libraries that define
those encodings: ``json`` (any schema, or none), ``cdr`` (ROS 2, with a ``ros2msg`` schema: ``mcap-ros2-support``,
no ROS install) and ``protobuf`` (a ``protobuf`` FileDescriptorSet schema: ``mcap-protobuf-support``). Any other
encoding is refused by name.

Bounded memory: a message is decoded only if it is at most ``MAX_MESSAGE_BYTES`` (``MAX_IMAGE_MESSAGE_BYTES`` on a
camera topic), and one decoded message is held at a time. The CDR decoder reads a sequence's elements until its
length prefix is reached or the bytes run out, so a prefix claiming 2**32 elements stops at the message's end --
except for an array of messages whose element type reads nothing bounds-checked (only fixed ``uint8[N]`` fields),
which it would build without end; such a schema is refused before any message is decoded.

Field paths (``Stream.field``) are dotted and read JSON objects, ROS 2 messages and protobuf messages alike: a name
is a field, an integer indexes a sequence (``joints.0.position``), and a name applied to a sequence of messages
reads that field of every element in order (``joints.position``). A field must hold a number, a list of numbers or
bytes (``uint8[]``, read as numbers).

Images (``camera = {...}`` in the mapping): ``sensor_msgs/msg/Image`` and ``foxglove.RawImage`` (``rgb8``,
``rgba8``, ``bgr8``, ``bgra8``, ``mono8``; rows of ``step`` bytes, padding dropped; the data must be exactly
``step * height`` bytes), ``sensor_msgs/msg/CompressedImage`` and ``foxglove.CompressedImage`` (JPEG or PNG, the
format read from the bytes, decoded by PIL). Every frame becomes RGB uint8 [H, W, 3].
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import importlib
import io
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError

MAX_MESSAGE_BYTES = 16 << 20  # a message on a numeric topic (a joint state is under a kilobyte)
MAX_IMAGE_MESSAGE_BYTES = 256 << 20  # a message on a camera topic (a 4K rgba8 frame is 33 MB)
MAX_FRAME_PIXELS = 1 << 26  # width * height of one decoded frame (8192 x 8192)
ENCODINGS = ("json", "cdr", "protobuf")
RAW_IMAGES = ("sensor_msgs/msg/Image", "sensor_msgs/Image", "foxglove.RawImage")
COMPRESSED_IMAGES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage", "foxglove.CompressedImage")
PIXELS = {"rgb8": (3, [0, 1, 2]), "rgba8": (4, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "bgra8": (4, [2, 1, 0]),
          "mono8": (1, [0, 0, 0])}  # fmt: skip
PIL_FORMATS = ["JPEG", "PNG"]
PIL_MODES = ("1", "L", "LA", "P", "PA", "RGB", "RGBA", "CMYK", "YCbCr")  # 8 bits a channel: convert("RGB") is exact


def _library(module: str, package: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MangoError(f"{what} needs {package} ({module.split('.')[0]}), which is not installed: "
                         f"pip install {package}") from None  # fmt: skip


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


class Decoders:
    """The decoders of one file's channels, made on first use (the schema checked once)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.by_channel: dict[int, object] = {}
        self.factories: dict[str, object] = {}

    def decode(self, schema, channel, message, limit: int = MAX_MESSAGE_BYTES) -> object:
        decode = self.by_channel.get(channel.id)
        if decode is None:
            decode = self.by_channel[channel.id] = self._make(schema, channel)
        where = f"{self.path}: the message on {channel.topic} at log time {message.log_time} ns"
        if len(message.data) > limit:
            raise MangoError(f"{where} is {len(message.data):,} bytes, more than the {limit:,} Mango decodes")
        if channel.message_encoding == "json":
            return files.parse_json(message.data, where)
        try:
            return decode(message.data)
        except Exception as exc:  # the libraries' errors: struct, UnicodeDecode, DecodeError...
            raise MangoError(f"{where} cannot be decoded as {channel.message_encoding} ({_first_line(exc)}; "
                             "truncated or corrupt?)") from None  # fmt: skip

    def _make(self, schema, channel):
        encoding, topic = channel.message_encoding, channel.topic
        if encoding == "json":
            return True
        if encoding not in ENCODINGS:
            raise MangoError(f"{self.path}: channel {topic} is {encoding!r}-encoded; Mango reads "
                             f"{', '.join(ENCODINGS)} (JSON, ROS 2 CDR, protobuf) MCAP messages")  # fmt: skip
        want = {"cdr": "ros2msg", "protobuf": "protobuf"}[encoding]
        if schema is None or schema.encoding != want:
            got = "no schema" if schema is None else f"a {schema.encoding!r} schema"
            raise MangoError(f"{self.path}: channel {topic} is {encoding}-encoded with {got}; Mango decodes "
                             f"{encoding} with a {want!r} schema")  # fmt: skip
        where = f"{self.path}: the {want} schema {schema.name!r} of channel {topic}"
        if encoding == "cdr":
            factory = self._factory("mcap_ros2.decoder", "mcap-ros2-support", f"{topic} (ROS 2 CDR)")
            try:
                with contextlib.redirect_stderr(io.StringIO()):  # rosidl's parser prints its error, then raises it
                    check_ros2_schema(schema.name, schema.data.decode("utf-8"), where)
            except MangoError:
                raise
            except Exception as exc:
                raise MangoError(f"{where} cannot be parsed ({_first_line(exc)})") from None
        else:
            factory = self._factory("mcap_protobuf.decoder", "mcap-protobuf-support", f"{topic} (protobuf)")
        try:
            with contextlib.redirect_stderr(io.StringIO()):  # the error is the one line below, not a print too
                decode = factory.decoder_for(encoding, schema)
        except Exception as exc:
            raise MangoError(f"{where} cannot be parsed ({_first_line(exc)})") from None
        if decode is None:
            raise MangoError(f"{where} is not one the {encoding} decoder reads")
        return decode

    def _factory(self, module: str, package: str, what: str):
        if module not in self.factories:
            self.factories[module] = _library(module, package, f"{self.path}: reading {what}").DecoderFactory()
        return self.factories[module]


def check_ros2_schema(name: str, text: str, where: str) -> None:
    """Refuse a ros2msg schema with an array of messages whose elements may decode without one bounds-checked read
    (the decoder would build such an array for as long as its length prefix claims, past the message's end)."""
    dynamic = _library("mcap_ros2._dynamic", "mcap-ros2-support", where)
    defs = {"builtin_interfaces/Time": dynamic.TimeDefinition, "builtin_interfaces/Duration": dynamic.TimeDefinition}
    dynamic._for_each_msgdef(name, text, lambda full, short, d: defs.update({full: d, short: d}))
    checked: dict[str, bool] = {}

    def reads(key: str) -> bool:  # decoding one value of this message type makes a bounds-checked read
        if key not in checked:
            checked[key] = True  # a type inside itself recurses until the decoder fails
            d = defs.get(key)
            checked[key] = d is None or not d.fields or any(field_reads(f.type) for f in d.fields)
        return checked[key]

    def field_reads(t) -> bool:
        if t.is_array and not t.is_fixed_size_array():
            return True  # a uint32 length prefix
        if t.is_primitive_type():
            return not (t.is_array and t.type in ("uint8", "byte"))  # a fixed byte array is a slice, unchecked
        return reads(f"{t.pkg_name}/{t.type}")

    for d in list(defs.values()):
        for f in d.fields:
            t = f.type
            if t.is_array and not t.is_primitive_type() and not reads(f"{t.pkg_name}/{t.type}"):
                raise MangoError(f"{where}: field {f.name!r} is an array of {t.pkg_name}/{t.type}, which decodes "
                                 "without reading a checked value; refusing it (its length could make the decoder "
                                 "run without end)")  # fmt: skip


# ---- field paths ----


def _is_sequence(x: object) -> bool:
    return isinstance(x, Sequence) and not isinstance(x, str | bytes | bytearray)


def _names(x: object) -> list[str]:
    if isinstance(x, dict):
        return [str(k) for k in x]
    if hasattr(x, "DESCRIPTOR") and hasattr(x, "ListFields"):  # a protobuf message
        return [f.name for f in x.DESCRIPTOR.fields]
    slots = getattr(type(x), "__slots__", None)  # a ROS 2 message (mcap-ros2-support's classes)
    return list(slots) if isinstance(slots, list | tuple) and hasattr(x, "_type") else []


def _child(x: object, part: str, path: str, where: str) -> object:
    if _is_sequence(x) and part.isdigit():
        if int(part) >= len(x):
            raise MangoError(f"{where}: field {path!r}: index {part} of a sequence of {len(x)}")
        return x[int(part)]
    if isinstance(x, dict):
        if part in x:
            return x[part]
    elif part in _names(x):
        return getattr(x, part)
    raise MangoError(f"{where}: no field {path!r} in a message ({', '.join(_names(x)) or type(x).__name__})")


def _walk(x: object, parts: list[str], path: str, where: str) -> list:
    for i, part in enumerate(parts):
        if _is_sequence(x) and not part.isdigit():  # the field of every element of a repeated message
            return [v for item in x for v in _walk(item, parts[i:], path, where)]
        x = _child(x, part, path, where)
    if isinstance(x, bytes | bytearray):
        return list(x)
    return list(x) if _is_sequence(x) else [x]


def field_values(payload: object, path: str, where: str) -> list[float]:
    """The numbers at the dotted ``path`` of a decoded message (JSON, ROS 2 or protobuf)."""
    values = _walk(payload, path.split("."), path, where)
    if not values or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        raise MangoError(f"{where}: field {path!r} is not a number or a list of numbers")
    try:
        return [float(v) for v in values]
    except OverflowError:
        raise MangoError(f"{where}: field {path!r} holds an integer too large for a float") from None


# ---- images ----


def image_kind(schema_name: str, where: str) -> str:
    if schema_name in RAW_IMAGES:
        return "raw"
    if schema_name in COMPRESSED_IMAGES:
        return "compressed"
    raise MangoError(f"{where}: its schema {schema_name!r} is not an image (one of "
                     f"{', '.join(RAW_IMAGES + COMPRESSED_IMAGES)})")  # fmt: skip


def _get(payload: object, name: str, where: str) -> object:
    return _child(payload, name, name, where)


def _data(payload: object, where: str) -> bytes:
    data = _get(payload, "data", where)
    if isinstance(data, str):  # Foxglove's JSON encoding of bytes
        try:
            return base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise MangoError(f"{where}: its image data is not base64") from None
    if isinstance(data, bytes | bytearray):
        return bytes(data)
    raise MangoError(f"{where}: its image data is not bytes")


def _dimension(payload: object, name: str, where: str) -> int:
    x = _get(payload, name, where)
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise MangoError(f"{where}: image {name} {x!r} is not a size")
    return x


def _raw_layout(payload: object, where: str) -> tuple[int, int, int, str]:
    """(height, width, step, encoding), the data's length checked against them before anything is allocated."""
    h, w, step = (_dimension(payload, k, where) for k in ("height", "width", "step"))
    encoding = _get(payload, "encoding", where)
    if encoding not in PIXELS:
        raise MangoError(f"{where}: image encoding {encoding!r} is not one Mango reads ({', '.join(PIXELS)})")
    channels = PIXELS[encoding][0]
    if not 0 < w * h <= MAX_FRAME_PIXELS:
        raise MangoError(f"{where}: a {w}x{h} image (Mango reads 1 to {MAX_FRAME_PIXELS:,} pixels)")
    if step < w * channels:
        raise MangoError(f"{where}: image step {step} is less than width {w} x {channels} bytes ({encoding})")
    size = len(_data(payload, where))
    if size != step * h:
        raise MangoError(f"{where}: a {w}x{h} {encoding} image of step {step} holds {step * h:,} bytes, its data "
                         f"{size:,}")  # fmt: skip
    return h, w, step, encoding


def _compressed(payload: object, where: str):
    from PIL import Image, UnidentifiedImageError

    data = _data(payload, where)
    try:
        with warnings.catch_warnings():  # Pillow warns (on stderr) of a large image, and raises past twice that
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data), formats=PIL_FORMATS)
    except (Image.DecompressionBombWarning, Image.DecompressionBombError):
        w, h = _declared_size(data)
        size = f"{w}x{h} pixels" if w and h else "more pixels than Pillow opens"
        raise MangoError(f"{where}: its compressed image declares {size}, more than the {MAX_FRAME_PIXELS:,} Mango "
                         "decodes (a decompression bomb?)") from None  # fmt: skip
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise MangoError(f"{where}: its compressed image is not a readable JPEG or PNG ({_first_line(exc)})") from None
    w, h = im.size
    if not 0 < w * h <= MAX_FRAME_PIXELS:
        raise MangoError(f"{where}: a {w}x{h} image (Mango reads 1 to {MAX_FRAME_PIXELS:,} pixels)")
    if im.mode not in PIL_MODES:
        raise MangoError(f"{where}: a {im.format} image of mode {im.mode!r}; Mango reads 8-bit images "
                         f"({', '.join(PIL_MODES)})")  # fmt: skip
    return im


def _declared_size(data: bytes) -> tuple[int, int]:
    """(width, height) a PNG or JPEG header declares, read without Pillow (which refuses to open a huge one)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    at = 2
    while data[:2] == b"\xff\xd8" and at + 9 <= len(data) and data[at] == 0xFF:
        marker, length = data[at + 1], int.from_bytes(data[at + 2 : at + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame: height, then width
            return int.from_bytes(data[at + 7 : at + 9], "big"), int.from_bytes(data[at + 5 : at + 7], "big")
        at += 2 + length
    return 0, 0


def frame_size(payload: object, kind: str, where: str) -> tuple[int, int]:
    """(height, width) of a camera message, its layout checked (a compressed image's header only)."""
    if kind == "raw":
        return _raw_layout(payload, where)[:2]
    w, h = _compressed(payload, where).size
    return h, w


def frame_pixels(payload: object, kind: str, where: str) -> np.ndarray:
    """A camera message's frame, RGB uint8 [H, W, 3]."""
    if kind == "raw":
        h, w, step, encoding = _raw_layout(payload, where)
        channels, order = PIXELS[encoding]
        rows = np.frombuffer(_data(payload, where), np.uint8).reshape(h, step)[:, : w * channels]
        return np.ascontiguousarray(rows.reshape(h, w, channels)[:, :, order])
    im = _compressed(payload, where)
    try:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as exc:
        raise MangoError(f"{where}: its {im.format} image cannot be decoded ({_first_line(exc)}; truncated or "
                         "corrupt?)") from None  # fmt: skip
