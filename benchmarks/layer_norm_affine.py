"""A stacked value MLP (OGBench's: Dense → GELU → LayerNorm per hidden layer, a 1-wide head), forward + backward of
every parameter, with several members' hidden LayerNorm affine applied by the next layer to its weights
(``StackedLayerNorm.defers_affine``, Mango's default) and applied to the rows (``addcmul``, as before), on one
``mango_learn.nets.StackedMLP`` of each kind with the same parameters. The shapes are the side-by-side harness's two
sizes, (256, 2×256) and (1024, 3×512), an ensemble of 2 (one agent) and 4 members (two agents), input 39 (an ant's
29-d observation and HIQL's 10-d goal representation). Interleaved rounds, medians, ms; one JSON object on stdout.

    python -m benchmarks.layer_norm_affine --threads 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import torch

from mango_learn.nets import StackedLayerNorm, StackedMLP

SIZES = {"small": (256, (256, 256)), "large": (1024, (512, 512, 512))}
FAN_IN = 39


def mlp_pair(members: int, hidden: tuple[int, ...]) -> tuple[StackedMLP, StackedMLP]:
    """(affine on the next weights, affine on the rows): one MLP, its copy with ``defers_affine`` off."""
    torch.manual_seed(0)
    deferred = StackedMLP(members, FAN_IN, hidden, 1, layer_norm=True)
    with torch.no_grad():  # scale and shift away from their initial 1 and 0, as after training
        for norm in deferred.norms:
            norm.scale.uniform_(0.5, 1.5)
            norm.shift.normal_(0.0, 0.1)
    rows = StackedMLP(members, FAN_IN, hidden, 1, layer_norm=True)
    rows.load_state_dict(deferred.state_dict())
    for module in rows.modules():
        if isinstance(module, StackedLayerNorm):
            module.defers_affine = False
    return deferred, rows


def timed_steps(mlp: StackedMLP, x: torch.Tensor, calls: int) -> float:
    """ms per forward + backward of every parameter, after one untimed call (``narrow_matmul.timed``)."""
    from benchmarks.narrow_matmul import timed

    params = list(mlp.parameters())
    return timed(lambda: torch.autograd.grad(mlp(x).sum(), params), calls) / 1e3


def main(argv: list[str] | None = None) -> None:
    from benchmarks.train_step import micro_header

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--calls", type=int, default=5, help="forward + backward passes per timing")
    p.add_argument("--sizes", default="small,large")
    p.add_argument("--members", default="2,4")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = micro_header("layer_norm_affine", args.threads, args.rounds)
    for size in args.sizes.split(","):
        batch, hidden = SIZES[size]
        for members in (int(m) for m in args.members.split(",")):
            deferred, rows = mlp_pair(members, hidden)
            x = torch.randn(members, batch, FAN_IN, generator=torch.Generator().manual_seed(1))
            torch.testing.assert_close(deferred(x), rows(x), rtol=1e-4, atol=1e-4)
            times: dict[str, list[float]] = {"affine_on_rows_ms": [], "affine_on_weights_ms": []}
            for _ in range(args.rounds):
                times["affine_on_rows_ms"].append(timed_steps(rows, x, args.calls))
                times["affine_on_weights_ms"].append(timed_steps(deferred, x, args.calls))
            row = {"size": size, "batch": batch, "hidden": list(hidden), "members": members,
                   **{k: round(statistics.median(v), 2) for k, v in times.items()}}  # fmt: skip
            row["weights_over_rows"] = round(row["affine_on_weights_ms"] / row["affine_on_rows_ms"], 3)
            result["rows"].append(row)
            print(f"[bench layer_norm_affine] {size}, {members} members: {row['affine_on_rows_ms']} → "
                  f"{row['affine_on_weights_ms']} ms", file=sys.stderr)
    json.dump(result, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
