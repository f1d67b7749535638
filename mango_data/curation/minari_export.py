"""Export to a Minari dataset: ``mango-data export DIR --format minari --out OUT``.

``OUT`` (named ``<name>-v<N>``, a Minari dataset id) becomes what Minari 0.5's HDF5 storage writes, written with
h5py (Minari itself is not needed): ``OUT/data/main_data.hdf5`` holds one group ``episode_<i>`` per exported episode
(attributes ``id`` and ``total_steps``) with ``observations`` (T+1, D) float32 (``data/state``, every row of the
episode), ``actions`` (T, A) float32 (``data/action`` of its rows that have a successor), ``rewards`` (T,) float32
(``data/reward`` of those rows: Mango's goal reward, one per row), ``terminations`` and ``truncations`` (T,) bool and an
empty ``infos`` group; ``OUT/data/metadata.json`` holds Minari's keys (``dataset_id`` = OUT's name, ``total_episodes``,
``total_steps``, ``data_format`` "hdf5", the two ``Box`` spaces serialized as Minari serializes them,
``minari_version``...) and, under ``mango``, what was exported (the dataset, its ``content_sha256``, the episodes, its
env), the mark ``--force`` requires before it replaces a directory. With ``MINARI_DATASETS_PATH`` set to OUT's
parent, ``minari.load_dataset("<name>-v<N>")`` opens it.

An episode of n rows gives n observations and n - 1 steps: its last row (``data/valid`` false, the state the last
action reached) has no action to export. Mango does not keep whether the simulator ended an episode: the last step
is a termination where the dataset's ``data/success`` is true on the episode's last row (a Minari episode that
terminated, a successful ManiSkill demo), else a truncation; no other step ends anything. So ``mango-data convert
OUT`` gives back the exported episodes' states, actions and success flags (for an ant environment, with
``--factorization``, the same joint-control arrays: the export records the env).

A dataset whose agents have rewards of their own (a multi-entity dataset of several robots) is refused: a Minari
step has one reward. Camera frames are not exported.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.curation.curate import chosen_episodes
from mango_data.errors import MangoError
from mango_data.format.reader import Dataset
from mango_data.format.writer import REFUSE, ExportWriter, export_entries
from mango_data.sources.minari import EXPORT_MARK, MAIN, METADATA, METADATA_BYTES
from mango_data.version import __version__

EXPORT = "minari"
MINARI_VERSION = "0.5.4"  # the Minari release whose layout this writes (it is in Minari's supported versions)
DATASET_ID = re.compile(r"^[-\w]+-v\d+$")
NOT_ID = re.compile(r"[^-\w]")


def check_is_export(root: Path) -> None:
    """A MangoError (naming the first foreign entry) unless ``root`` is wholly a Minari export of Mango's: a real
    directory holding only ``data/main_data.hdf5`` and ``data/metadata.json``, the latter with the export's mark."""
    if not files.is_real_dir(root):
        raise MangoError(f"{root}: is not a directory (a symbolic link?); {REFUSE}")
    for p, parts, is_dir in export_entries(root, "minari"):
        ok = parts == ("data",) if is_dir else len(parts) == 2 and parts[0] == "data" and parts[1] in (MAIN, METADATA)
        if not ok:
            raise MangoError(f"{p}: is not part of a Mango Minari export at {root}; {REFUSE}")
    try:
        meta = files.read_json(root / "data" / METADATA, "Minari metadata.json", METADATA_BYTES)
    except MangoError as exc:
        raise MangoError(f"{exc}; so {root} is not a Mango Minari export, {REFUSE}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get(EXPORT_MARK), dict) or (
            meta[EXPORT_MARK].get("export") != EXPORT):  # fmt: skip
        raise MangoError(f"{root / 'data' / METADATA}: has no Mango Minari export mark; {REFUSE}")


def _box(width: int) -> str:
    """A float32 ``Box`` of ``width`` unbounded values, serialized as ``minari.serialization`` does."""
    inf = [float("inf")] * width
    return json.dumps({"type": "Box", "dtype": "float32", "shape": [width], "low": [-x for x in inf], "high": inf})


def _rewards(ds: Dataset) -> None:
    shape = ds.manifest["arrays"]["data/reward"]["shape"]
    if len(shape) > 1 and shape[1] != 1:
        raise MangoError(f"{ds.root}: its {shape[1]} agents have a reward each, and a Minari step has one reward; "
                         "export it with --format lerobot or mcap")  # fmt: skip


