"""`mango-data plot`: pictures of a dataset, drawn with matplotlib.

- ``coverage`` (locomotion): a 2-D histogram of where the robot is (the torso or point-mass xy, columns 0–1 of
  ``data/state``) over the maze's walls, taken from the OGBench simulator named in the manifest (navigate, stitch and
  explore datasets look very different);
- ``frames`` (manipulation): a grid of each agent's camera (and the global cameras) at evenly spaced rows of one
  episode;
- ``actions``: per-agent histograms of every action dimension.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mango_data.errors import MangoError
from mango_data.format.reader import Dataset

KINDS = ("auto", "coverage", "frames", "actions")


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def maze_walls(env_id: str | None) -> list[tuple[float, float, float]]:
    """(x, y, size) of every wall cell of an OGBench maze env (its cells are squares centred on ``ij_to_xy``)."""
    if not env_id or ("maze" not in env_id and "soccer" not in env_id):
        return []
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import gymnasium
        import ogbench  # noqa: F401

        env = gymnasium.make(env_id)
    except Exception:  # an env this machine cannot build: draw the coverage alone
        return []
    u = env.unwrapped
    walls = [(*u.ij_to_xy((i, j)), float(u._maze_unit)) for i, j in np.argwhere(u.maze_map == 1)]
    env.close()
    return walls


def plot(ds: Dataset, out: str | Path, kind: str = "auto", episode: int = 0, bins: int = 120) -> str:
    """Draw ``kind`` of ``ds`` to the PNG ``out``; returns the kind drawn."""
    if kind not in KINDS:
        raise MangoError(f"--kind {kind!r}: expected one of {', '.join(KINDS)}")
    multi = ds.manifest.get("kind") == "multi-entity"
    if kind == "auto":
        kind = "frames" if multi else "coverage"
    if kind == "coverage" and multi:
        raise MangoError(f"{ds.root}: a manipulation dataset has no xy to cover; use --kind frames or actions")
    if kind == "frames" and not any(n.endswith("/image") or n.startswith("data/images/") for n in ds.array_names):
        raise MangoError(f"{ds.root}: has no camera images; use --kind actions")
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise MangoError(f"{out}: the picture is a PNG; name it *.png")
    plt = _figure()
    fig = {"coverage": _coverage, "frames": _frames, "actions": _actions}[kind](plt, ds, episode, bins)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, out)
    return kind


def _coverage(plt, ds: Dataset, episode: int, bins: int):
    xy = ds.array("data/state")[:, :2].astype(np.float64)
    env = (ds.manifest.get("dataset") or {}).get("env")
    walls = maze_walls(env)
    fig, ax = plt.subplots(figsize=(6.5, 6))
    if walls:
        lo = np.min([[x - s / 2, y - s / 2] for x, y, s in walls], axis=0)
        hi = np.max([[x + s / 2, y + s / 2] for x, y, s in walls], axis=0)
    else:
        lo, hi = xy.min(0), xy.max(0)
    h, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=[[lo[0], hi[0]], [lo[1], hi[1]]])
    masked = np.ma.masked_where(h.T == 0, np.log10(np.maximum(h.T, 1.0)))
    im = ax.imshow(masked, origin="lower", extent=[xe[0], xe[-1], ye[0], ye[-1]], cmap="viridis", aspect="equal")
    for x, y, s in walls:
        ax.add_patch(plt.Rectangle((x - s / 2, y - s / 2), s, s, color="0.35", zorder=0))
    fig.colorbar(im, ax=ax, label="log10 rows per bin")
    ax.set_facecolor("white")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"{ds.manifest['name']}\nxy coverage: {ds.num_rows:,} rows, {ds.num_episodes:,} episodes")
    return fig


def _frames(plt, ds: Dataset, episode: int, bins: int):
    ep = ds.episode(episode)
    streams = [(f"agent {k} ({a.name})", f"data/agents/{k}/image") for k, a in enumerate(ds.agents) if a.camera]
    streams += [(n.removeprefix("data/images/"), n) for n in ds.array_names if n.startswith("data/images/")]
    length = ep[streams[0][1]].shape[0]
    columns = min(8, length)
    picks = np.linspace(0, length - 1, columns).round().astype(int)
    fig, axes = plt.subplots(len(streams), columns, figsize=(1.6 * columns, 1.7 * len(streams)), squeeze=False)
    for r, (label, name) in enumerate(streams):
        for c, t in enumerate(picks):
            ax = axes[r][c]
            ax.imshow(ep[name][t])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"row {t}", fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.suptitle(f"{ds.manifest['name']}: episode {episode}")
    return fig


def _actions(plt, ds: Dataset, episode: int, bins: int):
    action = ds.array("data/action")
    valid = ds.array("data/valid")
    n = len(ds.agents)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.2), squeeze=False)
    for k, agent in enumerate(ds.agents):
        ax = axes[0][k]
        for c in agent.action_columns:
            ax.hist(action[valid, c], bins=60, histtype="step", label=f"a[{c}]")
        ax.set_title(f"agent {k}: {agent.name}", fontsize=9)
        ax.set_xlabel("action value")
        if len(agent.action_columns) <= 10:
            ax.legend(fontsize=6)
    fig.suptitle(f"{ds.manifest['name']}: actions of the valid rows")
    return fig
