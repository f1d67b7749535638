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
from mango_learn.run import EVAL_PREFIX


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
    datasets = sorted({d for d, _ in table})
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
    """Per-goal success bars (one panel per task, one bar colour per algorithm, std as whiskers), drawn with PIL."""
    from PIL import Image, ImageDraw

    datasets = sorted({d for d, _ in table})
    algos = sorted({a for _, a in table})
    colours = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
    panel_w, panel_h, margin = 720, 260, 40
    img = Image.new("RGB", (panel_w, panel_h * len(datasets) + 30), "white")
    draw = ImageDraw.Draw(img)
    for j, a in enumerate(algos):
        draw.rectangle([margin + 110 * j, 8, margin + 110 * j + 10, 18], fill=colours[j % len(colours)])
        draw.text((margin + 110 * j + 14, 6), a, fill="black")
    for i, d in enumerate(datasets):
        top = 30 + i * panel_h
        keys = sorted({k for (dd, _), cells in table.items() if dd == d for k in cells}, key=_order)
        draw.text((margin, top + 4), d, fill="black")
        base, height = top + panel_h - 30, panel_h - 60
        draw.line([margin, base, panel_w - 10, base], fill="black")
        for frac in (0.0, 0.5, 1.0):
            y = base - frac * height
            draw.text((4, y - 6), f"{int(frac * 100)}%", fill="black")
        group_w = (panel_w - margin - 20) / len(keys)
        bar_w = group_w * 0.8 / len(algos)
        for g, k in enumerate(keys):
            x0 = margin + g * group_w + group_w * 0.1
            draw.text((x0, base + 6), k, fill="black")
            for j, a in enumerate(algos):
                cell = table.get((d, a), {}).get(k)
                if cell is None:
                    continue
                x = x0 + j * bar_w
                y = base - cell.mean / 100 * height
                draw.rectangle([x, y, x + bar_w - 2, base], fill=colours[j % len(colours)])
                lo, hi = (
                    base - max(cell.mean - cell.std, 0) / 100 * height,
                    base - min(cell.mean + cell.std, 100) / 100 * height,
                )
                draw.line([x + bar_w / 2, lo, x + bar_w / 2, hi], fill="black")
    png = io.BytesIO()
    img.save(png, format="PNG")
    files.make_dirs(path.parent)
    files.write_atomic(path, png.getvalue())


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
