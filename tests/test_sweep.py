"""`mango-learn sweep`: a tiny grid end to end (serially, and on a local Ray with 2 CPUs), restart skipping finished
runs and resuming partial ones, the report, and bad specs."""

from __future__ import annotations

import json
import textwrap

import pytest
from click.testing import CliRunner

from mango_data.errors import MangoError
from mango_learn.cli import cli
from mango_learn.sweep import load_spec, status, sweep


def _spec(tmp_path, dataset, algos=("gcmbc", "igcivl"), seeds=(0, 1), steps=20, extra=""):
    path = tmp_path / "grid.toml"
    path.write_text(textwrap.dedent(f"""\
        out = "runs"
        datasets = ["{dataset}"]
        algos = {json.dumps(list(algos))}
        seeds = {json.dumps(list(seeds))}
        steps = {steps}
        eval_episodes = 1
        eval_goals = [2]

        [train]
        batch_size = 32
        log_every = 10
        checkpoint_every = 10

        [set]
        hidden = "16,16"

        [resources]
        cpus = 1
        """) + extra)
    return path


def test_serial_sweep_trains_evaluates_skips_and_resumes(tmp_path, pointmaze_2x1):
    spec = load_spec(_spec(tmp_path, pointmaze_2x1))
    assert [(r.algo, r.seed) for r in spec.runs] == [("gcmbc", 0), ("gcmbc", 1), ("igcivl", 0), ("igcivl", 1)]
    assert spec.runs[0].out == str(tmp_path / "runs" / "pointmaze-2x1" / "gcmbc" / "seed-0")
    summaries, table = sweep(spec, "serial", log=lambda _: None)
    assert [s["status"] for s in summaries] == ["done"] * 4
    assert "gcmbc" in table and "igcivl" in table and (tmp_path / "runs" / "report.md").read_text() == table + "\n"
    for run in spec.runs:
        result = json.loads((tmp_path / run.out / "RESULT.json").read_text())
        assert result["step"] == 20 and result["seed"] == run.seed and [t["task_id"] for t in result["tasks"]] == [2]
        assert status(run) == "finished"
    # A restart skips what is finished; a longer sweep resumes each run from its checkpoint.
    again, _ = sweep(spec, "serial", log=lambda _: None)
    assert [s["status"] for s in again] == ["skipped"] * 4
    longer = load_spec(_spec(tmp_path, pointmaze_2x1, algos=("gcmbc",), seeds=(0,), steps=30))
    assert status(longer.runs[0]) == "partial"
    (summary,), _ = sweep(longer, "serial", log=lambda _: None)
    assert summary["status"] == "done" and summary["was"] == "partial"
    lines = (tmp_path / longer.runs[0].out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines if "loss" in json.loads(x)] == [10, 20, 30]


def test_a_failing_run_is_reported_and_the_others_finish(tmp_path, pointmaze_2x1):
    extra = ""
    path = _spec(tmp_path, pointmaze_2x1, algos=("gcmbc",), seeds=(0,), extra=extra)
    text = path.read_text().replace(f'datasets = ["{pointmaze_2x1}"]', f'datasets = ["{pointmaze_2x1}", "missing"]')
    path.write_text(text)
    r = CliRunner().invoke(cli, ["sweep", str(path), "--executor", "serial"])
    assert r.exit_code == 1
    assert "2 runs: 1 trained, 0 already finished, 1 failed" in r.output
    assert "missing" in r.output and "Traceback" not in r.output


