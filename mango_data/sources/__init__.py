"""Source formats. Each format is known in exactly one module (``sources/<format>.py``)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError


@dataclass(frozen=True)
class SourceFile:
    """Identity of one input file, recorded in the manifest."""

    name: str
    sha256: str
    bytes: int
    format: str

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


def file_identity(path: Path, fmt: str) -> SourceFile:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(8 << 20):
            digest.update(block)
            size += len(block)
    return SourceFile(name=path.name, sha256=digest.hexdigest(), bytes=size, format=fmt)


def load_source(path: str | Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> JointControlSource:
    """Read a source file, picking its format from the name. ``on_episodes(episode_ends)`` is called as soon as the
    episode structure is known (before the large arrays are read)."""
    path = Path(path)
    if not path.exists():
        raise MangoError(f"{path}: no such file")
    if path.is_dir():
        raise MangoError(f"{path}: is a directory; expected an OGBench .npz file")
    if path.suffix == ".npz":
        from mango_data.sources.ogbench import load_npz

        return load_npz(path, on_episodes)
    raise MangoError(f"{path}: unknown source format {path.suffix!r}; expected an OGBench .npz file")


def check_finite(array: np.ndarray, key: str, where: str) -> None:
    """A MangoError naming the first row holding NaN or inf."""
    if np.isfinite(np.sum(array, dtype=np.float64)):  # exact: float32 values cannot overflow a float64 sum
        return
    bad = ~np.isfinite(array)
    if bad.any():
        row = int(np.argmax(bad.reshape(bad.shape[0], -1).any(axis=1)))
        raise MangoError(f"{where}: '{key}' holds NaN or inf (first at row {row})")
