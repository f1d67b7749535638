"""Converting a source file into a Mango dataset (format v1)."""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import tempfile
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zarr

from mango_data import __version__
from mango_data import format as fmt
from mango_data.errors import MangoError
from mango_data.factorization import AgentColumns, load_factorization
from mango_data.recipes import Recipe
from mango_data.relabel import GoalSampling, RewardSpec, episode_last_rows, goal_reward, sample_goals
from mango_data.sources import JointControlSource, load_source
from mango_data.sources.ogbench import dataset_name_of, env_id_of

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
    workers: int = 1  # threads writing arrays; not hashed
    force: bool = False  # replace an existing Mango dataset at the output


@dataclass(frozen=True)
class _Array:
    """A logical (all-shard) array, produced block by block from global row ranges."""

    dtype: np.dtype
    tail: tuple[int, ...]
    rows: Callable[[int, int], np.ndarray]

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
) -> dict:
    """Convert ``source`` into a Mango dataset at ``out`` and return its manifest.

    The output is written to a temporary directory beside ``out`` and renamed into place at the end, so a failure
    leaves nothing at ``out``.
    """
    remote = "://" in str(out)
    if remote:
        target = _RemoteTarget(str(out))
        target.check(options.force)
        out = Path(tempfile.mkdtemp(prefix="mango-upload-")) / target.name
    else:
        out = Path(out)
        check_output(out, options.force)
    if options.shard_rows < 1:
        raise MangoError(f"--shard-rows must be >= 1, got {options.shard_rows}")
    if options.workers < 1:
        raise MangoError(f"--workers must be >= 1, got {options.workers}")
    fact = load_factorization(options.factorization, options.neighbour_depth)
    src = load_source(source)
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
    rows = np.arange(n, dtype=np.int64)
    goal_index = sample_goals(
        rows, episode_last_rows(src.episode_ends), n, options.goals, np.random.default_rng(options.seed)
    )
    reward = goal_reward(rows, goal_index, reward_spec, src.observations)
    del rows
    valid = np.ones(n, dtype=bool)
    valid[src.episode_ends - 1] = False
    arrays = _joint_control_arrays(src, agents, goal_index, reward, valid)

    params = {
        "factorization": fact.name,
        "neighbour_depth": fact.neighbour_depth,
        "layout": layout.name,
        "seed": options.seed,
        "goals": options.goals.to_json(),
        "reward": reward_spec.to_json(),
    }
    dataset_name, split = dataset_name_of(Path(source))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        shard_entries, logical = _write_shards(tmp, shards, src.episode_ends, arrays, options.workers, progress)
        agents_json = [a.to_json() for a in agents]
        manifest = {
            "format": fmt.FORMAT,
            "format_version": fmt.FORMAT_VERSION,
            "name": recipe.name if recipe else out.name,
            "content_sha256": fmt.content_sha256(params, agents_json, logical),
            "kind": "joint-control",
            "rows": n,
            "episodes": len(src.episode_ends),
            "dataset": {"name": dataset_name, "split": split, "env": recipe.env if recipe else env_id_of(dataset_name)},
            "recipe": recipe.name if recipe else None,
            "source": [f.to_json() for f in src.files],
            "tool": {"name": "mango-data", "version": __version__},
            "params": params,
            "agents": agents_json,
            "arrays": logical,
            "shards": shard_entries,
            "stats": derived_stats(src.observations, src.actions, goal_index, reward, agents),
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        }
        (tmp / fmt.MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        if remote:
            target.upload(tmp)
        else:
            _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if remote:
            shutil.rmtree(out.parent, ignore_errors=True)
    return manifest


def is_mango_dataset(path: Path) -> bool:
    try:
        return json.loads((path / fmt.MANIFEST).read_text()).get("format") == fmt.FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_output(out: Path, force: bool) -> None:
    """Refuse a non-empty ``out`` without ``force``, and anything but a Mango dataset with it."""
    if out.is_file() or out.is_symlink():
        raise MangoError(f"{out}: exists and is not a directory; choose another --out")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise MangoError(f"{out}: already exists and is not empty; pass --force to replace it")
        if not is_mango_dataset(out):
            raise MangoError(
                f"{out}: is not a Mango dataset (no manifest.json of format {fmt.FORMAT!r}); "
                "refusing to replace it, even with --force"
            )


class _RemoteTarget:
    """An fsspec URL as output. Object stores have no atomic rename, so the shards are uploaded first and
    ``manifest.json`` last: a reader sees a dataset only once it is complete. ``--force`` removes the old manifest
    (hiding the old dataset) before replacing its files."""

    def __init__(self, url: str) -> None:
        import fsspec

        self.url = url.rstrip("/")
        self.fs, self.path = fsspec.core.url_to_fs(self.url)
        self.name = self.path.rstrip("/").rsplit("/", 1)[-1] or "dataset"

    def check(self, force: bool) -> None:
        if not self.fs.exists(self.path):
            return
        if not self.fs.isdir(self.path):
            raise MangoError(f"{self.url}: exists and is not a directory; choose another --out")
        if not self.fs.ls(self.path):
            return
        if not force:
            raise MangoError(f"{self.url}: already exists and is not empty; pass --force to replace it")
        manifest = f"{self.path}/{fmt.MANIFEST}"
        try:
            is_mango = json.loads(self.fs.cat_file(manifest)).get("format") == fmt.FORMAT
        except (OSError, ValueError, AttributeError):
            is_mango = False
        if not is_mango:
            raise MangoError(
                f"{self.url}: is not a Mango dataset (no manifest.json of format {fmt.FORMAT!r}); "
                "refusing to replace it, even with --force"
            )

    def upload(self, local: Path) -> None:
        if self.fs.exists(f"{self.path}/{fmt.MANIFEST}"):
            self.fs.rm(f"{self.path}/{fmt.MANIFEST}")
        if self.fs.exists(f"{self.path}/{fmt.SHARD_DIR}"):
            self.fs.rm(f"{self.path}/{fmt.SHARD_DIR}", recursive=True)
        for f in sorted(p for p in local.rglob("*") if p.is_file() and p.name != fmt.MANIFEST):
            self.fs.makedirs(f"{self.path}/{f.parent.relative_to(local).as_posix()}", exist_ok=True)
            self.fs.put_file(str(f), f"{self.path}/{f.relative_to(local).as_posix()}")
        self.fs.put_file(str(local / fmt.MANIFEST), f"{self.path}/{fmt.MANIFEST}")


def _publish(tmp: Path, out: Path) -> None:
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / "dataset")
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old)


