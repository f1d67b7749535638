"""The benchmark suite: ``python -m benchmarks all --json out.json`` (or one section: convert, train, eval,
manipulation, expert, verify), each figure printed beside the limit it is measured against.

- ``convert`` (P1): `mango-data convert` of an antmaze-sized OGBench file vs reading the source and writing its bytes
  raw (I/O), for 1 and 2 workers (``benchmarks/convert.py``);
- ``verify``: loading what the learner reads with checksum verification vs without (+10 % allowed)
  (``benchmarks/verify_load.py``);
- ``train`` (P2, P3): the sampler's batch time vs one plain gather of the same bytes and vs plain gathers of the same
  rows with their indices drawn in advance, and gradient steps/s of every
  algorithm vs the matmul-FLOP limit at this CPU's measured fp32/bf16 rate (``benchmarks/train_step.py``); with
  ``--ogbench CHECKOUT`` also each step time beside OGBench's own JAX agent's, eager and compiled, at (256, 2×256)
  and (1024, 3×512) (``benchmarks/side_by_side.py``);
- ``images``: the image encoder's forward + backward on a manipulation batch, per agent and as one grouped
  convolution, fp32 and bf16, vs its FLOP limit (``benchmarks/image_encoder.py``);
- ``eval`` (P4): OGBench's evaluation protocol vs the simulator alone (``benchmarks/eval.py``);
- ``manipulation`` (P5): RoboFactory-layout conversion vs h5py decoding of its frames
  (``benchmarks/convert_manipulation.py``);
- ``expert``: one SAC update vs its FLOP limit, env step and policy call (``benchmarks/expert_train.py``);
- ``shared``: ``fit`` and the README's Quick start with one core kept busy by another process vs quiet
  (``benchmarks/shared_machine.py``).

``--quick`` shrinks every section to a smoke run (seconds to minutes: the figures are then not the reference
ones); without it each section runs at its own defaults (antmaze-sized data: tens of minutes in all). The table goes
to stderr, the JSON (every section's full output plus the table's rows) to ``--json`` or stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

SECTIONS = ("convert", "verify", "train", "images", "eval", "manipulation", "expert", "shared")


def _run(module: str, argv: list[str]) -> dict[str, Any]:
    """A benchmark module's ``main(argv)``, its stdout JSON returned (its stderr progress passes through)."""
    main = importlib.import_module(f"benchmarks.{module}").main
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        main(argv)
    return json.loads(captured.getvalue())


def _figure(section: str, what: str, value: float, unit: str, limit: float, limit_what: str,
            higher_is_better: bool = False) -> dict[str, Any]:  # fmt: skip
    """One row: the measured value, the limit it is measured against, and value/limit (times: ≥ 1, slower than the
    limit by that factor; rates: ≤ 1, the share of the limit reached)."""
    return {"section": section, "what": what, "value": value, "unit": unit, "limit": limit,
            "limit_what": limit_what, "ratio": round(value / limit, 3) if limit else None,
            "higher_is_better": higher_is_better}  # fmt: skip


def convert_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    size = ["--episodes", "40", "--repeat", "1"] if quick else ["--repeat", "3"]
    argv = ["--workdir", str(work / "convert"), *size]
    out = _run("convert", argv)
    rows = [_figure("convert", f"convert {out['rows']:,} rows, {r['workers']} worker(s)", r["wall_s"], "s",
                    out["limit_s"], "np.load of the source + raw write (I/O)") for r in out["runs"]]  # fmt: skip
    return out, rows


def verify_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    out = _run("verify_load", ["--workdir", str(work / "verify"), *(["--quick"] if quick else [])])
    rows = [_figure("verify", f"load {out['rows']:,} rows with checksums (what fit reads)", out["verify_median_s"],
                    "s", out["plain_median_s"] * 1.10, "the same load without verification + 10%")]  # fmt: skip
    return out, rows


