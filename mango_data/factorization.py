"""Factorizations: how a robot's observation and action columns are split among agents.

The facts (joint addresses, actuator order, observation layouts, MaMuJoCo partitions) live in
``manifests/factorizations/*.toml``; this module only reads them and derives column indices. A user defines their own
in a file of the same schema and names it ``FILE.toml:NAME``; a file that gives only ``body = "ant"`` (a shipped
body's name) and ``[factorizations.*]`` extends that shipped body (``extend_shipped_body``). Every file, shipped or
not, is checked key by key (every actuator controlled exactly once, known joints, columns that fit each layout) with
one-line errors naming the file and the key. A dataset made from a user file records the factorization's whole
definition in its manifest (``params.factorization_definition``), so it is read, validated and trained on without
that file (``factorization_from_params``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cache
from importlib import resources

from mango_data import files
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
    qpos_offset: int = 0  # qpos addresses missing from the front (the torso's x, y): angle column = qpos - offset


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
    definition: dict | None = None  # a user file's body and this factorization, as the manifest records it

    @property
    def shipped(self) -> bool:
        return self.definition is None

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
                cols += [joint[j].qpos - layout.qpos_offset for j in own]
                names += [f"{j}.angle" for j in own]
            if "velocity" in layout.joint_columns:
                cols += [layout.nq + joint[j].dof for j in own]
                names += [f"{j}.velocity" for j in own]
            for j in self._neighbours(own) if "angle" in layout.joint_columns else ():
                cols.append(joint[j].qpos - layout.qpos_offset)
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


# The factorization of a multi-entity (manipulation) dataset: its agents are the source's robots, nothing is
# factorized. The converter records it as params.factorization; the learner tells manipulation runs by it.
PER_ROBOT = "per-robot"
JOINT_COLUMNS = ("angle", "velocity")
BODY_KEYS = {"body", "actuators", "joints", "edges", "layouts", "factorizations"}
LAYOUT_KEYS = {"width", "nq", "shared", "goal_xy", "envs", "joint_columns", "qpos_offset"}
MAX_COLUMNS = 1 << 16


@cache
def _body_files() -> tuple[tuple[str, dict], ...]:
    root = resources.files("mango_data.manifests").joinpath("factorizations")
    names = sorted(f.name for f in root.iterdir() if f.name.endswith(".toml"))
    return tuple((f"manifests/factorizations/{n}", files.parse_toml(root.joinpath(n).read_text(),
                                                                    f"manifests/factorizations/{n}")) for n in names)


def factorization_names() -> list[str]:
    return [name for _, body in _body_files() for name in body["factorizations"]]


def is_file_reference(name: str) -> bool:
    """``FILE.toml:NAME``: a factorization from the user's file."""
    path, sep, _ = str(name).rpartition(":")
    return bool(sep) and path.endswith(".toml")


def load_factorization(name: str, neighbour_depth: int = 0) -> Factorization:
    """The factorization called ``name``: a shipped one (``2x4``, ``2x4d``, ``4x2``, ``1x8``; ``2x1``, ``1x2``) or
    ``FILE.toml:NAME`` from the user's file."""
    if not isinstance(neighbour_depth, int) or isinstance(neighbour_depth, bool) or neighbour_depth < 0:
        raise MangoError(f"neighbour depth must be an integer >= 0, got {neighbour_depth!r}")
    if not isinstance(name, str):
        raise MangoError(f"factorization: expected a name, got {name!r}")
    if is_file_reference(name):
        path, _, key = name.rpartition(":")
        body = extend_shipped_body(files.read_toml(path, "factorization file"), path)
        fact = build_factorization(body, key, path, neighbour_depth)
        return _with_definition(fact, body, key)
    fact = _shipped(name, neighbour_depth)
    if fact is None:
        raise MangoError(f"unknown factorization {name!r}; known: {', '.join(factorization_names())}, "
                         "or FILE.toml:NAME for your own (docs/factorizations.md)")  # fmt: skip
    return fact


def _shipped(name: str, neighbour_depth: int) -> Factorization | None:
    """The shipped factorization called ``name`` (None if there is none): only Mango's own files are read."""
    for where, body in _body_files():
        if name in body.get("factorizations", {}):
            return build_factorization(body, name, where, neighbour_depth)
    return None


def shipped_bodies() -> dict[str, dict]:
    """Each shipped body by its name (``ant``, ``point``): its file's parsed contents."""
    return {body["body"]: body for _, body in _body_files()}


def extend_shipped_body(body: object, where: str) -> object:
    """A user file that gives only ``body`` (a shipped body's name) and ``[factorizations.*]`` extends that body: its
    actuators, joints, edges and layouts are the shipped file's. A file that gives any of them defines its own body
    and must give them all (``build_factorization`` checks every key either way)."""
    if not isinstance(body, dict) or set(body) - {"body", "factorizations"} or "factorizations" not in body:
        return body
    name, shipped = body.get("body"), shipped_bodies()
    if not isinstance(name, str):
        return body  # build_factorization names the bad key
    if name not in shipped:
        raise MangoError(f"{where}: body: {name!r} is not a shipped body ({', '.join(sorted(shipped))}); a file "
                         "that gives only body and [factorizations] extends a shipped body, otherwise give "
                         "actuators, joints and layouts too")  # fmt: skip
    return {**{k: v for k, v in shipped[name].items() if k != "factorizations"}, **body}


