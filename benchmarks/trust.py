"""Whether a side-by-side run may be published: the harness's self-check (``benchmarks/side_by_side.py``).

Three things can make a figure wrong while every step still runs correctly, and each is watched:

- **Another process on the pinned CPUs** (``LoadWatch``): their busy time in ``/proc/stat`` less the harness's own
  processes' CPU time, as a share of the pinned CPUs' time.
- **The two sides disturbing each other** (an idle XLA thread pool that spins, one process's memory or caches): each
  configuration is timed again alone in a fresh process and its median compared with the harness's.
- **The machine's own speed moving** (``SpeedProbe``): a virtual machine's vCPUs share their host's cores, caches and
  memory bandwidth with other guests, so the same code can run at half speed for seconds to minutes while nothing
  inside the guest is busy and ``/proc/stat`` shows no steal (the 2-core AMD EPYC guest, 2026-12-24: one fixed
  [1024, 512] × [512, 512] matmul took 6.2 to 13.7 ms within four minutes, one thread, nothing else running). A
  fixed matmul is timed before every timed round, on either side and alone, and kept in the JSON; a figure that is
  off from its solo figure is reported with the probe's median beside each, so that the machine's drift can be
  told from a real difference. The probe informs and does not judge: its median over five samples moved by up to
  32 % between the harness and the solo rounds where the figures themselves agreed within 7 % (two threads, same
  guest), so as a criterion it would refuse runs on its own noise.

Either of the first two above ``TOLERANCE`` (10 %) and the run is not trusted: its JSON says why, and no table is
written.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from pathlib import Path

TOLERANCE = 0.10  # largest allowed solo-vs-harness difference, and share of the pinned CPUs other processes may use
PROBE_SHAPE = (1024, 512, 512)  # the speed probe's matmul: [M, K] × [K, N], fp32
PROBE_BATCHES, PROBE_REPEATS = 5, 4  # a probe: the median of 5 timed batches of 4 matmuls (after one untimed);
# about 130 ms at one thread on a 2.4 GHz AVX2 core, 65 ms at two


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
    count, the median of ``PROBE_BATCHES`` batches of ``PROBE_REPEATS`` products each (a hiccup of the host moves
    one batch, not the median). Call it right before a timed round."""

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

        torch.mm(self._a, self._b, out=self._out)
        batches = []
        for _ in range(PROBE_BATCHES):
            start = time.perf_counter()
            for _ in range(PROBE_REPEATS):
                torch.mm(self._a, self._b, out=self._out)
            batches.append((time.perf_counter() - start) / PROBE_REPEATS * 1e3)
        return statistics.median(batches)


def spread(values: list[float]) -> float:
    """How far a run's probe figures range: (90th − 10th percentile) / median; 0 for fewer than two."""
    if len(values) < 2:
        return 0.0
    deciles = statistics.quantiles(values, n=10, method="inclusive")
    return (deciles[-1] - deciles[0]) / statistics.median(values)


def self_check(harness_ms: dict[str, float], alone_ms: dict[str, float], other_share: float,
               checked: bool = True, probe_ms: dict[str, tuple[float, float]] | None = None,
               loadavg_before: list[str] | None = None) -> list[str]:  # fmt: skip
    """Why a run's figures are not to be published (none: trusted): a figure more than ``TOLERANCE`` away from the
    same configuration timed alone, other processes above ``TOLERANCE`` of the pinned CPUs, or no check made.
    ``probe_ms`` (per key, the speed probe's median beside the harness's rounds and beside the solo rounds) is named
    beside a figure that is off, to tell the machine's own drift from a real difference; it is not a criterion.
    ``loadavg_before`` (``/proc/loadavg``'s three figures when the run began) is named beside a load that is off."""
    why = [] if checked else ["--no-self-check: no figure was checked alone"]
    probe_ms = probe_ms or {}
    for key, alone in alone_ms.items():
        off = abs(harness_ms[key] - alone) / alone
        if off > TOLERANCE:
            line = f"{key}: {harness_ms[key]:.2f} ms in the harness, {alone:.2f} ms alone ({off:.0%} apart)"
            if key in probe_ms:
                in_harness, solo = probe_ms[key]
                line += f"; the speed probe {in_harness:.2f} ms beside the one, {solo:.2f} beside the other"
            why.append(line)
    if other_share > TOLERANCE:
        line = f"other processes used {other_share:.0%} of the pinned CPUs during the rounds"
        if loadavg_before:
            line += f" (load average {' '.join(loadavg_before)} before)"
        why.append(line)
    return why