def test_sweep_on_local_ray_with_two_cpus(tmp_path, pointmaze_2x1, local_ray):
    assert local_ray.cluster_resources()["CPU"] == 2
    spec = load_spec(_spec(tmp_path, pointmaze_2x1))
    summaries, _ = sweep(spec, "ray", log=lambda _: None)
    assert sorted((s["algo"], s["seed"], s["status"]) for s in summaries) == [
        ("gcmbc", 0, "done"), ("gcmbc", 1, "done"), ("igcivl", 0, "done"), ("igcivl", 1, "done")]  # fmt: skip
    serial_dir = tmp_path / "serial"
    serial_dir.mkdir()
    serial = load_spec(_spec(serial_dir, pointmaze_2x1, algos=("gcmbc",), seeds=(1,)))
    sweep(serial, "serial", log=lambda _: None)
    on_ray = json.loads((tmp_path / spec.runs[1].out / "RESULT.json").read_text())
    alone = json.loads((serial_dir / serial.runs[0].out / "RESULT.json").read_text())
    assert on_ray["checkpoint_sha256"] == alone["checkpoint_sha256"]  # same run, wherever it ran
    again, _ = sweep(spec, "ray", log=lambda _: None)
    assert {s["status"] for s in again} == {"skipped"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("out = 'r'\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\n", "give 'tasks'"),
        ("out = 'r'\ndatasets = ['d']\nalgos = ['nope']\nseeds = [0]\nsteps = 5\n", "unknown algorithm 'nope'"),
        ("out = 'r'\ndatasets = ['d']\nalgos = ['gcmbc']\nseeds = []\nsteps = 5\n", "'seeds' must be a non-empty"),
        ("out = 'r'\ntasks = ['antmaze-*']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\n", "needs 'data_dir'"),
        ("out = 'r'\ndata_dir = 'd'\ntasks = ['zzz-*']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\n",
         "matches no recipe"),
        ("out = 'r'\ndatasets = ['d']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\nbogus = 1\n", "unknown key(s) bogus"),
        ("out = 'r'\ndatasets = ['d']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\n[train]\nsteps = 9\n",
         "top-level keys"),
        ("out = 'r'\ndatasets = ['d']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 'many'\n",
         "'steps': expected an integer, got 'many'"),
        ("out = [\n", "not valid TOML"),
    ],
)
def test_bad_specs_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(MangoError, match=message.replace("(", r"\(").replace(")", r"\)")) as info:
        load_spec(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


GOOD = "out = 'r'\ndatasets = ['d']\nalgos = ['gcmbc']\nseeds = [0]\nsteps = 5\n"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("datasets = ['d']", "datasets = 'ds'"), "'datasets' must be a non-empty list, got a string"),
        (("algos = ['gcmbc']", "algos = 'gcmbc'"), "'algos' must be a non-empty list, got a string"),
        (("seeds = [0]", "seeds = [0, 1, 0]"), "'seeds' lists seed 0 twice (its runs would share a directory)"),
        (("algos = ['gcmbc']", "algos = ['gcmbc', 'gcmbc']"), "'algos' lists algorithm 'gcmbc' twice"),
        (("seeds = [0]", "seeds = [-1]"), "seeds: must be in [0, "),
        (("seeds = [0]", "seeds = [1.5]"), "seeds: expected an integer, got 1.5"),
        (("seeds = [0]", "seeds = [true]"), "seeds: expected an integer, got True"),
        (("steps = 5", "steps = nan"), "'steps': expected an integer, got nan"),
        (("steps = 5", "steps = 0"), "'steps': must be in [1, "),
        (("steps = 5", "steps = 5\neval_episodes = 0"), "'eval_episodes': must be in [1, "),
        (("steps = 5", "steps = 5\neval_goals = [1, 1]"), "'eval_goals' lists goal 1 twice"),
        (("steps = 5", "steps = 5\n[train]\nprecision = 'fp64'"), "[train] precision: expected fp32 or bf16"),
        (("steps = 5", "steps = 5\n[train]\nbatch_size = 0"), "[train] batch_size: must be in [1, "),
        (("steps = 5", "steps = 5\n[train]\nbatch_size = '64'"), "[train] batch_size: expected an integer, got '64'"),
        (("steps = 5", "steps = 5\n[set]\nlr = nan"), "[set] for gcmbc: --set agent.lr=nan: must be a finite number"),
        (("steps = 5", "steps = 5\n[set]\nexpectile = 0.5"), "[set] for gcmbc: --set expectile: unknown setting"),
        (("steps = 5", "steps = 5\n[set]\nhidden = [0, 4]"), "--set agent.hidden=0,4: must be in [1, "),
        (("steps = 5", "steps = 5\n[resources]\ncpus = inf"), "[resources] cpus: must be a finite number"),
        (("steps = 5", "steps = 5\n[resources]\nmemory = 4"), "[resources] 'memory' is not a resource"),
        (("steps = 5", "steps = 5\n[ray]\nadress = 'auto'"), "[ray] 'adress' is not a Ray setting"),
        (("datasets = ['d']", "datasets = ['..']"), "dataset name (the task's directory) '..' must be a single name"),
        (("out = 'r'", "out = 'memory://runs'"), "'out' must be a local path, not a URL"),
        (("out = 'r'", "out = 3"), "'out' must be a non-empty string, got 3"),
    ],
)
def test_mistyped_sweep_fields_name_the_key(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    old, new = change
    assert old in GOOD
    path.write_text(GOOD.replace(old, new))
    with pytest.raises(MangoError) as info:
        load_spec(path)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_sweep_spec_errors_through_the_cli(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace("seeds = [0]", "seeds = [3, 3]"))
    r = CliRunner().invoke(cli, ["sweep", str(path), "--dry-run"])
    assert r.exit_code == 1 and "lists seed 3 twice" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "r").exists()


