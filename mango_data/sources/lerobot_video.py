"""LeRobot's mp4 files: an episode's frames of one camera, decoded with PyAV (``mango_data.sources.lerobot`` reads
where they are). Episodes follow each other in a file; frame i of an episode is the one at ``from_timestamp + i / fps``
(within LeRobot's default tolerance, 1e-4 s). Frames must have the size info.json declares, and a file holding fewer
frames than the episode needs (truncated) or that FFmpeg cannot decode is one line naming it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mango_data import sizes
from mango_data.errors import MangoError, one_line
from mango_data.images import check_fit, fit_frame
from mango_data.sources.base import FrameReader, open_regular

TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s between a frame's timestamp and the query


def av_module():
    try:
        import av
    except ImportError:
        raise MangoError("PyAV is not installed: pip install 'mango[lerobot]' (pyarrow and PyAV read and write "
                         "LeRobot datasets)") from None  # fmt: skip
    return av


def decode_frames(path: str, start_s: float, length: int, fps: float, size: tuple[int, int], what: str,
                  fitted: tuple[int, str] | None = None) -> np.ndarray:  # fmt: skip
    """``length`` RGB frames [length, H, W, 3] of the mp4 ``path`` from ``start_s`` seconds, one every 1/fps s (each
    within ``TOLERANCE_S`` of its time), or a MangoError naming the file. With ``fitted`` (S, fit) each frame is
    fitted to S×S as it is decoded (``mango_data.images.fit_frame``), and only [length, S, S, 3] is held."""
    av = av_module()
    h, w = size
    oh, ow = (fitted[0], fitted[0]) if fitted else (h, w)
    got = np.zeros(length, dtype=bool)
    with open_regular(path, "a LeRobot video file") as f:
        try:
            with av.open(f, "r") as container:
                if not container.streams.video:
                    raise MangoError(f"{path}: has no video stream ({what})")
                stream = container.streams.video[0]
                declared = (stream.codec_context.height, stream.codec_context.width)
                if declared != (h, w):  # before a frame is decoded: a header may declare a huge frame
                    raise MangoError(f"{path}: its video is {declared[0]}x{declared[1]}; info.json says {h}x{w}")
                sizes.check_memory(length * oh * ow * 3, path, f"{what}: {length:,} frames of {oh}x{ow}")
                out = np.empty((length, oh, ow, 3), dtype=np.uint8)
                if start_s > 0:
                    container.seek(int(start_s / stream.time_base), stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    t = float(frame.pts * stream.time_base) - start_s
                    k = round(t * fps)
                    if k >= length:
                        break
                    if k < 0 or abs(t - k / fps) > TOLERANCE_S:
                        continue
                    if (frame.height, frame.width) != (h, w):
                        raise MangoError(f"{path}: frames are {frame.height}x{frame.width}; info.json says {h}x{w}")
                    pixels = frame.to_ndarray(format="rgb24")
                    out[k] = pixels if fitted is None else fit_frame(pixels, *fitted)
                    got[k] = True
        except MangoError:
            raise
        except (av.FFmpegError, OSError, ValueError) as exc:
            detail = " ".join(str(getattr(exc, "strerror", None) or "").split()) or one_line(exc)
            raise MangoError(f"{path}: cannot be decoded (truncated or corrupt?): {detail}") from None
    if not got.all():
        raise MangoError(f"{path}: holds {int(got.sum())} of the {length} frames {what} needs from {start_s:.4g} s "
                         "(truncated?)")  # fmt: skip
    return out


@dataclass(frozen=True)
class LeRobotFrames(FrameReader):
    """Frames of each camera's video feature, episode by episode (holds only paths and numbers)."""

    keys: dict[str, str]  # camera name -> video feature key
    videos: dict[str, tuple[tuple[str, ...], tuple[float, ...]]]  # key -> per episode (mp4 path, from_timestamp)
    lengths: tuple[int, ...]
    fps: float
    sizes: dict[str, tuple[int, int]]  # key -> (height, width)

    def read(self, camera: str, episode: int) -> np.ndarray:
        return self._decoded(camera, episode, None)

    def read_fitted(self, camera: str, episode: int, size: int, fit: str) -> np.ndarray:
        return self._decoded(camera, episode, (size, check_fit(fit, "image fit")))

    def _decoded(self, camera: str, episode: int, fitted: tuple[int, str] | None) -> np.ndarray:
        key = self.keys[camera]
        paths, starts = self.videos[key]
        return decode_frames(paths[episode], starts[episode], self.lengths[episode], self.fps, self.sizes[key],
                             f"episode {episode} of {key!r}", fitted)  # fmt: skip
