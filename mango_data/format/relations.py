"""Deep validation's second half: every array derived from others recomputed from them, and a disagreement laid on
the array most likely changed (``Deep.blame``). ``mango_data.format.deep`` reads and re-hashes the arrays first and
reports what is found here; see its docstring for the relations checked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params
from mango_data.format import spec as fmt
from mango_data.format.reader import Dataset
from mango_data.relabel import GoalSampling, GoalStages, RewardSpec, entity_rewards, goal_reward, relabel_rows

Culprit = Callable[[np.ndarray], tuple[int, str] | None]  # bad rows t of a relation -> (this array's row, why)


@dataclass
class Finding:
    row: int
    reason: str


@dataclass
class Deep:
    """What deep validation knows of a dataset so far: its decoded arrays, the arrays that fail their checksum and
    the first bad row found of each."""

    ds: Dataset
    problems: list[str]
    full: dict[str, np.ndarray] = field(default_factory=dict)  # decoded logical arrays (no images)
    edited: dict[str, str] = field(default_factory=dict)  # array -> first shard whose values fail its checksum
    unreadable: set[str] = field(default_factory=set)  # arrays that could not be read whole
    findings: dict[str, Finding] = field(default_factory=dict)  # array -> its first bad row, and why

    def blame(self, bad: np.ndarray, culprits: dict[str, Culprit], inputs: tuple[str, ...] = ()) -> None:
        """A relation fails on rows ``bad``: lay it on the culprits whose checksum failed, else on those already found
        wrong, else on the first (the derived array). Skipped when another input of the relation was edited: its
        failure says nothing then."""
        if bad.size == 0 or any(name in self.edited for name in inputs):
            return
        suspects = ([name for name in culprits if name in self.edited]
                    or [name for name in culprits if name in self.findings]  # one fault explaining several relations
                    or [next(iter(culprits))])  # fmt: skip
        for name in suspects:
            found = culprits[name](bad)
            if found is not None and (name not in self.findings or found[0] < self.findings[name].row):
                self.findings[name] = Finding(*found)

    def has(self, *names: str) -> bool:
        return all(name in self.full for name in names)


def check_agents(d: Deep) -> None:
    """The agents' columns: the factorization's (joint control), or tiling the state and action (multi-entity)."""
    m, root = d.ds.manifest, d.ds.root
    if not d.has("data/state", "data/action"):
        return
    width, actions = d.full["data/state"].shape[1], d.full["data/action"].shape[1]
    if m.get("kind") == "multi-entity":
        obs = [c for agent in m["agents"] for c in agent["obs_columns"]]
        act = [c for agent in m["agents"] for c in agent["action_columns"]]
        if obs != list(range(width)) or act != list(range(actions)):
            d.problems.append(f"{root}: manifest agents' columns do not tile data/state ({width}) and data/action "
                              f"({actions}) in order")  # fmt: skip
        return
    params = m["params"]
    try:
        fact = factorization_from_params(params, root)
        layout = fact.layout_for_width(width, root)
    except (KeyError, TypeError, MangoError) as exc:
        d.problems.append(f"{root}: manifest params name no usable factorization: {exc}")
        return
    for k, (want, have) in enumerate(zip([a.to_json() for a in fact.agent_columns(layout)], m["agents"],
                                         strict=False)):  # fmt: skip
        differs = [key for key in want if want[key] != have.get(key)]
        if differs:
            d.problems.append(f"{root}: manifest agents[{k}].{differs[0]} is not factorization {fact.name!r}'s")
            return
    if len(m["agents"]) != len(fact.agents):
        d.problems.append(f"{root}: manifest has {len(m['agents'])} agents, factorization {fact.name!r} "
                          f"{len(fact.agents)}")  # fmt: skip


def _rows_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rows where two time-first arrays of one shape differ (NaN differs from everything)."""
    ne = a != b
    return np.flatnonzero(ne.reshape(ne.shape[0], -1).any(axis=1)) if ne.ndim > 1 else np.flatnonzero(ne)


def _first(bad: np.ndarray, why: Callable[[int], str]) -> tuple[int, str]:
    t = int(bad[0])
    return t, why(t)


