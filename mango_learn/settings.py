"""The training loop's settings (``TrainConfig``), the ant expert's (``ExpertConfig``) and the compile setting,
without torch: ``fit``, ``expert train`` and the command line read their defaults, choices and help from here
(``mango-learn fit --help`` works on a data-only install)."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Literal

from mango_learn.ranges import BatchSize, Count, NonNegativeInt, Seed

COMPILE_MIN_STEPS = 5_000  # below this, a one-time compile (5 s from inductor's cache, a minute cold) doesn't pay
COMPILE_MAX_WIDTH = 511  # auto compiles networks up to this wide: wider, compiled and eager steps are within ±11 %


CompileSetting = Literal["auto", "true", "false"]  # train.compile and the expert's compile


def compile_setting(value: Any) -> Any:
    """A compile setting with a bool (compile=True / False from Python, or a run that recorded one) as "true" /
    "false"; anything else as it is (the config checks validate it)."""
    return ("true" if value else "false") if isinstance(value, bool) else value


class Defaults:
    """What the command line asks of a settings class: a field's default and a ``Literal`` field's choices."""

    @classmethod
    def default(cls, name: str) -> Any:
        """The default of the field ``name`` (what the command line's help states)."""
        return next(f.default for f in dataclasses.fields(cls) if f.name == name)

    @classmethod
    def choices(cls, name: str) -> tuple[str, ...]:
        """The values the ``Literal`` field ``name`` may take (the command line's choices)."""
        return typing.get_args(typing.get_type_hints(cls)[name])


@dataclass(frozen=True)
class TrainConfig(Defaults):
    steps: Count = 1_000_000  # gradient steps
    batch_size: BatchSize = 1024  # rows per batch (for every agent)
    seed: Seed = 0  # network initialization and batch sampling
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto | cpu | cuda
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16: autocast the forward passes (AMX on this CPU)
    log_every: Count = 1000  # write metrics.jsonl every this many steps (and at the last step)
    checkpoint_every: Count = 100_000  # keep checkpoints/step-N.pt every this many steps
    eval_every: NonNegativeInt = 0  # evaluate in the simulator every this many steps (and at the last step); 0: never
    eval_episodes: Count = 10  # episodes per task in those evaluations
    eval_env: str = ""  # simulator for them [default: the dataset's]
    # The whole step as one torch.compile'd graph (mango_learn.training.compiled): "auto" compiles when the run has at
    # least COMPILE_MIN_STEPS steps and its networks are at most COMPILE_MAX_WIDTH wide (where
    # benchmarks/side_by_side.py measures the gain); resolved to "true" or "false" when the run starts.
    compile: CompileSetting = "auto"
    # torch's CPU threads; 0: one per CPU that other processes leave at least half free when the run starts
    # (mango_learn.threads), resolved and recorded, so a resumed run keeps the count it started with.
    threads: NonNegativeInt = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "compile", compile_setting(self.compile))


EXPERT_ENV = "online-ant-xy-v0"  # the expert's online environment (mango_learn.expert.ant.DirectionalAnt)


@dataclass(frozen=True)
class ExpertConfig(Defaults):
    env: str = EXPERT_ENV  # the online environment (only online-ant-xy-v0 is known)
    steps: Count = 400_000  # environment steps, one SAC update each after the seed steps (OGBench's 400k)
    seed_steps: NonNegativeInt = 10_000  # uniform random actions before learning starts
    batch_size: Count = 256  # replay rows per update
    envs: Count = 1  # environments stepped in lockstep
    seed: Seed = 0  # networks, replay sampling, environments
    checkpoint_every: Count = 50_000  # keep checkpoint.pt every this many steps (episodes are cut there)
    eval_every: Count = 50_000  # evaluate the deterministic policy every this many steps (and at the end)
    eval_episodes: Count = 5  # 1000-step episodes per evaluation
    log_every: Count = 1000  # write training metrics every this many steps
    # torch intra-op threads; 0: one per CPU that other processes leave at least half free when the run starts
    # (mango_learn.threads), resolved and recorded, so a resume keeps the count
    threads: NonNegativeInt = 0
    # The update as one torch.compile'd graph (mango_learn.training.compiled.CompiledSACUpdate): "auto" compiles runs
    # of at least COMPILE_MIN_STEPS steps; resolved to "true" / "false" when the run starts and recorded, so a
    # resume keeps the mode.
    compile: CompileSetting = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "compile", compile_setting(self.compile))