def factorization_from_params(params: dict, where: str = "manifest") -> Factorization:
    """The factorization a dataset was made with: the definition its manifest records (a user's), else the shipped
    one of that name. Never a file that the manifest names: a dataset's meaning comes from the dataset alone, so a
    ``FILE.toml:NAME`` (or any name Mango does not ship) without a recorded definition is refused."""
    depth = params.get("neighbour_depth", 0)
    definition = params.get("factorization_definition")
    if definition is None:
        name = params.get("factorization")
        if not isinstance(depth, int) or isinstance(depth, bool) or depth < 0:
            raise MangoError(f"{where}: params.neighbour_depth {depth!r} is not an integer >= 0")
        fact = _shipped(name, depth) if isinstance(name, str) and not is_file_reference(name) else None
        if fact is None:
            raise MangoError(f"{where}: {unrecorded_factorization(name)}")
        return fact
    if not isinstance(definition, dict):
        raise MangoError(f"{where}: params.factorization_definition is not an object")
    name = params.get("factorization")
    fact = build_factorization(definition, name, f"{where}: params.factorization_definition", depth)
    return _with_definition(fact, definition, name)


def unrecorded_factorization(name: object) -> str:
    """Why a manifest whose ``params.factorization`` is ``name`` and which records no definition is refused."""
    what = "names a file" if isinstance(name, str) and is_file_reference(name) else "is not a shipped factorization"
    return (f"params.factorization {name!r} {what} and params.factorization_definition is missing; a manifest "
            "must record its factorization (Mango never opens a file a manifest names)")


def _with_definition(fact: Factorization, body: dict, name: str) -> Factorization:
    """``fact`` carrying the part of ``body`` that defines it, for the manifest (the other factorizations left out)."""
    definition = {k: v for k, v in body.items() if k != "factorizations"}
    definition["factorizations"] = {name: body["factorizations"][name]}
    return Factorization(**{**fact.__dict__, "definition": definition})


