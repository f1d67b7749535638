"""`mango-learn report`: success rates of several runs aggregated over seeds (mean ± std), per task and overall, as
the paper's tables (Markdown or CSV) and as per-goal bar charts (PNG)."""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files, numbers
from mango_data.errors import MangoError
from mango_learn.run_files import EVAL_PREFIX


@dataclass(frozen=True)
class Cell:
    mean: float  # success in percent
    std: float
    runs: int

    def text(self) -> str:
        return f"{self.mean:.1f} ± {self.std:.1f}"


def latest_result(path: Path) -> dict:
    """A run directory's latest evaluation (``eval-step-N.json``), or an evaluation JSON file itself; every field
    the report uses is checked (a one-line MangoError naming the file)."""
    if path.is_file():
        chosen = path
    elif path.is_dir():
        steps = sorted((int(m.group(1)), p) for p in path.iterdir()
                       if (m := re.fullmatch(rf"{EVAL_PREFIX}([0-9]+)\.json", p.name)))  # fmt: skip
        if not steps:
            raise MangoError(f"{path}: no evaluation yet; run `mango-learn eval {path}` first")
        chosen = steps[-1][1]
    else:
        raise MangoError(f"{path}: no such run directory or result file")
    result = files.read_json(chosen, "evaluation result", limit=64 << 20)
    where = str(chosen)
    if not (isinstance(result, dict) and isinstance(result.get("tasks"), list) and isinstance(result.get("algo"), str)
            and isinstance(result.get("dataset"), dict) and isinstance(result["dataset"].get("name"), str)
            and "overall_success" in result):  # fmt: skip
        raise MangoError(f"{where}: not a mango-learn evaluation result (needs tasks, algo, dataset, overall)")
    numbers.probability(result["overall_success"], f"{where}: overall_success")
    for k, t in enumerate(result["tasks"]):
        if not isinstance(t, dict):
            raise MangoError(f"{where}: tasks[{k}] is not an object")
        numbers.integer(t.get("task_id"), f"{where}: tasks[{k}].task_id", 0)
        numbers.probability(t.get("success"), f"{where}: tasks[{k}].success")
    return result