def train_section(work: Path, quick: bool, ogbench: Path | None = None, jax_python: str | None = None
                  ) -> tuple[dict, list[dict]]:  # fmt: skip
    argv = ["--workdir", str(work / "train"), "--factorizations", "2x4"]
    argv += ["--episodes", "40", "--steps", "3", "--algos", "gcmbc,ihiql"] if quick else []
    out = _run("train_step", argv)

    def sampler_label(s: dict) -> str:
        return (f"sampler batch {out['batch_size']}, {s['factorization']}"
                f"{' hierarchical' if s['hierarchical'] else ''} {s.get('mode', 'eager')}")  # fmt: skip

    rows = [_figure("sampler", sampler_label(s), s["ms_per_batch"], "ms", s["gather_limit_ms"],
                    "one index_select of the same bytes (memory)") for s in out["sampler"]]  # fmt: skip
    rows += [_figure("sampler", sampler_label(s), s["ms_per_batch"], "ms", s["row_gather_limit_ms"],
                     "index_select of the same rows, indices known (memory)")
             for s in out["sampler"] if "row_gather_limit_ms" in s]  # fmt: skip
    rows += [_figure("train", f"{r['algo']} {r['factorization']} {r['precision']} batch {out['batch_size']}",
                     r["steps_per_s"], "steps/s", r["limit_steps_per_s"],
                     f"matmul FLOPs at {out['matmul_rate'][r['precision']]['gflop_per_s']:.0f} GFLOP/s",
                     higher_is_better=True) for r in out["runs"]]  # fmt: skip
    if ogbench is not None:  # OGBench's own JAX agents beside Mango's, in one run (benchmarks/side_by_side.py)
        argv = ["--workdir", str(work / "train"), "--ogbench", str(ogbench)]
        argv += ["--jax-python", jax_python] if jax_python else []
        argv += ["--episodes", "40", "--rounds", "2", "--seconds", "0.1", "--algos", "hiql", "--sizes", "small",
                 "--factorizations", "1x8,2x4"] if quick else ["--threads", "1,2"]  # fmt: skip
        out["side_by_side"] = _run("side_by_side", argv)
        if not out["side_by_side"]["trusted"]:  # the harness's self-check failed: its figures are not published
            print("[benchmarks] side_by_side is not trusted (" + "; ".join(out["side_by_side"]["untrusted_because"])
                  + "): its rows are left out of the table", file=sys.stderr, flush=True)  # fmt: skip
            return out, rows
        rows += [_figure("train", f"{r['mango']} {r['factorization']} {r['precision']} {r['mode']} batch {r['batch']} "
                         f"{'×'.join(map(str, r['hidden']))}", r["mango_ms"], "ms", r["ogbench_ms"],
                         f"OGBench's JAX {r['ogbench'].upper()}, one agent, same size, {r['threads']} thread(s), "
                         f"{r['isa']}")
                 for r in out["side_by_side"]["rows"] if r["ogbench_ms"]]  # fmt: skip
    return out, rows


def eval_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    argv = ["--workdir", str(work / "eval")] + (["--episodes", "2", "--tasks", "1", "--sequential-episodes", "1"]
                                                if quick else [])  # fmt: skip
    out = _run("eval", argv)
    rows = [_figure("eval", f"evaluate {len(out['tasks'])} goals × {out['episodes_per_task']} episodes "
                    f"({out['env_steps']:,} steps)", out["eval_s"], "s", out["sim_s"],
                    "the simulator alone, same steps (random actions)")]  # fmt: skip
    rows += [_figure("eval", f"the same, simulators in {p['workers']} worker processes", p["eval_s"], "s",
                     out["sim_s"], "the simulator alone on one core, same steps") for p in out.get("parallel", [])]
    return out, rows


def images_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    quick_argv = ["--images", "32", "--size", "32", "--rounds", "1", "--rate-seconds", "0.05"]
    out = _run("image_encoder", quick_argv if quick else [])
    rows = [_figure("images", f"image encoder fwd+bwd {out['members']}×{out['images_per_member']} "
                    f"{out['size']}² {r['precision']} {r['mode'].replace('_', '-')}", r["seconds_median"], "s",
                    r["flop_limit_s"], f"conv FLOPs at {r['matmul_gflops']:.0f} GFLOP/s")
            for r in out["results"]]  # fmt: skip
    return out, rows


