"""Reading back a LeRobot v3 directory that Mango exported (``mango_data.curation.lerobot_export``): the manifest in
``meta/mango.json`` (in exports of the earlier layout: ``meta/info.json``'s ``mango`` entry) and the frame columns
become the arrays of the dataset it was exported from, checked before anything is written (the per-agent columns,
goals and rewards must be what the state, action and goal rows give, as ``validate`` would require). Writing them is
``mango_data.convert``'s job.

Which feature holds which Mango array (``feature_keys``):

=============================  ==============================  ===========================================
Mango array                    LeRobot feature                 dtype, shape
=============================  ==============================  ===========================================
``data/state``                 ``observation.state``           float32 (D,), names: the columns' names
``data/action``                ``action``                      float32 (A,)
``data/goal``                  ``observation.goal``            float32 (D,)
``data/goal_index``            ``goal_index``                  int64 (1,), a frame's ``index``
``data/reward``                ``reward``                      float32 (1,) or (N,) (multi-entity)
``data/success``               ``success``                     bool (1,)
``data/stage_goal_index``      ``stage_goal_index``            int64 (K,)
``data/agents/<k>/obs``        ``observation.agent_<k>.state`` float32 (D_k,)
``data/agents/<k>/action``     ``action.agent_<k>``            float32 (A_k,)
``data/agents/<k>/goal``       ``observation.agent_<k>.goal``  float32 (D_k,)
``data/agents/<k>/image``      ``observation.images.<camera>`` video (S, S, 3)
``data/images/<camera>``       ``observation.images.<camera>`` video (S, S, 3)
``data/valid``, episode ends   the episodes (an episode's last frame has no successor)
=============================  ==============================  ===========================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params
from mango_data.format import spec as fmt
from mango_data.format.derived import rebuild_derived
from mango_data.relabel import GoalSampling, RewardSpec
from mango_data.sources.lerobot import (
    IMAGES,
    INFO,
    INFO_BYTES,
    MANGO_META,
    MARK,
    check_info,
    frames_of,
    member,
    read_lerobot,
)

EXPORT = "lerobot"  # the mark's "export"
MARK_BYTES = 64 << 20  # meta/mango.json: the manifest and the feature table


def feature_key(name: str, manifest: dict) -> str | None:
    """The LeRobot feature holding the Mango array ``name`` (None: kept in the episodes instead)."""
    fixed = {"data/state": "observation.state", "data/action": "action", "data/goal": "observation.goal",
             "data/goal_index": "goal_index", "data/reward": "reward", "data/success": "success",
             "data/stage_goal_index": "stage_goal_index"}  # fmt: skip
    if name in fixed:
        return fixed[name]
    if name.startswith("data/images/"):
        return IMAGES + name.removeprefix("data/images/")
    if name.startswith("data/agents/"):
        k, what = name.removeprefix("data/agents/").split("/")
        if what == "image":
            return IMAGES + manifest["agents"][int(k)]["camera"]
        return {"obs": f"observation.agent_{k}.state", "action": f"action.agent_{k}",
                "goal": f"observation.agent_{k}.goal"}[what]  # fmt: skip
    return None  # meta/episode_ends, data/valid


def feature_keys(manifest: dict) -> dict[str, str]:
    """Mango array -> LeRobot feature, for every exported array of a manifest, in the format's order."""
    keys = {}
    for name in fmt.expected_array_names(manifest):
        key = feature_key(name, manifest)
        if key is not None:
            keys[name] = key
    if len(set(keys.values())) != len(keys):
        raise MangoError(f"{manifest.get('name')}: two arrays would share a LeRobot feature (a global camera named "
                         "like an agent's?)")  # fmt: skip
    return keys


@dataclass(frozen=True)
class ExportMark:
    """What marks a LeRobot directory as a Mango export: its ``meta/mango.json`` (``where`` names the file, or
    info.json's ``mango`` entry in an export of the earlier layout) and what it holds (``mark``)."""

    mark: dict
    where: str