def test_recipe_patterns_expand_to_tasks(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text("out = 'r'\ndata_dir = 'data'\ntasks = ['antmaze-medium-*-2x4']\nalgos = ['gcmbc', 'ihiql']\n"
                    "seeds = [0, 1, 2]\nsteps = 1000000\n")  # fmt: skip
    spec = load_spec(path)
    tasks = sorted({r.task for r in spec.runs})
    assert tasks == ["antmaze-medium-explore-2x4", "antmaze-medium-navigate-2x4", "antmaze-medium-stitch-2x4"]
    assert len(spec.runs) == 3 * 2 * 3 and spec.runs[0].dataset == str(tmp_path / "data" / spec.runs[0].task)
    r = CliRunner().invoke(cli, ["sweep", str(path), "--dry-run"])
    assert r.exit_code == 0 and r.output.count("new ") == 18


def test_the_log_the_report_and_unevaluable_datasets(tmp_path, pointmaze_2x1):
    """One word per outcome in the log; report.md covers every finished run in `out`, not only this sweep's; a
    dataset naming no simulator fails before anything is trained."""
    import shutil

    from mango_data.format import spec as fmt

    lines: list[str] = []
    first = load_spec(_spec(tmp_path, pointmaze_2x1, algos=("gcmbc",), seeds=(0,), steps=10))
    summaries, _ = sweep(first, "serial", log=lines.append)
    assert summaries[0]["status"] == "done"
    assert lines[0].startswith("[1/1] pointmaze-2x1 gcmbc seed 0: done, success ")

    blind = tmp_path / "blind"
    shutil.copytree(pointmaze_2x1, blind)
    m = json.loads((blind / "manifest.json").read_text())
    m["dataset"]["env"] = None
    m["content_sha256"] = fmt.manifest_content_sha256(m)
    (blind / "manifest.json").write_text(json.dumps(m))
    second = load_spec(_spec(tmp_path, blind, algos=("igcivl",), seeds=(1,), steps=10))
    lines.clear()
    summaries, table = sweep(second, "serial", log=lines.append)
    assert summaries[0]["status"] == "failed" and not (tmp_path / second.runs[0].out).exists()  # nothing trained
    assert lines == [f"[1/1] blind igcivl seed 1: failed: {blind}: names no simulator, so runs on it cannot be "
                     "evaluated; convert it with --env (e.g. antmaze-medium-v0) (0s)"]  # fmt: skip
    assert "FAILED" not in lines[0]
    report_md = (tmp_path / "runs" / "report.md").read_text()
    assert "gcmbc" in report_md and report_md == table + "\n"  # the first sweep's run is still reported
