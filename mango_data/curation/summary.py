"""What `mango-data inspect` shows: a summary of a dataset, as a dict (for --json) or as text tables."""

from __future__ import annotations

import numpy as np

from mango_data.format.reader import Dataset


def summarize(ds: Dataset) -> dict:
    m = ds.manifest
    ends = ds.episode_ends
    lengths = np.diff(ends, prepend=0)
    arrays = {}
    for name, entry in m["arrays"].items():
        stats = m.get("stats", {}).get(name)
        arrays[name] = {"shape": entry["shape"], "dtype": entry["dtype"]}
        if stats:
            arrays[name]["stats"] = {k: _reduce(v, k) for k, v in stats.items()}
    return {
        "path": ds.root,
        "name": m["name"],
        "content_sha256": m["content_sha256"],
        "format_version": m["format_version"],
        "kind": m.get("kind"),
        "dataset": m.get("dataset"),
        "recipe": m.get("recipe"),
        "rows": ds.num_rows,
        "episodes": ds.num_episodes,
        "valid_rows": ds.num_rows - ds.num_episodes,
        "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())},
        "shards": len(ds.shards),
        "params": m["params"],
        "agents": m["agents"],
        "arrays": arrays,
        "source": m.get("source", []),
        "tool": m.get("tool"),
        "created": m.get("created"),
    }


def describe_lineage(lineage: dict) -> str:
    """``split (fractions [0.9, 0.1], seed 0, part train) of ds 1a2b3c4d5e6f`` — a curated dataset's operation, its
    arguments and every parent (name, content_sha256 and, where the parents differ, task)."""
    args = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in lineage.items() if k not in ("operation", "parents"))
    parents = lineage.get("parents") or []
    tasks = {str((p.get("dataset") or {}).get("name")) for p in parents if isinstance(p, dict)}

    def parent(p: dict) -> str:
        task = (p.get("dataset") or {}).get("name")
        return f"{p.get('name')} {str(p.get('content_sha256'))[:12]}" + (f" [{task}]" if len(tasks) > 1 else "")

    return (f"{lineage.get('operation')}{f' ({args})' if args else ''} of "
            f"{', '.join(parent(p) for p in parents if isinstance(p, dict))}")  # fmt: skip


def _reduce(values: float | list[float], kind: str) -> float:
    """One number per array: min of mins, max of maxes, mean of column means/stds."""
    v = np.atleast_1d(np.asarray(values, dtype=np.float64))
    return float({"min": v.min, "max": v.max}.get(kind, v.mean)())


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_summary(s: dict) -> str:
    p = s["params"]
    g = p["goals"]
    r = p["reward"]
    ds = s.get("dataset") or {}
    el = s["episode_length"]
    head = [
        f"{s['name']}  ({s['path']})",
        f"content_sha256  {s['content_sha256']}",
        f"source          {', '.join(f['name'] + ' sha256:' + f['sha256'][:12] for f in s['source'])}"
        f"  [{ds.get('name')}/{ds.get('split')}, {_simulator(ds.get('env'), p.get('layout'))}]",
        f"rows            {s['rows']:,} ({s['valid_rows']:,} valid transitions) in {s['episodes']:,} episodes "
        f"(length {el['min']}..{el['max']}, mean {el['mean']:.1f}), {s['shards']} shard(s)",
        f"factorization   {p['factorization']} on the {p.get('layout')} layout, neighbour depth "
        f"{p.get('neighbour_depth', 0)}",
        f"goals           seed {p.get('seed')}: cur {g['p_cur']} / traj {g['p_traj']} / rand {g['p_rand']}, "
        f"{'geometric' if g['geometric'] else 'uniform'} offsets, discount {g['discount']}",
        f"reward          {r['kind']}: {r['hit']} at the goal, {r['miss']} elsewhere"
        + (f" (goal columns {r['columns']} within {r['threshold']})" if r["kind"] == "distance" else ""),
        f"tool            {s['tool']['name']} {s['tool']['version']}"
        + (f", created {s['created']}" if s.get("created") else ""),
    ]
    lineage = p.get("derived_from")
    if isinstance(lineage, dict):
        head.insert(-1, f"lineage         {describe_lineage(lineage)}")
    if s.get("kind") == "multi-entity":
        stages = p.get("goal_stages")
        head.insert(-1, f"images          {_images(p, s['agents'])}")
        if stages:
            head.insert(-1, f"goal stages     {len(stages['fractions'])} per episode at {stages['fractions']} of the "
                            f"way to its {'first success' if stages['anchor'] == 'success' else 'end'}")
        head[4] = f"agents          one per robot ({s['params']['layout']} source)"
    agent_rows = [
        [
            str(k),
            a["name"],
            ", ".join(a["joints"]) or (a.get("camera") or "-"),
            str(a["action_columns"]),
            f"{len(a['obs_columns'])}: {_ranges(a['obs_columns'])}",
        ]
        for k, a in enumerate(s["agents"])
    ]
    array_rows = []
    for name, a in s["arrays"].items():
        st = a.get("stats")
        nums = [f"{st[k]:.4g}" for k in ("mean", "std", "min", "max")] if st else ["", "", "", ""]
        array_rows.append([name, "x".join(map(str, a["shape"])), a["dtype"], *nums])
    return "\n".join(
        [
            *head,
            "",
            _table([
                "#", "agent", "camera" if s.get("kind") == "multi-entity" else "joints", "action columns",
                "obs columns (of data/state)",
            ], agent_rows),
            "",
            _table(["array", "shape", "dtype", "mean", "std", "min", "max"], array_rows),
        ]
    )


def _simulator(env: object, layout: object) -> str:
    """The source line's simulator: ``env antmaze-large-v0``; for robot recordings without one, saying so."""
    from mango_data.sources import is_robot_recording

    if env:
        return f"env {env}"
    return "no simulator (real-robot data)" if is_robot_recording(layout) else "no simulator known"


def _images(p: dict, agents: list[dict]) -> str:
    """The images line: the frame size, which agents have a camera of their own, the global cameras, how non-square
    frames were made square (``--image-fit``) and the resize."""
    size = p.get("image_size")
    if not size:
        return "none"
    own = [a["camera"] for a in agents if a.get("camera")]
    views = "per agent camera" if len(own) == len(agents) else (
        f"{len(own)} of {len(agents)} agents with a camera" if own else "no agent camera")
    cameras = p.get("global_cameras") or []
    where = f", global {', '.join(cameras)}" if cameras else ""
    fit = f"; fit {p['image_fit']}" if p.get("image_fit") else ""  # recorded where some camera is not square
    return f"{size}x{size}: {views}{where}{fit} ({p['image_resize']})"


def _ranges(cols: list[int]) -> str:
    """[0,1,2,3,7] -> '0-3,7'."""
    out, start, prev = [], None, None
    for c in [*cols, None]:
        if start is not None and (c is None or c != prev + 1):
            out.append(f"{start}-{prev}" if prev != start else f"{start}")
            start = None
        if c is not None and start is None:
            start = c
        prev = c
    return ",".join(out)
