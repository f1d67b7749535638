"""Joint-control conversion: an OGBench source's arrays (read by ``mango_data.sources.ogbench``) turned into rows of a
Mango dataset (format v1/v2), written through ``mango_data.format.writer``."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.factorization import AgentColumns, Factorization, load_factorization
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats
from mango_data.format.writer import (
    ArraySpec,
    DatasetWriter,
    Progress,
    RowBlock,
    ShardEvent,
    agent_views,
    writer_workers,
)
from mango_data.recipes import Recipe
from mango_data.relabel import GoalSampling, RewardSpec, goal_reward, relabel_rows
from mango_data.sources import load_source
from mango_data.sources.ogbench import dataset_name_of, env_id_of


@dataclass(frozen=True)
class ConvertOptions:
    """Everything that decides a conversion's output (besides the source)."""

    factorization: str  # name of a factorization in manifests/factorizations (2x4, 2x4d, 4x2)
    neighbour_depth: int = 0  # add the angles of joints this many edges away from an agent's own (0: none)
    seed: int = 0  # seed of the goal relabeling
    goals: GoalSampling = field(default_factory=GoalSampling)
    reward: RewardSpec = field(default_factory=RewardSpec)
    shard_rows: int = fmt.DEFAULT_SHARD_ROWS  # at most this many rows per shard (whole episodes); not hashed
    workers: int | None = None  # threads handing blocks to zarr (None: one per CPU); not hashed
    force: bool = False  # replace an existing Mango dataset at the output
    resume: bool = False  # reuse the verified shards an interrupted conversion to the same output finished
    env: str | None = None  # the simulator (None: the recipe's, else OGBench's pairing by the file name, if any)



def convert(
    source: str | Path,
    out: str | Path,
    options: ConvertOptions,
    recipe: Recipe | None = None,
    progress: Progress | None = None,
    on_shard: ShardEvent | None = None,
) -> dict:
    """Convert ``source`` into a Mango dataset at ``out`` and return its manifest.

    The output is built in a staging directory beside ``out`` (``mango_data.format.staging``) and renamed into place at
    the end, so a failure leaves nothing at ``out``; with ``options.resume`` the shards an interrupted conversion
    finished there are reused once verified. ``on_shard(index, "reused" | "written")`` reports each shard.
    """
    options = replace(options, workers=writer_workers(options.shard_rows, options.workers))
    fact = load_factorization(options.factorization, options.neighbour_depth)
    background = ThreadPoolExecutor(max_workers=1)  # relabeling, then stats, overlap reading and writing
    try:
        with DatasetWriter.open(out, options.force, options.resume, on_shard) as writer:
            return _convert(source, writer, options, fact, recipe, progress, background)
    finally:
        background.shutdown(wait=True, cancel_futures=True)


def _convert(
    source: str | Path,
    writer: DatasetWriter,
    options: ConvertOptions,
    fact: Factorization,
    recipe: Recipe | None,
    progress: Progress | None,
    background: ThreadPoolExecutor,
) -> dict:
    relabeling: list[Future] = []

    def on_episodes(episode_ends: np.ndarray) -> None:
        relabeling.append(background.submit(relabel_rows, episode_ends, options.goals, options.seed))

    src = load_source(source, on_episodes)
    layout = fact.layout_for_width(src.observations.shape[1], src.where)
    if src.actions.shape[1] != len(fact.actuators):
        raise MangoError(
            f"{src.where}: actions have {src.actions.shape[1]} columns but factorization {fact.name!r} "
            f"controls {len(fact.actuators)} actuators ({', '.join(fact.actuators)})"
        )
    agents = fact.agent_columns(layout)
    reward_spec = options.reward
    if reward_spec.kind == "distance" and not reward_spec.columns:
        if not layout.goal_xy:
            raise MangoError(f"{src.where}: the {layout.name} layout has no position columns (goal_xy), so --reward "
                             "distance does not apply; use --reward index")  # fmt: skip
        reward_spec = replace(reward_spec, columns=layout.goal_xy)

    n = src.observations.shape[0]
    goal_index = relabeling[0].result()
    reward = goal_reward(np.arange(n, dtype=np.int64), goal_index, reward_spec, src.observations)
    valid = np.ones(n, dtype=bool)
    valid[src.episode_ends - 1] = False
    arrays = _joint_control_arrays(agents, src.observations.shape[1], src.actions.shape[1], goal_index, reward, valid)

    params = {
        "factorization": fact.name,
        "neighbour_depth": fact.neighbour_depth,
        **({} if fact.shipped else {"factorization_definition": fact.definition}),  # a user's file, recorded whole
        "layout": layout.name,
        "seed": options.seed,
        "goals": options.goals.to_json(),
        "reward": reward_spec.to_json(),
    }
    dataset_name, split = dataset_name_of(Path(source))
    agents_json = [a.to_json() for a in agents]
    sources = [f.to_json() for f in src.files]
    writer.begin("joint-control", src.episode_ends, arrays, params, agents_json, sources, options.shard_rows,
                 fmt.BLOCK_ROWS, src.where)  # fmt: skip
    stats = background.submit(derived_stats, src.observations, src.actions, goal_index, reward, agents)
    obs, act = src.observations, src.actions

    def block(lo: int, hi: int) -> RowBlock:
        return RowBlock(obs[lo:hi], act[lo:hi], obs[goal_index[lo:hi]], lo, hi)

    writer.append(block, options.workers, progress)
    env = options.env or (recipe.env if recipe else env_id_of(dataset_name))
    return writer.close(stats.result(), recipe.name if recipe else None, {"name": dataset_name, "split": split,
                        "env": env}, recipe.name if recipe else None)  # fmt: skip


def _joint_control_arrays(
    agents: tuple[AgentColumns, ...],
    d: int,
    a: int,
    goal_index: np.ndarray,
    reward: np.ndarray,
    valid: np.ndarray,
) -> dict[str, ArraySpec]:
    f32, names = np.dtype(np.float32), fmt.joint_control_array_names(len(agents))
    arrays = {
        "data/state": ArraySpec(f32, (d,), lambda b: b.state),
        "data/action": ArraySpec(f32, (a,), lambda b: b.action),
        "data/valid": ArraySpec(np.dtype(bool), (), lambda b: valid[b.lo : b.hi]),
        "data/goal_index": ArraySpec(np.dtype(np.int64), (), lambda b: goal_index[b.lo : b.hi]),
        "data/goal": ArraySpec(f32, (d,), lambda b: b.goal),
        "data/reward": ArraySpec(f32, (), lambda b: reward[b.lo : b.hi]),
    }
    for k, agent in enumerate(agents):
        arrays |= agent_views(k, agent.obs_columns, agent.action_columns)
    assert list(arrays) == names[1:]
    return arrays
