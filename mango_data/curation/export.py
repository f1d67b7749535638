"""MCAP export of Mango datasets (for Foxglove): ``mango-data export``.

One channel per stream. Images use Foxglove's own schema, ``foxglove.RawImage`` from ``foxglove-schemas-protobuf``
(protobuf-encoded, its FileDescriptorSet registered by ``mcap-protobuf-support``; ``rgb8``): per agent
``/agent_<k>/image`` and ``/images/<camera>`` for global cameras. Mango's own streams are JSON-encoded with JSON
schemas (``jsonschema``), which Foxglove plots: ``/state``, ``/action``, ``/goal`` (``{"data": [...]}``),
``/reward`` (``{"reward": x}`` or, multi-entity, one per agent), ``/episode`` (``{"episode", "step", "row",
"valid", "goal_index"[, "success", "stage_goal_index"]}``) and per agent ``/agent_<k>/obs|action|goal``.

Row r of the exported rows is logged at ``start_time + r / rate`` seconds (``--start-time``, default now: a real
wall-clock time, not 1970), the image's ``timestamp`` likewise. The dataset's manifest (of the exported episodes),
the rate and the start time are the MCAP metadata record ``mango``, so such a file imports back without a mapping
(``mango_data.sources.mango_mcap``) and gives the same arrays and ``content_sha256``. The same dataset, episodes,
rate and start time give a byte-identical file.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.curation.curate import chosen_episodes, lineage_of, select
from mango_data.curation.start_time import MAX_NS, iso
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.derived import rebuild_derived
from mango_data.format.reader import Dataset
from mango_data.sources.mango_mcap import METADATA
from mango_data.sources.mcap import NS

MAX_LOG_TIME = 2**63 - 1  # MCAP log times are uint64 ns; Foxglove (and numpy) read them as int64


def _vector_schema(title: str) -> dict:
    return {"title": title, "type": "object", "properties": {"data": {"type": "array", "items": {"type": "number"}}}}


EPISODE_SCHEMA = {
    "title": "mango.Episode",
    "type": "object",
    "properties": {k: {"type": t} for k, t in (("episode", "integer"), ("step", "integer"), ("row", "integer"),
                                               ("valid", "boolean"), ("goal_index", "integer"),
                                               ("success", "boolean"))},
}  # fmt: skip
REWARD_SCHEMA = {"title": "mango.Reward", "type": "object",
                 "properties": {"reward": {"type": ["number", "array"], "items": {"type": "number"}}}}  # fmt: skip


def _foxglove():
    """Foxglove's RawImage class and mcap-protobuf-support's schema registration (imported when an export has
    images)."""
    try:
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        from mcap_protobuf.schema import register_schema
    except ImportError as exc:
        package = "foxglove-schemas-protobuf" if "foxglove" in str(exc.name) else "mcap-protobuf-support"
        raise MangoError(f"exporting camera frames needs {package}, which is not installed: pip install "
                         f"{package}") from None  # fmt: skip
    return RawImage, register_schema


def _floats(row: np.ndarray) -> list[float]:
    return [float(x) for x in row]  # float32 → float64 is exact, and back again


def export_mcap(ds: Dataset, out: str | Path, episodes: list[int] | None = None, rate: float = 10.0,
                force: bool = False, start_time: int | None = None) -> dict:  # fmt: skip
    """Write the episodes ``episodes`` (default all) of the Mango dataset ``ds`` to the MCAP file ``out``, row r
    logged at ``start_time`` (ns since the unix epoch; default now) ``+ r / rate`` s."""
    from mcap.writer import CompressionType, Writer

    out = Path(out)
    if not rate > 0:
        raise MangoError(f"--rate must be > 0, got {rate}")
    start = time.time_ns() if start_time is None else start_time
    if isinstance(start, bool) or not isinstance(start, int) or not 0 <= start < MAX_NS:
        raise MangoError(f"--start-time must be ns since 1970 before 2100, got {start_time!r}")
    if out.exists() and not force:
        raise MangoError(f"{out}: already exists; pass --force to replace it")
    if out.suffix != ".mcap":
        raise MangoError(f"{out}: an MCAP file must end in .mcap")
    manifest = dict(ds.manifest)
    if episodes is None:
        arrays = {name: ds.array(name) for name in ds.array_names if name != fmt.EPISODE_ENDS}
        ends = ds.episode_ends
    else:
        chosen = chosen_episodes(ds, episodes)
        arrays, ends = select(ds, np.asarray(chosen, dtype=np.int64), seed=0)
        lineage = lineage_of("export", [ds], episodes=chosen)
        manifest["params"] = {**manifest["params"], "derived_from": lineage}
        rebuild_derived(arrays, manifest["kind"], manifest["params"], manifest["agents"])
    n = int(ends[-1])
    if start + (n - 1) * NS / rate > MAX_LOG_TIME:
        raise MangoError(f"--rate {rate}: {n:,} rows from {iso(start)} would end past the last MCAP log time; "
                         "raise --rate")  # fmt: skip
    image_streams = [(f"/agent_{k}/image", f"data/agents/{k}/image") for k, a in enumerate(ds.agents) if a.camera]
    image_streams += [(f"/images/{n[len('data/images/'):]}", n) for n in ds.array_names if n.startswith("data/images/")]
    files.make_dirs(out.parent)
    fd, tmp_name = files.temporary_file(out)  # the umask's permissions, as any new file
    try:
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="mango-data")

            def channel(topic: str, schema: dict) -> int:
                sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
                return w.register_channel(topic, "json", sid)

            vec = {t: channel(t, _vector_schema(f"mango.{t.strip('/').replace('/', '.')}"))
                   for t in ("/state", "/action", "/goal")}  # fmt: skip
            agent_ch = {(k, kind): channel(f"/agent_{k}/{kind}", _vector_schema(f"mango.agent.{kind}"))
                        for k in range(len(ds.agents)) for kind in ("obs", "action", "goal")}  # fmt: skip
            reward_ch, episode_ch = channel("/reward", REWARD_SCHEMA), channel("/episode", EPISODE_SCHEMA)
            image_ch = {}
            if image_streams:
                RawImage, register_schema = _foxglove()
                raw_image = register_schema(w, RawImage)
                image_ch = {topic: w.register_channel(topic, "protobuf", raw_image) for topic, _ in image_streams}
            starts = np.concatenate([[0], ends[:-1]])
            episode_of = np.repeat(np.arange(len(ends)), ends - starts)
            extras = [k for k in ("data/success", "data/stage_goal_index") if k in arrays]
            seq = 0
            for r in range(n):
                t = start + round(r * NS / rate)

                def put(ch: int, payload: dict | bytes, t: int = t) -> None:
                    nonlocal seq
                    data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                    w.add_message(ch, log_time=t, data=data, publish_time=t, sequence=seq)
                    seq += 1

                e = int(episode_of[r])
                marker = {"episode": e, "step": r - int(starts[e]), "row": r, "valid": bool(arrays["data/valid"][r]),
                          "goal_index": int(arrays["data/goal_index"][r])}  # fmt: skip
                if "data/success" in extras:
                    marker["success"] = bool(arrays["data/success"][r])
                if "data/stage_goal_index" in extras:
                    marker["stage_goal_index"] = [int(x) for x in arrays["data/stage_goal_index"][r]]
                put(episode_ch, marker)
                put(vec["/state"], {"data": _floats(arrays["data/state"][r])})
                put(vec["/action"], {"data": _floats(arrays["data/action"][r])})
                put(vec["/goal"], {"data": _floats(arrays["data/goal"][r])})
                rew = arrays["data/reward"][r]
                put(reward_ch, {"reward": _floats(rew) if np.ndim(rew) else float(rew)})
                for k in range(len(ds.agents)):
                    for kind in ("obs", "action", "goal"):
                        put(agent_ch[(k, kind)], {"data": _floats(arrays[f"data/agents/{k}/{kind}"][r])})
                for topic, name in image_streams:
                    img = arrays[name][r]
                    frame = RawImage(frame_id=topic, width=int(img.shape[1]), height=int(img.shape[0]),
                                     encoding="rgb8", step=int(img.shape[1] * 3), data=img.tobytes())  # fmt: skip
                    frame.timestamp.seconds, frame.timestamp.nanos = t // NS, t % NS
                    put(image_ch[topic], frame.SerializeToString(deterministic=True))
            exported = {k: manifest[k] for k in ("name", "kind", "params", "agents", "dataset", "recipe", "source")}
            exported["arrays"] = list(manifest["arrays"])
            exported["content_sha256"] = ds.content_sha256 if episodes is None else None
            w.add_metadata(METADATA, {"manifest": json.dumps(exported), "rate": repr(float(rate)),
                                      "rows": str(n), "episodes": str(len(ends)), "start_time_ns": str(start),
                                      "start_time": iso(start)})  # fmt: skip
            w.finish()
        os.replace(tmp_name, out)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return {"path": str(out), "rows": n, "episodes": len(ends), "messages": seq, "start_time_ns": start}
