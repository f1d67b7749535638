"""Multi-entity conversion: manipulation demonstrations (ManiSkill / RoboFactory, or mapped MCAP logs), as read by
``mango_data.sources``, turned into rows of a Mango dataset, written through ``mango_data.format.writer``.

One row per observation: a ManiSkill trajectory of T actions gives T+1 rows, the last with a zero action and
``data/valid`` false, so the final state (where a successful demo reaches its goal) can be a goal. Per agent k:
``data/agents/k/obs`` its proprioception (qpos ‖ qvel), ``action``, ``goal`` (its obs at ``goal_index``) and
``image`` (its camera at ``--image-size``, fitted by ``--image-fit``, see ``mango_data.images``); global
cameras go to ``data/images/<name>``; ``data/reward`` is [R, N], one goal reward per agent
(``mango_data.relabel.entity_rewards``; ``distance``: within the threshold on the agent's own observation columns).
Image goals are given by ``goal_index``, not copied. See docs/format.md.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.factorization import PER_ROBOT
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
from mango_data.images import DEFAULT_FIT, check_fit, resize_description
from mango_data.recipes import Recipe
from mango_data.relabel import GoalSampling, GoalStages, RewardSpec, entity_rewards, relabel_rows
from mango_data.sources import load_entity_source
from mango_data.sources.base import FrameReader, MultiEntitySource


@dataclass(frozen=True)
class EntityOptions:
    """Everything that decides a manipulation conversion's output (besides the sources)."""

    image_size: int = 64  # S: every camera frame becomes S×S (0: no images)
    image_fit: str = DEFAULT_FIT  # how a non-square frame becomes square: crop, pad or stretch
    seed: int = 0  # seed of the goal relabeling
    goals: GoalSampling = field(default_factory=GoalSampling)
    reward: RewardSpec = field(default_factory=RewardSpec)
    goal_stages: GoalStages | None = None  # the task's sequential goals, as data/stage_goal_index
    shard_rows: int = fmt.DEFAULT_SHARD_ROWS  # not hashed
    workers: int | None = None  # threads decoding and resizing frames, and writing (None: one per CPU); not hashed
    force: bool = False
    resume: bool = False  # reuse the verified shards an interrupted conversion to the same output finished
    env: str | None = None  # the simulator (None: the recipe's, else the one the source names)


def _episode_frames(reader: FrameReader, cameras: tuple[str, ...], episode: int, size: int,
                    fit: str) -> dict[str, np.ndarray]:  # fmt: skip
    """One episode's frames of every camera at ``size``, fitted by ``fit`` (run in a worker thread: PIL and the zarr
    codecs release the GIL)."""
    return {c: reader.read_fitted(c, episode, size, fit) for c in cameras}


class _Frames:
    """Resized frames by row range, read episode by episode (``workers`` threads, a few episodes ahead)."""

    AHEAD = 4  # episodes read ahead per worker

    def __init__(self, src: MultiEntitySource, size: int, fit: str, pool: ThreadPoolExecutor | None,
                 workers: int) -> None:  # fmt: skip
        self.src, self.size, self.fit, self.pool = src, size, fit, pool
        self.ahead = self.AHEAD * workers
        self.cameras = tuple(c.name for c in src.cameras)
        self.ends = src.episode_ends
        self.pending: dict[int, Future] = {}
        self.done: dict[int, dict[str, np.ndarray]] = {}
        self.next_to_submit = 0

    def _get(self, episode: int) -> dict[str, np.ndarray]:
        if episode in self.done:
            return self.done[episode]
        if self.pool is None:
            frames = _episode_frames(self.src.frames, self.cameras, episode, self.size, self.fit)
        else:
            window = episode + self.ahead
            for e in [e for e in self.pending if e < episode]:  # episodes of a shard --resume reused
                self.pending.pop(e).cancel()
            self.next_to_submit = max(self.next_to_submit, episode)
            while self.next_to_submit < min(window, len(self.ends)):
                e = self.next_to_submit
                self.pending[e] = self.pool.submit(_episode_frames, self.src.frames, self.cameras, e, self.size,
                                                   self.fit)  # fmt: skip
                self.next_to_submit += 1
            frames = self.pending.pop(episode).result()
        self.done[episode] = frames
        return frames

    def rows(self, lo: int, hi: int) -> dict[str, np.ndarray]:
        first = int(np.searchsorted(self.ends, lo, side="right"))
        last = int(np.searchsorted(self.ends, hi - 1, side="right"))
        for e in [e for e in self.done if e < first]:
            del self.done[e]
        parts: dict[str, list[np.ndarray]] = {c: [] for c in self.cameras}
        for e in range(first, last + 1):
            start = int(self.ends[e - 1]) if e else 0
            frames = self._get(e)
            a, b = max(lo, start) - start, min(hi, int(self.ends[e])) - start
            for c in self.cameras:
                parts[c].append(frames[c][a:b])
        return {c: np.concatenate(p) for c, p in parts.items()}


