"""`mango-learn report --plot`: matplotlib bars with labelled axes and error bars, tasks in the paper's order."""

import json
import subprocess
import sys

import pytest
from PIL import Image

from mango_learn.report import aggregate, figure, latest_result, task_order

TASKS = ("antmaze-large-navigate-v0", "antmaze-medium-navigate-v0", "my-own-task")


@pytest.fixture
def results(tmp_path):
    """Evaluation results as `mango-learn eval` writes them: 3 tasks × 2 algorithms × 2 seeds, 5 goals each."""
    paths = []
    for ds in TASKS:
        for algo, bonus in (("ihiql", 0.3), ("gcmbc", 0.0)):
            for seed in range(2):
                tasks = [{"task_id": k, "success": min(1.0, 0.1 * k + 0.2 * seed + bonus)} for k in range(1, 6)]
                path = tmp_path / f"{ds}-{algo}-{seed}.json"
                path.write_text(json.dumps({"tasks": tasks, "algo": algo, "overall_success": 0.1 * (seed + 1),
                                            "dataset": {"name": ds, "factorization": "2x4"}}))  # fmt: skip
                paths.append(path)
    return paths


def test_tasks_follow_the_papers_order():
    labels = [f"{t} (2x4)" for t in TASKS] + ["antmaze-medium-navigate-v0 (4x2)"]
    assert sorted(labels, key=task_order) == ["antmaze-medium-navigate-v0 (2x4)", "antmaze-medium-navigate-v0 (4x2)",
                                              "antmaze-large-navigate-v0 (2x4)", "my-own-task (2x4)"]  # fmt: skip


def test_the_figure_has_a_panel_per_task_bars_error_bars_and_labels(results):
    fig = figure(aggregate([latest_result(p) for p in results]))
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == ["antmaze-medium-navigate-v0 (2x4)", "antmaze-large-navigate-v0 (2x4)",
                                               "my-own-task (2x4)"]  # fmt: skip
    for ax in axes:
        assert ax.get_ylabel() == "success (%)" and ax.get_ylim() == (0.0, 105.0)
        assert [t.get_text() for t in ax.get_xticklabels()] == ["goal 1", "goal 2", "goal 3", "goal 4", "goal 5",
                                                                "overall"]  # fmt: skip
        bars = [c for c in ax.containers if c.__class__.__name__ == "BarContainer"]
        assert [len(b) for b in bars] == [6, 6]  # two algorithms, six groups
        heights = [round(r.get_height(), 6) for r in bars[1]]  # ihiql: mean over seeds 0 and 1 of 10k + 30 + 10
        assert heights == [50.0, 60.0, 70.0, 80.0, 90.0, 15.0]
        assert sum(1 for c in ax.containers if c.__class__.__name__ == "ErrorbarContainer") == 2
    assert axes[-1].get_xlabel() == "evaluation goal (mean ± std over runs)"
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == ["gcmbc", "ihiql"]


def test_report_plot_through_the_cli(results, tmp_path):
    out = tmp_path / "bars.png"
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", "report", *map(str, results), "--plot", str(out)],
                       capture_output=True, text=True)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stdout.index("antmaze-medium-navigate-v0") < p.stdout.index("antmaze-large-navigate-v0")
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size[0] == 800 and img.size[1] == 3 * 280
        assert len(img.convert("RGB").getcolors(maxcolors=1 << 20)) > 50  # drawn, not blank
