"""The LeRobot export's videos (``mango_data.curation.lerobot_export``): the codec and one mp4 per camera per data
file, encoded with PyAV from the kept rows of an image array.

AV1 (PyAV's libsvtav1) in yuv420p with a keyframe every 2 frames, preset 12: LeRobot's own defaults, so LeRobot
(torchcodec or PyAV, with dav1d) and browsers decode it, but crf 23 rather than 30, as Mango's frames are small
(64x64: at most 10/255 off a pixel, 1.5 on average, where crf 30 gives 18 and 1.7). H.264 (libx264, crf 23) where
PyAV lacks SVT-AV1 or the frames are smaller than 32 pixels (SVT-AV1 3.x crashes on them; H.264 needs even sides).
A file's frames have pts 0, 1, ... in a time base of 1/fps, so frame i of an episode is at ``from_timestamp + i / fps``
exactly.
"""

from __future__ import annotations

import hashlib
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format.reader import Dataset
from mango_data.sources import lerobot as layout
from mango_data.sources.lerobot_video import av_module

CODECS = (("libsvtav1", "av1", {"g": "2", "crf": "23", "preset": "12"}), ("libx264", "h264", {"g": "2", "crf": "23"}))
PIX_FMT = "yuv420p"
AV1_MIN_SIDE = 32


def video_codec(side: int | None) -> tuple[str, str, dict]:
    """(PyAV encoder, codec name LeRobot records, options) for frames whose smaller side is ``side``: SVT-AV1 where
    PyAV has it and the frames are at least ``AV1_MIN_SIDE`` (SVT-AV1 3.x, which PyAV 15 bundles, dies of SIGFPE on
    smaller ones), else H.264."""
    av = av_module()
    for encoder, name, options in CODECS:
        if encoder == "libsvtav1" and side is not None and side < AV1_MIN_SIDE:
            continue
        try:
            av.codec.Codec(encoder, "w")
        except Exception:  # PyAV raises assorted errors for an encoder its FFmpeg lacks
            continue
        return encoder, name, dict(options)
    raise MangoError("PyAV's FFmpeg has neither libsvtav1 nor libx264; cannot write LeRobot videos")


def file_location(j: int) -> dict:
    """The ``chunk_index`` and ``file_index`` of the export's ``j``-th data file, and of its videos."""
    return {"chunk_index": j // layout.CHUNKS_SIZE, "file_index": j % layout.CHUNKS_SIZE}


def _image_blocks(ds: Dataset, name: str, keep: np.ndarray):
    """The kept rows of image array ``name``, shard by shard; its checksum is verified once all are read."""
    digest = hashlib.sha256()
    for shard in ds.shards:
        data = np.ascontiguousarray(ds.shard_array(shard, name, verify=False))  # hashed whole below
        digest.update(data.data)
        yield data[keep[shard.row_offset : shard.row_offset + shard.rows]]
    if digest.hexdigest() != ds.manifest["arrays"][name]["sha256"]:
        raise MangoError(f"{ds.root}: array {name} does not match the manifest's checksum; run mango-data validate "
                         "--deep (nothing was exported)")  # fmt: skip


def write_video(ds: Dataset, name: str, key: str, keep: np.ndarray, ends: np.ndarray, plan, fps: int, tmp: Path,
                codec: tuple[str, str, dict]) -> list[np.ndarray]:  # fmt: skip
    """Encode image array ``name``'s kept rows (``keep``: a flag per row of ``ds``; ``ends``: the exported episodes'
    ends) as feature ``key`` into one mp4 per data file of ``plan`` (its (first, end) episodes) under ``tmp``;
    returns each episode's pixel histogram [3, 256]."""
    av = av_module()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration at every encoder start otherwise
    file_of = np.repeat(np.arange(len(plan)), [ends[b - 1] - (ends[a - 1] if a else 0) for a, b in plan])
    episode_of = np.repeat(np.arange(len(ends)), np.diff(ends, prepend=0))
    starts = np.array([ends[a - 1] if a else 0 for a, _ in plan])
    hists = [np.zeros((3, 256), dtype=np.int64) for _ in ends]
    container = stream = None
    current, row = -1, 0

    def close() -> None:
        if container is not None:
            for packet in stream.encode():
                container.mux(packet)
            container.close()

    try:
        for block in _image_blocks(ds, name, keep):
            for img in block:
                j = int(file_of[row])
                if j != current:
                    close()
                    path = tmp / layout.VIDEO_PATH.format(video_key=key, **file_location(j))
                    files.make_dirs(path.parent)
                    container = av.open(str(path), "w")
                    stream = container.add_stream(codec[0], rate=fps, options=codec[2])
                    stream.pix_fmt, stream.width, stream.height = PIX_FMT, img.shape[1], img.shape[0]
                    stream.time_base = Fraction(1, fps)
                    current = j
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                frame.pts = row - int(starts[j])
                for packet in stream.encode(frame):
                    container.mux(packet)
                h = hists[int(episode_of[row])]
                for c in range(3):
                    h[c] += np.bincount(img[..., c].ravel(), minlength=256)
                row += 1
        close()
        container = None
    except av.FFmpegError as exc:
        raise MangoError(f"{tmp}: cannot encode {key} with {codec[0]} ({exc}); nothing was exported") from None
    finally:
        if container is not None:
            container.close()
    assert row == int(ends[-1])
    return hists
