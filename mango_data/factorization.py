"""Factorizations: how a robot's observation and action columns are split among agents.

The facts (joint addresses, actuator order, observation layouts, MaMuJoCo partitions) live in
``manifests/factorizations/*.toml``; this module only reads them and derives column indices.
"""

from __future__ import annotations

import tomllib
from collections import deque
from dataclasses import dataclass
from functools import cache
from importlib import resources

from mango_data.errors import MangoError


@dataclass(frozen=True)
class Layout:
    """One observation layout of a body: which global-state column holds what."""

    name: str
    width: int  # number of columns in the global state
    nq: int  # qpos columns come first, then qvel: joint velocity column = nq + dof address
    shared: tuple[tuple[str, int, int], ...]  # (block name, first column, end column) given to every agent
    goal_xy: tuple[int, ...]  # columns a `distance` reward compares (torso xy or ball xy)
    envs: tuple[str, ...]  # simulator ids with this layout
    joint_columns: tuple[str, ...] = ("angle", "velocity")  # which per-joint columns an agent gets for its joints


@dataclass(frozen=True)
class Joint:
    name: str
    qpos: int  # qpos address = column of the joint angle in the observation
    dof: int  # velocity address; the velocity column is layout.nq + dof


@dataclass(frozen=True)
class AgentColumns:
    """One agent of a factorization, resolved against a layout."""

    name: str
    joints: tuple[str, ...]
    obs_columns: tuple[int, ...]  # columns of the global state that make the agent's local observation
    obs_names: tuple[str, ...]  # a name per local observation column
    action_columns: tuple[int, ...]  # columns of the joint action (actuator order) the agent controls

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "joints": list(self.joints),
            "obs_columns": list(self.obs_columns),
            "obs_names": list(self.obs_names),
            "action_columns": list(self.action_columns),
        }


@dataclass(frozen=True)
class Factorization:
    """A named split of a body's joints among agents (e.g. MaMuJoCo's Ant ``2x4``)."""

    name: str
    body: str
    description: str
    joints: tuple[Joint, ...]
    actuators: tuple[str, ...]  # joint name of each action column, in the simulator's actuator order
    edges: tuple[tuple[str, str], ...]
    agents: tuple[tuple[str, tuple[str, ...]], ...]  # (agent name, its joints)
    layouts: tuple[Layout, ...]
    neighbour_depth: int = 0  # add the angles of joints within this many edges of the agent's own joints

    def layout_for_width(self, width: int, where: str) -> Layout:
        """The layout whose width is ``width``; a MangoError naming the expected widths otherwise."""
        for layout in self.layouts:
            if layout.width == width:
                return layout
        expected = ", ".join(f"{lay.width} ({lay.name})" for lay in self.layouts)
        raise MangoError(
            f"{where}: observations have {width} columns, which fits no {self.body} layout of factorization "
            f"{self.name!r}; expected {expected}"
        )

    def agent_columns(self, layout: Layout) -> tuple[AgentColumns, ...]:
        """Each agent's observation and action columns under ``layout``."""
        joint = {j.name: j for j in self.joints}
        shared_cols: list[int] = []
        shared_names: list[str] = []
        for block, lo, hi in layout.shared:
            shared_cols.extend(range(lo, hi))
            shared_names.extend(f"{block}[{i}]" for i in range(hi - lo))
        out = []
        for agent_name, own in self.agents:
            cols = list(shared_cols)
            names = list(shared_names)
            if "angle" in layout.joint_columns:
                cols += [joint[j].qpos for j in own]
                names += [f"{j}.angle" for j in own]
            if "velocity" in layout.joint_columns:
                cols += [layout.nq + joint[j].dof for j in own]
                names += [f"{j}.velocity" for j in own]
            for j in self._neighbours(own) if "angle" in layout.joint_columns else ():
                cols.append(joint[j].qpos)
                names.append(f"{j}.angle")
            actions = tuple(self.actuators.index(j) for j in own)
            out.append(AgentColumns(agent_name, own, tuple(cols), tuple(names), actions))
        return tuple(out)

    def _neighbours(self, own: tuple[str, ...]) -> list[str]:
        """Joints within ``neighbour_depth`` edges of ``own`` (not ``own`` itself), in the body's joint order."""
        if self.neighbour_depth <= 0:
            return []
        adjacent: dict[str, set[str]] = {j.name: set() for j in self.joints}
        for a, b in self.edges:
            adjacent[a].add(b)
            adjacent[b].add(a)
        depth = dict.fromkeys(own, 0)
        queue = deque(own)
        while queue:
            j = queue.popleft()
            if depth[j] == self.neighbour_depth:
                continue
            for n in sorted(adjacent[j]):
                if n not in depth:
                    depth[n] = depth[j] + 1
                    queue.append(n)
        return [j.name for j in self.joints if depth.get(j.name, 0) > 0]


@cache
def _body_files() -> tuple[dict, ...]:
    root = resources.files("mango_data.manifests").joinpath("factorizations")
    return tuple(
        tomllib.loads(f.read_text()) for f in sorted(root.iterdir(), key=lambda p: p.name) if f.name.endswith(".toml")
    )


def factorization_names() -> list[str]:
    return [name for body in _body_files() for name in body["factorizations"]]


def load_factorization(name: str, neighbour_depth: int = 0) -> Factorization:
    """The factorization called ``name`` (``2x4``, ``2x4d``, ``4x2``)."""
    if neighbour_depth < 0:
        raise MangoError(f"neighbour depth must be >= 0, got {neighbour_depth}")
    for body in _body_files():
        spec = body["factorizations"].get(name)
        if spec is None:
            continue
        layouts = tuple(
            Layout(
                name=lname,
                width=lay["width"],
                nq=lay["nq"],
                shared=tuple((b, lo, hi) for b, lo, hi in lay["shared"]),
                goal_xy=tuple(lay["goal_xy"]),
                envs=tuple(lay["envs"]),
                joint_columns=tuple(lay.get("joint_columns", ("angle", "velocity"))),
            )
            for lname, lay in body["layouts"].items()
        )
        return Factorization(
            name=name,
            body=body["body"],
            description=spec.get("description", ""),
            joints=tuple(Joint(j["name"], j["qpos"], j["dof"]) for j in body["joints"]),
            actuators=tuple(body["actuators"]),
            edges=tuple((a, b) for a, b in body["edges"]),
            agents=tuple((a["name"], tuple(a["joints"])) for a in spec["agents"]),
            layouts=layouts,
            neighbour_depth=neighbour_depth,
        )
    raise MangoError(f"unknown factorization {name!r}; known: {', '.join(factorization_names())}")
