"""Run configuration: the algorithm's config, the sampler's, the training loop's (``TrainConfig``, from
``mango_learn.settings``); OGBench's per-dataset overrides;
``--set key=value`` parsing; a run's ``config.json`` read back (``saved_config``) into its algorithm
(``get_agent_class``), its checked ``RunConfig`` and its dataset's record (``open_dataset`` opens it, identity
checked)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import mango_data
from mango_data.errors import MangoError
from mango_data.recipes import recipes
from mango_learn import ranges
from mango_learn.agents import AGENTS
from mango_learn.agents.base import Agent
from mango_learn.run_files import CONFIG
from mango_learn.sampler import SamplerConfig
from mango_learn.settings import TrainConfig


@dataclass
class RunConfig:
    algo: str
    agent: Any  # the algorithm's config dataclass
    sampler: SamplerConfig
    train: TrainConfig
    overrides: dict[str, Any] = field(default_factory=dict)  # what the dataset's family changed, for the record

    def to_json(self) -> dict:
        return {
            "algo": self.algo,
            "agent": asdict(self.agent),
            "sampler": asdict(self.sampler),
            "train": asdict(self.train),
            "overrides": self.overrides,
        }


def dataset_overrides(algo: str, manifest: dict) -> dict[str, Any]:
    """OGBench's per-dataset hyperparameters (impls/hyperparameters.sh) for the dataset this manifest came from, as
    ``section.field`` → value. GCBC never gets overrides; everyone else takes the giant discount and the stitch /
    explore actor goals; HIQL's alphas rise to 10 on explore; CRL's alpha is per family."""
    dataset = (manifest.get("dataset") or {}).get("name") or ""
    recipe = next((r for r in recipes().values() if r.dataset == dataset), None)
    if recipe is None or algo == "gcmbc":
        return {}
    if recipe.kind != "locomotion":
        return {"sampler.discount": recipe.discount, "agent.discount": recipe.discount}
    learner = recipe.learner
    out: dict[str, Any] = {
        "sampler.actor_p_traj": learner["actor_p_trajgoal"],
        "sampler.actor_p_rand": learner["actor_p_randomgoal"],
        "sampler.discount": recipe.discount,
        "agent.discount": recipe.discount,
    }
    if algo in ("ihiql", "hiql-ctde"):
        out["agent.high_alpha"] = learner["hiql_high_alpha"]
        out["agent.low_alpha"] = learner["hiql_low_alpha"]
    if algo == "icrl":
        out["agent.alpha"] = learner["crl_alpha"]
    return out


def build_config(algo: str, agent_cls: type, manifest: dict, sets: dict[str, str], train: TrainConfig) -> RunConfig:
    """Defaults → the algorithm's own goal sampling (its ``Config.sampler``) → the dataset's overrides → the user's
    ``--set`` values."""
    base = RunConfig(algo, agent_cls.Config(), replace(SamplerConfig(), **agent_cls.sampler_defaults), train)
    overrides = dataset_overrides(algo, manifest)
    cfg = base
    for key, value in overrides.items():
        cfg = _assign(cfg, key, value)
    cfg = apply_sets(cfg, sets)
    given = {q for key in sets for q in _targets(cfg, key)}
    cfg = complete_goal_mixes(cfg, given)
    # the record (and `fit`'s announcement) keeps the overrides that changed a default and that no --set replaced
    cfg.overrides = {k: v for k, v in overrides.items() if k not in given and _value(base, k) != _value(cfg, k)}
    return cfg


GOAL_MIXES = (("sampler.value_p_cur", "sampler.value_p_traj", "sampler.value_p_rand"),
              ("sampler.actor_p_traj", "sampler.actor_p_rand"))  # fmt: skip


def complete_goal_mixes(cfg: RunConfig, given: set[str]) -> RunConfig:
    """A goal mix of which ``--set`` gave some probabilities: the ones not given are rescaled (keeping their ratio)
    to make the mix sum to 1, so ``--set sampler.actor_p_rand=0.5`` means a half-random actor goal whatever the
    dataset's override was. A mix the user gave whole, or whose other probabilities are all zero, is left as it is
    (the sampler then refuses one that does not sum to 1, naming it)."""
    for mix in GOAL_MIXES:
        mine = [k for k in mix if k in given]
        rest = [k for k in mix if k not in given]
        if not mine or not rest:
            continue
        left = 1.0 - sum(_value(cfg, k) for k in mine)
        weights = [_value(cfg, k) for k in rest]
        if left < 0 or sum(weights) <= 0:
            if left < 0:
                raise MangoError(f"{', '.join(f'{k}={_value(cfg, k)}' for k in mine)}: these goal probabilities "
                                 "already sum to more than 1")  # fmt: skip
            continue
        for k, w in zip(rest, weights, strict=True):
            cfg = _assign(cfg, k, left * w / sum(weights))
    return cfg


def apply_sets(cfg: RunConfig, sets: dict[str, str]) -> RunConfig:
    """``cfg`` with the ``--set`` values ``sets`` (``key`` or ``section.key`` → text) parsed and assigned."""
    for key, text in sets.items():
        for qualified in _targets(cfg, key):
            cfg = _assign(cfg, qualified, text, parse=True)
    return cfg


def _targets(cfg: RunConfig, key: str) -> tuple[str, ...]:
    """The fields a ``--set key`` assigns: one, or for ``discount`` both γs (the agent's and its goal offsets')."""
    if key == "discount" and hasattr(cfg.agent, "discount"):
        return ("agent.discount", "sampler.discount")
    return (_qualify(cfg, key),)


def _value(cfg: RunConfig, qualified: str) -> Any:
    section, _, name = qualified.partition(".")
    return getattr(_sections(cfg)[section], name)


def parse_sets(items: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise MangoError(f"--set {item!r}: expected key=value")
        out[key.strip()] = value.strip()
    return out


def _sections(cfg: RunConfig) -> dict[str, Any]:
    return {"agent": cfg.agent, "sampler": cfg.sampler, "train": cfg.train}


def _qualify(cfg: RunConfig, key: str) -> str:
    """``high_alpha`` → ``agent.high_alpha``; ``sampler.discount`` stays. Ambiguous or unknown keys are errors."""
    sections = _sections(cfg)
    if "." in key:
        return key
    owners = [name for name, obj in sections.items() if key in {f.name for f in fields(obj)}]
    if not owners:
        known = sorted(f"{s}.{f.name}" for s, obj in sections.items() for f in fields(obj))
        raise MangoError(f"--set {key}: unknown setting for {cfg.algo}; known: {', '.join(known)}")
    if len(owners) > 1:
        raise MangoError(f"--set {key}: ambiguous, say {' or '.join(f'{o}.{key}' for o in owners)}")
    return f"{owners[0]}.{key}"


def _assign(cfg: RunConfig, key: str, value: Any, parse: bool = False) -> RunConfig:
    """``cfg`` with the field ``section.name`` set to ``value``, checked against the field's type and range
    (``parse``: ``value`` is a ``--set`` value, parsed from its text when it is a string)."""
    section, _, name = key.partition(".")
    sections = _sections(cfg)
    if section not in sections or name not in {f.name for f in fields(sections[section])}:
        raise MangoError(f"--set {key}: unknown setting for {cfg.algo}")
    obj = sections[section]
    hint = ranges.hints(type(obj))[name]
    if parse and isinstance(value, str):
        value = parse_value(key, value, hint)
    else:
        value = ranges.check_value(f"--set {key}" if parse else key, value, hint)
    new = replace(obj, **{name: value})
    return RunConfig(cfg.algo, *(new if s == section else o for s, o in sections.items()), cfg.overrides)


def parse_value(key: str, text: str, hint: Any) -> Any:
    """A ``--set key=value`` text for a field annotated ``hint`` (bool, int, float, str, a Literal or a tuple of
    ints, with the range its annotation gives): the value, or a one-line MangoError naming the key."""
    return ranges.check_value(f"--set {key}={text}", text, hint, text=True)


def get_agent_class(algo: str) -> type[Agent]:
    if algo not in AGENTS:
        raise MangoError(f"unknown algorithm {algo!r}; known: {', '.join(AGENTS)}")
    return AGENTS[algo]


def saved_config(out: Path, saved: dict) -> tuple[str, RunConfig, dict]:
    """A fit run's ``config.json`` (``saved``, as ``read_config`` returned it), every section checked: its algorithm,
    its ``RunConfig`` and its dataset record (a one-line MangoError naming the file and the key)."""
    where = str(out / CONFIG)
    algo = saved.get("algo")
    if not isinstance(algo, str):
        raise MangoError(f"{where}: not a mango-learn run config (no algo)")
    agent_cls = get_agent_class(algo)
    dataset = saved.get("dataset")
    if not (isinstance(dataset, dict) and isinstance(dataset.get("path"), str)
            and isinstance(dataset.get("content_sha256"), str)):  # fmt: skip
        raise MangoError(f"{where}: not a mango-learn run config (no dataset path and content_sha256)")
    sampler = saved.get("sampler")
    if isinstance(sampler, dict):  # a run made before these options: as it was trained
        sampler = {"global_images": False, "action_scaling": "none", **sampler}
    cfg = RunConfig(algo, ranges.build(agent_cls.Config, saved.get("agent"), f"{where}: agent"),
                    ranges.build(SamplerConfig, sampler, f"{where}: sampler"),
                    ranges.build(TrainConfig, saved.get("train"), f"{where}: train"),
                    saved.get("overrides") if isinstance(saved.get("overrides"), dict) else {})  # fmt: skip
    return algo, cfg, dataset


def open_dataset(path: str) -> mango_data.Dataset:
    """The dataset at ``path``, its manifest checked against its own ``content_sha256`` (an edited name, env or
    recipe is refused before it can change the overrides or the simulator); its arrays are verified as they load."""
    ds = mango_data.open(path)
    ds.check_identity()
    return ds