def check_relations(d: Deep) -> None:
    m, full = d.ds.manifest, d.full
    n, params = d.ds.num_rows, m["params"]
    multi = m.get("kind") == "multi-entity"
    gi = full.get("data/goal_index")
    in_range = None
    if gi is not None:
        outside = np.flatnonzero((gi < 0) | (gi >= n))
        d.blame(outside, {"data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, outside 0..{n - 1}")})
        in_range = np.flatnonzero((gi >= 0) & (gi < n))

    if d.has("data/goal", "data/state", "data/goal_index"):
        goal, state = full["data/goal"], full["data/state"]
        bad = in_range[_rows_differ(goal[in_range], state[gi[in_range]])]

        def state_row(b: np.ndarray) -> tuple[int, str]:
            t = int(b[np.argmin(gi[b])])
            return int(gi[t]), f"differs from data/goal row {t}, whose goal it is"

        d.blame(bad, {
            "data/goal": lambda b: _first(b, lambda t: f"is not data/state[goal_index] (row {int(gi[t])})"),
            "data/state": state_row,
            "data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, whose state is not data/goal row {t}"),
        })  # fmt: skip

    for k, agent in enumerate(m["agents"]):
        for kind, source, cols in (("obs", "data/state", agent["obs_columns"]),
                                   ("action", "data/action", agent["action_columns"]),
                                   ("goal", "data/goal", agent["obs_columns"])):  # fmt: skip
            name = f"data/agents/{k}/{kind}"
            if not d.has(name, source) or (full[source].ndim != 2 or max(cols, default=-1) >= full[source].shape[1]):
                continue
            picked = full[source][:, list(cols)]
            if picked.shape != full[name].shape:
                d.problems.append(f"{d.ds.root}: {name} has shape {list(full[name].shape)}, agent {agent['name']}'s "
                                  f"columns of {source} {list(picked.shape)}")  # fmt: skip
                continue
            bad = _rows_differ(full[name], picked)
            d.blame(bad, {
                name: lambda b, s=source, a=agent["name"]: _first(b, lambda t: f"is not {s}[{t}, agent {a}'s columns]"),
                source: lambda b, x=name: _first(b, lambda t: f"differs from {x} there"),
            })  # fmt: skip

    try:
        spec = RewardSpec(**{**params["reward"], "columns": tuple(params["reward"]["columns"])})
    except (KeyError, TypeError, MangoError) as exc:
        d.problems.append(f"{d.ds.root}: manifest params.reward is unusable: {exc}")
        spec = None
    if spec is not None and d.has("data/reward", "data/goal_index", "data/state") and len(in_range) == n:
        state, reward = full["data/state"], full["data/reward"]
        rows = np.arange(n)
        expected = entity_rewards(state, gi, spec, m["agents"]) if multi else goal_reward(rows, gi, spec, state)
        if expected.shape != reward.shape:
            d.problems.append(f"{d.ds.root}: data/reward has shape {list(reward.shape)}, the reward spec gives "
                              f"{list(expected.shape)}")  # fmt: skip
        else:
            bad = _rows_differ(reward, expected)

            def wrong_reward(t: int) -> str:
                return f"is {_show(reward[t])}, the {spec.kind} reward of its goal (row {int(gi[t])}) is " \
                       f"{_show(expected[t])}"  # fmt: skip

            d.blame(bad, {
                "data/reward": lambda b: _first(b, wrong_reward),
                "data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, which does not give data/reward "
                                                                 f"{_show(reward[t])} there"),
            }, inputs=("data/state",) if spec.kind == "distance" else ())  # fmt: skip

    ends = full.get(fmt.EPISODE_ENDS)
    if ends is not None and gi is not None and "derived_from" not in params:
        try:
            draw = relabel_rows(ends, GoalSampling(**params["goals"]), params["seed"])
        except (KeyError, TypeError, MangoError) as exc:
            d.problems.append(f"{d.ds.root}: manifest params.goals or seed are unusable: {exc}")
        else:
            bad = np.flatnonzero(draw != gi)
            d.blame(bad, {"data/goal_index": lambda b: _first(b, lambda t: f"is {int(gi[t])}, the recorded draw "
                                                              f"(seed {params['seed']}) gives {int(draw[t])}")},
                    inputs=(fmt.EPISODE_ENDS,))  # fmt: skip

    if ends is not None and "data/valid" in full:
        valid = full["data/valid"]
        expected_valid = np.ones(n, dtype=bool)
        expected_valid[ends - 1] = False
        bad = np.flatnonzero(valid != expected_valid)
        implied = np.flatnonzero(~valid) + 1

        def ends_row(b: np.ndarray) -> tuple[int, str] | None:
            k = min(len(implied), len(ends))
            differ = np.flatnonzero(implied[:k] != ends[:k])
            e = int(differ[0]) if differ.size else k
            if e >= len(ends):
                return None
            said = f"ends it at row {int(implied[e])}" if e < len(implied) else "has no such episode"
            return e, f"is {int(ends[e])} (dataset row), but data/valid {said}"

        def wrong_valid(t: int) -> str:
            last = "not the last" if expected_valid[t] else "the last"
            return f"is {str(bool(valid[t])).lower()}, but row {t} is {last} of its episode"

        d.blame(bad, {"data/valid": lambda b: _first(b, wrong_valid), fmt.EPISODE_ENDS: ends_row})

    stages = params.get("goal_stages")
    if stages and ends is not None and d.has("data/stage_goal_index", "data/success"):
        stage, success = full["data/stage_goal_index"], full["data/success"]
        try:
            goal_stages = GoalStages(stages["anchor"], tuple(stages["fractions"]))
            expected_stages = goal_stages.rows(ends, success)
        except (KeyError, TypeError, ValueError, MangoError) as exc:
            d.problems.append(f"{d.ds.root}: manifest params.goal_stages is unusable: {exc}")
            return
        if expected_stages.shape != stage.shape:
            d.problems.append(f"{d.ds.root}: data/stage_goal_index has shape {list(stage.shape)}, the goal stages "
                              f"give {list(expected_stages.shape)}")  # fmt: skip
            return

        def success_row(b: np.ndarray) -> tuple[int, str] | None:
            """The first success frame the stored stage goals were made from, against today's."""
            if goal_stages.anchor != "success" or goal_stages.fractions[-1] != 1.0:
                return None
            e = int(np.searchsorted(ends, b[0], side="right"))
            lo, hi = (int(ends[e - 1]) if e else 0), int(ends[e])
            hits = np.flatnonzero(success[lo:hi])
            now, then = (lo + int(hits[0]) if hits.size else hi - 1), int(stage[lo, -1])
            if now == then:
                return None
            return min(now, then), f"makes row {now} the first success of episode {e}; its goal stages say {then}"

        d.blame(_rows_differ(stage, expected_stages), {
            "data/stage_goal_index": lambda b: _first(b, lambda t: f"is {stage[t].tolist()}, the goal stages of its "
                                                                   f"episode are {expected_stages[t].tolist()}"),
            "data/success": success_row,
        }, inputs=(fmt.EPISODE_ENDS,))  # fmt: skip


def _show(x: np.ndarray | np.generic) -> str:
    return str(np.asarray(x).tolist())
