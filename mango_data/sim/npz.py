"""OGBench's dataset file: the arrays of a simulated dataset, written as OGBench's generators write them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mango_data import files

KEYS = ("observations", "actions", "terminals", "qpos", "qvel")  # what an OGBench locomotion file holds


def save_ogbench_npz(out: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as OGBench's generators do (``np.savez_compressed``), to a temporary name beside ``out`` that
    is renamed at the end, so ``out`` is never partial."""
    files.make_dirs(out.parent)
    fd, tmp = files.temporary_file(out, suffix=".npz")  # the umask's permissions, not mkstemp's 0600
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
