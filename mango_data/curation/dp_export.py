"""Export to RoboFactory's per-agent Diffusion Policy zarr files: ``mango-data export DIR --format dp-zarr``.

``--out OUT`` becomes a directory of one zarr store (format 2, what Diffusion Policy's ``ReplayBuffer`` reads with
its zarr 2) per agent, named as RoboFactory's ``parse_pkl_to_zarr_dp.py`` names them, ``<task>_Agent<k>_<n>.zarr``
(``<task>``: the dataset's env, else its name; ``<n>``: the number of exported episodes):

- ``data/head_camera`` (N, 3, S, S) uint8: agent k's camera (``data/agents/<k>/image``), NHWC turned NCHW;
- ``data/state`` (N, D_k) float32: agent k's observation (``data/agents/<k>/obs``);
- ``data/action`` and ``data/tcp_action`` (N, A_k) float32: agent k's action (RoboFactory's files hold the same
  commanded action in both);
- ``meta/episode_ends`` (M,) int64, cumulative;
- every array Blosc(zstd, level 3, byte shuffle), no filters, 100-row chunks (``episode_ends`` one chunk), every chunk
  written (zarr 3 skips chunks equal to the fill value unless told not to; RoboFactory's files and Mango's reader
  have them all);
- the root's ``.zattrs`` carries ``{"mango": {...}}``: what was exported (dataset, content_sha256, episodes, agent,
  obs names) — the mark ``--force`` requires before it replaces a directory.

Rows: a ManiSkill trajectory's final observation (the last row of each episode of a ``maniskill-h5`` dataset, with a
zero action) is dropped, as RoboFactory's pipeline drops it; every other layout's rows all carry a real action and
are all written. So ``mango-data convert`` of the exported files gives back each agent's obs, action and image of
every exported row and their episodes (shorter by the dropped row). Goals, rewards and success flags (which this
layout has no place for), global cameras, the agents' names and the dataset's other columns are not exported.

Only multi-entity datasets with a camera per agent are exported: the layout is one image policy per robot. A
joint-control dataset (one body split into agents that share columns, and no cameras) is refused in one line.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.curation.curate import chosen_episodes
from mango_data.errors import MangoError
from mango_data.format.reader import Dataset
from mango_data.format.writer import REFUSE, ExportWriter, export_entries
from mango_data.sources.robofactory import AGENT_FILE
from mango_data.version import __version__

EXPORT = "dp-zarr"
# layouts (sources.maniskill.FORMAT, not imported: it needs h5py) whose episodes end in an observation without action
FINAL_OBSERVATION_LAYOUTS = ("maniskill-h5",)
ROWS_PER_CHUNK = 100  # RoboFactory's chunks: (100, ...) rows
ARRAYS = {"data": ("head_camera", "state", "action", "tcp_action"), "meta": ("episode_ends",)}
CHUNK_FILE = re.compile(r"^\d+(\.\d+)*$")
ATTRS_BYTES = 1 << 20


def _task(ds: Dataset) -> str:
    d = ds.manifest.get("dataset") or {}
    task = d.get("env") or d.get("name") or ds.manifest.get("name")
    files.component(task, "task name (the dataset's env or name)", ds.root)
    return task


def _check_exportable(ds: Dataset) -> None:
    if ds.manifest.get("kind") != "multi-entity":
        raise MangoError(f"{ds.root}: a {ds.manifest.get('kind')} dataset (one body split into agents that share "
                         "columns, no cameras) cannot be exported as dp-zarr, RoboFactory's one image policy per "
                         "robot; export it with --format mcap")  # fmt: skip
    names = ds.array_names
    missing = [a.name for k, a in enumerate(ds.agents) if not a.camera or f"data/agents/{k}/image" not in names]
    if missing:
        raise MangoError(f"{ds.root}: agent(s) {', '.join(missing)} have no camera images, and RoboFactory's "
                         "Diffusion Policy layout needs one per agent (data/head_camera); convert with --image-size "
                         "> 0")  # fmt: skip


def _is_export_store(store: Path, root: Path) -> None:
    """A MangoError unless ``store`` holds only what ``export_dp_zarr`` writes, with its mark."""
    for p, parts, is_dir in export_entries(store, "dp-zarr"):
        if len(parts) == 1:
            ok = parts[0] in ARRAYS if is_dir else parts[0] in (".zgroup", ".zattrs")
        elif len(parts) == 2:
            ok = parts[1] in ARRAYS.get(parts[0], ()) if is_dir else parts[1] in (".zgroup", ".zattrs")
        else:
            ok = (len(parts) == 3 and not is_dir and parts[1] in ARRAYS.get(parts[0], ())
                  and (parts[2] in (".zarray", ".zattrs") or CHUNK_FILE.match(parts[2]) is not None))  # fmt: skip
        if not ok:
            raise MangoError(f"{p}: is not part of a Mango dp-zarr export at {root}; {REFUSE}")
    try:
        mark = files.read_json(store / ".zattrs", "zarr attributes", ATTRS_BYTES)
    except MangoError as exc:
        raise MangoError(f"{exc}; so {root} is not a Mango dp-zarr export, {REFUSE}") from None
    if not isinstance(mark, dict) or not isinstance(mark.get("mango"), dict) or mark["mango"].get("export") != EXPORT:
        raise MangoError(f"{store}: has no Mango dp-zarr export mark in .zattrs; {REFUSE}")


def check_is_export(root: Path) -> None:
    """A MangoError (naming the first foreign entry) unless ``root`` is wholly a dp-zarr export, as ``--force``
    requires before replacing it: a real directory of ``<task>_Agent<k>_<n>.zarr`` stores, each holding only the
    export's groups, arrays, zarr metadata and chunk files, with the export's mark in its root ``.zattrs``."""
    if not files.is_real_dir(root):
        raise MangoError(f"{root}: is not a directory (a symbolic link?); {REFUSE}")
    entries = sorted(root.iterdir())
    for p in entries:
        if p.is_symlink() or not files.is_real_dir(p) or not AGENT_FILE.match(p.name):
            raise MangoError(f"{p}: is not one of a dp-zarr export's <task>_Agent<k>_<n>.zarr stores; {REFUSE}")
        _is_export_store(p, root)


class _Column:
    """One exported array, filled in row order and written a whole number of chunks at a time."""

    def __init__(self, group, name: str, shape: tuple[int, ...], dtype: str) -> None:
        from numcodecs import Blosc

        chunks = (shape[0],) if name == "meta/episode_ends" else (ROWS_PER_CHUNK, *shape[1:])
        self.array = group.create_array(name, shape=shape, dtype=dtype, chunks=chunks, fill_value=0,
                                        compressors=Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE),
                                        config={"write_empty_chunks": True})  # fmt: skip
        self.pending: list[np.ndarray] = []
        self.buffered = 0
        self.at = 0

    def add(self, rows: np.ndarray) -> None:
        if len(rows):
            self.pending.append(rows)
            self.buffered += len(rows)
        if self.buffered >= 16 * ROWS_PER_CHUNK:
            self.flush(whole_chunks=True)

    def flush(self, whole_chunks: bool = False) -> None:
        if not self.pending:
            return
        data = np.concatenate(self.pending)
        take = len(data) - len(data) % ROWS_PER_CHUNK if whole_chunks else len(data)
        self.array[self.at : self.at + take] = data[:take]
        self.at += take
        self.pending = [data[take:]] if take < len(data) else []
        self.buffered = len(data) - take


def export_dp_zarr(ds: Dataset, out: str | Path, episodes: list[int] | None = None, force: bool = False) -> dict:
    """Write the episodes ``episodes`` (default all) of the multi-entity dataset ``ds`` as one RoboFactory Diffusion
    Policy zarr per agent into the directory ``out`` (see the module's docstring). Every array read is checked
    against the manifest's checksum before the output is renamed into place."""
    import zarr

    out = files.local_path(out, "--out")
    _check_exportable(ds)
    ds.check_identity()
    task = _task(ds)
    chosen = chosen_episodes(ds, episodes)
    ends = ds.episode_ends  # verified against the manifest
    starts = np.concatenate([[0], ends[:-1]])
    drop_final = ds.manifest["params"].get("layout") in FINAL_OBSERVATION_LAYOUTS
    lengths = (ends - starts)[chosen] - int(drop_final)
    if (lengths <= 0).any():
        e = chosen[int(np.argmax(lengths <= 0))]
        raise MangoError(f"{ds.root}: episode {e} has no action (only its final observation); leave it out with "
                         "--episodes")  # fmt: skip
    keep = np.zeros(ds.num_rows, dtype=bool)
    for e in chosen:
        keep[starts[e] : ends[e] - int(drop_final)] = True
    n_out = int(lengths.sum())
    export = ExportWriter.checked(out, force, check_is_export)
    names = [f"{task}_Agent{k}_{len(chosen)}.zarr" for k in range(len(ds.agents))]
    with export.build() as tmp:
        columns, hashes = [], {}
        for k, (agent, name) in enumerate(zip(ds.agents, names, strict=True)):
            root = zarr.open_group(str(tmp / name), mode="w-", zarr_format=2)
            root.attrs["mango"] = {
                "export": EXPORT, "tool": f"mango-data {__version__}", "dataset": ds.manifest.get("name"),
                "content_sha256": ds.content_sha256, "episodes": "all" if episodes is None else chosen,
                "agent": k, "agent_name": agent.name, "camera": agent.camera, "obs_names": list(agent.obs_names),
                "final_observation_dropped": drop_final,
            }  # fmt: skip
            spec = ds.manifest["arrays"]
            obs, act, img = (spec[f"data/agents/{k}/{x}"]["shape"] for x in ("obs", "action", "image"))
            columns.append({
                "image": _Column(root, "data/head_camera", (n_out, 3, img[1], img[2]), "uint8"),
                "obs": _Column(root, "data/state", (n_out, obs[1]), "float32"),
                "action": _Column(root, "data/action", (n_out, act[1]), "float32"),
                "tcp": _Column(root, "data/tcp_action", (n_out, act[1]), "float32"),
            })  # fmt: skip
            _Column(root, "meta/episode_ends", (len(chosen),), "int64").array[:] = np.cumsum(lengths)
            hashes.update({f"data/agents/{k}/{x}": hashlib.sha256() for x in ("obs", "action", "image")})
        for shard in ds.shards:  # every shard in order: the arrays' checksums are over all of them
            rows = keep[shard.row_offset : shard.row_offset + shard.rows]
            for k, col in enumerate(columns):
                for x in ("obs", "action", "image"):
                    name = f"data/agents/{k}/{x}"
                    data = np.ascontiguousarray(ds.shard_array(shard, name, verify=False))  # hashed whole below
                    hashes[name].update(data.data)
                    kept = data[rows]
                    if x == "image":
                        col["image"].add(np.ascontiguousarray(kept.transpose(0, 3, 1, 2)))
                    else:
                        col[x].add(kept.astype(np.float32, copy=False))
                        if x == "action":
                            col["tcp"].add(kept.astype(np.float32, copy=False))
        for name, h in hashes.items():
            if h.hexdigest() != ds.manifest["arrays"][name]["sha256"]:
                raise MangoError(f"{ds.root}: array {name} does not match the manifest's checksum; run mango-data "
                                 "validate --deep (nothing was exported)")  # fmt: skip
        for col in columns:
            for c in col.values():
                c.flush()
                assert c.at == n_out
    return {"path": str(out), "files": names, "rows": n_out, "episodes": len(chosen),
            "dropped_rows": len(chosen) if drop_final else 0, "task": task}  # fmt: skip
