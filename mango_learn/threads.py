"""How many torch threads a process should use: the CPUs that other processes leave free.

torch's CPU kernels run on OpenMP threads that wait for each other at the end of every parallel region. When another
process keeps one of the cores busy, the thread that shares its core is descheduled for whole time slices and every
other thread waits for it: on a 2-core machine with one core busy, IHIQL (2x4, 2×256) trained 2.2× slower at torch's
default of 2 threads than at 1 (docs/performance.md, "Threads"). So ``threads=0`` ("auto", the default of ``fit``,
``eval``, ``expert train`` and the sweep's serial runs) looks at the machine before the work starts:

- the CPUs this process may run on: its affinity mask (``taskset``, a container's cpuset), capped by a cgroup v2 CPU
  quota (``cpu.max``, Docker's ``--cpus``);
- how busy those CPUs are with other processes, sampled from ``/proc/stat`` over ``SAMPLE_S`` seconds, minus this
  process's own CPU time. Niced processes count too: the scheduler gives this process the core first, but each time
  one of its threads waits at a barrier the niced process runs and the thread wakes late (IHIQL's Quick start fit
  took 70 s at 2 threads beside a niced test run, 42 s alone). Steal time counts (a hypervisor's other guests hold
  the core);

and uses one thread per CPU that is at least half free, at least one. The choice is made once, when a run starts, and
recorded resolved in the run's ``config.json`` (``train.threads``): a resumed run keeps it, so a resume equals an
uninterrupted run whatever the machine is doing then. A number (``--set threads=N``, ``--threads N``) is taken as
given.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

SAMPLE_S = 0.15  # how long /proc/stat is watched for other processes' work
FREE_SHARE = 0.5  # a CPU counts as free when other processes use less than this share of it


@dataclass(frozen=True)
class ThreadChoice:
    """The torch thread count a process uses and what it was chosen from."""

    threads: int
    cpus: int  # CPUs this process may use (affinity, cgroup quota)
    busy: float | None  # CPUs' worth of other processes' work when it was chosen (None: given, or not measurable)
    given: bool  # the caller named the count (not chosen from the machine)

    def describe(self) -> str:
        if self.given:
            return f"{self.threads} torch thread{'s' * (self.threads != 1)} (as given)"
        load = "load not measurable" if self.busy is None else f"{self.busy:.1f} busy with other processes"
        return f"{self.threads} torch thread{'s' * (self.threads != 1)} ({self.cpus} CPUs, {load})"


def usable_cpus(proc: Path = Path("/proc"), cgroup_root: Path = Path("/sys/fs/cgroup")) -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup v2 CPU quota (rounded up)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = cgroup_quota(proc, cgroup_root)
    if quota is not None:
        cpus = min(cpus, max(1, math.ceil(quota - 1e-9)))
    return max(1, cpus)


def cgroup_quota(proc: Path = Path("/proc"), cgroup_root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """The cgroup v2 ``cpu.max`` quota of this process's cgroup in CPUs, or None (no limit, no cgroup v2)."""
    try:
        lines = (proc / "self" / "cgroup").read_text().splitlines()
        group = next((line.split(":", 2)[2] for line in lines if line.startswith("0::")), None)
        if group is None or ".." in Path(group).parts:
            return None
        text = (cgroup_root / group.lstrip("/") / "cpu.max").read_text().split()
    except (OSError, IndexError, ValueError):
        return None
    if len(text) != 2 or text[0] == "max":
        return None
    try:
        quota, period = int(text[0]), int(text[1])
    except ValueError:
        return None
    return quota / period if quota > 0 and period > 0 else None


def cpu_ticks(cpus: set[int]) -> tuple[int, int] | None:
    """(busy, total) clock ticks of ``cpus`` from /proc/stat; busy counts user, nice, system, irq, softirq and steal
    time, not idle or iowait."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    busy = total = 0
    seen = 0
    for line in lines:
        name, _, rest = line.partition(" ")
        if not name.startswith("cpu") or name == "cpu" or not name[3:].isdigit() or int(name[3:]) not in cpus:
            continue
        values = [int(v) for v in rest.split()[:8]]
        if len(values) < 8:
            return None
        user, nice, system, idle, iowait, irq, softirq, steal = values
        busy += user + nice + system + irq + softirq + steal
        total += user + nice + system + idle + iowait + irq + softirq + steal
        seen += 1
    return (busy, total) if seen else None


def busy_elsewhere(sample_s: float = SAMPLE_S) -> float | None:
    """CPUs' worth of work that other processes did on this process's CPUs over ``sample_s`` seconds, or
    None where /proc/stat cannot be read."""
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    before, own_before, t0 = cpu_ticks(cpus), _own_seconds(), time.monotonic()
    if before is None:
        return None
    time.sleep(sample_s)
    after, own_after, t1 = cpu_ticks(cpus), _own_seconds(), time.monotonic()
    if after is None or after[1] <= before[1]:
        return None
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    busy_cpu_s = (after[0] - before[0]) / tick - (own_after - own_before)
    return max(0.0, busy_cpu_s / max(t1 - t0, 1e-6))


def _own_seconds() -> float:
    t = os.times()
    return t.user + t.system


def choose(threads: int = 0, sample_s: float = SAMPLE_S) -> ThreadChoice:
    """``threads`` when it is a count (> 0), else one per usable CPU that other processes leave at least half free
    (at least one)."""
    cpus = usable_cpus()
    if threads > 0:
        return ThreadChoice(threads, cpus, None, True)
    busy = busy_elsewhere(sample_s)
    if busy is None:
        return ThreadChoice(cpus, cpus, None, False)
    free = cpus - busy
    return ThreadChoice(max(1, min(cpus, math.floor(free + FREE_SHARE))), cpus, round(busy, 2), False)


def use(threads: int = 0, sample_s: float = SAMPLE_S) -> ThreadChoice:
    """``choose`` and set torch's intra-op thread count to the choice."""
    import torch

    choice = choose(threads, sample_s)
    torch.set_num_threads(choice.threads)
    return choice