def build_factorization(body: object, name: str, where: str, neighbour_depth: int = 0) -> Factorization:
    """The factorization ``name`` of a parsed factorization file ``body``, every key checked (``where`` names the
    file in the errors)."""
    def bad(key: str, problem: str) -> MangoError:
        return MangoError(f"{where}: {key}: {problem}")

    def table(obj, key, keys, required=()):
        if not isinstance(obj, dict):
            raise bad(key, f"expected a table, got {type(obj).__name__}")
        if unknown := sorted(set(obj) - set(keys)):
            raise bad(key, f"unknown key {unknown[0]!r}; expected {', '.join(sorted(keys))}")
        if missing := [k for k in required if k not in obj]:
            raise bad(f"{key}.{missing[0]}" if key else missing[0], "missing")
        return obj

    def text(obj, key):
        if not isinstance(obj, str) or not obj.strip() or len(obj) > 256:
            raise bad(key, f"expected a name, got {obj!r}")
        return obj

    def integer(obj, key, lo=0, hi=MAX_COLUMNS):
        if not isinstance(obj, int) or isinstance(obj, bool) or not lo <= obj <= hi:
            raise bad(key, f"expected an integer in [{lo}, {hi}], got {obj!r}")
        return obj

    def array(obj, key):
        if not isinstance(obj, list):
            raise bad(key, f"expected an array, got {type(obj).__name__}")
        return obj

    table(body, "", BODY_KEYS, ("body", "actuators", "joints", "layouts", "factorizations"))
    facts = body["factorizations"]
    if not isinstance(facts, dict):
        raise bad("factorizations", f"expected a table of factorizations, got {type(facts).__name__}")
    if not isinstance(name, str) or name not in facts:
        raise MangoError(f"{where}: no factorization {name!r}; it defines {', '.join(sorted(facts)) or 'none'}")
    joints = []
    for i, j in enumerate(array(body["joints"], "joints")):
        table(j, f"joints[{i}]", {"name", "qpos", "dof"}, ("name", "qpos", "dof"))
        joints.append(Joint(text(j["name"], f"joints[{i}].name"), integer(j["qpos"], f"joints[{i}].qpos"),
                            integer(j["dof"], f"joints[{i}].dof")))  # fmt: skip
    known = [j.name for j in joints]
    if len(set(known)) != len(known):
        raise bad("joints", f"joint {next(n for n in known if known.count(n) > 1)!r} is defined twice")

    def joint_name(obj, key):
        if text(obj, key) not in known:
            raise bad(key, f"unknown joint {obj!r}; known: {', '.join(known)}")
        return obj

    actuators = [joint_name(a, f"actuators[{i}]") for i, a in enumerate(array(body["actuators"], "actuators"))]
    if not actuators or len(set(actuators)) != len(actuators):
        raise bad("actuators", "expected each actuated joint once")
    edges = []
    for i, e in enumerate(array(body.get("edges", []), "edges")):
        if not isinstance(e, list) or len(e) != 2:
            raise bad(f"edges[{i}]", f"expected a pair of joints, got {e!r}")
        edges.append((joint_name(e[0], f"edges[{i}][0]"), joint_name(e[1], f"edges[{i}][1]")))
    layouts = []
    if not isinstance(body["layouts"], dict):
        raise bad("layouts", f"expected a table of layouts, got {type(body['layouts']).__name__}")
    for lname, lay in body["layouts"].items():
        key = f"layouts.{lname}"
        table(lay, key, LAYOUT_KEYS, ("width", "nq", "shared", "goal_xy", "envs"))
        width = integer(lay["width"], f"{key}.width", 1)
        nq = integer(lay["nq"], f"{key}.nq", 0, width)
        shared = []
        for i, block in enumerate(array(lay["shared"], f"{key}.shared")):
            if not (isinstance(block, list) and len(block) == 3):
                raise bad(f"{key}.shared[{i}]", f"expected [name, first column, end column], got {block!r}")
            lo = integer(block[1], f"{key}.shared[{i}][1]", 0, width)
            shared.append((text(block[0], f"{key}.shared[{i}][0]"), lo,
                           integer(block[2], f"{key}.shared[{i}][2]", lo + 1, width)))  # fmt: skip
        goal_xy = tuple(integer(c, f"{key}.goal_xy[{i}]", 0, width - 1)
                        for i, c in enumerate(array(lay["goal_xy"], f"{key}.goal_xy")))  # fmt: skip
        envs = tuple(text(e, f"{key}.envs[{i}]") for i, e in enumerate(array(lay["envs"], f"{key}.envs")))
        columns = tuple(array(lay.get("joint_columns", list(JOINT_COLUMNS)), f"{key}.joint_columns"))
        if any(c not in JOINT_COLUMNS for c in columns) or len(set(columns)) != len(columns):
            raise bad(f"{key}.joint_columns", f"expected some of {', '.join(JOINT_COLUMNS)}, got {list(columns)}")
        offset = integer(lay.get("qpos_offset", 0), f"{key}.qpos_offset", 0, width)
        for j in joints:
            if "angle" in columns and not 0 <= j.qpos - offset < nq:
                raise bad(f"{key}", f"joint {j.name!r}'s angle column {j.qpos - offset} is not a qpos column (nq {nq})")
            if "velocity" in columns and nq + j.dof >= width:
                raise bad(f"{key}", f"joint {j.name!r}'s velocity column {nq + j.dof} is beyond width {width}")
        layouts.append(Layout(lname, width, nq, tuple(shared), goal_xy, envs, columns, offset))
    if not layouts:
        raise bad("layouts", "defines no layout")
    spec = table(facts[name], f"factorizations.{name}", {"description", "agents"}, ("agents",))
    description = spec.get("description", "")
    if not isinstance(description, str):
        raise bad(f"factorizations.{name}.description", f"expected a string, got {description!r}")
    agents, controlled = [], []
    for i, a in enumerate(array(spec["agents"], f"factorizations.{name}.agents")):
        key = f"factorizations.{name}.agents[{i}]"
        table(a, key, {"name", "joints"}, ("name", "joints"))
        own = tuple(joint_name(j, f"{key}.joints[{k}]") for k, j in enumerate(array(a["joints"], f"{key}.joints")))
        if not own:  # it would have no action: nothing to learn, and an array of width 0 to store
            raise bad(f"{key}.joints", f"agent {a['name']!r} controls no joint; every agent controls at least one")
        for j in own:
            if j not in actuators:
                raise bad(f"{key}.joints", f"joint {j!r} has no actuator; actuated: {', '.join(actuators)}")
            if j in controlled:
                raise bad(f"{key}.joints", f"actuator {j!r} is controlled by two agents; give each to one")
            controlled.append(j)
        agents.append((files.component(text(a["name"], f"{key}.name"), f"{key}.name", where), own))
    if not agents:
        raise bad(f"factorizations.{name}.agents", "defines no agent")
    if len({n for n, _ in agents}) != len(agents):
        raise bad(f"factorizations.{name}.agents", "two agents have the same name")
    if missing := [a for a in actuators if a not in controlled]:
        raise bad(f"factorizations.{name}.agents", f"no agent controls {', '.join(missing)}; every actuator must "
                  "be controlled by exactly one agent")  # fmt: skip
    return Factorization(name=name, body=text(body["body"], "body"), description=description, joints=tuple(joints),
                         actuators=tuple(actuators), edges=tuple(edges), agents=tuple(agents),
                         layouts=tuple(layouts), neighbour_depth=neighbour_depth)  # fmt: skip
