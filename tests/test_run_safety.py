"""The learner side of data safety (issue 15): `fit --force` replaces only a Mango run, one writer per run directory,
writes that are whole or absent, every number checked, the dataset pinned as it loads, and every hostile but
ordinary input a one-line error naming it."""

from __future__ import annotations

import ast
import dataclasses
import errno
import json
import os
import shutil
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
import torch
import zarr
from click.testing import CliRunner

import mango_data
import mango_learn
from mango_data.errors import MangoError
from mango_learn import ranges
from mango_learn.agents import AGENTS
from mango_learn.agents.sac import SACConfig
from mango_learn.cli import cli
from mango_learn.config import TrainConfig
from mango_learn.expert.training import ExpertConfig
from mango_learn.sampler import SamplerConfig

TINY = ["--steps", "2", "--batch-size", "8", "--hidden", "8", "--log-every", "1"]


def invoke(*args) -> tuple[int, str]:
    """The command in this process: its exit code and output (a Python exception is a test failure)."""
    r = CliRunner().invoke(cli, [str(a) for a in args])
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.output


def refused(args: list, message: str, code: int = 1) -> str:
    """The command fails with ``code`` and an ``Error:`` line containing ``message`` (no traceback)."""
    status, output = invoke(*args)
    errors = [line for line in output.splitlines() if line.startswith("Error:")]
    assert status == code and len(errors) == 1, output
    assert message in errors[0], output
    assert "Traceback" not in output
    return errors[0]


def snapshot(root: Path) -> dict[str, bytes | str]:
    """Every entry under ``root`` (links as their targets, never followed) and its bytes."""
    out: dict[str, bytes | str] = {}
    for dirpath, dirs, names in os.walk(root):
        for name in dirs + names:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            out[rel] = f"-> {os.readlink(p)}" if p.is_symlink() else (b"<dir>" if p.is_dir() else p.read_bytes())
    return out


@pytest.fixture(scope="module")
def tiny_run(antmaze_2x4, tmp_path_factory):
    """A finished 2-step gcmbc run (shared: copy it before changing it)."""
    out = tmp_path_factory.mktemp("runs") / "run"
    mango_learn.fit("gcmbc", str(antmaze_2x4), out, steps=2, batch_size=8, sets={"hidden": "8"}, log_every=1)
    return out


