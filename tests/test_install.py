"""A data-only install: `mango-data convert / inspect / validate / curate / plot / export` without torch, MuJoCo,
OGBench or Gymnasium, and one line naming the extra for a command that needs one.

Each case runs the real CLI in a subprocess twice over: in this environment with every optional dependency made
unimportable (a ``sitecustomize`` on PYTHONPATH), and, when ``MANGO_DATA_ONLY_PYTHON`` names one (``.ci/run``
builds it with ``pip install -e .``, the core dependencies only), in a virtual environment where they were never
installed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests import helpers

OPTIONAL = ("torch", "mujoco", "ogbench", "gymnasium", "dm_control", "mani_skill", "sapien", "ray", "pyarrow", "av")
BLOCKER = f"""
import importlib.abc, sys

class _NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {OPTIONAL!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None

sys.meta_path.insert(0, _NotInstalled())
"""


def interpreters() -> list[str]:
    found = ["blocked"]
    if os.environ.get("MANGO_DATA_ONLY_PYTHON"):
        found.append("data-only venv")
    elif os.environ.get("CI"):
        pytest.fail("CI must set MANGO_DATA_ONLY_PYTHON (.ci/run builds the data-only venv)")
    return found


@pytest.fixture(params=interpreters())
def data_only(request, tmp_path):
    """Run a CLI (``mango_data.cli`` or ``mango_learn.cli``) as a data-only install would."""
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    if request.param == "blocked":
        site = tmp_path / "site"
        site.mkdir()
        (site / "sitecustomize.py").write_text(BLOCKER)
        env["PYTHONPATH"] = os.pathsep.join([str(site), str(Path(__file__).parents[1])])
        python = sys.executable
    else:
        python = os.environ["MANGO_DATA_ONLY_PYTHON"]

    def run(cli: str, *args) -> subprocess.CompletedProcess:  # cli: a module to run, or "-c" and a program
        command = [python, cli] if cli == "-c" else [python, "-m", cli]
        return subprocess.run([*command, *map(str, args)], capture_output=True, text=True, env=env, cwd=tmp_path,
                              timeout=300)  # fmt: skip

    return run


def ok(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    return p.stdout


def test_nothing_optional_is_importable(data_only):
    """The premise of the other tests: none of the optional packages can be imported there."""
    probe = (f"import importlib\nfor m in {OPTIONAL!r}:\n    try:\n        importlib.import_module(m)\n"
             "        print(m)\n    except ModuleNotFoundError:\n        pass\n")  # fmt: skip
    assert ok(data_only("-c", probe)) == ""


def test_data_commands_without_the_learner_or_simulators(data_only, antmaze_npz, tmp_path):
    src = tmp_path / "am.npz"
    src.write_bytes(antmaze_npz.read_bytes())
    out = ok(data_only("mango_data.cli", "convert", src, "--factorization", "2x4", "--env", "antmaze-medium-v0",
                       "--out", "ds", "--quiet"))  # fmt: skip
    assert "ds" in out
    info = json.loads(ok(data_only("mango_data.cli", "inspect", "ds", "--json")))
    assert info["rows"] == 6 * 61 and [a["name"] for a in info["agents"]] == ["front", "back"]
    assert "ok" in ok(data_only("mango_data.cli", "validate", "ds", "--deep")).lower()
    ok(data_only("mango_data.cli", "split", "ds", "--fractions", "0.5,0.5", "--names", "a,b", "--out", "parts"))
    ok(data_only("mango_data.cli", "merge", "parts/a", "parts/b", "--out", "ab"))
    ok(data_only("mango_data.cli", "subsample", "ds", "--episodes", "2", "--out", "sub"))
    ok(data_only("mango_data.cli", "filter", "ds", "--min-length", "10", "--out", "long"))
    ok(data_only("mango_data.cli", "plot", "ds", "--out", "cov.png"))
    assert (tmp_path / "cov.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lock = ok(data_only("mango_data.cli", "lock", "ds"))
    (tmp_path / "mango.lock").write_text(lock)
    ok(data_only("mango_data.cli", "verify", "ds", "--lock", "mango.lock"))
    ok(data_only("mango_data.cli", "export", "ds", "--format", "mcap", "--out", "ds.mcap"))
    ok(data_only("mango_data.cli", "convert", "ds.mcap", "--out", "again", "--quiet"))
    original = json.loads((tmp_path / "ds" / "manifest.json").read_text())["content_sha256"]
    assert json.loads((tmp_path / "again" / "manifest.json").read_text())["content_sha256"] == original


def test_manipulation_and_robot_logs_without_the_learner(data_only, tmp_path):
    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[6, 5])
    ok(data_only("mango_data.cli", "convert", h5, "--out", "lift", "--image-size", "16", "--quiet"))
    ok(data_only("mango_data.cli", "export", "lift", "--format", "dp-zarr", "--out", "lift-dp"))
    assert sorted(p.name for p in (tmp_path / "lift-dp").iterdir()) == ["LiftBarrier-rf_Agent0_2.zarr",
                                                                        "LiftBarrier-rf_Agent1_2.zarr"]
    log = helpers.robot_log_mcap(tmp_path / "robot.mcap")
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic"))
    ok(data_only("mango_data.cli", "convert", log, "--mapping", mapping, "--out", "robot", "--quiet"))
    assert json.loads(ok(data_only("mango_data.cli", "inspect", "robot", "--json")))["episodes"] == 2


@pytest.mark.parametrize(("cli", "args", "needs"), [
    ("mango_data.cli", ["demo", "--out", "d"], "mango[sim,learn]"),
    ("mango_data.cli", ["example", "pointmaze-medium-navigate-v0", "--out", "p.npz"], "mango[sim]"),
    ("mango_learn.cli", ["fit", "gcmbc", "ds", "--out", "run"], "mango[learn]"),
    ("mango_learn.cli", ["eval", "run"], "mango[learn,sim]"),
])  # fmt: skip
def test_a_command_that_needs_an_extra_names_it(data_only, cli, args, needs, tmp_path):
    p = data_only(cli, *args)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("Error: this command needs ") and needs in p.stderr and len(p.stderr.splitlines()) == 1
    assert not (tmp_path / "d").exists() and not (tmp_path / "run").exists() and not (tmp_path / "p.npz").exists()


def test_the_learners_help_works_without_torch(data_only):
    assert "fit" in ok(data_only("mango_learn.cli", "--help"))
    assert "mango-learn" in ok(data_only("mango_learn.cli", "--version"))
    # --lr's per-algorithm defaults come from the agents' Configs, which need torch: without it, the help says so
    assert "[default: the algorithm's Config.lr: its Config's]" in " ".join(ok(data_only("mango_learn.cli", "fit",
                                                                                           "--help")).split())


SIM = ("mujoco", "ogbench", "dm_control")  # the sim extra's own packages (ManiSkill brings Gymnasium itself)


def _without(blocked: tuple[str, ...], root: Path, fake: tuple[str, ...] = ()) -> dict:
    """An environment where ``blocked`` cannot be imported and each of ``fake`` is an installed, empty package."""
    site = root / "site"
    site.mkdir(parents=True, exist_ok=True)
    (site / "sitecustomize.py").write_text(BLOCKER.replace(repr(OPTIONAL), repr(blocked)))
    for name in fake:
        (site / name).mkdir(exist_ok=True)
        (site / name / "__init__.py").write_text("")
    path = os.pathsep.join([str(site), str(Path(__file__).parents[1])])
    return {**os.environ, "MANGO_OFFLINE": "1", "PYTHONPATH": path}


def _learn(env: dict, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mango_learn.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip


def test_evaluating_a_maniskill_run_needs_the_maniskill_extra_not_sim(tmp_path, antmaze_npz):
    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[6, 5], height=8, width=8)
    runs = {}
    for name, source, extra in (("lift", h5, ["--image-size", "8"]), ("maze", antmaze_npz, ["-f", "2x4"])):
        ok(subprocess.run([sys.executable, "-m", "mango_data.cli", "convert", source, "--out", tmp_path / name,
                           "--quiet", *extra], capture_output=True, text=True))  # fmt: skip
        runs[name] = tmp_path / f"run-{name}"
        ok(_learn(os.environ, "fit", "gcmbc", tmp_path / name, "--out", runs[name], "--steps", "2", "--batch-size",
                  "8", "--hidden", "8", "--quiet"))  # fmt: skip
    neither = _without((*SIM, "mani_skill", "sapien"), tmp_path / "neither")
    for args in ([runs["lift"]], [runs["lift"], "--demos", h5]):
        p = _learn(neither, "eval", *args)
        assert p.returncode == 1 and len(p.stderr.splitlines()) == 1, p.stderr
        assert p.stderr == ("Error: this command needs ManiSkill (maniskill), not installed: pip install torch==2.13.0 "
                            "first (the CPU build), then pip install 'mango[maniskill]'\n")  # fmt: skip
    p = _learn(neither, "eval", runs["maze"])  # a locomotion run is evaluated in OGBench's simulator
    assert p.returncode == 1 and "MuJoCo, OGBench (sim)" in p.stderr and "mango[sim]" in p.stderr, p.stderr
    # with ManiSkill there (an empty stand-in) and no MuJoCo or OGBench, eval gets past the extras to its own checks
    maniskill_only = _without(SIM, tmp_path / "maniskill", fake=("mani_skill",))
    p = _learn(maniskill_only, "eval", runs["lift"])
    assert p.returncode == 1 and "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1, p.stderr
    assert p.stderr.startswith(f"Error: {runs['lift']}: a manipulation run is evaluated on held-out demonstrations: "
                               "pass --demos FILE.h5"), p.stderr  # fmt: skip
