"""Converting a source file into a Mango dataset (format v1)."""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zarr

from mango_data import __version__, files
from mango_data import format as fmt
from mango_data.errors import MangoError
from mango_data.factorization import AgentColumns, Factorization, load_factorization
from mango_data.publish import RemoteTarget, finish, prepare_output
from mango_data.recipes import Recipe
from mango_data.relabel import GoalSampling, RewardSpec, goal_reward, relabel_rows
from mango_data.sources import load_source
from mango_data.sources.ogbench import dataset_name_of, env_id_of
from mango_data.staging import ShardEvent, Staging

Progress = Callable[[int, int], None]  # (bytes done, bytes total)
STATS_BLOCK_ROWS = 1 << 16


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


@dataclass(frozen=True)
class ArraySpec:
    """A logical (all-shard) array, produced block by block from global row ranges."""

    dtype: np.dtype
    tail: tuple[int, ...]
    rows: Callable[[_RowBlock], np.ndarray]  # this array's rows of a block

    def row_bytes(self) -> int:
        return int(np.dtype(self.dtype).itemsize * int(np.prod(self.tail, dtype=np.int64)))


@dataclass(frozen=True)
class _Shard:
    index: int
    row_offset: int
    rows: int
    episode_ends: np.ndarray  # global, exclusive


def convert(
    source: str | Path,
    out: str | Path,
    options: ConvertOptions,
    recipe: Recipe | None = None,
    progress: Progress | None = None,
    on_shard: ShardEvent | None = None,
) -> dict:
    """Convert ``source`` into a Mango dataset at ``out`` and return its manifest.

    The output is built in a staging directory beside ``out`` (``mango_data.staging``) and renamed into place at
    the end, so a failure leaves nothing at ``out``; with ``options.resume`` the shards an interrupted conversion
    finished there are reused once verified. ``on_shard(index, "reused" | "written")`` reports each shard.
    """
    if options.shard_rows < 1:
        raise MangoError(f"--shard-rows must be >= 1, got {options.shard_rows}")
    if options.workers is not None and options.workers < 1:
        raise MangoError(f"--workers must be >= 1, got {options.workers}")
    options = replace(options, workers=options.workers or min(8, os.cpu_count() or 1))
    fact = load_factorization(options.factorization, options.neighbour_depth)
    check_resume(out, options.resume)
    out, target = prepare_output(out, options.force)
    background = ThreadPoolExecutor(max_workers=1)  # relabeling, then stats, overlap reading and writing
    try:
        with staged(out, target, options.resume, on_shard) as staging:
            return _convert(source, out, options, fact, recipe, progress, target, background, staging)
    finally:
        background.shutdown(wait=True, cancel_futures=True)
        if target is not None:
            files.remove_tree(out.parent)  # the upload build directory prepare_output made