def manipulation_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    argv = ["--workdir", str(work / "manipulation")] + (["--episodes", "2", "--steps", "20", "--repeat", "1"]
                                                        if quick else [])  # fmt: skip
    out = _run("convert_manipulation", argv)
    rows = [_figure("manipulation", f"convert {out['frames']:,} frames to {out['image_size']}², {c['workers']} "
                    "worker(s)", c["convert_s"], "s", out["decode_s"], "h5py decoding of the frames")
            for c in out["convert"]]
    return out, rows


def expert_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    out = _run("expert_train", ["--updates", "30", "--rounds", "1", "--no-compiled"] if quick else ["--updates", "300"])
    rows = []
    for p, r in out["precision"].items():
        limit = f"matmul FLOPs at {r['matmul_gflops_per_s']:.0f} GFLOP/s"
        rows.append(_figure("expert", f"SAC update batch {out['batch_size']} {p}", r["update_ms"], "ms",
                            r["flop_limit_ms"], limit))  # fmt: skip
        if "compiled_update_ms" in r:
            rows.append(_figure("expert", f"SAC update batch {out['batch_size']} {p}, compiled",
                                r["compiled_update_ms"], "ms", r["flop_limit_ms"], limit))  # fmt: skip
    return out, rows


def shared_section(work: Path, quick: bool) -> tuple[dict, list[dict]]:
    argv = ["--workdir", str(work / "shared")] + (["--rounds", "1", "--steps", "20", "--only", "fit"] if quick else [])
    out = _run("shared_machine", argv)
    rows = [_figure("shared", f"{r['what']}, one core busy", r["one_core_busy_s"], "s", r["quiet_s"],
                    "the same command on a quiet machine") for r in out["rows"]]  # fmt: skip
    return out, rows


def table(rows: list[dict]) -> str:
    lines = [f"{'figure':58} {'value':>12} {'limit':>12}  {'ratio':>7}  limit is"]
    for r in rows:
        value, limit = f"{r['value']:.4g} {r['unit']}", f"{r['limit']:.4g} {r['unit']}"
        ratio = f"{r['ratio']:.2f}×" if r["ratio"] is not None else "-"
        lines.append(f"{r['what'][:58]:58} {value:>12} {limit:>12}  {ratio:>7}  {r['limit_what']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    p.add_argument("section", choices=["all", *SECTIONS])
    p.add_argument("--json", type=Path, help="write the JSON here [default: stdout]")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/mango-benchmarks"), help="built data, cached")
    p.add_argument("--quick", action="store_true", help="smoke-sized runs (not the reference figures)")
    p.add_argument("--ogbench", type=Path, help="train: also time OGBench's JAX agents from this checkout beside "
                   "Mango's (benchmarks/side_by_side.py)")  # fmt: skip
    p.add_argument("--jax-python", help="train --ogbench: a Python with jax and OGBench's agent dependencies "
                   "[$MANGO_JAX_PYTHON, else python]")  # fmt: skip
    args = p.parse_args(argv)
    sections = SECTIONS if args.section == "all" else (args.section,)
    result: dict[str, Any] = {"benchmark": "suite", "quick": args.quick, "sections": {}, "figures": []}
    for name in sections:
        start = time.perf_counter()
        print(f"[benchmarks] {name} …", file=sys.stderr, flush=True)
        extra = {"ogbench": args.ogbench, "jax_python": args.jax_python} if name == "train" else {}
        out, rows = globals()[f"{name}_section"](args.workdir, args.quick, **extra)
        result["sections"][name] = {**out, "suite_wall_s": round(time.perf_counter() - start, 1)}
        result["figures"] += rows
    print(table(result["figures"]), file=sys.stderr)
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    else:
        print(text)


if __name__ == "__main__":
    main()