def aggregate(results: list[dict]) -> dict[tuple[str, str], dict[str, Cell]]:
    """(dataset, algo) → {"task k": Cell, ..., "overall": Cell} over the runs (seeds) given."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        label = f"{r['dataset']['name']} ({r['dataset'].get('factorization', '?')})"
        trained_env = r["dataset"].get("env")
        if trained_env and r.get("env") and r["env"] != trained_env:  # evaluated on another simulator than its own
            label += f" on {r['env']}"
        if r.get("goal_stages"):  # a manipulation run scored on its demonstrations' goal stages one after another
            label += ", goal stages"
        groups.setdefault((label, r["algo"]), []).append(r)
    out = {}
    for key, runs in sorted(groups.items()):
        cells: dict[str, Cell] = {}
        task_ids = sorted({t["task_id"] for r in runs for t in r["tasks"]})
        for k in task_ids:
            values = [100 * t["success"] for r in runs for t in r["tasks"] if t["task_id"] == k]
            cells[f"task {k}"] = Cell(float(np.mean(values)), float(np.std(values)), len(values))
        overall = [100 * r["overall_success"] for r in runs]
        cells["overall"] = Cell(float(np.mean(overall)), float(np.std(overall)), len(overall))
        out[key] = cells
    return out


def markdown(table: dict[tuple[str, str], dict[str, Cell]]) -> str:
    """The paper's layout: one row per dataset, one column per algorithm (overall success %), then per-goal rows."""
    datasets = sorted({d for d, _ in table}, key=task_order)
    algos = sorted({a for _, a in table})
    lines = ["| task | " + " | ".join(algos) + " |", "|---" * (len(algos) + 1) + "|"]
    for d in datasets:
        cells = [table[(d, a)]["overall"].text() if (d, a) in table else "—" for a in algos]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    lines += ["", "Per goal (success %, mean ± std over runs):", ""]
    for d in datasets:
        keys = sorted({k for (dd, _), cells in table.items() if dd == d for k in cells}, key=_order)
        lines += [f"| {d} | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
        for a in algos:
            if (d, a) in table:
                lines.append(f"| {a} | " + " | ".join(table[(d, a)][k].text() for k in keys) + " |")
        lines.append("")
    return "\n".join(lines)


def csv_text(table: dict[tuple[str, str], dict[str, Cell]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["task", "algo", "goal", "success_mean", "success_std", "runs"])
    for (d, a), cells in table.items():
        for k in sorted(cells, key=_order):
            w.writerow([d, a, k, f"{cells[k].mean:.2f}", f"{cells[k].std:.2f}", cells[k].runs])
    return buf.getvalue()


def plot(table: dict[tuple[str, str], dict[str, Cell]], path: Path) -> None:
    """``figure(table)`` as a PNG at ``path`` (written atomically)."""
    png = io.BytesIO()
    figure(table).savefig(png, format="png", dpi=100)
    files.make_dirs(path.parent)
    files.write_atomic(path, png.getvalue())


def figure(table: dict[tuple[str, str], dict[str, Cell]]):
    """Per-goal success bars (a matplotlib Figure, no pyplot state): one panel per task in the paper's order, one
    bar colour per algorithm, the std over runs as error bars, labelled axes and a legend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    datasets = sorted({d for d, _ in table}, key=task_order)
    algos = sorted({a for _, a in table})
    fig = Figure(figsize=(8, 2.8 * len(datasets)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(datasets), 1, squeeze=False)[:, 0]
    width = 0.8 / len(algos)
    for ax, d in zip(axes, datasets, strict=True):
        keys = sorted({k for (dd, _), cells in table.items() if dd == d for k in cells}, key=_order)
        for j, a in enumerate(algos):
            cells = table.get((d, a), {})
            xs = [g + (j - (len(algos) - 1) / 2) * width for g, k in enumerate(keys) if k in cells]
            means = [cells[k].mean for k in keys if k in cells]
            stds = [cells[k].std for k in keys if k in cells]
            ax.bar(xs, means, width, yerr=stds, capsize=3, label=a, color=f"C{j}")
        ax.set_xticks(range(len(keys)), [k.replace("task ", "goal ") for k in keys])
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)")
        ax.set_title(d, fontsize="medium")
    axes[-1].set_xlabel("evaluation goal (mean ± std over runs)")
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small", title="algorithm")
    return fig


def task_order(label: str) -> tuple[int, str]:
    """The paper's task order — the recipes' (``manifests/recipes.toml``): antmaze navigate, stitch and explore over
    medium, large and teleport, then giant, antsoccer, manipulation, each with its factorizations — for a report
    label ``dataset (factorization)``; unknown tasks after, by name."""
    from mango_data.recipes import recipes

    order = {f"{r.dataset} ({r.factorization})": i for i, r in enumerate(recipes().values())}
    return order.get(label, len(order)), label


def report(paths: list[str | Path], out: str | Path | None = None, plot_path: str | Path | None = None) -> str:
    """Aggregate the runs (or result files) ``paths``; write ``out`` (.md or .csv) and ``plot_path`` (.png)."""
    if not paths:
        raise MangoError("give at least one run directory or evaluation result")
    out = files.local_path(out, "--out") if out is not None else None
    png = files.local_path(plot_path, "--plot") if plot_path is not None else None
    if out is not None and out.suffix not in (".md", ".csv"):
        raise MangoError(f"{out}: --out must end in .md or .csv")
    if png is not None and png.suffix != ".png":
        raise MangoError(f"{png}: --plot must end in .png")
    table = aggregate([latest_result(files.local_path(p, "RUNS")) for p in paths])
    text = markdown(table)
    if out is not None:
        files.make_dirs(out.parent)
        files.write_atomic(out, (csv_text(table) if out.suffix == ".csv" else text + "\n").encode())
    if png is not None:
        plot(table, png)
    return text


def _order(key: str) -> tuple[int, int]:
    return (1, 0) if key == "overall" else (0, int(key.split()[-1]))
