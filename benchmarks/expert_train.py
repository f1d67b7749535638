"""Where the time of `mango-learn expert train` goes: one SAC update (fp32 and bf16 hidden layers), one environment
step, one policy call — each timed alone on this CPU — and what that projects for OGBench's 400k steps, beside the
matmul-FLOP limit of an update at this CPU's measured matmul rate. One JSON object on stdout.

    MUJOCO_GL=egl python benchmarks/expert_train.py --threads 1
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def seconds_per_call(fn, calls: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls


def matmul_rate(dtype: torch.dtype) -> float:
    a, b = torch.randn(2, 256, 256, dtype=dtype), torch.randn(2, 256, 256, dtype=dtype)
    return 2 * 2 * 256**3 / seconds_per_call(lambda: torch.bmm(a, b), 300)


def update_flops(batch: int, obs: int = 29, act: int = 8, hidden: int = 256, critics: int = 2) -> float:
    """Matmul FLOPs of one update, in forward passes (a backward pass costs two): the actor on s' (1) and on s with
    its backward (3); the target critics (1), the critics with their backward (3), and the critics inside the actor
    loss with the backward to their input only (2)."""
    actor = 2 * batch * (obs * hidden + hidden * hidden + hidden * 2 * act)
    critic = critics * 2 * batch * ((obs + act) * hidden + hidden * hidden + hidden)
    return 4 * actor + 6 * critic


def main(argv: list[str] | None = None) -> None:
    from mango_learn.agents.sac import SAC, SACConfig, Transitions
    from mango_learn.expert import DirectionalAnt

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=256)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    b = args.batch_size
    g = torch.Generator().manual_seed(0)
    batch = Transitions(torch.randn(b, 29), torch.rand(b, 8) * 2 - 1, torch.randn(b), torch.ones(b), torch.randn(b, 29))
    flops = update_flops(b)
    result: dict = {"benchmark": "expert_train", "threads": args.threads, "batch_size": b,
                    "update_matmul_gflop": round(flops / 1e9, 3), "precision": {}}  # fmt: skip
    rates = {"fp32": matmul_rate(torch.float32), "bf16": matmul_rate(torch.bfloat16)}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        sac = SAC(SACConfig(precision=precision), 29, 8)
        opt = torch.optim.Adam(sac.trainable_parameters(), lr=1e-4, foreach=True)

        def update(sac=sac, opt=opt):
            loss, _ = sac.total_loss(batch, g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sac.after_step()

        s = seconds_per_call(update, args.updates)
        result["precision"][precision] = {
            "update_ms": round(1e3 * s, 2),
            "matmul_gflops_per_s": round(rates[precision] / 1e9, 1),
            "flop_limit_ms": round(1e3 * flops / rates[precision], 2),
        }
    env = DirectionalAnt(np.random.default_rng(0))
    env.reset()
    zero = np.zeros(8)

    def env_step():
        _, _, terminated, truncated = env.step(zero)
        if terminated or truncated:
            env.reset()

    sac = SAC(SACConfig(), 29, 8)
    obs = torch.randn(1, 29)
    result["env_step_ms"] = round(1e3 * seconds_per_call(env_step, 2000), 3)
    result["policy_call_ms"] = round(1e3 * seconds_per_call(lambda: sac.act(obs, g), 2000), 3)
    for r in result["precision"].values():
        per_step = r["update_ms"] + result["env_step_ms"] + result["policy_call_ms"]
        r["projected_400k_min"] = round(400_000 * per_step / 1e3 / 60, 1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
