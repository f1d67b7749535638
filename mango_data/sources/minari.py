"""Minari datasets (Farama's offline-RL standard), as Minari 0.5's ``DataCollector`` and HDF5 storage write them.

A dataset is a directory ``<id>/data/`` holding ``metadata.json`` (``data_format``, ``total_episodes``,
``total_steps``, the serialized ``observation_space`` and ``action_space``, ``env_spec``, ``minari_version``...) and
``main_data.hdf5``: one group per episode, ``episode_<i>`` for i = 0 .. total_episodes - 1, each with
``observations`` (T+1, D) (a group of such arrays, one per key, for a ``Dict`` space), ``actions`` (T, A),
``rewards``, ``terminations`` and ``truncations`` (T,), and ``infos`` (a group, often empty). Observation t is the
one before action t; the T+1-th is the state the last action reached. Minari itself is not needed to read it.

Each episode becomes T+1 rows: the last has a zero action and no successor (``valid`` false), as for ManiSkill. The
rewards, terminations and truncations are not kept: Mango relabels goals and rewards itself
(``mango_data.relabel``), as for OGBench; a last step that ``terminations`` ends is the episode's success flag.

Ant environments map onto OGBench's ant layout (29 columns: qpos 15 ‖ qvel 14), so the ant factorizations apply
(``manifests/factorizations/ant.toml``):

- Gymnasium-Robotics' ``AntMaze_*`` (D4RL's antmaze): ``achieved_goal`` is the torso's x, y and ``observation``'s
  first 27 columns are the rest of qpos and qvel (its remaining columns, where there are any, are contact forces,
  which OGBench's layout does not hold and which are left out);
- Gymnasium's ``Ant-v4`` / ``Ant-v5`` (Minari's ``mujoco/ant``): qpos 15 ‖ qvel 14 when it was recorded with
  ``exclude_current_positions_from_observation=False``; by default the x, y are left out of the observation, and
  are then taken from the infos (``x_position``, ``y_position``) where the collector kept them; where it did not
  (Minari's own ``mujoco/ant`` datasets), the 27 columns qpos[2:] ‖ qvel are the ant's ``gymnasium_ant`` layout,
  which the factorizations also apply to (without a position, so without a ``distance`` reward);
- OGBench's own ant environments (``antmaze-*-v0``, ``antsoccer-*-v0``): their observation is already the layout.

Every other environment is one agent whose observation is the observation's columns (a ``Dict``'s keys in order).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.sources.base import (
    FrameReader,
    JointControlSource,
    MultiEntitySource,
    SourceFile,
    check_finite,
    file_identity,
)
from mango_data.sources.hdf5 import H5_ERRORS, check_declared, opened_h5

FORMAT = "minari-hdf5"
METADATA = "metadata.json"
MAIN = "main_data.hdf5"
METADATA_BYTES = 16 << 20  # a metadata.json holds two spaces and two env specs: a few KiB to a few MiB
EPISODE = re.compile(r"^episode_(0|[1-9]\d*)$")
MAX_EPISODES = 10_000_000
STEP_KEYS = ("rewards", "terminations", "truncations")
AGENT = "agent"  # the one agent of an environment that is not the ant
ANT_QPOS_QVEL = 27  # qpos[2:15] ‖ qvel[0:14]: the ant's state without the torso's x, y
GYM_ANT = re.compile(r"^Ant-v[45]$")
ANT_EXTRA = (0, 78, 84)  # the contact forces Ant-v5 (78) and Ant-v4 with use_contact_forces (84) append
EXPORT_MARK = "mango"  # the key of metadata.json under which Mango's Minari export records what it wrote


def dataset_dir(path: str | Path) -> Path | None:
    """The Minari dataset directory ``path`` names (the one holding ``data/``, or ``data/`` itself), None if it is
    not one: a real directory with a ``metadata.json`` beside a ``main_data.hdf5``."""
    p = Path(path)
    for root, data in ((p, p / "data"), (p.parent, p)):
        if files.is_real_dir(data) and files.exists(data / METADATA) and files.exists(data / MAIN):
            return root
    return None


def is_minari_dir(path: str | Path) -> bool:
    return dataset_dir(path) is not None


def env_id(path: str | Path) -> str | None:
    """The id of the environment the Minari dataset at ``path`` was recorded in (its env_spec's), from metadata.json
    alone; None where it names none."""
    root = dataset_dir(path)
    return None if root is None else _metadata(root / "data", str(path))[2]


@dataclass(frozen=True)
class MinariEpisodes:
    """A Minari dataset's episodes as rows (one per observation) before they are mapped to agents."""

    files: tuple[SourceFile, ...]
    env_id: str | None  # env_spec's id (or, for Mango's own export, the env it records)
    env_kwargs: dict
    layout: str | None  # Mango's export of a joint-control dataset: the layout its observations are in
    fields: tuple[tuple[str, np.ndarray], ...]  # (key, float32 [R, D_k]) of the observation ("" for a Box)
    actions: np.ndarray  # float32 [R, A]; zero on each episode's last row
    terminated: np.ndarray  # bool [R]: true on the last row of an episode whose last step terminated
    infos_xy: np.ndarray | None  # float32 [R, 2]: infos x_position, y_position, where the collector kept them
    episode_ends: np.ndarray  # int64 [E], cumulative (exclusive)
    name: str
    where: str

    def field(self, key: str) -> np.ndarray | None:
        return dict(self.fields).get(key)


def _text(value: object, key: str, where: str) -> dict:
    """A JSON object that metadata.json holds as a string (a space or an env spec), parsed with the same bounds."""
    if not isinstance(value, str):
        raise MangoError(f"{where}: '{key}' is {type(value).__name__}, expected the JSON string Minari writes")
    obj = files.parse_json(value, f"{where}: '{key}'", METADATA_BYTES)
    if not isinstance(obj, dict):
        raise MangoError(f"{where}: '{key}' is not a JSON object")
    return obj


def _space_keys(space: dict, key: str, where: str) -> tuple[str, ...] | None:
    """The keys of a ``Dict`` space of 1-D ``Box`` spaces, or None for one 1-D ``Box``; refused otherwise."""
    kind = space.get("type")
    if kind == "Dict" and key == "observation_space":
        subs = space.get("subspaces")
        if not isinstance(subs, dict) or not subs:
            raise MangoError(f"{where}: '{key}' is a Dict space without subspaces")
        for name, sub in subs.items():
            files.component(name, f"'{key}' key", where)
            if not isinstance(sub, dict) or sub.get("type") != "Box":
                kind = sub.get("type") if isinstance(sub, dict) else sub
                raise MangoError(f"{where}: '{key}' key {name!r} is a {kind} space; Mango reads Box observations "
                                 "(or a Dict of Boxes)")  # fmt: skip
            _box(sub, f"{key}.{name}", where)
        return tuple(subs)
    if kind != "Box":
        raise MangoError(f"{where}: '{key}' is a {kind} space; Mango reads Box "
                         f"{'observations (or a Dict of Boxes)' if key == 'observation_space' else 'actions'}")
    _box(space, key, where)
    return None


def _box(space: dict, key: str, where: str) -> None:
    shape = space.get("shape")
    if not isinstance(shape, list) or len(shape) != 1:
        raise MangoError(f"{where}: '{key}' has shape {shape}; Mango reads vectors (images and matrices are not "
                         "supported)")  # fmt: skip


def _metadata(data: Path, where: str) -> tuple[dict, tuple[str, ...] | None, str | None, dict, str | None]:
    meta = files.read_json(data / METADATA, "Minari metadata.json", METADATA_BYTES)
    here = str(data / METADATA)
    if not isinstance(meta, dict):
        raise MangoError(f"{here}: not a Minari metadata.json (expected an object)")
    missing = [k for k in ("data_format", "total_episodes", "observation_space", "action_space") if k not in meta]
    if missing:
        raise MangoError(f"{here}: missing key(s) {', '.join(missing)}")
    if meta["data_format"] != "hdf5":
        raise MangoError(f"{here}: data_format {meta['data_format']!r}; Mango reads Minari's hdf5 storage")
    n = meta["total_episodes"]
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_EPISODES:
        raise MangoError(f"{here}: total_episodes {n!r} is not a count of 1 .. {MAX_EPISODES:,}")
    keys = _space_keys(_text(meta["observation_space"], "observation_space", here), "observation_space", here)
    _space_keys(_text(meta["action_space"], "action_space", here), "action_space", here)
    env_id, kwargs = None, {}
    if meta.get("env_spec") is not None:
        spec = _text(meta["env_spec"], "env_spec", here)
        env_id = spec.get("id")
        kwargs = spec.get("kwargs") if isinstance(spec.get("kwargs"), dict) else {}
    mark = meta.get(EXPORT_MARK)
    mark = mark if isinstance(mark, dict) else {}
    if env_id is None:
        env_id = mark.get("env")
    layout = mark.get("layout") if mark.get("kind") == "joint-control" else None
    if env_id is not None:
        try:
            files.component(env_id, "env id", here)
        except MangoError:  # a namespaced id (ALE/Pong-v5) names no simulator Mango's --env could take
            env_id = None
    return meta, keys, env_id, kwargs, layout if isinstance(layout, str) else None


def _member(group: h5py.Group, key: str, where: str, dataset: bool = True):
    """``group[key]`` reached by a hard link, a dataset (or, ``dataset=False``, a group); one line otherwise."""
    here = f"{where}: '{group.name.rstrip('/')}/{key}'"
    link = group.get(key, getlink=True)
    if link is None:
        raise MangoError(f"{here} is missing (a Minari episode has observations, actions, "
                         f"{', '.join(STEP_KEYS)})")  # fmt: skip
    if not isinstance(link, h5py.HardLink):
        raise MangoError(f"{here} is a {type(link).__name__}, not an array stored in the file; Minari writes "
                         "none")  # fmt: skip
    obj = group[key]
    if dataset and not isinstance(obj, h5py.Dataset):
        raise MangoError(f"{here} is a group, expected an array")
    if not dataset and not isinstance(obj, h5py.Group):
        raise MangoError(f"{here} is an array, expected a group")
    return obj


def _declared(ds: h5py.Dataset, rows: int | None, dims: int, where: str, file_bytes: int) -> int:
    """The rows of a dataset checked (dtype, declared bytes, dimensions, and ``rows`` if given) before it is read."""
    key = ds.name
    check_declared(ds, key, where, file_bytes)
    if len(ds.shape) != dims:
        raise MangoError(f"{where}: '{key}' has shape {ds.shape}; expected {dims} dimension(s)")
    if rows is not None and ds.shape[0] != rows:
        raise MangoError(f"{where}: length mismatch: '{key}' has {ds.shape[0]} rows, expected {rows}")
    return int(ds.shape[0])


def _read(ds: h5py.Dataset, where: str) -> np.ndarray:
    try:
        data = ds[...]
    except H5_ERRORS as exc:
        raise MangoError(f"{where}: '{ds.name}' cannot be read (truncated or corrupt?): {exc}") from None
    check_finite(data, ds.name, where)
    return data


def _episode_plan(f: h5py.File, n: int, keys: tuple[str, ...] | None, where: str, file_bytes: int) -> list[dict]:
    """Each episode's arrays with their declared shapes, all cross-checked before any data is read."""
    names = set(f)
    extra = sorted(x for x in names if not EPISODE.match(x))
    if extra:
        raise MangoError(f"{where}: holds {extra[0]!r}; a Minari file holds only episode_<i> groups")
    if len(names) != n:
        raise MangoError(f"{where}: holds {len(names)} episode(s) but metadata.json's total_episodes is {n}")
    plan, width = [], {}
    for i in range(n):
        if f"episode_{i}" not in names:
            raise MangoError(f"{where}: has no 'episode_{i}' (total_episodes is {n})")
        ep = _member(f, f"episode_{i}", where, dataset=False)
        actions = _member(ep, "actions", where)
        steps = _declared(actions, None, 2, where, file_bytes)
        if steps < 1:
            raise MangoError(f"{where}: 'episode_{i}' holds no step")
        obs = _member(ep, "observations", where, dataset=keys is None)
        fields = {"": obs} if keys is None else {k: _member(obs, k, where) for k in keys}
        if keys is not None and set(obs) != set(keys):
            raise MangoError(f"{where}: '{obs.name}' holds {sorted(obs)}, but the observation space has "
                             f"{sorted(keys)}")  # fmt: skip
        for ds in fields.values():
            _declared(ds, steps + 1, 2, where, file_bytes)
        for k in STEP_KEYS:
            _declared(_member(ep, k, where), steps, 1, where, file_bytes)
        xy = None
        if "infos" in ep:
            infos = _member(ep, "infos", where, dataset=False)
            if "x_position" in infos and "y_position" in infos:
                xy = [_member(infos, k, where) for k in ("x_position", "y_position")]
                for ds in xy:
                    _declared(ds, steps + 1, 1, where, file_bytes)
        shapes = {"actions": actions.shape[1], **{f"observations/{k}": ds.shape[1] for k, ds in fields.items()}}
        for k, d in shapes.items():
            if width.setdefault(k, d) != d:
                raise MangoError(f"{where}: 'episode_{i}/{k}' has {d} columns but episode 0's has {width[k]}")
        plan.append({"steps": steps, "fields": fields, "actions": actions, "terminations": ep["terminations"],
                     "xy": xy})  # fmt: skip
    return plan


def read_minari(path: str | Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> MinariEpisodes:
    """Read and check a Minari dataset directory (see the module's docstring). Every episode's declared shapes are
    checked against metadata.json and each other before anything is read; ``on_episodes(episode_ends)`` is called
    then."""
    root = dataset_dir(path)
    if root is None:
        raise MangoError(f"{path}: not a Minari dataset (expected data/{METADATA} and data/{MAIN})")
    data = root / "data"
    meta, keys, env_id, kwargs, layout = _metadata(data, str(path))
    h5 = data / MAIN
    where = str(h5)
    identity = [file_identity(data / METADATA, FORMAT), file_identity(h5, FORMAT)]
    resolved = files.regular_file(h5, "a Minari main_data.hdf5")
    file_bytes = identity[1].bytes
    with opened_h5(resolved, where) as f:
        plan = _episode_plan(f, meta["total_episodes"], keys, where, file_bytes)
        total = meta.get("total_steps")
        steps = sum(p["steps"] for p in plan)
        if total is not None and total != steps:
            raise MangoError(f"{data / METADATA}: total_steps is {total!r} but the episodes hold {steps} steps")
        ends = np.cumsum([p["steps"] + 1 for p in plan], dtype=np.int64)
        if on_episodes is not None:
            on_episodes(ends)
        return _rows(plan, ends, keys, env_id, kwargs, layout, tuple(identity), root.name, where)


def _rows(plan: list[dict], ends: np.ndarray, keys: tuple[str, ...] | None, env_id: str | None, kwargs: dict,
          layout: str | None, identity: tuple[SourceFile, ...], name: str, where: str) -> MinariEpisodes:  # fmt: skip
    n = int(ends[-1])
    first = plan[0]
    fields = {k: np.empty((n, ds.shape[1]), np.float32) for k, ds in first["fields"].items()}
    actions = np.zeros((n, first["actions"].shape[1]), np.float32)
    terminated = np.zeros(n, bool)
    xy = np.empty((n, 2), np.float32) if all(p["xy"] for p in plan) else None
    lo = 0
    for p, hi in zip(plan, ends, strict=True):
        for k, ds in p["fields"].items():
            fields[k][lo:hi] = _read(ds, where)
        actions[lo : hi - 1] = _read(p["actions"], where)
        term = _read(p["terminations"], where)
        if term.dtype.kind not in "biu" or not np.isin(term, (0, 1)).all():
            raise MangoError(f"{where}: '{p['terminations'].name}' must be 0/1 or bool, got dtype {term.dtype}")
        terminated[hi - 1] = bool(term[-1])
        if xy is not None:
            for c, ds in enumerate(p["xy"]):
                xy[lo:hi, c] = _read(ds, where)
        lo = int(hi)
    return MinariEpisodes(files=identity, env_id=env_id, env_kwargs=kwargs, layout=layout,
                          fields=tuple(fields.items()) if keys is None else tuple((k, fields[k]) for k in keys),
                          actions=actions, terminated=terminated, infos_xy=xy, episode_ends=ends, name=name,
                          where=where)  # fmt: skip


def _ant_layout_width(env_id: str | None, layout: str | None = None) -> int | None:
    """The width of the ant's layout (``manifests/factorizations/ant.toml``) that lists ``env_id`` among its
    environments (OGBench's ``antmaze-medium-v0``..., Gymnasium's ``Ant-v5``) or is named ``layout``, else None."""
    from mango_data.factorization import load_factorization

    for lay in load_factorization("2x4").layouts:
        if env_id in lay.envs or layout == lay.name:
            return lay.width
    return None


def is_ant(ep: MinariEpisodes) -> bool:
    """Whether the dataset's environment is the MuJoCo ant (see the module's docstring)."""
    env = ep.env_id or ""
    return (env.startswith("AntMaze_") or bool(GYM_ANT.match(env))
            or _ant_layout_width(ep.env_id, ep.layout) is not None)  # fmt: skip


def ant_state(ep: MinariEpisodes) -> np.ndarray:
    """The episodes' observations in one of the ant's layouts (OGBench's qpos 15 ‖ qvel 14 or its wider antsoccer,
    or the 27-column ``gymnasium_ant``); a one-line MangoError where the dataset does not hold the state that
    needs."""
    env, where = ep.env_id or "", ep.where
    box = ep.fields[0][1] if len(ep.fields) == 1 and ep.fields[0][0] == "" else None
    found = ", ".join(f"{k or 'obs'}: {a.shape[1]}" for k, a in ep.fields)
    width = _ant_layout_width(None, ep.layout) if ep.layout is not None else None
    if width is not None:  # Mango's export of a joint-control dataset: in the layout it records
        if box is None or box.shape[1] != width:
            raise MangoError(f"{where}: Mango's export in the {ep.layout} layout holds {found} columns, not a Box "
                             f"of {width}")  # fmt: skip
        return box
    if env.startswith("AntMaze_"):
        obs, xy = ep.field("observation"), ep.field("achieved_goal")
        if obs is None or xy is None or xy.shape[1] != 2 or obs.shape[1] - ANT_QPOS_QVEL not in ANT_EXTRA:
            raise MangoError(f"{where}: {env}'s observations are not AntMaze's (achieved_goal: 2 columns, "
                             f"observation: {ANT_QPOS_QVEL} (+ contact forces)); found {found}")  # fmt: skip
        return np.concatenate([xy, obs[:, :ANT_QPOS_QVEL]], axis=1)
    obs = box
    if obs is None:
        raise MangoError(f"{where}: {env} has a Dict observation; expected the ant's Box")
    if not GYM_ANT.match(env):
        width = _ant_layout_width(env)
        if obs.shape[1] != width:
            raise MangoError(f"{where}: {env}'s observations have {obs.shape[1]} columns; OGBench's has {width}")
        return obs
    excluded = ep.env_kwargs.get("exclude_current_positions_from_observation", True)
    full = ANT_QPOS_QVEL + (0 if excluded else 2)
    if obs.shape[1] - full not in ANT_EXTRA:
        raise MangoError(f"{where}: {env}'s observations have {obs.shape[1]} columns; expected {full} (+ contact "
                         "forces) for exclude_current_positions_from_observation="
                         f"{excluded}")  # fmt: skip
    if not excluded:
        return obs[:, :full]
    if ep.infos_xy is None:  # the ant without its position: the 27-column gymnasium_ant layout
        return obs[:, :ANT_QPOS_QVEL]
    return np.concatenate([ep.infos_xy, obs[:, :ANT_QPOS_QVEL]], axis=1)


def load_minari_joint(path: str | Path, on_episodes: Callable[[np.ndarray], None] | None = None) -> JointControlSource:
    """A Minari dataset of the ant as one robot under joint control, in OGBench's ant layout."""
    ep = read_minari(path, on_episodes)
    if not is_ant(ep):
        raise MangoError(f"{path}: environment {ep.env_id or 'unknown (no env_spec)'} is not the ant, so no "
                         "factorization applies; convert it without --factorization (one agent)")  # fmt: skip
    state = ant_state(ep)
    return JointControlSource(files=ep.files, observations=np.ascontiguousarray(state, dtype=np.float32),
                              actions=ep.actions, episode_ends=ep.episode_ends, where=ep.where)  # fmt: skip


class _NoFrames(FrameReader):
    def read(self, camera: str, episode: int) -> np.ndarray:  # pragma: no cover - a Minari source has no camera
        raise MangoError(f"a Minari source has no camera {camera!r}")


def load_minari_entity(path: str | Path) -> MultiEntitySource:
    """A Minari dataset as one agent: its observation's columns (a Dict's keys in order) and its action."""
    ep = read_minari(path)
    names = tuple(f"{k or 'obs'}[{i}]" for k, a in ep.fields for i in range(a.shape[1]))
    state = np.concatenate([a for _, a in ep.fields], axis=1) if len(ep.fields) > 1 else ep.fields[0][1]
    valid = np.ones(len(state), bool)
    valid[ep.episode_ends - 1] = False
    return MultiEntitySource(files=ep.files, agent_names=(AGENT,), obs=(state,), obs_names=(names,),
                             actions=(ep.actions,), valid=valid, success=ep.terminated, episode_ends=ep.episode_ends,
                             cameras=(), frames=_NoFrames(), env_id=ep.env_id, name=ep.name, format=FORMAT,
                             where=ep.where)  # fmt: skip