def convert_entities(
    sources: list[str | Path] | MultiEntitySource,
    out: str | Path,
    options: EntityOptions,
    recipe: Recipe | None = None,
    progress: Progress | None = None,
    on_shard: ShardEvent | None = None,
) -> dict:
    """Convert manipulation ``sources`` (one ManiSkill .h5, or RoboFactory's per-agent .zarr files, or an already
    read source such as a mapped MCAP log) into a multi-entity Mango dataset at ``out``; returns its manifest.
    Built in a staging directory and renamed; ``options.resume`` and ``on_shard`` as for ``convert``."""
    workers = writer_workers(options.shard_rows, options.workers)
    if options.image_size < 0 or options.image_size > 1024:
        raise MangoError(f"--image-size must lie in 0..1024, got {options.image_size}")
    check_fit(options.image_fit)
    options = replace(options, workers=workers)
    with DatasetWriter.open(out, options.force, options.resume, on_shard) as writer:
        src = sources if isinstance(sources, MultiEntitySource) else load_entity_source(list(sources))
        return _convert(src, writer, options, recipe, progress)


def _agents_json(src: MultiEntitySource, image: bool) -> list[dict]:
    agents, col, acol = [], 0, 0
    cams = {c.agent: c.name for c in src.cameras if c.agent is not None}
    for k, name in enumerate(src.agent_names):
        d, a = src.obs[k].shape[1], src.actions[k].shape[1]
        agents.append({
            "name": name,
            "joints": [],
            "obs_columns": list(range(col, col + d)),
            "obs_names": list(src.obs_names[k]),
            "action_columns": list(range(acol, acol + a)),
            "camera": cams.get(k) if image else None,
        })  # fmt: skip
        col, acol = col + d, acol + a
    return agents


def _convert(
    src: MultiEntitySource,
    writer: DatasetWriter,
    options: EntityOptions,
    recipe: Recipe | None,
    progress: Progress | None,
) -> dict:
    size = options.image_size
    image = size > 0 and bool(src.cameras)
    # the fit is recorded (and hashed) only where it decides the frames: some camera's are not square
    fit = options.image_fit if image and any(c.height != c.width for c in src.cameras) else None
    agents = _agents_json(src, image)
    global_cameras = [c.name for c in src.cameras if c.agent is None] if image else []
    state = np.concatenate(src.obs, axis=1)
    action = np.concatenate(src.actions, axis=1)
    goal_index = relabel_rows(src.episode_ends, options.goals, options.seed)
    reward = entity_rewards(state, goal_index, options.reward, agents)
    stages = options.goal_stages.rows(src.episode_ends, src.success) if options.goal_stages else None

    f32, d, a = np.dtype(np.float32), state.shape[1], action.shape[1]
    arrays: dict[str, ArraySpec] = {
        "data/state": ArraySpec(f32, (d,), lambda b: b.state),
        "data/action": ArraySpec(f32, (a,), lambda b: b.action),
        "data/valid": ArraySpec(np.dtype(bool), (), lambda b: src.valid[b.lo : b.hi]),
        "data/success": ArraySpec(np.dtype(bool), (), lambda b: src.success[b.lo : b.hi]),
        "data/goal_index": ArraySpec(np.dtype(np.int64), (), lambda b: goal_index[b.lo : b.hi]),
        "data/goal": ArraySpec(f32, (d,), lambda b: b.goal),
        "data/reward": ArraySpec(f32, (len(agents),), lambda b: reward[b.lo : b.hi]),
    }
    if stages is not None:
        k_stages = stages.shape[1]
        arrays["data/stage_goal_index"] = ArraySpec(np.dtype(np.int64), (k_stages,), lambda b: stages[b.lo : b.hi])
    u8 = np.dtype(np.uint8)
    for k, agent in enumerate(agents):
        arrays |= agent_views(k, agent["obs_columns"], agent["action_columns"])
        if agent["camera"]:
            arrays[f"data/agents/{k}/image"] = ArraySpec(u8, (size, size, 3), lambda b, c=agent["camera"]: b.images[c])
    for cam in global_cameras:
        arrays[f"data/images/{cam}"] = ArraySpec(u8, (size, size, 3), lambda b, c=cam: b.images[c])
    assert list(arrays) == fmt.multi_entity_array_names(agents, global_cameras, stages is not None)[1:]

    params = {
        "factorization": PER_ROBOT,
        "neighbour_depth": 0,
        "layout": src.format,
        "seed": options.seed,
        "goals": options.goals.to_json(),
        "reward": options.reward.to_json(),
        "image_size": size if image else 0,
        "image_resize": resize_description(fit or "stretch") if image else None,
        **({"image_fit": fit} if fit else {}),
        "global_cameras": global_cameras,
        "goal_stages": options.goal_stages.to_json() if options.goal_stages else None,
    }
    sources = [f.to_json() for f in src.files]
    block_rows = fmt.IMAGE_BLOCK_ROWS if image else fmt.BLOCK_ROWS
    writer.begin("multi-entity", src.episode_ends, arrays, params, agents, sources, options.shard_rows, block_rows,
                 src.where)  # fmt: skip
    pool: ThreadPoolExecutor | None = None
    if image and options.workers > 1:
        pool = ThreadPoolExecutor(options.workers)
    try:
        frames = _Frames(src, size, options.image_fit, pool, options.workers) if image else None

        def block(lo: int, hi: int) -> RowBlock:
            images = frames.rows(lo, hi) if frames is not None else {}
            return RowBlock(state[lo:hi], action[lo:hi], state[goal_index[lo:hi]], lo, hi, images)

        with ThreadPoolExecutor(max_workers=1) as background:
            stats = background.submit(derived_stats, state, action, goal_index, reward, agents)
            writer.append(block, options.workers, progress)
            stats_result = stats.result()
        dataset = {"name": src.name, "split": "train", "env": options.env or (recipe.env if recipe else src.env_id)}
        return writer.close(stats_result, recipe.name if recipe else None, dataset, recipe.name if recipe else None)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
