"""A stacked linear layer with few outputs, forward and forward + backward, computed as ``x @ W + b`` (one batched
matmul with the outputs as columns) and as ``(Wᵀ xᵀ + bᵀ)ᵀ`` (the outputs as rows), which ``StackedLinear`` uses on
a CPU below ``mango_learn.nets.NARROW_OUT`` outputs. The shapes are the heads of the benchmark's networks: a value
(1 output), a goal representation (10), an ant's actions (8), at both of the side-by-side sizes, one and two
members, and widths around the cut-off (16, 32). Interleaved rounds, medians, µs; one JSON object on stdout.

    python -m benchmarks.narrow_matmul --threads 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

import torch


def columns(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(b, x, w)


def rows(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(b.mT, w.mT, x.mT).mT


def timed(fn: Callable[[], object], calls: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def passes(f: Callable, b: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
           upstream: torch.Tensor) -> tuple[Callable[[], object], Callable[[], object]]:  # fmt: skip
    """The forward pass of ``f`` and its forward + backward pass (all three gradients), as calls to time."""
    return (lambda: f(b, x, w)), (lambda: torch.autograd.grad(f(b, x, w), (x, w, b), upstream))


def main(argv: list[str] | None = None) -> None:
    from benchmarks.train_step import micro_header

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--calls", type=int, default=50, help="calls per timing")
    p.add_argument("--outputs", default="1,8,10,16,32")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    shapes = [(m, b, k, n) for m in (1, 2) for b, k in ((256, 256), (1024, 512))
              for n in (int(v) for v in args.outputs.split(","))]  # fmt: skip
    result = micro_header("narrow_matmul", args.threads, args.rounds)
    for members, batch, fan_in, fan_out in shapes:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(members, batch, fan_in, generator=g, requires_grad=True)
        w = torch.randn(members, fan_in, fan_out, generator=g, requires_grad=True)
        b = torch.randn(members, 1, fan_out, generator=g, requires_grad=True)
        upstream = torch.randn(members, batch, fan_out, generator=g)
        torch.testing.assert_close(rows(b, x, w), columns(b, x, w), rtol=1e-4, atol=1e-3)
        times: dict[str, list[float]] = {}
        for _ in range(args.rounds):
            for name, f in (("columns", columns), ("rows", rows)):
                forward, both = passes(f, b, x, w, upstream)
                with torch.no_grad():
                    times.setdefault(f"{name}_forward_us", []).append(timed(forward, args.calls))
                times.setdefault(f"{name}_forward_backward_us", []).append(timed(both, args.calls))
        row = {"members": members, "batch": batch, "fan_in": fan_in, "fan_out": fan_out,
               **{k: round(statistics.median(v), 1) for k, v in times.items()}}  # fmt: skip
        row["rows_over_columns_forward_backward"] = round(
            row["rows_forward_backward_us"] / row["columns_forward_backward_us"], 2)
        result["rows"].append(row)
        print(f"[bench narrow_matmul] {members}×[{batch}, {fan_in}] → {fan_out}: "
              f"{row['columns_forward_backward_us']} → {row['rows_forward_backward_us']} µs", file=sys.stderr)
    json.dump(result, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