def find_mark(path: str | os.PathLike) -> ExportMark | None:
    """The Mango mark of a LeRobot directory (None for a dataset Mango did not export): ``meta/mango.json``, read as
    a regular file inside the directory (a link, a FIFO, a directory in its place is refused), bounded in size and
    depth; or, in an export of the earlier layout, ``meta/info.json``'s ``mango`` entry. Both at once is refused."""
    given = Path(path)
    info = check_info(files.read_json(member(given.resolve(), INFO, "LeRobot meta/info.json"),
                                      "LeRobot meta/info.json", INFO_BYTES), str(given / INFO))  # fmt: skip
    legacy, own = info.get(MARK), given / MANGO_META
    if files.exists(own):
        if legacy is not None:
            raise MangoError(f"{given / INFO}: has a '{MARK}' entry beside {MANGO_META}; a Mango export keeps its "
                             "mark in one of them, refusing to read it")  # fmt: skip
        if own.is_symlink():
            raise MangoError(f"{own}: is a symbolic link; a Mango export's {MANGO_META} is a regular file, refusing "
                             "to read it")  # fmt: skip
        # no links followed by the read itself either: a link swapped in after the check above is refused too
        mark, where = files.read_json(own, f"Mango {MANGO_META}", MARK_BYTES, follow_links=False), str(own)
    elif legacy is None:
        return None
    else:
        mark, where = legacy, f"{given / INFO}: its '{MARK}' entry"
    if not isinstance(mark, dict) or mark.get("export") != EXPORT or not isinstance(mark.get("manifest"), dict):
        raise MangoError(f"{where}: is not a Mango LeRobot export's mark (export 'lerobot' and a manifest)")
    return ExportMark(mark, where)


def export_mark(path: str | os.PathLike) -> dict | None:
    """The mark of a LeRobot directory Mango exported (``find_mark``), None for any other LeRobot dataset."""
    found = find_mark(path)
    return None if found is None else found.mark


def _text(x: object) -> bool:
    return isinstance(x, str)


