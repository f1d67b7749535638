"""Training on a shared machine: how much of its quiet speed a command keeps while another process keeps one core
busy (``python -m benchmarks.shared_machine``, or ``python -m benchmarks shared``).

Each command runs as users run it, in a fresh process, in rounds that alternate the quiet case and the loaded one
(a spinning Python process pinned to the last CPU, started a second before the command). Figures are medians of the
rounds' wall times:

- ``fit``: ``mango-learn fit ihiql`` on a 2x4 antmaze dataset (2×256 networks, batch 256, 300 steps; the issue's
  case), with the thread count chosen by Mango (``--threads 0``, the default) and with every CPU (``--threads N``,
  what torch alone does);
- ``quick_start``: everything the README's Quick start's first command does after the install (demo, fit, eval),
  read from the README itself.

The goal (issue 29): a loaded run keeps at least 60 % of its quiet speed; the Quick start's part after the install
takes at most 45 s quiet and 90 s loaded. One JSON object to stdout, progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def log(message: str) -> None:
    print(f"[bench shared_machine] {message}", file=sys.stderr, flush=True)


class BusyCore:
    """A process spinning on the last CPU this process may use, while the ``with`` block runs."""

    def __enter__(self) -> BusyCore:
        cpu = sorted(os.sched_getaffinity(0))[-1]
        code = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass"
        self.proc = subprocess.Popen([sys.executable, "-c", code])
        time.sleep(1.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def timed(cmd: str, cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, shell=True, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})  # fmt: skip
    return time.perf_counter() - start


def quick_start_commands() -> str:
    """The README Quick start's first command after its install (``pip install … &&``)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quick start", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    first = block.strip().splitlines()[0]
    return first.split("&&", 1)[1].strip()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.shared_machine", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, help="scratch [default: a new temporary directory]")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=300, help="fit's steps")
    p.add_argument("--only", choices=["fit", "quick_start"], help="one of the two cases")
    args = p.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="mango-bench-shared-"))
    work.mkdir(parents=True, exist_ok=True)
    cpus = len(os.sched_getaffinity(0))
    demo = work / "demo"
    log(f"making the demo dataset in {demo}")
    timed(f"mango-data demo --out {shlex.quote(str(demo))} --force", work)
    dataset = demo / "antmaze-medium-navigate-2x4"
    fit = (f"mango-learn fit ihiql {shlex.quote(str(dataset))} --out {shlex.quote(str(work / 'run'))} "
           f"--steps {args.steps} --batch-size 256 --hidden 256,256 --force --quiet")  # fmt: skip
    cases = {"fit, threads chosen by Mango": f"{fit} --threads 0", f"fit, {cpus} threads (torch's default)":
             f"{fit} --threads {cpus}", "quick start after the install": quick_start_commands()}  # fmt: skip
    if args.only == "fit":
        cases.pop("quick start after the install")
    elif args.only == "quick_start":
        cases = {"quick start after the install": cases["quick start after the install"]}
    times: dict[str, dict[str, list[float]]] = {name: {"quiet": [], "loaded": []} for name in cases}
    chosen: dict[str, dict[str, list[int]]] = {name: {"quiet": [], "loaded": []} for name in cases}

    def record_threads(name: str, how: str, where: Path) -> None:
        """The thread count the run recorded (fit: its config.json)."""
        config = (where / "run" if where == work else where / "mango-demo" / "ihiql") / "config.json"
        if config.exists():
            chosen[name][how].append(json.loads(config.read_text())["train"]["threads"])

    scratch = work / "quick-start"
    scratch.mkdir(exist_ok=True)
    for r in range(args.rounds):
        for name, cmd in cases.items():
            where = scratch if name.startswith("quick") else work
            times[name]["quiet"].append(timed(cmd, where))
            record_threads(name, "quiet", where)
            with BusyCore():
                times[name]["loaded"].append(timed(cmd, where))
            record_threads(name, "loaded", where)
            log(f"round {r + 1}/{args.rounds} {name}: quiet {times[name]['quiet'][-1]:.1f} s, one core busy "
                f"{times[name]['loaded'][-1]:.1f} s")  # fmt: skip
    from benchmarks.side_by_side import cpu_isa, cpu_name

    rows = []
    for name, t in times.items():
        quiet, loaded = statistics.median(t["quiet"]), statistics.median(t["loaded"])
        rows.append({"what": name, "quiet_s": round(quiet, 2), "one_core_busy_s": round(loaded, 2),
                     "kept_speed": round(quiet / loaded, 3), "all_s": t, "threads": chosen[name]})  # fmt: skip
    print(json.dumps({"benchmark": "shared_machine", "cpu": cpu_name(), "isa": cpu_isa(), "cpus": cpus,
                      "rounds": args.rounds, "fit_steps": args.steps, "rows": rows}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
