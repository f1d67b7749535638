"""Conversion: a source's arrays turned into the rows of a Mango dataset, written through ``mango_data.format.writer``.

Reading each source format is ``mango_data.sources``' job (one module per format); here each kind of dataset has its
converter: ``joint`` (OGBench: one robot split into agents by a factorization), ``entities`` (ManiSkill, RoboFactory
and mapped MCAP logs: one agent per robot, with cameras; ``images`` resizes their frames), ``batch`` (many recipes at
once, serially or as Ray tasks). ``convert_sources`` is ``mango-data convert``: it decides from the sources (and the
recipe) which converter applies and which options apply to it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mango_data import files
from mango_data.convert.batch import convert_pattern
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.errors import MangoError
from mango_data.factorization import PER_ROBOT
from mango_data.format import spec as fmt
from mango_data.format.writer import Progress, write_arrays
from mango_data.images import DEFAULT_FIT
from mango_data.recipes import Recipe, find_source, get_recipe
from mango_data.relabel import GoalSampling, GoalStages, RewardSpec
from mango_data.sources import is_manipulation_source
from mango_data.sources.lerobot import is_lerobot_dir, load_lerobot
from mango_data.sources.mango_lerobot import export_mark, read_mango_lerobot
from mango_data.sources.mango_mcap import read_mango_mcap
from mango_data.sources.mcap import read_mapped_mcap
from mango_data.sources.minari import dataset_dir as minari_dataset_dir
from mango_data.sources.minari import env_id as minari_env_id
from mango_data.sources.minari import is_minari_dir, load_minari_entity


@dataclass(frozen=True)
class ConvertRequest:
    """What ``mango-data convert`` was asked, option by option (None: not given, so the recipe's or the default)."""

    sources: tuple[Path, ...] = ()
    out: str = ""
    factorization: str | None = None
    recipe: str | None = None  # a recipe's name, or a pattern of names (converted one by one, or as Ray tasks)
    source_dir: Path | None = None
    split: str = "train"
    seed: int = 0
    shard_rows: int = fmt.DEFAULT_SHARD_ROWS
    workers: int | None = None
    force: bool = False
    resume: bool = False
    neighbour_depth: int = 0
    p_cur: float = GoalSampling.p_cur  # the relabeling and reward defaults are GoalSampling's and RewardSpec's
    p_traj: float = GoalSampling.p_traj
    p_rand: float = GoalSampling.p_rand
    offsets: str = "geometric" if GoalSampling.geometric else "uniform"
    discount: float | None = None
    reward_kind: str = RewardSpec.kind
    reward_hit: float = RewardSpec.hit
    reward_miss: float = RewardSpec.miss
    reward_threshold: float = RewardSpec.threshold
    image_size: int | None = None
    image_fit: str | None = None  # crop, pad or stretch [default: crop]
    goal_stages: str | None = None
    mapping: Path | None = None
    env: str | None = None  # the simulator the data comes from [default: the recipe's, or the file name's]
    executor: str | None = None
    address: str | None = None


@dataclass
class Converted:
    """One conversion's manifest and each shard's event ("reused" or "written"), or a recipe pattern's outcomes."""

    manifest: dict | None = None
    shard_events: list[str] = field(default_factory=list)
    outcomes: list[dict] | None = None  # per recipe: {"recipe", "out", "status": done | exists | failed, ...}


def convert_sources(request: ConvertRequest, progress: Progress | None = None,
                    log: Callable[[dict], None] | None = None) -> Converted:  # fmt: skip
    """Convert what ``request`` names: an OGBench .npz (joint control), manipulation sources (a ManiSkill /
    RoboFactory .h5, RoboFactory's .zarr files), MCAP files (a Mango export, or robot logs with a mapping), a recipe's
    file, or every recipe a pattern matches (``log`` hears each one's outcome as it ends)."""
    r = request
    if r.env is not None:
        files.component(r.env, "--env")
    if r.recipe and (r.executor or any(c in r.recipe for c in "*?[")):
        _refuse_per_recipe_options(r)
        return Converted(outcomes=convert_pattern(r.recipe, r.out, r.source_dir, r.split, r.seed, r.shard_rows,
                                                  r.workers, r.force, r.resume, r.executor or "serial", r.address,
                                                  log))  # fmt: skip
    if r.executor or r.address:
        raise MangoError("--executor and --address apply to a --recipe pattern, e.g. --recipe 'antmaze-*'")
    rec, factorization, sources = None, r.factorization, r.sources
    if r.recipe:
        rec = get_recipe(r.recipe)
        if factorization and factorization != rec.factorization:
            raise MangoError(f"recipe {rec.name} uses factorization {rec.factorization}, not {factorization}")
        factorization = rec.factorization
        if not sources:
            sources = (find_source(rec, r.source_dir, r.split),)
    if not sources:
        raise MangoError("give a SOURCE file or --recipe NAME")
    discount = r.discount if r.discount is not None else (rec.discount if rec else GoalSampling.discount)
    goals = GoalSampling(r.p_cur, r.p_traj, r.p_rand, r.offsets == "geometric", discount)
    reward = RewardSpec(r.reward_kind, r.reward_hit, r.reward_miss, r.reward_threshold)
    done = Converted()

    def on_shard(index: int, event: str) -> None:
        done.shard_events.append(event)

    if any(is_lerobot_dir(s) for s in sources):
        done.manifest = _convert_lerobot(r, sources, _entity_options(r, rec, goals, reward), rec, progress, on_shard)
    elif any(is_minari_dir(s) for s in sources):
        done.manifest = _convert_minari(r, sources, factorization, goals, reward, rec, progress, on_shard)
    elif any(Path(s).suffix == ".mcap" for s in sources):
        paths = [Path(s) for s in sources]
        if r.mapping is None:
            if r.env:
                raise MangoError("--env applies to conversions; a Mango export keeps its own env")
            if r.image_fit:
                raise MangoError("--image-fit applies to conversions; a Mango export keeps its own frames")
            done.manifest = import_mango_mcap(paths, r.out, r.force, r.resume)
        else:
            options = EntityOptions(image_size=r.image_size if r.image_size is not None else 64,
                                    image_fit=r.image_fit or DEFAULT_FIT, seed=r.seed, goals=goals, reward=reward,
                                    shard_rows=r.shard_rows, workers=r.workers, force=r.force, resume=r.resume,
                                    env=r.env)  # fmt: skip
            done.manifest = convert_entities(read_mapped_mcap(paths, r.mapping), r.out, options, progress=progress,
                                             on_shard=on_shard)  # fmt: skip
    elif (rec is not None and rec.kind == "manipulation") or any(is_manipulation_source(s) for s in sources):
        if factorization not in (None, PER_ROBOT):
            raise MangoError(f"manipulation sources have one agent per robot; drop --factorization {factorization}")
        done.manifest = convert_entities(list(sources), r.out, _entity_options(r, rec, goals, reward), recipe=rec,
                                         progress=progress, on_shard=on_shard)  # fmt: skip
    else:
        if r.image_size is not None or r.image_fit is not None or r.goal_stages:
            raise MangoError("--image-size, --image-fit and --goal-stages apply to manipulation sources (.h5, .zarr, "
                             "MCAP robot logs, LeRobot datasets)")
        if len(sources) != 1:
            raise MangoError(f"{', '.join(map(str, sources))}: convert one OGBench .npz file at a time")
        if not factorization:
            raise MangoError("give --factorization (2x4, 2x4d, 4x2 for the ant; 2x1 for the point mass) or "
                             "--recipe NAME")
        options = ConvertOptions(factorization=factorization, neighbour_depth=r.neighbour_depth, seed=r.seed,
                                 goals=goals, reward=reward, shard_rows=r.shard_rows, workers=r.workers,
                                 force=r.force, resume=r.resume, env=r.env)  # fmt: skip
        done.manifest = convert(sources[0], r.out, options, recipe=rec, progress=progress, on_shard=on_shard)
    return done


def import_mango_mcap(paths: list[Path], out: str | Path, force: bool = False, resume: bool = False) -> dict:
    """The dataset an MCAP file that Mango exported holds, written again at ``out``: the same arrays and params give
    the same ``content_sha256``."""
    if len(paths) != 1:
        raise MangoError("import one Mango-exported .mcap at a time (or give --mapping for robot logs)")
    if resume:
        raise MangoError(f"{paths[0]}: --resume applies to conversions, not to importing a Mango export")
    base, arrays, ends = read_mango_mcap(paths[0])
    return write_arrays(out, arrays, ends, base, force=force)


def _convert_lerobot(r: ConvertRequest, sources, options: EntityOptions, rec: Recipe | None, progress,
                     on_shard) -> dict:  # fmt: skip
    """A LeRobot v3 directory: one Mango exported is imported (its arrays and params kept, ``write_arrays``); any
    other is converted as one robot with its cameras (``mango_data.sources.lerobot``)."""
    if len(sources) != 1:
        raise MangoError(f"{', '.join(map(str, sources))}: convert one LeRobot dataset directory at a time")
    if r.factorization not in (None, PER_ROBOT) or r.mapping:
        raise MangoError("--factorization and --mapping do not apply to a LeRobot dataset (one agent per robot)")
    if export_mark(sources[0]) is None:
        return convert_entities(load_lerobot(sources[0]), r.out, options, recipe=rec, progress=progress,
                                on_shard=on_shard)  # fmt: skip
    given = [o for o, v in (("--env", r.env), ("--resume", r.resume), ("--image-size", r.image_size),
                            ("--image-fit", r.image_fit), ("--goal-stages", r.goal_stages)) if v]  # fmt: skip
    if given:
        raise MangoError(f"{sources[0]}: {', '.join(given)} apply to conversions; a Mango export keeps its own")
    base, arrays, ends = read_mango_lerobot(sources[0])
    return write_arrays(r.out, arrays, ends, base, force=r.force)


def _convert_minari(r: ConvertRequest, sources, factorization: str | None, goals: GoalSampling, reward: RewardSpec,
                    rec: Recipe | None, progress, on_shard) -> dict:  # fmt: skip
    """A Minari dataset directory: with ``--factorization``, the ant split into agents (``joint``: its observations
    in OGBench's ant layout); without, one agent (``entities``). See ``mango_data.sources.minari``."""
    if len(sources) != 1:
        raise MangoError(f"{', '.join(map(str, sources))}: convert one Minari dataset directory at a time")
    if r.mapping or r.image_size is not None or r.image_fit or r.goal_stages:
        raise MangoError("--mapping, --image-size, --image-fit and --goal-stages do not apply to a Minari dataset")
    root = minari_dataset_dir(sources[0])
    if factorization in (None, PER_ROBOT):
        return convert_entities(load_minari_entity(root), r.out, _entity_options(r, rec, goals, reward), recipe=rec,
                                progress=progress, on_shard=on_shard)  # fmt: skip
    env = r.env or minari_env_id(root)
    options = ConvertOptions(factorization=factorization, neighbour_depth=r.neighbour_depth, seed=r.seed, goals=goals,
                             reward=reward, shard_rows=r.shard_rows, workers=r.workers, force=r.force,
                             resume=r.resume, env=env)  # fmt: skip
    return convert(root, r.out, options, recipe=rec, progress=progress, on_shard=on_shard)


def _entity_options(r: ConvertRequest, rec: Recipe | None, goals: GoalSampling, reward: RewardSpec) -> EntityOptions:
    stages = r.goal_stages or (rec.goal_stages if rec else None)
    return EntityOptions(
        image_size=r.image_size if r.image_size is not None else (rec.image_size if rec else 64),
        image_fit=r.image_fit or DEFAULT_FIT, seed=r.seed, goals=goals, reward=reward,
        goal_stages=GoalStages.parse(stages) if stages else None,
        shard_rows=r.shard_rows, workers=r.workers, force=r.force, resume=r.resume, env=r.env,
    )  # fmt: skip


def _refuse_per_recipe_options(r: ConvertRequest) -> None:
    """A recipe pattern converts each recipe with its own settings: options that would override them are refused."""
    d = ConvertRequest()  # the defaults
    given = dict(sources=r.sources, factorization=r.factorization, neighbour_depth=r.neighbour_depth,
                 p_cur=r.p_cur != d.p_cur, p_traj=r.p_traj != d.p_traj, p_rand=r.p_rand != d.p_rand,
                 offsets=r.offsets != d.offsets, discount=r.discount, reward=r.reward_kind != d.reward_kind,
                 reward_hit=r.reward_hit != d.reward_hit, reward_miss=r.reward_miss != d.reward_miss,
                 image_size=r.image_size, image_fit=r.image_fit, goal_stages=r.goal_stages, mapping=r.mapping,
                 env=r.env)  # fmt: skip
    extra = [k for k, v in given.items() if v]
    if extra:
        raise MangoError(f"--recipe {r.recipe!r} converts each recipe with its own settings; drop "
                         f"{', '.join('SOURCES' if k == 'sources' else '--' + k.replace('_', '-') for k in extra)}")