def _check_manifest(m: dict, where: str) -> None:
    """The embedded manifest's fields, with the types and values the import relies on."""

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise MangoError(f"{where}: {what}")

    need(m.get("kind") in ("joint-control", "multi-entity"), "kind is not 'joint-control' or 'multi-entity'")
    agents, params = m.get("agents"), m.get("params")
    need(isinstance(agents, list) and bool(agents) and all(isinstance(a, dict) for a in agents), "agents is not a "
         "list of agents")  # fmt: skip
    need(isinstance(params, dict) and _text(params.get("factorization")), "params is not an object with a "
         "factorization")  # fmt: skip
    for k, a in enumerate(agents):
        need(_text(a.get("name")), f"agents[{k}] has no name")
        for key in ("joints", "obs_names"):
            need(isinstance(a.get(key), list) and all(_text(x) for x in a[key]), f"agents[{k}].{key} is not a list "
                 "of names")  # fmt: skip
        for key in ("obs_columns", "action_columns"):
            cols = a.get(key)
            need(isinstance(cols, list) and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < 1 << 31
                                                for c in cols), f"agents[{k}].{key} is not a list of columns")
        need(len(a["obs_names"]) == len(a["obs_columns"]), f"agents[{k}] has {len(a['obs_names'])} obs_names for "
             f"{len(a['obs_columns'])} obs_columns")  # fmt: skip
        need(a.get("camera") is None or _text(a["camera"]), f"agents[{k}].camera is not a name")
        if a.get("camera"):
            files.component(a["camera"], f"agents[{k}].camera", where)
    cameras = params.get("global_cameras", [])
    need(isinstance(cameras, list), "params.global_cameras is not a list")
    for c in cameras:
        files.component(c, "params.global_cameras entry", where)
    for key, spec in (("goals", GoalSampling), ("reward", RewardSpec)):
        value = params.get(key)
        need(isinstance(value, dict), f"params.{key} is not an object")
        try:
            spec(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        except (TypeError, MangoError) as exc:
            need(False, f"params.{key} is unusable ({exc})")
    described = m.get("dataset")
    need(described is None or (isinstance(described, dict) and all(v is None or _text(v) for v in described.values())),
         "dataset is not an object of names")  # fmt: skip
    need(all(m.get(k) is None or _text(m[k]) for k in ("name", "recipe")), "name or recipe is not a name")
    need(isinstance(m.get("source", []), list) and all(isinstance(s, dict) for s in m.get("source", [])),
         "source is not a list of files")  # fmt: skip


def _check_columns(m: dict, d: int, a: int, where: str) -> None:
    """The agents' columns fit the widths, tile them (multi-entity) or are the factorization's (joint control)."""
    agents, params = m["agents"], m["params"]
    for k, agent in enumerate(agents):
        if any(c >= d for c in agent["obs_columns"]) or any(c >= a for c in agent["action_columns"]):
            raise MangoError(f"{where}: agents[{k}]'s columns go past the state's {d} or the action's {a}")
    if any(c >= d for c in params["reward"].get("columns", [])):
        raise MangoError(f"{where}: params.reward.columns go past the state's {d}")
    if m["kind"] == "multi-entity":
        obs = [c for agent in agents for c in agent["obs_columns"]]
        act = [c for agent in agents for c in agent["action_columns"]]
        if obs != list(range(d)) or act != list(range(a)):
            raise MangoError(f"{where}: the agents' columns do not tile the state ({d}) and the action ({a})")
        return
    fact = factorization_from_params(params, where)
    layout = fact.layout_for_width(d, where)
    if [x.to_json() for x in fact.agent_columns(layout)] != agents:
        raise MangoError(f"{where}: agents differ from factorization {fact.name!r}")


def read_mango_lerobot(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    """(base manifest, arrays, episode ends) of a LeRobot directory that Mango exported, checked as ``validate``
    would check the dataset they make, so that an edited export is refused before anything is written."""
    found = find_mark(path)
    if found is None:
        raise MangoError(f"{Path(path)}: has no {MANGO_META}; not a LeRobot directory Mango exported")
    manifest, where = found.mark["manifest"], f"{found.where}: the manifest"
    try:
        _check_manifest(manifest, where)
        keys = feature_keys(manifest)
        return _read(Path(path), manifest, keys, where)
    except MangoError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:  # damaged input
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise MangoError(f"{where}: malformed ({type(exc).__name__}: {first})") from None


def _read(path: Path, manifest: dict, keys: dict[str, str], where: str):
    images = {name: key for name, key in keys.items() if name.endswith("/image") or name.startswith("data/images/")}
    d = read_lerobot(path, [key for name, key in keys.items() if name not in images])
    features, cols = d.features, d.columns
    n, ends = len(d.columns["observation.state"]), d.ends
    state, action = cols["observation.state"], cols["action"]
    if state.ndim != 2 or action.ndim != 2 or state.dtype != np.float32 or action.dtype != np.float32:
        raise MangoError(f"{path / INFO}: observation.state and action are not float32 vectors")
    _check_columns(manifest, state.shape[1], action.shape[1], where)
    for name, key in keys.items():
        if key not in features:
            raise MangoError(f"{path / INFO}: has no feature {key!r}, where a Mango export keeps {name}")
        want = {"data/goal_index": "int64", "data/stage_goal_index": "int64", "data/success": "bool"}.get(
            name, "video" if name in images else "float32")  # fmt: skip
        if features[key]["dtype"] != want:
            raise MangoError(f"{path / INFO}: feature {key!r} is {features[key]['dtype']}; a Mango export's is {want}")
    valid = np.ones(n, dtype=bool)
    valid[ends - 1] = False
    arrays = {"data/state": state, "data/action": action, "data/valid": valid,
              "data/goal_index": cols["goal_index"].reshape(n)}  # fmt: skip
    if "data/success" in keys:
        arrays["data/success"] = cols["success"].reshape(n)
    gi = arrays["data/goal_index"]
    if gi.min() < 0 or gi.max() >= n:
        raise MangoError(f"{path}: goal_index leaves the frames 0..{n - 1}")
    if "data/stage_goal_index" in keys:
        stages = cols["stage_goal_index"].reshape(n, -1)
        first = np.repeat(np.concatenate([[0], ends[:-1]]), np.diff(ends, prepend=0))[:, None]
        last = np.repeat(ends - 1, np.diff(ends, prepend=0))[:, None]
        if ((stages < first) | (stages > last)).any() or (np.diff(stages, axis=1) < 0).any():
            raise MangoError(f"{path}: stage_goal_index leaves its episode or goes backwards")
        arrays["data/stage_goal_index"] = stages
    size = manifest["params"].get("image_size")
    if images:
        frames = frames_of(d, {name: key for name, key in images.items()})
        for name, key in images.items():
            if frames.sizes[key] != (size, size):
                raise MangoError(f"{path / INFO}: video {key!r} is {frames.sizes[key]}; params.image_size is {size}")
            arrays[name] = np.concatenate([frames.read(name, e) for e in range(len(ends))])
    derived = dict(arrays)
    rebuild_derived(derived, manifest["kind"], manifest["params"], manifest["agents"])
    for name, key in keys.items():
        if name in arrays or name in images:
            continue
        stored = cols[key].reshape(derived[name].shape)
        if not np.array_equal(stored, derived[name]):
            raise MangoError(f"{path}: feature {key!r} is not what observation.state, action and goal_index give "
                             f"({name}); the export was edited, refusing it")  # fmt: skip
    base = {k: manifest.get(k) for k in ("name", "kind", "params", "agents", "dataset", "recipe")}
    base["source"] = manifest.get("source", [])
    return base, arrays, ends
