"""OGBench's raw dataset files (``<dataset>.npz`` and ``<dataset>-val.npz``).

Written by OGBench's generators with ``np.savez_compressed``: ``observations`` float32 [T, D], ``actions`` float32
[T, A], ``terminals`` bool [T] (true on the last row of each episode), optionally ``qpos`` and ``qvel``. Row t holds the
observation *before* action t; the last row of an episode has an action but no successor. This module reads the raw
file (the "compact" view of ``ogbench.utils.load_dataset``), so episodes keep all their rows.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.sources import JointControlSource, SourceFile, check_finite, file_identity

REQUIRED_KEYS = ("observations", "actions", "terminals")
FORMAT = "ogbench-npz"


def load_npz(path: Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> JointControlSource:
    """Read and check an OGBench file. ``on_episodes(episode_ends)`` is called as soon as the (small) ``terminals``
    array is read and checked, before the large arrays are decompressed, so callers can start work that needs only
    the episode structure."""
    where = str(path)
    with ThreadPoolExecutor(max_workers=1) as pool:
        identity = pool.submit(file_identity, path, FORMAT)  # hashes the file while numpy decompresses it
        try:
            with np.load(path, allow_pickle=False) as npz:
                missing = [k for k in REQUIRED_KEYS if k not in npz.files]
                if missing:
                    raise MangoError(
                        f"{where}: missing key(s) {', '.join(missing)}; an OGBench file has "
                        f"{', '.join(REQUIRED_KEYS)} (found {', '.join(npz.files) or 'nothing'})"
                    )
                episode_ends = _episode_ends(npz["terminals"], where)
                if on_episodes is not None:
                    on_episodes(episode_ends)
                observations = npz["observations"]
                actions = npz["actions"]
        except MangoError:
            raise
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
            raise MangoError(f"{where}: not a readable .npz file (truncated or corrupt?): {exc}") from None
        files = (identity.result(),)
    return _checked(observations, actions, episode_ends, files, where)


def _episode_ends(terminals: np.ndarray, where: str) -> np.ndarray:
    if terminals.ndim != 1:
        raise MangoError(f"{where}: 'terminals' has shape {terminals.shape}; expected 1 dimension(s)")
    if terminals.shape[0] == 0:
        raise MangoError(f"{where}: holds no rows")
    if terminals.dtype.kind not in "fbiu" or (terminals.dtype.kind != "b" and not np.isin(terminals, (0, 1)).all()):
        raise MangoError(f"{where}: 'terminals' must be 0/1 or bool, got dtype {terminals.dtype}")
    terminals = terminals.astype(bool)
    if not terminals[-1]:
        after = terminals.shape[0] - 1 - int(np.flatnonzero(terminals)[-1]) if terminals.any() else terminals.shape[0]
        raise MangoError(
            f"{where}: the last row is not terminal, so the last episode is incomplete ({after} rows after the last "
            "terminal)"
        )
    return (np.flatnonzero(terminals) + 1).astype(np.int64)


def _checked(
    observations: np.ndarray, actions: np.ndarray, episode_ends: np.ndarray, files: tuple[SourceFile, ...], where: str
) -> JointControlSource:
    if observations.dtype == np.uint8:
        raise MangoError(
            f"{where}: 'observations' are uint8 images (a visual dataset); only state datasets are supported"
        )
    for key, arr in (("observations", observations), ("actions", actions)):
        if arr.ndim != 2:
            raise MangoError(f"{where}: '{key}' has shape {arr.shape}; expected 2 dimension(s)")
        if arr.dtype.kind not in "fiu":
            raise MangoError(f"{where}: '{key}' has dtype {arr.dtype}; expected numbers")
    n = observations.shape[0]
    for key, rows in (("actions", actions.shape[0]), ("terminals", int(episode_ends[-1]))):
        if rows != n:
            raise MangoError(f"{where}: length mismatch: 'observations' has {n} rows but '{key}' has {rows}")
    check_finite(observations, "observations", where)
    check_finite(actions, "actions", where)
    return JointControlSource(
        files=files,
        observations=np.ascontiguousarray(observations, dtype=np.float32),
        actions=np.ascontiguousarray(actions, dtype=np.float32),
        episode_ends=episode_ends,
        where=where,
    )


def dataset_name_of(path: Path) -> tuple[str, str]:
    """OGBench dataset name and split of a file.

    ``antmaze-large-navigate-v0-val.npz`` -> (``antmaze-large-navigate-v0``, ``val``)."""
    stem = path.name.removesuffix(".npz")
    if stem.endswith("-val"):
        return stem.removesuffix("-val"), "val"
    return stem, "train"


def env_id_of(dataset: str) -> str | None:
    """The simulator id OGBench pairs with a dataset: drop the dataset-type token (``antmaze-large-navigate-v0`` ->
    ``antmaze-large-v0``), as ``ogbench.make_env_and_datasets`` does. None if the name is not of that shape."""
    parts = dataset.split("-")
    if len(parts) < 3 or not parts[-1].startswith("v"):
        return None
    return "-".join(parts[:-2] + parts[-1:])
