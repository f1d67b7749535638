"""The 47 MangoBench recipes (``manifests/recipes.toml``): 45 locomotion tasks (OGBench dataset x factorization)
and the two RoboFactory manipulation tasks."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

from mango_data import files
from mango_data.errors import MangoError
from mango_data.relabel import GoalSampling


@dataclass(frozen=True)
class Recipe:
    name: str  # e.g. "antmaze-large-stitch-2x4d"
    dataset: str  # OGBench dataset name, e.g. "antmaze-large-stitch-v0"; the file is <dataset>.npz
    env: str  # simulator id used for evaluation, e.g. "antmaze-large-v0"
    factorization: str
    family: str  # navigate | stitch | explore: which of OGBench's hyperparameter families applies
    episodes: int  # episodes in the training file
    episode_rows: int  # rows per episode in the training file
    discount: float
    learner: dict[str, float]  # OGBench's per-dataset learner overrides
    kind: str = "locomotion"  # locomotion (an OGBench .npz) | manipulation (a RoboFactory .h5)
    image_size: int = 0  # manipulation: camera frames resized to this size
    goal_stages: str | None = None  # manipulation: --goal-stages of the task's sequential goals

    @property
    def source_file(self) -> str:
        return f"{self.dataset}.h5" if self.kind == "manipulation" else f"{self.dataset}.npz"

    @property
    def goals(self) -> GoalSampling:
        """OGBench's value-goal mix with this dataset's discount."""
        return GoalSampling(discount=self.discount)

    @property
    def rows(self) -> int:
        return self.episodes * self.episode_rows


@cache
def recipes() -> dict[str, Recipe]:
    text = resources.files("mango_data.manifests").joinpath("recipes.toml").read_text()
    data = files.parse_toml(text, "mango_data/manifests/recipes.toml")
    out = {}
    for dataset, spec in data["datasets"].items():
        for fact in data["factorizations"]:
            name = f"{dataset.removesuffix('-v0')}-{fact}"
            out[name] = Recipe(
                name=name,
                dataset=dataset,
                env=spec["env"],
                factorization=fact,
                family=spec["family"],
                episodes=spec["episodes"],
                episode_rows=spec["episode_rows"],
                discount=spec["discount"],
                learner=dict(spec["learner"]),
            )
    for name, spec in data.get("manipulation", {}).items():
        out[name] = Recipe(
            name=name,
            dataset=spec["dataset"],
            env=spec["env"],
            factorization="per-robot",
            family=spec["family"],
            episodes=spec["episodes"],
            episode_rows=0,
            discount=spec["discount"],
            learner={},
            kind="manipulation",
            image_size=spec["image_size"],
            goal_stages=spec["goal_stages"],
        )
    return out


def get_recipe(name: str) -> Recipe:
    try:
        return recipes()[name]
    except KeyError:
        close = [n for n in recipes() if name.split("-")[0] in n][:6]
        hint = f" (e.g. {', '.join(close)})" if close else ""
        raise MangoError(f"unknown recipe {name!r}; `mango-data recipes` lists the 47 recipes{hint}") from None


DEFAULT_SOURCE_DIR = "~/.ogbench/data"
DEFAULT_MANIPULATION_DIR = "data/h5_data"  # where RoboFactory's pipeline keeps <TaskName>.h5
OGBENCH_HOST = ("rail.eecs.berkeley.edu", 443)


def _network_allows() -> bool:
    if os.environ.get("MANGO_OFFLINE"):
        return False
    try:
        with socket.create_connection(OGBENCH_HOST, timeout=3):
            return True
    except OSError:
        return False


def find_source(recipe: Recipe, source_dir: str | Path | None = None, split: str = "train") -> Path:
    """``<dataset>.npz`` (or ``<dataset>-val.npz``) in ``source_dir``.

    If absent, OGBench's downloader fetches it when the network allows (never when ``MANGO_OFFLINE`` is set)."""
    if recipe.kind == "manipulation":
        directory = Path(source_dir or DEFAULT_MANIPULATION_DIR).expanduser()
        path = directory / recipe.source_file
        if path.exists():
            return path
        raise MangoError(
            f"{path}: not found; RoboFactory's demos are generated, not downloaded: run its motion planner "
            f"(`python script/generate_data.py --config configs/table/<task>.yaml --num {recipe.episodes}`) and "
            f"place {recipe.source_file} with its .json in {directory}, or pass --source-dir DIR"
        )
    directory = Path(source_dir or DEFAULT_SOURCE_DIR).expanduser()
    filename = f"{recipe.dataset}{'-val' if split == 'val' else ''}.npz"
    path = directory / filename
    if path.exists():
        return path
    if _network_allows():
        import ogbench

        ogbench.download_datasets([recipe.dataset], dataset_dir=str(directory))
        if path.exists():
            return path
    raise MangoError(
        f"{path}: not found and it cannot be downloaded here; place OGBench's {filename} "
        f"(from OGBench's dataset server, as `ogbench.download_datasets(['{recipe.dataset}'])` fetches it) in "
        f"{directory}, or pass --source-dir DIR"
    )
