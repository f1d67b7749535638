"""Whether a side-by-side run may be published: the harness's self-check (``benchmarks/side_by_side.py``).

Three things can make a figure wrong while every step still runs correctly, and each is watched:

- **Another process on the pinned CPUs** (``LoadWatch``): their busy time in ``/proc/stat`` less the harness's own
  processes' CPU time, as a share of the pinned CPUs' time.
- **The two sides disturbing each other** (an idle XLA thread pool that spins, one process's memory or caches): each
  configuration is timed again alone in a fresh process and its median compared with the harness's.
- **The machine's own speed moving** (``SpeedProbe``): a virtual machine's vCPUs share their host's cores, caches and
  memory bandwidth with other guests, so the same code can run at half speed for minutes while nothing inside the
  guest is busy and ``/proc/stat`` shows no steal (measured on the 2-core AMD EPYC guest, 2026-12-24: one fixed
  [1024, 512] × [512, 512] matmul took 6.2 to 13.7 ms within four minutes, one thread, nothing else running). A
  fixed matmul is timed before every timed round, on either side and alone; when its spread over the run is above
  ``TOLERANCE`` figures measured at different moments do not compare, and the run says so, naming the probe's own
  figures, so that a solo mismatch can be told from a real one.

Any of them above ``TOLERANCE`` (10 %) and the run is not trusted: its JSON says why, and no table is written.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from pathlib import Path

TOLERANCE = 0.10  # largest allowed solo-vs-harness difference, share of the pinned CPUs for other processes, and
# spread of the speed probe over a run
PROBE_SHAPE = (1024, 512, 512)  # the speed probe's matmul: [M, K] × [K, N], fp32
PROBE_REPEATS = 8  # matmuls per probe, after two untimed ones (about 50 ms at one thread on a 2.4 GHz AVX2 core)


class LoadWatch:
    """Other processes' work on the pinned CPUs while rounds run: the CPUs' busy time (``/proc/stat``: user, nice,
    system, irq, softirq, steal) less this process's and the JAX worker's own CPU time."""

    def __init__(self) -> None:
        self.cpus = os.sched_getaffinity(0)
        self.other_s = 0.0  # CPU-seconds of other processes
        self.wall_s = 0.0
        self._start: tuple[float, float, float] | None = None
        self.pids: list[int] = []

    def _ticks(self) -> float:
        from mango_learn.threads import cpu_ticks

        ticks = cpu_ticks(self.cpus)
        if ticks is None:
            raise SystemExit("side_by_side: /proc/stat is not readable here, so the machine's load cannot be watched")
        return ticks[0] / os.sysconf("SC_CLK_TCK")

    def _ours(self) -> float:
        t = os.times()
        total = t.user + t.system
        for pid in self.pids:
            with contextlib.suppress(OSError, IndexError, ValueError):
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        return total

    def __enter__(self) -> LoadWatch:
        self._start = (self._ticks(), self._ours(), time.perf_counter())
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._start is not None
        ticks, ours, wall = self._start
        self.other_s += max(0.0, (self._ticks() - ticks) - (self._ours() - ours))
        self.wall_s += time.perf_counter() - wall

    @property
    def share(self) -> float:
        """Other processes' work as a share of the pinned CPUs' time."""
        return self.other_s / max(self.wall_s * len(self.cpus), 1e-9)


class SpeedProbe:
    """The machine's own speed, sampled: ms per fixed fp32 matmul (``PROBE_SHAPE``) at this process's torch thread
    count, the mean of ``PROBE_REPEATS`` after two untimed ones. Call it right before a timed round."""

    def __init__(self) -> None:
        import torch

        m, k, n = PROBE_SHAPE
        generator = torch.Generator().manual_seed(0)
        self._a = torch.randn(m, k, generator=generator)
        self._b = torch.randn(k, n, generator=generator)
        self._out = torch.empty(m, n)
        for _ in range(5):  # the first products of a process pay for its page faults and the BLAS's set-up
            torch.mm(self._a, self._b, out=self._out)

    def __call__(self) -> float:
        import torch

        for _ in range(2):
            torch.mm(self._a, self._b, out=self._out)
        start = time.perf_counter()
        for _ in range(PROBE_REPEATS):
            torch.mm(self._a, self._b, out=self._out)
        return (time.perf_counter() - start) / PROBE_REPEATS * 1e3


def spread(values: list[float]) -> float:
    """How far a run's probe figures range: (90th − 10th percentile) / median; 0 for fewer than two."""
    if len(values) < 2:
        return 0.0
    deciles = statistics.quantiles(values, n=10, method="inclusive")
    return (deciles[-1] - deciles[0]) / statistics.median(values)


def self_check(harness_ms: dict[str, float], alone_ms: dict[str, float], other_share: float,
               checked: bool = True, probe_ms: dict[str, tuple[float, float]] | None = None,
               probe_spread: float = 0.0) -> list[str]:  # fmt: skip
    """Why a run's figures are not to be published (none: trusted): a figure more than ``TOLERANCE`` away from the
    same configuration timed alone, other processes above ``TOLERANCE`` of the pinned CPUs, the speed probe's spread
    above ``TOLERANCE``, or no check made. ``probe_ms``: per key, the probe's median (in the harness, alone), named
    beside a figure that is off."""
    why = [] if checked else ["--no-self-check: no figure was checked alone"]
    for key, alone in alone_ms.items():
        off = abs(harness_ms[key] - alone) / alone
        if off > TOLERANCE:
            line = f"{key}: {harness_ms[key]:.2f} ms in the harness, {alone:.2f} ms alone ({off:.0%} apart)"
            if probe_ms and key in probe_ms:
                harness_probe, alone_probe = probe_ms[key]
                line += f"; the speed probe {harness_probe:.2f} ms beside the one, {alone_probe:.2f} beside the other"
            why.append(line)
    if other_share > TOLERANCE:
        why.append(f"other processes used {other_share:.0%} of the pinned CPUs during the rounds")
    if probe_spread > TOLERANCE:
        m, k, n = PROBE_SHAPE
        why.append(f"the machine's own speed moved: the speed probe (a fixed [{m}, {k}] × [{k}, {n}] fp32 matmul, "
                   f"timed before every round) ranged {probe_spread:.0%} (10th to 90th percentile over its median), "
                   "so figures taken at different moments do not compare")  # fmt: skip
    return why
