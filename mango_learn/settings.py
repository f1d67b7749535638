"""The training loop's settings (``TrainConfig``) and the compile setting, without torch: ``fit`` and the command line
read their defaults, choices and help from here (``mango-learn fit --help`` works on a data-only install)."""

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


@dataclass(frozen=True)
class TrainConfig:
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

    @classmethod
    def default(cls, name: str) -> Any:
        """The default of the field ``name`` (what the command line's help states)."""
        return next(f.default for f in dataclasses.fields(cls) if f.name == name)

    @classmethod
    def choices(cls, name: str) -> tuple[str, ...]:
        """The values the ``Literal`` field ``name`` may take (the command line's choices)."""
        return typing.get_args(typing.get_type_hints(cls)[name])