def export_minari(ds: Dataset, out: str | Path, episodes: list[int] | None = None, force: bool = False) -> dict:
    """Write the episodes ``episodes`` (default all) of ``ds`` as the Minari dataset ``out`` (see the module's
    docstring). Every array read is checked against the manifest's checksum; the output is built beside ``out``
    and renamed into place."""
    import h5py

    out = files.local_path(out, "--out")
    if not DATASET_ID.match(out.name):
        example = NOT_ID.sub("_", out.name) or "mango"
        raise MangoError(f"{out}: a Minari dataset's directory is named by its id, <name>-v<version> (e.g. "
                         f"{example}-v0)")  # fmt: skip
    _rewards(ds)
    ds.check_identity()
    chosen = chosen_episodes(ds, episodes)
    ends = ds.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    if ((ends - starts)[chosen] < 2).any():
        e = chosen[int(np.argmax((ends - starts)[chosen] < 2))]
        raise MangoError(f"{ds.root}: episode {e} has one row, so no step a Minari episode could hold; leave it out "
                         "with --episodes")  # fmt: skip
    export = ExportWriter.checked(out, force, check_is_export)
    names = set(ds.array_names)
    wanted = set(chosen)
    steps = 0
    with export.build() as tmp:
        (tmp / "data").mkdir()
        with h5py.File(tmp / "data" / MAIN, "w", track_order=False) as f:
            written = 0
            for shard in ds.shards:
                first = int(np.searchsorted(ends, shard.row_offset, side="right"))
                mine = [e for e in range(first, first + shard.episodes) if e in wanted]
                if not mine:
                    continue
                get = {k: ds.shard_array(shard, f"data/{k}") for k in ("state", "action", "valid", "reward")}
                success = ds.shard_array(shard, "data/success") if "data/success" in names else None
                for e in mine:
                    lo, hi = int(starts[e]) - shard.row_offset, int(ends[e]) - shard.row_offset
                    valid = get["valid"][lo:hi]
                    if not valid[:-1].all() or valid[-1]:
                        raise MangoError(f"{ds.root}: episode {e} has rows without a successor before its last (or "
                                         "a last row with one); a Minari episode is one run of steps")  # fmt: skip
                    t = hi - lo - 1
                    ended = bool(success[hi - 1]) if success is not None else False
                    group = f.create_group(f"episode_{written}")
                    group.attrs["id"] = np.int64(written)
                    group.attrs["total_steps"] = np.int64(t)
                    term = np.zeros(t, bool)
                    trunc = np.zeros(t, bool)
                    (term if ended else trunc)[-1] = True
                    reward = get["reward"][lo : hi - 1].reshape(t)
                    for key, value in (("observations", get["state"][lo:hi]), ("actions", get["action"][lo : hi - 1]),
                                       ("rewards", reward), ("terminations", term), ("truncations", trunc)):
                        group.create_dataset(key, data=np.ascontiguousarray(value), track_times=False)  # fmt: skip
                    group.create_group("infos")
                    written += 1
                    steps += t
        env = (ds.manifest.get("dataset") or {}).get("env")
        meta = {
            "total_episodes": len(chosen), "total_steps": steps, "data_format": "hdf5", "jpeg_encoding": False,
            "observation_space": _box(ds.manifest["arrays"]["data/state"]["shape"][1]),
            "action_space": _box(ds.manifest["arrays"]["data/action"]["shape"][1]),
            "dataset_id": out.name, "algorithm_name": "mango-data export", "author": ["Mango"],
            "description": f"Mango dataset {ds.manifest.get('name')} ({ds.content_sha256[:12]}), exported by "
                           f"mango-data {__version__}",
            "minari_version": MINARI_VERSION,
            "dataset_size": round((tmp / "data" / MAIN).stat().st_size / 1e6, 1),
            EXPORT_MARK: {"export": EXPORT, "tool": f"mango-data {__version__}", "dataset": ds.manifest.get("name"),
                          "content_sha256": ds.content_sha256, "episodes": "all" if episodes is None else chosen,
                          "env": env, "kind": ds.manifest.get("kind"),
                          "layout": ds.manifest["params"].get("layout")},
        }  # fmt: skip
        (tmp / "data" / METADATA).write_text(json.dumps(meta, indent=1))
    return {"path": str(out), "episodes": len(chosen), "steps": steps, "rows": steps + len(chosen), "env": env}