@pytest.fixture
def run_copy(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    return out


@pytest.fixture
def dataset_copy(antmaze_2x4, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(antmaze_2x4, out)
    return out


# 1. Never delete what Mango did not write ----------------------------------------------------------------------


def test_a_run_directory_is_marked_and_follows_the_umask(tiny_run):
    config = json.loads((tiny_run / "config.json").read_text())
    assert (config["format"], config["format_version"], config["kind"]) == ("mango-run", 1, "fit")
    umask = os.umask(0)
    os.umask(umask)
    for name in ("config.json", "checkpoint.pt", "metrics.jsonl"):
        assert (tiny_run / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    assert sorted(p.name for p in tiny_run.iterdir()) == ["checkpoint.pt", "config.json", "metrics.jsonl"]


def test_force_on_a_user_directory_with_a_config_json_deletes_nothing(antmaze_2x4, tmp_path):
    """Issue 15's example: `fit --force` on any directory with a config.json deleted files in it."""
    mine = tmp_path / "mine"
    (mine / "photos").mkdir(parents=True)
    (mine / "config.json").write_text('{"lr": 3, "notes": "my own experiment"}')
    (mine / "metrics.jsonl").write_text('{"mine": true}\n')
    (mine / "checkpoint.pt").write_bytes(b"my weights")
    (mine / "photos" / "a.jpg").write_bytes(b"\xff\xd8 a photo")
    before = snapshot(mine)
    line = refused(["fit", "gcmbc", antmaze_2x4, "--out", mine, "--force", *TINY], "config.json: not a mango-learn run")
    assert "refusing to replace" in line
    assert snapshot(mine) == before


def test_force_refuses_a_run_holding_a_foreign_file(antmaze_2x4, run_copy):
    (run_copy / "notes.txt").write_text("keep me")
    before = snapshot(run_copy)
    refused(["fit", "gcmbc", antmaze_2x4, "--out", run_copy, "--force", *TINY],
            f"{run_copy / 'notes.txt'}: is not a file a mango-learn run writes; refusing to replace")  # fmt: skip
    assert snapshot(run_copy) == before
    (run_copy / "notes.txt").unlink()
    (run_copy / "checkpoints").mkdir()
    (run_copy / "checkpoints" / "best.pt").write_bytes(b"mine")  # not a step-N.pt a run writes
    refused(["fit", "gcmbc", antmaze_2x4, "--out", run_copy, "--force", *TINY], "checkpoints/best.pt: is not a file")
    assert (run_copy / "checkpoints" / "best.pt").read_bytes() == b"mine"


@pytest.mark.parametrize("entry", ["checkpoint.pt", "checkpoints", "eval-step-2.json"])
def test_force_never_follows_a_symlinked_entry(antmaze_2x4, run_copy, tmp_path, entry):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "step-00000001.pt").write_bytes(b"someone else's")
    target = elsewhere if entry == "checkpoints" else elsewhere / "step-00000001.pt"
    (run_copy / entry).unlink(missing_ok=True)
    (run_copy / entry).symlink_to(target)
    before, outside = snapshot(run_copy), snapshot(elsewhere)
    refused(["fit", "gcmbc", antmaze_2x4, "--out", run_copy, "--force", *TINY],
            f"{run_copy / entry}: is a symbolic link, which a run never writes")  # fmt: skip
    assert snapshot(run_copy) == before and snapshot(elsewhere) == outside


def test_force_replaces_a_run_with_its_evaluations_and_stray_temporaries(antmaze_2x4, run_copy):
    (run_copy / "checkpoints").mkdir()
    (run_copy / "checkpoints" / "step-00000002.pt").write_bytes(b"old")
    (run_copy / "eval-step-2.json").write_text("{}")
    (run_copy / "RESULT.json").write_text("{}")
    (run_copy / ".checkpoint.pt.k2j4h1x_.tmp").write_bytes(b"left by a killed run")
    status, output = invoke("fit", "igcivl", antmaze_2x4, "--out", run_copy, "--force", *TINY)
    assert status == 0, output
    assert sorted(p.name for p in run_copy.iterdir()) == ["checkpoint.pt", "config.json", "metrics.jsonl"]
    assert json.loads((run_copy / "config.json").read_text())["algo"] == "igcivl"
    refused(["report", run_copy], "no evaluation yet")  # the replaced run's evaluations are gone


def test_without_force_a_foreign_directory_is_called_so(antmaze_2x4, tmp_path, tiny_run):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text("{}")
    refused(["fit", "gcmbc", antmaze_2x4, "--out", mine, *TINY], "is not empty and holds no mango-learn run")
    refused(["fit", "gcmbc", antmaze_2x4, "--out", tiny_run, *TINY], "already holds a run; pass --resume")


# 2. One writer per output ----------------------------------------------------------------------------------------


def test_a_second_fit_into_the_same_out_fails_while_the_first_trains(antmaze_2x4, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    first = subprocess.Popen([sys.executable, "-m", "mango_learn.cli", "fit", "gcmbc", str(antmaze_2x4), "--out",
                              str(out), "--steps", "100000000", "--batch-size", "8", "--hidden", "8", "--log-every",
                              "1000", "--checkpoint-every", "100000000"], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (out / "config.json").exists():
            assert first.poll() is None, first.stderr.read()
            assert time.monotonic() < deadline, "the first fit never started"
            time.sleep(0.2)
        for args in (["gcmbc", str(antmaze_2x4), "--force", *TINY], ["gcmbc", "--resume", "--steps", "5"]):
            second = subprocess.run([sys.executable, "-m", "mango_learn.cli", "fit", *args, "--out", str(out)],
                                    env=env, capture_output=True, text=True)  # fmt: skip
            assert second.returncode == 1 and "Traceback" not in second.stderr, second.stderr
            assert second.stderr == f"Error: {out}: another mango-learn process is writing this run; wait for it " \
                                    "to finish or choose another --out\n"
        assert first.poll() is None  # undisturbed
        assert json.loads((out / "config.json").read_text())["train"]["steps"] == 100000000
    finally:
        first.terminate()
        first.wait(30)


def test_the_lock_is_released_when_fit_returns(antmaze_2x4, tmp_path):
    from mango_learn.training.loop import start

    out = tmp_path / "run"
    run = start("gcmbc", str(antmaze_2x4), out, TrainConfig(steps=1, batch_size=8), {"hidden": "8"})
    with pytest.raises(MangoError, match="another mango-learn process is writing this run"):
        start("gcmbc", str(antmaze_2x4), out, TrainConfig(steps=1, batch_size=8), {"hidden": "8"}, force=True)
    run.release()
    mango_learn.fit("gcmbc", str(antmaze_2x4), out, steps=1, batch_size=8, sets={"hidden": "8"}, force=True)
    mango_learn.fit("gcmbc", "", out, steps=2, resume_run=True)  # fit released its lock


# 3. Write failures leave nothing partial -------------------------------------------------------------------------


def _failing_replace(monkeypatch, name: str) -> None:
    real = os.replace

    def replace(src, dst, *a, **k):
        if Path(dst).name == name:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", replace)


def test_a_full_disk_at_the_checkpoint_leaves_no_partial_file(antmaze_2x4, tmp_path, monkeypatch):
    out = tmp_path / "run"
    _failing_replace(monkeypatch, "checkpoint.pt")
    refused(["fit", "gcmbc", antmaze_2x4, "--out", out, *TINY],
            f"{out / 'checkpoint.pt'}: cannot be written (No space left on device); nothing was changed")  # fmt: skip
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "metrics.jsonl"]  # no temporary file, no checkpoint
    assert json.loads((out / "config.json").read_text())["format"] == "mango-run"
    monkeypatch.undo()
    status, output = invoke("fit", "gcmbc", "--out", out, "--resume")  # from step 0: there was no checkpoint
    assert status == 0 and "to step 2" in output, output
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]


def test_a_config_that_cannot_be_written_leaves_no_directory(antmaze_2x4, tmp_path, monkeypatch):
    out = tmp_path / "new" / "run"
    _failing_replace(monkeypatch, "config.json")
    refused(["fit", "gcmbc", antmaze_2x4, "--out", out, *TINY], "config.json: cannot be written (No space left")
    assert not out.exists()  # the directory fit made is removed again: nothing half made


def test_a_torn_metrics_line_is_dropped_on_resume(run_copy):
    with open(run_copy / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "lo')  # a full disk mid-line
    status, output = invoke("fit", "gcmbc", "--out", run_copy, "--resume", "--steps", "3")
    assert status == 0, output
    steps = [json.loads(line)["step"] for line in (run_copy / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


@pytest.mark.parametrize("kind", ["parent is a file", "url", "out is a file"])
def test_out_must_be_a_local_directory(antmaze_2x4, tmp_path, kind):
    (tmp_path / "file").write_text("mine")
    out, message = {
        "parent is a file": (tmp_path / "file" / "run", "cannot create directory (Not a directory)"),
        "url": ("memory://runs/a", "memory://runs/a: --out must be a local path, not a URL"),
        "out is a file": (tmp_path / "file", "exists and is not a directory"),
    }[kind]
    refused(["fit", "gcmbc", antmaze_2x4, "--out", out, *TINY], message)
    assert (tmp_path / "file").read_text() == "mine" and not Path("memory:").exists()


# 4. Every number checked -------------------------------------------------------------------------------------------


CONFIGS = [*(cls.Config for cls in AGENTS.values()), SamplerConfig, TrainConfig, ExpertConfig, SACConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_config_field_has_a_checked_type_and_range(cls):
    types = ranges.hints(cls)
    defaults = cls()
    ranges.check_config(defaults, cls.__name__)  # the defaults pass
    for f in dataclasses.fields(cls):
        hint = types[f.name]
        base = ranges._split(hint)[0]
        assert base in (bool, int, float, str) or typing.get_origin(base) in (tuple, typing.Literal), f.name
        if base in (int, float) or typing.get_origin(base) is tuple:
            for bad in ("nan", "inf", "-1", "true", ""):
                if bad == "-1" and ranges._split(hint)[1].lo is None:
                    continue
                with pytest.raises(MangoError, match=f"--set {f.name}="):
                    ranges.check_value(f"--set {f.name}={bad}", bad, hint, text=True)
        text = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else str(f.default)
        assert ranges.check_value(f.name, text, hint, text=True) == f.default


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("lr=nan", "--set agent.lr=nan: must be a finite number"),
        ("lr=0", "--set agent.lr=0: must be > 0"),
        ("hidden=0,4", "--set agent.hidden=0,4: must be in [1, 65536]"),
        ("hidden=", "--set agent.hidden=: expected comma-separated integers"),
        ("batch_size=1.5", "--set train.batch_size=1.5: '1.5' is not an integer"),
        ("batch_size=0", "--set train.batch_size=0: must be in [1, "),
        ("seed=-1", "--set train.seed=-1: must be in [0, "),
        ("precision=fp64", "--set train.precision=fp64: expected fp32 or bf16"),
        ("device=tpu", "--set train.device=tpu: expected auto or cpu or cuda"),
        ("value_p_cur=1.5", "--set sampler.value_p_cur=1.5: must be in [0, 1]"),
        ("sampler.discount=1", "--set sampler.discount=1: must be in (0, 1)"),
        ("subgoal_steps=-3", "--set sampler.subgoal_steps=-3: must be in [1, "),
        ("shaped_radius=inf", "--set sampler.shaped_radius=inf: must be a finite number"),
        ("images=maybe", "--set sampler.images=maybe: expected true or false"),
        ("nonsense=1", "--set nonsense: unknown setting for gcmbc"),
        ("lr", "--set 'lr': expected key=value"),
    ],
)
def test_set_values_are_checked_against_their_field(antmaze_2x4, tmp_path, setting, message):
    refused(["fit", "gcmbc", antmaze_2x4, "--out", tmp_path / "run", "--steps", "2", "--set", setting], message)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("option", "value"),
    [("--steps", "0"), ("--steps", "1.5"), ("--batch-size", "-8"), ("--lr", "nan"), ("--lr", "-1e-3"),
     ("--seed", "-1"), ("--log-every", "0"), ("--checkpoint-every", "inf"), ("--eval-every", "-1"),
     ("--eval-episodes", "0")],
)  # fmt: skip
def test_fit_options_are_checked(antmaze_2x4, tmp_path, option, value):
    args = ["fit", "gcmbc", antmaze_2x4, "--out", tmp_path / "run", *TINY, option, value]
    refused(args, f"Invalid value for '{option}'", code=2)
    assert not (tmp_path / "run").exists()


def test_the_python_api_checks_its_arguments(antmaze_2x4, tmp_path):
    fit = mango_learn.fit
    ds, out = str(antmaze_2x4), tmp_path / "run"
    cases = [
        (dict(steps="5"), "steps: expected an integer, got '5'"),
        (dict(steps=2, batch_size=1.5), "batch_size: expected an integer, got 1.5"),
        (dict(steps=2, seed=True), "seed: expected an integer, got True"),
        (dict(steps=2, precision="fp64"), "precision: expected fp32 or bf16, got 'fp64'"),
        (dict(steps=2, batchsize=8), "fit: unknown setting 'batchsize' for gcmbc"),
        (dict(steps=2, sets={"lr": float("nan")}), "--set agent.lr: must be a finite number"),
        (dict(steps=2, sets=["lr=1"]), "sets: expected a dict"),
    ]
    for kwargs, message in cases:
        with pytest.raises(MangoError) as info:
            fit("gcmbc", ds, out, **kwargs)
        assert message in str(info.value), (kwargs, info.value)
        assert "sets" in kwargs or "--" not in str(info.value), info.value  # Python terms, not the CLI's flags
    assert not out.exists()


# 5. What trains is what is pinned ---------------------------------------------------------------------------------


@pytest.mark.parametrize("array", ["data/state", "data/reward"])
def test_fit_refuses_a_dataset_whose_array_bytes_were_edited(dataset_copy, tmp_path, array):
    stored = zarr.open_array(str(dataset_copy / "shards" / "shard-00000.zarr" / array), mode="r+")
    index = (5, 3) if stored.ndim == 2 else (5,)
    stored[index] = stored[index] + 1
    assert not mango_data.validate(str(dataset_copy)).ok  # what `mango-data validate` rejects...
    refused(["fit", "gcmbc", dataset_copy, "--out", tmp_path / "run", *TINY],
            f"shard-00000.zarr/{array}: checksum mismatch")  # ...fit refuses, naming the array  # fmt: skip
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("field", "value"), [("dataset.name", "antmaze-giant-stitch-v0"),
                                              ("dataset.env", "antmaze-giant-v0"),
                                              ("recipe", "antmaze-giant-stitch-2x4")])  # fmt: skip
def test_an_edited_manifest_fails_fit_and_eval(dataset_copy, tmp_path, field, value):
    run = tmp_path / "run"
    assert invoke("fit", "gcmbc", dataset_copy, "--out", run, *TINY)[0] == 0
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    section, _, key = field.rpartition(".")
    (manifest[section] if section else manifest)[key] = value
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    message = f"{dataset_copy / 'manifest.json'}: content_sha256 does not match"
    refused(["fit", "gcmbc", dataset_copy, "--out", tmp_path / "other", *TINY], message)
    refused(["fit", "gcmbc", "--out", run, "--resume", "--steps", "3"], message)
    refused(["eval", run, "--episodes", "1", "--tasks", "1"], message)
    assert not list(run.glob("eval-step-*.json"))


def test_eval_of_a_run_on_another_dataset_is_refused(dataset_copy, antmaze_4x2, tmp_path):
    run = tmp_path / "run"
    assert invoke("fit", "gcmbc", dataset_copy, "--out", run, *TINY)[0] == 0
    shutil.rmtree(dataset_copy)
    shutil.copytree(antmaze_4x2, dataset_copy)  # another dataset where the run's was
    refused(["eval", run, "--episodes", "1", "--tasks", "1"], "it is not the run's dataset")


def test_an_eval_whose_dataset_vanished_runs_from_the_run_record(dataset_copy, tmp_path):
    run = tmp_path / "run"
    assert invoke("fit", "gcmbc", dataset_copy, "--out", run, *TINY)[0] == 0
    shutil.rmtree(dataset_copy)
    status, output = invoke("eval", run, "--episodes", "1", "--tasks", "1")
    assert status == 0, output
    assert json.loads((run / "eval-step-2.json").read_text())["dataset_checked"] is False


def test_the_sampler_reads_only_through_the_verifying_array(antmaze_2x4, monkeypatch):
    from mango_data.format.reader import Dataset
    from mango_learn.sampler import SAMPLER_ARRAYS, Sampler

    calls = []
    real = Dataset.array

    def array(self, name, verify=True):
        calls.append((name, verify))
        return real(self, name, verify)

    def bypass(*args, **kwargs):
        raise AssertionError("a read that skips verification")

    monkeypatch.setattr(Dataset, "array", array)
    for other in ("shard_array", "episodes_array", "episode"):
        monkeypatch.setattr(Dataset, other, bypass)
    Sampler(mango_data.open(str(antmaze_2x4)), SamplerConfig(), torch.device("cpu"), seed=0)
    assert {n for n, _ in calls} == set(SAMPLER_ARRAYS) and all(v for _, v in calls)


def test_every_torch_load_is_weights_only():
    roots = [Path(mango_learn.__file__).parent, Path(mango_data.__file__).parent]
    calls = 0
    for path in (p for root in roots for p in root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.load":
                calls += 1
                kw = {k.arg: k.value for k in node.keywords}
                assert "weights_only" in kw and ast.literal_eval(kw["weights_only"]) is True, f"{path}:{node.lineno}"
    assert calls >= 2  # mango_learn.run_files.load_checkpoint and mango_data.sim.actor.read_expert_file


# 8. Errors name the input -----------------------------------------------------------------------------------------


def _damage(run: Path, what: str) -> None:
    if what == "config not JSON":
        (run / "config.json").write_text("{not json")
    elif what == "config missing":
        (run / "config.json").unlink()
    elif what == "config wrong type":
        config = json.loads((run / "config.json").read_text())
        config["train"]["batch_size"] = "many"
        (run / "config.json").write_text(json.dumps(config))
    elif what == "config unknown algo":
        config = json.loads((run / "config.json").read_text())
        config["algo"] = "nope"
        (run / "config.json").write_text(json.dumps(config))
    elif what == "config bad agents":
        config = json.loads((run / "config.json").read_text())
        config["dataset"]["agents"][0]["obs_columns"] = [10_000]
        (run / "config.json").write_text(json.dumps(config))
    elif what == "checkpoint truncated":
        data = (run / "checkpoint.pt").read_bytes()
        (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    elif what == "checkpoint foreign":
        torch.save({"weights": torch.zeros(3)}, run / "checkpoint.pt")
    elif what == "checkpoint of other networks":
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        state["agent"] = {k: torch.zeros(1) for k in state["agent"]}
        torch.save(state, run / "checkpoint.pt")


DAMAGE = {
    "config not JSON": "config.json: not valid JSON",
    "config missing": "(no config.json)",
    "config wrong type": "config.json: train.batch_size: expected an integer, got 'many'",
    "config unknown algo": "unknown algorithm 'nope'",
    "config bad agents": "config.json: dataset.agents[0].obs_columns: must be in [0, 28], got 10000",
    "checkpoint truncated": "checkpoint.pt: not a readable checkpoint (truncated or damaged?",
    "checkpoint foreign": "checkpoint.pt: not a mango-learn checkpoint (no 'step')",
    "checkpoint of other networks": "checkpoint.pt: does not fit the run's gcmbc networks",
}


@pytest.mark.parametrize("what", list(DAMAGE))
def test_a_damaged_run_is_a_one_line_error_for_resume_and_eval(run_copy, what):
    _damage(run_copy, what)
    message = DAMAGE[what]
    if what != "config bad agents":  # resume rebuilds the layout from the dataset
        refused(["fit", "gcmbc", "--out", run_copy, "--resume", "--steps", "3"], message)
    refused(["eval", run_copy, "--episodes", "1", "--tasks", "1"], message)


def test_hostile_eval_and_report_inputs(tiny_run, tmp_path):
    (tmp_path / "file").write_text("x")
    refused(["eval", tmp_path / "file"], "is not a run directory")
    refused(["eval", tmp_path / "nowhere"], "no such run directory")
    refused(["eval", tiny_run, "--tasks", "1,x"], "--tasks '1,x': 'x' is not an integer")
    refused(["eval", tiny_run, "--tasks", "1,1"], "expected distinct comma-separated task ids")
    refused(["eval", tiny_run, "--tasks", "0"], "must be in [1, ")
    refused(["eval", tiny_run, "--episodes", "0"], "Invalid value for '--episodes'", code=2)
    refused(["eval", tiny_run, "--seed", "-2"], "Invalid value for '--seed'", code=2)
    refused(["eval", tiny_run, "--out", "s3://bucket/r.json", "--episodes", "1"], "--out must be a local path")
    refused(["eval", "memory://runs/r"], "RUN must be a local path")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "eval-step-3.json").write_text(json.dumps({"tasks": [{"task_id": 1, "success": "high"}], "algo": "gcmbc",
                                                      "dataset": {"name": "d"}, "overall_success": 0.5}))  # fmt: skip
    (bad / "eval-step-x.json").write_text("ignored: not a step")
    refused(["report", bad], "eval-step-3.json: tasks[0].success: expected a number, got 'high'")
    (bad / "eval-step-4.json").write_text("[1, 2")
    refused(["report", bad], "eval-step-4.json: not valid JSON")
    refused(["report", tiny_run, "--out", "memory://t.md"], "--out must be a local path")


def test_hostile_expert_inputs(tmp_path):
    refused(["expert", "train", "--out", tmp_path / "e", "--set", "lr=nan"], "--set lr=nan: must be a finite")
    refused(["expert", "train", "--out", tmp_path / "e", "--set", "seed_steps=-1"], "--set seed_steps=-1: must be")
    refused(["expert", "train", "--out", tmp_path / "e", "--envs", "0"], "Invalid value for '--envs'", code=2)
    refused(["expert", "train", "--out", "memory://e"], "--out must be a local path")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text("{}")
    (mine / "expert.pt").write_bytes(b"my own expert")
    before = snapshot(mine)
    refused(["expert", "train", "--out", mine, "--force", "--steps", "10"], "not a mango-learn run config")
    assert snapshot(mine) == before
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"format": "mango-run", "format_version": 1, "kind": "expert",
                                                 "expert": {"steps": 0}, "sac": {}}))  # fmt: skip
    (run / "checkpoint.pt").write_bytes(b"torn")
    refused(["expert", "train", "--out", run, "--resume"], "config.json: expert.steps: must be in [1, ")
