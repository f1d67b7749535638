"""Source formats: reading them, never writing. Each format is known in exactly one module (``sources/<format>.py``:
``ogbench``, ``maniskill``, ``robofactory``, ``mcap``, ``minari``, and ``mango_mcap`` for MCAP files Mango
exported); what they read into is ``sources.base``. Turning what they read into a dataset's rows is
``mango_data.convert``'s job."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.sources.base import JointControlSource, MultiEntitySource

MANIPULATION_SUFFIXES = (".h5", ".zarr")


def is_robot_recording(layout: object) -> bool:
    """Whether a dataset whose ``params.layout`` is ``layout`` was recorded from robots rather than simulated: a
    LeRobot dataset, or MCAP robot logs. Such a dataset names no simulator unless its conversion was told one
    (``--env``, or the mapping's ``env``), and that is expected: Mango's ``eval`` and ``plot`` know OGBench's and
    ManiSkill's simulators only."""
    from mango_data.sources.lerobot import FORMAT as LEROBOT
    from mango_data.sources.mcap import FORMAT as MCAP

    return layout in (LEROBOT, MCAP)


def is_manipulation_source(path: str | Path) -> bool:
    """A ManiSkill / RoboFactory trajectory file (.h5) or RoboFactory Diffusion Policy zarr."""
    return Path(path).suffix in MANIPULATION_SUFFIXES


def load_entity_source(paths: list[str | Path]) -> MultiEntitySource:
    """Read a manipulation source: one ManiSkill/RoboFactory ``.h5`` (with its ``.json``), or RoboFactory's
    per-agent Diffusion Policy zarr files given together."""
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise MangoError(f"{p}: no such file")
        if p.suffix == ".h5":
            files.regular_file(p, "a ManiSkill trajectory .h5")
    suffixes = {p.suffix for p in paths}
    if suffixes == {".h5"}:
        if len(paths) != 1:
            raise MangoError(f"{', '.join(map(str, paths))}: convert one trajectory .h5 file at a time")
        from mango_data.sources.maniskill import load_h5

        return load_h5(paths[0])
    if suffixes == {".zarr"}:
        from mango_data.sources.robofactory import load_dp_zarr

        return load_dp_zarr(paths)
    raise MangoError(
        f"{', '.join(map(str, paths))}: expected one ManiSkill .h5 file or RoboFactory's per-agent .zarr files"
    )


def load_source(path: str | Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> JointControlSource:
    """Read a source file, picking its format from the name. ``on_episodes(episode_ends)`` is called as soon as the
    episode structure is known (before the large arrays are read)."""
    path = Path(path)
    if path.suffix == ".npz":
        files.regular_file(path, "an OGBench .npz file")
        from mango_data.sources.ogbench import load_npz

        return load_npz(path, on_episodes)
    if path.is_dir():
        from mango_data.sources.minari import is_minari_dir, load_minari_joint

        if is_minari_dir(path):
            return load_minari_joint(path, on_episodes)
    if not path.exists():
        raise MangoError(f"{path}: no such file")
    if path.is_dir():
        raise MangoError(f"{path}: is a directory; expected an OGBench .npz file or a Minari dataset directory")
    raise MangoError(f"{path}: unknown source format {path.suffix!r}; expected an OGBench .npz file")
