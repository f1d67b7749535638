"""Fixture builders for the tests: OGBench-format files made by the real simulator, and files written exactly to
OGBench's layout with deliberate defects. Everything is written under the directory the caller passes (tmp_path)."""

from __future__ import annotations

import shutil
from functools import cache
from pathlib import Path

import numpy as np

from mango_data.examples import make_example


@cache
def _simulated(name: str, episodes: int, episode_rows: int, seed: int, root: str) -> Path:
    out = Path(root) / f"{name}.{episodes}x{episode_rows}.s{seed}" / f"{name}.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    return make_example(name, out, episodes=episodes, episode_rows=episode_rows, seed=seed, force=True)


def simulated_npz(
    tmp_root: Path,
    name: str = "antmaze-medium-navigate-v0",
    episodes: int = 6,
    episode_rows: int = 61,
    seed: int = 0,
    dest: Path | None = None,
) -> Path:
    """A small OGBench-format file from the real simulator (simulated once per session into ``tmp_root``); copied to
    ``dest`` when given."""
    path = _simulated(name, episodes, episode_rows, seed, str(tmp_root))
    if dest is None:
        return path
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, dest)
    return dest


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    """Write arrays the way OGBench's generators do (``np.savez_compressed``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def uneven_episodes(path: Path, lengths: list[int], width: int = 29, seed: int = 0) -> Path:
    """An OGBench-layout file with the given episode lengths (values drawn at random; layout exact)."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    terminals = np.zeros(n, dtype=bool)
    terminals[np.cumsum(lengths) - 1] = True
    nq = 15 if width == 29 else 22
    obs = rng.normal(size=(n, width)).astype(np.float32)
    return write_npz(
        path,
        observations=obs,
        actions=rng.uniform(-1, 1, size=(n, 8)).astype(np.float32),
        terminals=terminals,
        qpos=obs[:, :nq],
        qvel=obs[:, nq:],
    )
