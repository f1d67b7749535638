"""Where the time of `mango-learn expert train` goes: one SAC update (fp32 and bf16 hidden layers), eager and
compiled (``training.compiled.CompiledSACUpdate``), one environment step, one policy call — each timed alone on
this CPU — and what that projects for OGBench's 400k steps, beside the matmul-FLOP limit of an update at this CPU's
measured matmul rate. Eager and compiled updates are timed in interleaved rounds (medians); both sample their batch
from a filled replay buffer, as the trainer does. One JSON object on stdout.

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
    from mango_learn.agents.sac import SAC, SACConfig
    from mango_learn.expert.ant import DirectionalAnt
    from mango_learn.expert.training import Replay
    from mango_learn.training.compiled import CompiledSACUpdate

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--updates", type=int, default=300, help="updates per round")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of eager and compiled updates")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--no-compiled", action="store_true", help="time the eager update only")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    b = args.batch_size
    rng = np.random.default_rng(0)
    rows = 20_000
    replay = Replay(rows, 29, 8)
    replay.add(rng.standard_normal((rows, 29)).astype(np.float32), rng.uniform(-1, 1, (rows, 8)).astype(np.float32),
               rng.standard_normal(rows).astype(np.float32), np.ones(rows, np.float32),
               rng.standard_normal((rows, 29)).astype(np.float32))  # fmt: skip
    flops = update_flops(b)
    result: dict = {"benchmark": "expert_train", "threads": args.threads, "batch_size": b,
                    "update_matmul_gflop": round(flops / 1e9, 3), "precision": {}}  # fmt: skip
    rates = {"fp32": matmul_rate(torch.float32), "bf16": matmul_rate(torch.bfloat16)}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        sac = SAC(SACConfig(precision=precision), 29, 8)
        opt = torch.optim.Adam(sac.trainable_parameters(), lr=1e-4, foreach=True)
        g = torch.Generator().manual_seed(0)

        def update(sac=sac, opt=opt, g=g):
            loss, _ = sac.total_loss(replay.sample(b, g), g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sac.after_step()

        compiled = None
        if not args.no_compiled:
            torch.manual_seed(0)
            sac_c = SAC(SACConfig(precision=precision), 29, 8)
            opt_c = torch.optim.Adam(sac_c.trainable_parameters(), lr=1e-4, foreach=True)
            compiled = CompiledSACUpdate(sac_c, opt_c, replay, b, torch.Generator().manual_seed(0))
            compiled()  # compiles (or loads inductor's cache)
        eager_s, compiled_s = [], []
        for _ in range(args.rounds):
            eager_s.append(seconds_per_call(update, args.updates))
            if compiled is not None:
                compiled_s.append(seconds_per_call(compiled, args.updates))
        r = result["precision"][precision] = {
            "update_ms": round(1e3 * float(np.median(eager_s)), 2),
            "matmul_gflops_per_s": round(rates[precision] / 1e9, 1),
            "flop_limit_ms": round(1e3 * flops / rates[precision], 2),
        }
        if compiled is not None:
            r["compiled_update_ms"] = round(1e3 * float(np.median(compiled_s)), 2)
            r["compiled_speedup"] = round(float(np.median(eager_s)) / float(np.median(compiled_s)), 2)
            r["compile_s"] = round(compiled.compile_seconds, 1)
    env = DirectionalAnt(np.random.default_rng(0))
    env.reset()
    zero = np.zeros(8)

    def env_step():
        _, _, terminated, truncated = env.step(zero)
        if terminated or truncated:
            env.reset()

    sac = SAC(SACConfig(), 29, 8)
    obs = torch.randn(1, 29)
    g = torch.Generator().manual_seed(0)
    result["env_step_ms"] = round(1e3 * seconds_per_call(env_step, 2000), 3)
    result["policy_call_ms"] = round(1e3 * seconds_per_call(lambda: sac.act(obs, g), 2000), 3)
    for r in result["precision"].values():
        rest = result["env_step_ms"] + result["policy_call_ms"]
        r["projected_400k_min"] = round(400_000 * (r["update_ms"] + rest) / 1e3 / 60, 1)
        if "compiled_update_ms" in r:
            r["compiled_projected_400k_min"] = round(400_000 * (r["compiled_update_ms"] + rest) / 1e3 / 60, 1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
