"""The image encoder's forward + backward pass on a manipulation run's batch: each agent through its own group of the
stacked convolutions (``ImageEncoder.forward``, what training runs) beside one grouped convolution per layer over
every agent's channels (``ImageEncoder.forward_grouped``, how it ran before), in fp32 and under bf16 autocast,
against the convolution-FLOP limit at this CPU's measured matmul rate. Interleaved rounds, medians; one JSON object
on stdout.

The default batch is a learning check's: 256 rows, each agent encoding four 64×64 frames per row (observation, next
observation and the two goals), two agents.

    python benchmarks/image_encoder.py --threads 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch


def log(message: str) -> None:
    print(f"[bench image_encoder] {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> None:
    from benchmarks.train_step import matmul_rate
    from mango_learn.nets import ImageEncoder

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--members", type=int, default=2, help="agents")
    p.add_argument("--images", type=int, default=1024, help="frames per agent per step (rows × 4)")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--rate-seconds", type=float, default=1.0, help="length of each matmul-rate measurement")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc = ImageEncoder(args.members, args.size)
    images = torch.randint(0, 256, (args.members, args.images, args.size, args.size, 3), dtype=torch.uint8)
    passes = {"per_agent": enc.forward, "grouped": enc.forward_grouped}

    def step(forward, dtype: torch.dtype) -> None:
        enc.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            out = forward(images)
        out.float().square().mean().backward()

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        step(enc.forward, torch.float32)
    flops = counter.get_total_flops()
    seconds: dict[tuple[str, str], list[float]] = {}
    precisions = {"fp32": torch.float32, "bf16": torch.bfloat16}
    for dtype in precisions.values():
        for forward in passes.values():
            step(forward, dtype)  # warm-up (oneDNN primitive creation)
    for r in range(args.rounds):
        for pname, dtype in precisions.items():
            for mode, forward in passes.items():
                start = time.perf_counter()
                step(forward, dtype)
                seconds.setdefault((pname, mode), []).append(time.perf_counter() - start)
        log(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{p}/{m} {v[-1]:.3f}s" for (p, m), v in seconds.items()))
    rows = []
    rates = {p: matmul_rate(d, torch.device("cpu"), seconds=args.rate_seconds)["gflop_per_s"] * 1e9
             for p, d in precisions.items()}  # fmt: skip
    for pname in precisions:
        # A CPU without native bf16 (no AMX or AVX512-BF16: e.g. an AMD EPYC without them) emulates bf16 matmuls far
        # below its fp32 rate, while oneDNN's bf16 convolutions convert and run at about the fp32 one: the bound is
        # the faster of the two rates.
        rate = max(rates.values()) if pname == "bf16" else rates[pname]
        for mode in passes:
            median = statistics.median(seconds[(pname, mode)])
            rows.append({"precision": pname, "mode": mode, "seconds_median": round(median, 4),
                         "seconds_all": [round(s, 4) for s in seconds[(pname, mode)]],
                         "flop_limit_s": round(flops / rate, 4), "ratio_to_limit": round(median * rate / flops, 2),
                         "matmul_gflops": round(rate / 1e9, 1)})  # fmt: skip
    speedup = {p: round(statistics.median(seconds[(p, "grouped")]) / statistics.median(seconds[(p, "per_agent")]), 2)
               for p in precisions}  # fmt: skip
    print(json.dumps({
        "what": "ImageEncoder forward + backward (the loss: mean square of the features)",
        "members": args.members, "images_per_member": args.images, "size": args.size, "threads": args.threads,
        "rounds": args.rounds, "flops_per_pass": flops,
        "limit": "FLOPs (torch.utils.flop_counter: convolutions and the linear layer, forward and backward) / "
                 "torch.bmm's best rate at the same precision (bf16: the faster of the bf16 and fp32 rates)",
        "results": rows, "per_agent_speedup_over_grouped": speedup,
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