def plan_shards(episode_ends: np.ndarray, shard_rows: int, where: str) -> list[_Shard]:
    """Pack whole episodes, in order, into shards of at most ``shard_rows`` rows."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    lengths = episode_ends - starts
    too_long = np.flatnonzero(lengths > shard_rows)
    if too_long.size:
        e = int(too_long[0])
        raise MangoError(
            f"{where}: episode {e} has {int(lengths[e])} rows, more than --shard-rows {shard_rows}; "
            "shards hold whole episodes, so raise --shard-rows"
        )
    shards: list[_Shard] = []
    first = 0
    while first < len(episode_ends):
        offset = int(starts[first])
        last = int(np.searchsorted(episode_ends, offset + shard_rows, side="right"))  # episodes [first, last) fit
        shards.append(_Shard(len(shards), offset, int(episode_ends[last - 1]) - offset, episode_ends[first:last]))
        first = last
    return shards


def _joint_control_arrays(
    src: JointControlSource,
    agents: tuple[AgentColumns, ...],
    goal_index: np.ndarray,
    reward: np.ndarray,
    valid: np.ndarray,
) -> dict[str, _Array]:
    obs, act = src.observations, src.actions
    d, a = obs.shape[1], act.shape[1]
    arrays = {
        "data/state": _Array(np.dtype(np.float32), (d,), lambda lo, hi: obs[lo:hi]),
        "data/action": _Array(np.dtype(np.float32), (a,), lambda lo, hi: act[lo:hi]),
        "data/valid": _Array(np.dtype(bool), (), lambda lo, hi: valid[lo:hi]),
        "data/goal_index": _Array(np.dtype(np.int64), (), lambda lo, hi: goal_index[lo:hi]),
        "data/goal": _Array(np.dtype(np.float32), (d,), lambda lo, hi: obs[goal_index[lo:hi]]),
        "data/reward": _Array(np.dtype(np.float32), (), lambda lo, hi: reward[lo:hi]),
    }
    for k, agent in enumerate(agents):
        oc, ac = np.array(agent.obs_columns), np.array(agent.action_columns)
        arrays[f"data/agents/{k}/obs"] = _Array(np.dtype(np.float32), (len(oc),), lambda lo, hi, c=oc: obs[lo:hi][:, c])
        arrays[f"data/agents/{k}/action"] = _Array(
            np.dtype(np.float32), (len(ac),), lambda lo, hi, c=ac: act[lo:hi][:, c]
        )
        arrays[f"data/agents/{k}/goal"] = _Array(
            np.dtype(np.float32), (len(oc),), lambda lo, hi, c=oc: obs[goal_index[lo:hi][:, None], c[None, :]]
        )
    assert list(arrays) == fmt.joint_control_array_names(len(agents))[1:]
    return arrays


def _write_shards(
    root: Path,
    shards: list[_Shard],
    episode_ends: np.ndarray,
    arrays: dict[str, _Array],
    workers: int,
    progress: Progress | None,
) -> tuple[list[dict], dict[str, dict]]:
    """Write every shard; return the manifest's shard entries and the logical arrays' {shape, dtype, sha256}."""
    import hashlib

    total = sum(a.row_bytes() for a in arrays.values()) * int(episode_ends[-1])
    done = 0
    lock = threading.Lock()
    logical = {name: hashlib.sha256() for name in arrays}
    ends_hash = hashlib.sha256(np.ascontiguousarray(episode_ends, dtype=np.int64).data)

    def write_array(group: zarr.Group, name: str, spec: _Array, shard: _Shard) -> dict:
        nonlocal done
        z = group[name]
        step = z.shards[0] if z.shards else z.chunks[0]
        h = hashlib.sha256()
        for lo in range(0, shard.rows, step):
            hi = min(lo + step, shard.rows)
            block = np.ascontiguousarray(spec.rows(shard.row_offset + lo, shard.row_offset + hi), dtype=spec.dtype)
            h.update(block.data)
            logical[name].update(block.data)
            z[lo:hi] = block
            if progress is not None:
                with lock:
                    done += block.nbytes
                    progress(done, total)
        return {"shape": [shard.rows, *spec.tail], "dtype": spec.dtype.name, "sha256": h.hexdigest()}

    entries = []
    with warnings.catch_warnings(), ThreadPoolExecutor(max_workers=workers) as pool:
        warnings.simplefilter("ignore", category=UserWarning)
        for shard in shards:
            path = fmt.shard_path(shard.index)
            group = zarr.open_group(str(root / path), mode="w-", zarr_format=3)
            group.attrs.update(
                {"format": fmt.FORMAT, "format_version": fmt.FORMAT_VERSION, "row_offset": shard.row_offset}
            )
            local_ends = (shard.episode_ends - shard.row_offset).astype(np.int64)
            group.create_array(fmt.EPISODE_ENDS, data=local_ends, compressors=fmt.compressors())
            for name, spec in arrays.items():
                rows_per_chunk = min(fmt.chunk_rows(spec.row_bytes()), max(1, shard.rows))
                group.create_array(
                    name,
                    shape=(shard.rows, *spec.tail),
                    dtype=spec.dtype,
                    chunks=(rows_per_chunk, *spec.tail),
                    shards=(rows_per_chunk * fmt.CHUNKS_PER_ZARR_SHARD, *spec.tail),
                    compressors=fmt.compressors(),
                    fill_value=0,
                )
            if workers == 1:
                results = [write_array(group, name, spec, shard) for name, spec in arrays.items()]
            else:
                results = list(
                    pool.map(lambda item, g=group, s=shard: write_array(g, item[0], item[1], s), arrays.items())
                )
            shard_arrays = {
                fmt.EPISODE_ENDS: {
                    "shape": [len(local_ends)],
                    "dtype": "int64",
                    "sha256": hashlib.sha256(local_ends.data).hexdigest(),
                },
                **dict(zip(arrays, results, strict=True)),
            }
            zarr.consolidate_metadata(str(root / path))
            entries.append(
                {
                    "path": path,
                    "rows": shard.rows,
                    "episodes": len(shard.episode_ends),
                    "row_offset": shard.row_offset,
                    "arrays": shard_arrays,
                }
            )
    n = int(episode_ends[-1])
    out = {fmt.EPISODE_ENDS: {"shape": [len(episode_ends)], "dtype": "int64", "sha256": ends_hash.hexdigest()}}
    for name, spec in arrays.items():
        out[name] = {"shape": [n, *spec.tail], "dtype": spec.dtype.name, "sha256": logical[name].hexdigest()}
    return entries, out


def _column_stats(blocks) -> dict:
    count, total, total_sq = 0, None, None
    lo = hi = None
    for b in blocks:
        b = b.astype(np.float64).reshape(b.shape[0], -1)
        count += b.shape[0]
        s, sq, mn, mx = b.sum(0), (b * b).sum(0), b.min(0), b.max(0)
        total = s if total is None else total + s
        total_sq = sq if total_sq is None else total_sq + sq
        lo = mn if lo is None else np.minimum(lo, mn)
        hi = mx if hi is None else np.maximum(hi, mx)
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean * mean, 0.0))
    return {"mean": mean, "std": std, "min": lo, "max": hi}


def derived_stats(state: np.ndarray, action: np.ndarray, goal_index: np.ndarray, reward: np.ndarray, agents) -> dict:
    """Per-column mean/std/min/max of the float arrays, over fixed blocks (independent of sharding and workers).

    ``agents`` are anything with ``obs_columns`` and ``action_columns``; their arrays' stats are column picks."""
    n = state.shape[0]

    def blocks(f):
        return (f(lo, min(lo + STATS_BLOCK_ROWS, n)) for lo in range(0, n, STATS_BLOCK_ROWS))

    base = {
        "data/state": _column_stats(blocks(lambda lo, hi: state[lo:hi])),
        "data/action": _column_stats(blocks(lambda lo, hi: action[lo:hi])),
        "data/goal": _column_stats(blocks(lambda lo, hi: state[goal_index[lo:hi]])),
        "data/reward": _column_stats(blocks(lambda lo, hi: reward[lo:hi])),
    }

    def pick(s: dict, cols) -> dict:
        return {k: v[list(cols)] for k, v in s.items()}

    out = dict(base)
    for k, agent in enumerate(agents):
        out[f"data/agents/{k}/obs"] = pick(base["data/state"], agent.obs_columns)
        out[f"data/agents/{k}/action"] = pick(base["data/action"], agent.action_columns)
        out[f"data/agents/{k}/goal"] = pick(base["data/goal"], agent.obs_columns)
    out["data/reward"] = {k: v[0] for k, v in out["data/reward"].items()}
    return {
        name: {k: (v.tolist() if isinstance(v, np.ndarray) else float(v)) for k, v in s.items()}
        for name, s in out.items()
    }
