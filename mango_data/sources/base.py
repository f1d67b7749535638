"""What every source format reads into: the sources' dataclasses, the identity of an input file, the finite-value
check."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.images import resize_frames
from mango_data.numbers import FLOAT32_MAX


@dataclass(frozen=True)
class SourceFile:
    """Identity of one input file, recorded in the manifest: its name as given, its bytes' sha256 and size, its
    format. The resolved path that was read (a symbolic link followed) is kept for messages but not recorded: the
    same bytes in another folder or on another machine give the same manifest."""

    name: str
    sha256: str
    bytes: int
    format: str
    path: str = ""  # the resolved (absolute, links followed) path of what was read; not in the manifest

    def to_json(self) -> dict:
        return {"name": self.name, "sha256": self.sha256, "bytes": self.bytes, "format": self.format}


@dataclass(frozen=True)
class JointControlSource:
    """Episodes of one robot under joint control: a global state and a joint action per row."""

    files: tuple[SourceFile, ...]
    observations: np.ndarray  # float32 [T, D], the source's global observation at row t
    actions: (
        np.ndarray
    )  # float32 [T, A], in the simulator's actuator order; the last row of an episode has no successor
    episode_ends: np.ndarray  # int64 [E], cumulative (exclusive) row index where each episode ends
    where: str  # the file, for error messages


@dataclass(frozen=True)
class Camera:
    """One camera stream of a manipulation source."""

    name: str
    agent: int | None  # index of the agent whose camera it is (``head_camera_agent<i>``); None: a global camera
    height: int
    width: int


class FrameReader:
    """Reads one episode's frames of one camera, uint8 [rows, H, W, 3] (one per dataset row of the episode).
    Implementations hold only paths and names, so they can be sent to worker processes; each process opens the
    files itself."""

    def read(self, camera: str, episode: int) -> np.ndarray:
        raise NotImplementedError

    def read_fitted(self, camera: str, episode: int, size: int, fit: str) -> np.ndarray:
        """The same frames fitted to uint8 [rows, size, size, 3] (``mango_data.images``). Readers that decode frame
        by frame (videos, MCAP logs) override it to fit each frame as it is decoded, so an episode is never held at
        its source resolution: memory is bounded by the output's size, not by what the source declares."""
        return resize_frames(self.read(camera, episode), size, fit)


@dataclass(frozen=True)
class MultiEntitySource:
    """Episodes of several robots (arms), each with its own proprioception, action and camera.

    One row per observation: rows ``valid`` have an action leading to the next row; a row without one (the final
    observation of a ManiSkill trajectory) has a zero action."""

    files: tuple[SourceFile, ...]
    agent_names: tuple[str, ...]  # e.g. panda-0, panda-1 (as the source names them)
    obs: tuple[np.ndarray, ...]  # per agent float32 [R, D_k]: its proprioception
    obs_names: tuple[tuple[str, ...], ...]  # per agent, D_k column names
    actions: tuple[np.ndarray, ...]  # per agent float32 [R, A_k]
    valid: np.ndarray  # bool [R]
    success: np.ndarray  # bool [R]: the task's success flag at this observation (False where the source has none)
    episode_ends: np.ndarray  # int64 [E], cumulative (exclusive)
    cameras: tuple[Camera, ...]
    frames: FrameReader
    env_id: str | None  # the simulator the demos were recorded in, when the source says
    name: str  # a dataset name derived from the file name(s)
    format: str
    where: str  # the file(s), for error messages


open_regular = files.open_regular  # re-exported for the format modules


def file_identity(path: Path, fmt: str) -> SourceFile:
    """The identity of the regular file ``path`` (a FIFO or device is refused unread), with its resolved path."""
    resolved = files.regular_file(path, fmt)
    digest = hashlib.sha256()
    size = 0
    with open_regular(resolved, fmt) as f:
        while block := f.read(8 << 20):
            digest.update(block)
            size += len(block)
    return SourceFile(name=Path(path).name, sha256=digest.hexdigest(), bytes=size, format=fmt, path=str(resolved))


def check_finite(array: np.ndarray, key: str, where: str, offset: int = 0) -> None:
    """A MangoError naming the first row holding NaN or inf, or (for wider floats) a value beyond float32's range,
    which the conversion to float32 would turn into inf. Call it on the source's own values, before any cast.
    ``offset``: the row number of ``array``'s first row (for a block of a larger array)."""
    if array.dtype.kind not in "fc" or array.size == 0:
        return  # integers and bools are finite, and every int64 fits in float32's range
    wide = array.dtype.itemsize > 4 and array.dtype.kind == "f"
    if wide:
        with np.errstate(over="ignore", invalid="ignore"):
            total = float(np.sum(np.abs(array), dtype=array.dtype))
        if total <= FLOAT32_MAX:  # NaN compares false, inf exceeds it: both fall through
            return
    elif np.isfinite(np.sum(array, dtype=np.float64)):  # exact: float32 values cannot overflow a float64 sum
        return
    bad = ~np.isfinite(array)
    flat = bad.reshape(bad.shape[0], -1).any(axis=1) if array.ndim else bad.reshape(1)
    if flat.any():
        raise MangoError(f"{where}: '{key}' holds NaN or inf (first at row {offset + int(np.argmax(flat))})")
    if wide:
        with np.errstate(invalid="ignore"):
            big = np.abs(array) > FLOAT32_MAX
        rows = big.reshape(big.shape[0], -1).any(axis=1) if array.ndim else big.reshape(1)
        if rows.any():
            row = int(np.argmax(rows))
            value = float(np.asarray(array).reshape(array.shape[0] if array.ndim else 1, -1)[row][
                big.reshape(rows.shape[0], -1)[row]][0])
            raise MangoError(f"{where}: '{key}' holds {value:.6g} at row {offset + row}, beyond float32's range "
                             f"(|x| <= {FLOAT32_MAX:.4g}); it would be stored as inf")  # fmt: skip