def _convert(
    source: str | Path,
    out: Path,
    options: ConvertOptions,
    fact: Factorization,
    recipe: Recipe | None,
    progress: Progress | None,
    target: RemoteTarget | None,
    background: ThreadPoolExecutor,
    staging: Staging,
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
        reward_spec = replace(reward_spec, columns=layout.goal_xy)
    shards = plan_shards(src.episode_ends, options.shard_rows, src.where)

    n = src.observations.shape[0]
    goal_index = relabeling[0].result()
    reward = goal_reward(np.arange(n, dtype=np.int64), goal_index, reward_spec, src.observations)
    valid = np.ones(n, dtype=bool)
    valid[src.episode_ends - 1] = False
    arrays = _joint_control_arrays(agents, src.observations.shape[1], src.actions.shape[1], goal_index, reward, valid)

    params = {
        "factorization": fact.name,
        "neighbour_depth": fact.neighbour_depth,
        "layout": layout.name,
        "seed": options.seed,
        "goals": options.goals.to_json(),
        "reward": reward_spec.to_json(),
    }
    dataset_name, split = dataset_name_of(Path(source))
    agents_json = [a.to_json() for a in agents]
    sources = [f.to_json() for f in src.files]
    staging.begin(conversion_record("joint-control", sources, params, agents_json, arrays, fmt.BLOCK_ROWS, shards))
    stats = background.submit(derived_stats, src.observations, src.actions, goal_index, reward, agents)
    obs, act = src.observations, src.actions

    def block(lo: int, hi: int) -> _RowBlock:
        return _RowBlock(obs[lo:hi], act[lo:hi], obs[goal_index[lo:hi]], lo, hi)

    shard_entries, logical = write_shards(
        staging.dataset, shards, src.episode_ends, arrays, block, fmt.BLOCK_ROWS, options.workers, progress, staging
    )
    dataset = {"name": dataset_name, "split": split, "env": recipe.env if recipe else env_id_of(dataset_name)}
    manifest = make_manifest("joint-control", recipe.name if recipe else out.name, params, agents_json, logical,
                             shard_entries, stats.result(), len(src.episode_ends), dataset,
                             recipe.name if recipe else None, sources)  # fmt: skip
    finish(staging.dataset, out, manifest, target, options.force)
    return manifest


def check_resume(out: str | Path, resume: bool) -> None:
    """``--resume`` needs a local output: a URL's dataset is built in a temporary directory no later run finds."""
    if resume and "://" in str(out):
        raise MangoError(f"{out}: --resume needs a local --out (output to a URL is built in a temporary directory)")


@contextmanager
def staged(out: Path, target: RemoteTarget | None, resume: bool, on_shard: ShardEvent | None) -> Iterator[Staging]:
    """The staging directory of a conversion to ``out``, removed when the conversion is published or fails
    (a failed ``resume`` keeps it, to be resumed again); an interrupted conversion leaves it for ``--resume``."""
    staging = Staging.temporary(out.parent, out.name) if target is not None else Staging.for_output(out, resume)
    staging.on_shard = on_shard
    try:
        yield staging
    except OSError as exc:  # the filesystem refused a write: a full disk, a read-only directory, a quota
        staging.release() if resume else staging.remove()
        raise write_error(out, exc, resume) from None
    except Exception:
        staging.release() if resume else staging.remove()
        raise
    except BaseException:  # KeyboardInterrupt, SystemExit: interrupted, not failed
        staging.release() if staging.resumable else staging.remove()
        raise
    staging.remove()


def write_error(out: Path | str, exc: OSError, kept: bool = False) -> MangoError:
    """A write that the filesystem refused, as one line naming the output (and the file, when the OS says)."""
    what = f" ({exc.filename})" if exc.filename else ""
    left = "what was finished is kept for --resume" if kept else "nothing was left behind"
    return MangoError(f"{out}: cannot be written{what}: {exc.strerror or exc}; {left}")


def conversion_record(
    kind: str,
    sources: list[dict],
    params: dict,
    agents: list[dict],
    arrays: dict[str, ArraySpec],
    block_rows: int,
    shards: list[_Shard],
) -> dict:
    """What a conversion is, for ``--resume`` to check that it continues the same one: everything its shards'
    bytes depend on."""
    return {
        "kind": kind,
        "tool": {"name": "mango-data", "version": __version__},
        "source": [{k: v for k, v in s.items() if k != "path"} for s in sources],  # the same bytes moved: the same
        "params": params,
        "agents": agents,
        "arrays": {name: [spec.dtype.name, list(spec.tail)] for name, spec in arrays.items()},
        "block_rows": block_rows,
        "shards": [[s.row_offset, s.rows, len(s.episode_ends)] for s in shards],
    }


def make_manifest(
    kind: str,
    name: str,
    params: dict,
    agents: list[dict],
    logical: dict[str, dict],
    shard_entries: list[dict],
    stats: dict,
    episodes: int,
    dataset: dict,
    recipe: str | None,
    sources: list[dict],
) -> dict:
    """The manifest of a dataset whose shards are written (``logical``: the arrays' {shape, dtype, sha256})."""
    manifest = {
        "format": fmt.FORMAT,
        "format_version": fmt.FORMAT_VERSION,
        "name": name,
        "content_sha256": "",
        "kind": kind,
        "rows": sum(e["rows"] for e in shard_entries),
        "episodes": episodes,
        "dataset": dataset,
        "recipe": recipe,
        "source": sources,
        "tool": {"name": "mango-data", "version": __version__},
        "params": params,
        "agents": agents,
        "arrays": logical,
        "shards": shard_entries,
        "stats": stats,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    manifest["content_sha256"] = fmt.manifest_content_sha256(manifest)
    return manifest


def plan_shards(episode_ends: np.ndarray, shard_rows: int, where: str) -> list[_Shard]:
    """Pack whole episodes, in order, into as few shards of at most ``shard_rows`` rows as greedy packing needs,
    balanced so that no shard is a small tail (1,001,000 rows at 1,000,000 become two shards of about 500,000)."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    lengths = episode_ends - starts
    too_long = np.flatnonzero(lengths > shard_rows)
    if too_long.size:
        e = int(too_long[0])
        raise MangoError(
            f"{where}: episode {e} has {int(lengths[e])} rows, more than --shard-rows {shard_rows}; "
            "shards hold whole episodes, so raise --shard-rows"
        )

    def pack(limit: int) -> list[tuple[int, int]]:
        out, first = [], 0
        while first < len(episode_ends):
            offset = int(starts[first])
            last = max(first + 1, int(np.searchsorted(episode_ends, offset + limit, side="right")))
            out.append((first, last))
            first = last
        return out

    groups = pack(shard_rows)
    total = int(episode_ends[-1])
    target = -(-total // len(groups))  # try to balance at the same shard count
    while target < shard_rows:
        balanced = pack(target)
        if len(balanced) == len(groups):
            groups = balanced
            break
        target += max(1, int(lengths.max()) // 2)
    shards = []
    for i, (first, last) in enumerate(groups):
        offset = int(starts[first])
        shards.append(_Shard(i, offset, int(episode_ends[last - 1]) - offset, episode_ends[first:last]))
    return shards


@dataclass(frozen=True)
class _RowBlock:
    """Global rows ``lo .. hi`` of a joint-control source, with the goal rows gathered once for every array."""

    state: np.ndarray
    action: np.ndarray
    goal: np.ndarray
    lo: int
    hi: int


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
        oc, ac = np.array(agent.obs_columns), np.array(agent.action_columns)
        arrays[f"data/agents/{k}/obs"] = ArraySpec(f32, (len(oc),), lambda b, c=oc: np.take(b.state, c, axis=1))
        arrays[f"data/agents/{k}/action"] = ArraySpec(f32, (len(ac),), lambda b, c=ac: np.take(b.action, c, axis=1))
        arrays[f"data/agents/{k}/goal"] = ArraySpec(f32, (len(oc),), lambda b, c=oc: np.take(b.goal, c, axis=1))
    assert list(arrays) == names[1:]
    return arrays


def write_shards(
    root: Path,
    shards: list[_Shard],
    episode_ends: np.ndarray,
    arrays: dict[str, ArraySpec],
    make_block: Callable[[int, int], object],
    block_rows: int,
    workers: int,
    progress: Progress | None,
    staging: Staging | None = None,
) -> tuple[list[dict], dict[str, dict]]:
    """Write every shard; return the manifest's shard entries and the logical arrays' {shape, dtype, sha256}.

    All arrays advance together in blocks of ``block_rows`` rows (one zarr shard file each): ``make_block(lo, hi)``
    builds what the arrays' ``rows`` read (e.g. the goal rows, gathered once per block). Two stages overlap: this
    thread builds and hashes block i+1 (in row order, so hashes do not depend on ``workers``) while ``workers``
    threads hand block i to zarr, which compresses its chunks in its own threads. At most two blocks are in
    memory.

    With ``staging`` (``root`` is ``staging.dataset``), a shard an interrupted run finished is reused when it verifies
    (``_reuse``), and each shard written gets its completion record."""
    n = int(episode_ends[-1])
    total = sum(a.row_bytes() for a in arrays.values()) * n
    done = 0
    logical = {name: hashlib.sha256() for name in arrays}
    ends_hash = hashlib.sha256(np.ascontiguousarray(episode_ends, dtype=np.int64).data)

    def store(z: zarr.Array, local_lo: int, data: np.ndarray) -> None:
        z[local_lo : local_lo + data.shape[0]] = data

    entries = []
    with (
        warnings.catch_warnings(),
        zarr.config.set({"array.write_empty_chunks": True}),
        ThreadPoolExecutor(max_workers=workers) as pool,
    ):
        warnings.simplefilter("ignore", category=UserWarning)  # zarr: consolidated metadata is not in the v3 spec
        for shard in shards:
            path = fmt.shard_path(shard.index)
            local_ends = (shard.episode_ends - shard.row_offset).astype(np.int64)
            if staging is not None:
                reused = _reuse(staging, shard, local_ends, arrays, block_rows, logical)
                if reused is not None:
                    entries.append(reused)
                    staging.record_reused(shard.index)
                    done += sum(a.row_bytes() for a in arrays.values()) * shard.rows
                    if progress is not None:
                        progress(done, total)
                    continue
                staging.forget(shard.index)
            group = zarr.open_group(str(root / path), mode="w-", zarr_format=3)
            group.attrs.update(
                {"format": fmt.FORMAT, "format_version": fmt.FORMAT_VERSION, "row_offset": shard.row_offset}
            )
            group.create_array(fmt.EPISODE_ENDS, data=local_ends, compressors=fmt.compressors())
            zs = {name: _create(group, name, spec, shard.rows, block_rows) for name, spec in arrays.items()}
            hashes = {name: hashlib.sha256() for name in arrays}
            in_flight: list = []
            for local_lo in range(0, shard.rows, block_rows):
                lo = shard.row_offset + local_lo
                hi = min(lo + block_rows, shard.row_offset + shard.rows)
                block = make_block(lo, hi)
                datas = {
                    name: np.ascontiguousarray(spec.rows(block), dtype=spec.dtype) for name, spec in arrays.items()
                }
                for name, data in datas.items():
                    hashes[name].update(data.data)
                    logical[name].update(data.data)
                for f in in_flight:
                    f.result()
                in_flight = [pool.submit(store, zs[name], local_lo, data) for name, data in datas.items()]
                done += sum(d.nbytes for d in datas.values())
                if progress is not None:
                    progress(done, total)
            for f in in_flight:
                f.result()
            zarr.consolidate_metadata(str(root / path))
            shard_arrays = {
                fmt.EPISODE_ENDS: {
                    "shape": [len(local_ends)],
                    "dtype": "int64",
                    "sha256": hashlib.sha256(local_ends.data).hexdigest(),
                }
            }
            for name, spec in arrays.items():
                shard_arrays[name] = {
                    "shape": [shard.rows, *spec.tail],
                    "dtype": spec.dtype.name,
                    "sha256": hashes[name].hexdigest(),
                }
            entries.append(
                {
                    "path": path,
                    "rows": shard.rows,
                    "episodes": len(shard.episode_ends),
                    "row_offset": shard.row_offset,
                    "arrays": shard_arrays,
                }
            )
            if staging is not None:
                staging.done(shard.index, entries[-1])
    out = {fmt.EPISODE_ENDS: {"shape": [len(episode_ends)], "dtype": "int64", "sha256": ends_hash.hexdigest()}}
    for name, spec in arrays.items():
        out[name] = {"shape": [n, *spec.tail], "dtype": spec.dtype.name, "sha256": logical[name].hexdigest()}
    return entries, out


def _reuse(
    staging: Staging,
    shard: _Shard,
    local_ends: np.ndarray,
    arrays: dict[str, ArraySpec],
    block_rows: int,
    logical: dict,  # name -> the running sha256 of the logical array
) -> dict | None:
    """The manifest entry of ``shard`` as an interrupted run finished it, if it is the shard this run would write
    and every array decodes to the checksum its completion record holds; the logical hashes then advance over its
    stored values. None (nothing advanced) otherwise."""
    record = staging.finished(shard.index)
    if record is None:
        return None
    entry = record["entry"]
    expected = {fmt.EPISODE_ENDS: ([len(local_ends)], "int64")}
    expected |= {name: ([shard.rows, *spec.tail], spec.dtype.name) for name, spec in arrays.items()}
    try:
        if (entry["rows"], entry["episodes"], entry["row_offset"]) != (shard.rows, len(local_ends), shard.row_offset):
            return None
        if list(entry["arrays"]) != list(expected) or any(
            (a["shape"], a["dtype"]) != expected[name] for name, a in entry["arrays"].items()
        ):
            return None
        if entry["arrays"][fmt.EPISODE_ENDS]["sha256"] != hashlib.sha256(local_ends.data).hexdigest():
            return None
        group = zarr.open_group(str(staging.dataset / entry["path"]), mode="r", zarr_format=3)
        if group.attrs.get("row_offset") != shard.row_offset:
            return None
        advanced = {}
        for name, (shape, dtype) in expected.items():
            z = group[name]
            if list(z.shape) != shape or z.dtype != np.dtype(dtype):
                return None
            digest = hashlib.sha256()
            running = logical[name].copy() if name in logical else None
            for lo in range(0, shape[0], block_rows):
                data = np.ascontiguousarray(z[lo : lo + block_rows])
                digest.update(data.data)
                if running is not None:
                    running.update(data.data)
            if digest.hexdigest() != entry["arrays"][name]["sha256"]:
                return None
            if running is not None:
                advanced[name] = running
    except Exception:  # a damaged or partial shard fails to open or decode in assorted ways: write it again
        return None
    logical.update(advanced)
    return entry


def _create(group: zarr.Group, name: str, spec: ArraySpec, rows: int, block_rows: int) -> zarr.Array:
    """A time-chunked array: chunks of about ``TARGET_CHUNK_BYTES``, one zarr shard file per ``block_rows`` rows."""
    chunk = min(fmt.chunk_rows(spec.row_bytes()), block_rows)
    return group.create_array(
        name,
        shape=(rows, *spec.tail),
        dtype=spec.dtype,
        chunks=(chunk, *spec.tail),
        shards=(block_rows, *spec.tail),
        compressors=fmt.compressors(),
        fill_value=0,
    )


class _ColumnStats:
    """Per-column (weighted) sums in float64, accumulated block by block in a fixed order."""

    def __init__(self) -> None:
        self.count = 0.0
        self.total: np.ndarray | float = 0.0
        self.total_sq: np.ndarray | float = 0.0
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None

    def add(self, b: np.ndarray, weight: np.ndarray | None = None) -> None:
        """Add a float64 block [rows, columns]; ``weight`` counts how often each row occurs."""
        if weight is None:
            self.count += b.shape[0]
            self.total = self.total + b.sum(0)
            self.total_sq = self.total_sq + np.einsum("ij,ij->j", b, b)
        else:
            keep = weight > 0
            if not keep.any():
                return
            w = weight.astype(np.float64)
            self.count += float(w.sum())
            self.total = self.total + np.einsum("i,ij->j", w, b)
            self.total_sq = self.total_sq + np.einsum("i,ij,ij->j", w, b, b)
            b = b[keep]
        mn, mx = b.min(0), b.max(0)
        self.lo = mn if self.lo is None else np.minimum(self.lo, mn)
        self.hi = mx if self.hi is None else np.maximum(self.hi, mx)

    def result(self) -> dict[str, np.ndarray]:
        mean = np.asarray(self.total) / self.count
        std = np.sqrt(np.maximum(np.asarray(self.total_sq) / self.count - mean * mean, 0.0))
        assert self.lo is not None and self.hi is not None
        return {"mean": mean, "std": std, "min": self.lo, "max": self.hi}


def derived_stats(state: np.ndarray, action: np.ndarray, goal_index: np.ndarray, reward: np.ndarray, agents) -> dict:
    """Per-column mean/std/min/max of the float arrays, over fixed blocks (independent of sharding and workers).

    ``data/goal`` = ``state[goal_index]``, so its stats are the state's weighted by how often each row is a goal.
    ``agents`` are manifest agent entries or anything with ``obs_columns`` and ``action_columns``; their arrays'
    stats are column picks."""
    n = state.shape[0]
    goal_weight = np.bincount(goal_index, minlength=n)
    acc = {name: _ColumnStats() for name in ("data/state", "data/action", "data/goal", "data/reward")}
    for lo in range(0, n, STATS_BLOCK_ROWS):
        hi = min(lo + STATS_BLOCK_ROWS, n)
        block = state[lo:hi].astype(np.float64)
        acc["data/state"].add(block)
        acc["data/goal"].add(block, goal_weight[lo:hi])
        acc["data/action"].add(action[lo:hi].astype(np.float64))
        acc["data/reward"].add(reward[lo:hi].astype(np.float64).reshape(hi - lo, -1))
    base = {name: a.result() for name, a in acc.items()}

    def pick(s: dict, cols) -> dict:
        return {k: v[list(cols)] for k, v in s.items()}

    out = dict(base)
    for k, agent in enumerate(agents):
        obs, act = (agent["obs_columns"], agent["action_columns"]) if isinstance(agent, dict) else (
            agent.obs_columns, agent.action_columns)  # fmt: skip
        out[f"data/agents/{k}/obs"] = pick(base["data/state"], obs)
        out[f"data/agents/{k}/action"] = pick(base["data/action"], act)
        out[f"data/agents/{k}/goal"] = pick(base["data/goal"], obs)
    if reward.ndim == 1:
        out["data/reward"] = {k: float(v[0]) for k, v in out["data/reward"].items()}
    return {name: {k: np.asarray(v).tolist() for k, v in st.items()} for name, st in out.items()}
