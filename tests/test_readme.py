"""The README's examples, run as written.

Every command in the README's ``bash`` blocks (and each ``python`` block) is either run here or listed in SKIPPED
with the reason, so a new example must be classified. They run in README order in one sandbox (cwd and HOME under
tmp_path), with the inputs they name put where they name them (simulated by the real simulators, or written to the
documented source layouts), and only their budget shrunk: flags appended after the README's own (click takes the last
value), e.g. ``--steps 2`` after ``fit``'s, ``--episodes 1`` after ``eval``'s."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests import helpers

README = Path(__file__).parents[1] / "README.md"
NET = ["--batch-size", "16", "--hidden", "32,32", "--quiet"]
# (pattern matched at the start of a command, flags appended to shrink its budget)
BUDGET = [
    (r"mango-data collect ", ["--episodes", "2", "--episode-steps", "30", "--val-episodes", "0", "--quiet"]),
    (r"mango-learn fit \S+ --out \S+ .*--resume", ["--steps", "4", *NET]),
    (r"mango-learn fit .*--eval-every", ["--steps", "2", *NET, "--eval-every", "2", "--eval-episodes", "1"]),
    (r"mango-learn fit ", ["--steps", "2", *NET]),
    (r"mango-learn eval ", ["--episodes", "1", "--quiet"]),
    (r"mango-data convert ", ["--quiet"]),
]
# (regex a command fully matches, why it is not run here)
SKIPPED = {
    r"pip install torch==2\.13\.0 -e .*": ".ci/run runs the Quick start itself (install, demo, fit, eval, tests)",
    r"python -m pytest -q": "the test command itself",
    r"mango-learn expert train .*": "SAC for 400k steps; tests/test_expert.py trains and resumes the expert",
    r"pip install -e \"\.\[ray\]\"": "installing; .ci/run installs the ray extra",
    r"mango-learn sweep grid\.toml --address .*": "needs a Ray cluster",
    r"mango-learn sweep grid\.toml": "trains 1M-step runs; tests/test_sweep.py runs sweeps on a local Ray",
    r"mango-data collect (MangoLiftBarrier|MangoPlaceFood|TwoRobotStackCube)-v1 .*": "ManiSkill; "
    "tests/test_maniskill_closed_loop.py runs collect, convert, fit and eval --demos in the simulator",
    r"mango-data convert demos/lift\.h5 .*": "converts the ManiSkill demos above (tests/test_maniskill_closed_loop.py)",
    r"mango-learn fit gcmbc data/lift-mango .*": "trains on the ManiSkill demos above "
    "(tests/test_maniskill_closed_loop.py)",
    r"mango-learn eval runs/lift-gcmbc .*": "ManiSkill closed loop; tests/test_maniskill_closed_loop.py runs it",
    r"mango-data convert demos/lift-s\.h5 .*": "converts and trains on the noisy ManiSkill demos above "
    "(benchmarks/learning_check.py --task lift-barrier --noise, docs/learning_check.md)",
    r"mango-learn eval runs/lift-s .*": "ManiSkill closed loop; tests/test_maniskill_closed_loop.py runs eval --demos",
}
PYTHON_SKIPPED = {
    "mango_learn.fit(": "100k steps, and local_obs is the user's; docs/python.md's example is run by tests",
}


def blocks(lang: str, text: str | None = None) -> list[str]:
    """The ``lang`` code blocks of ``text`` (default the README), in order; docs/pipelines.md's test reads its own."""
    return re.findall(rf"^```{lang}\n(.*?)^```", README.read_text() if text is None else text, flags=re.S | re.M)


def commands(text: str | None = None) -> list[str]:
    """Each command line of the bash blocks: continuations joined, trailing comments dropped."""
    found = []
    for block in blocks("bash", text):
        for line in block.replace("\\\n", " ").splitlines():
            line = " ".join(re.sub(r"(^|\s)#.*$", "", line).split())
            if line:
                found.append(line)
    return found


def skipped(command: str) -> str | None:
    return next((why for pattern, why in SKIPPED.items() if re.fullmatch(pattern, command)), None)


def budget(command: str) -> list[str]:
    return next((flags for pattern, flags in BUDGET if re.match(pattern, command)), [])


def test_every_readme_example_is_classified_and_every_skip_still_exists():
    cmds = commands()
    assert len(cmds) > 30
    assert all(c.startswith(("mango-data ", "mango-learn ", "pip ", "python ")) for c in cmds), cmds
    for pattern in SKIPPED:
        assert any(re.fullmatch(pattern, c) for c in cmds), f"SKIPPED has {pattern!r}, which the README no longer has"
    for marker in PYTHON_SKIPPED:
        assert any(marker in b for b in blocks("python")), marker


def _inputs(home: Path, sandbox: Path, sim_root: Path, antsoccer_npz: Path) -> None:
    """What the examples read, where they name it."""
    data = home / ".ogbench" / "data"
    data.mkdir(parents=True)
    shutil.copyfile(antsoccer_npz, data / "antsoccer-arena-navigate-v0.npz")
    helpers.maniskill_h5(sandbox / "data/h5_data/LiftBarrier-rf.h5", steps=[6, 5] * 4)  # export --episodes 0,3,7
    helpers.maniskill_h5(sandbox / "demos/PlaceFood-rf/motionplanning/20250807_101500.h5", steps=[7, 6],
                         env_id="PlaceFood-rf", seed=1)  # fmt: skip
    (sandbox / "zarr").mkdir()
    helpers.robofactory_zarr(sandbox / "zarr", [40, 35, 35, 40])
    for p in (sandbox / "zarr").iterdir():  # the README names RoboFactory's 150-demo files
        p.rename(p.with_name(p.name.replace("_4.zarr", "_150.zarr")))
    helpers.robot_log_mcap(sandbox / "robot.mcap")
    (sandbox / "map.toml").write_text(helpers.ROBOT_MAPPING.format(by="topic"))
    (sandbox / "grid.toml").write_text(blocks("toml")[0])


# Datasets an example names that an earlier example does not make: (before this command, the commands that make it)
MADE_BEFORE = {
    "mango-data convert --recipe antmaze-large-stitch-2x4d": [
        "mango-data collect antmaze-large-v0 --kind stitch --episodes 3 --episode-steps 40 --val-episodes 0 "
        "--out ~/.ogbench/data/antmaze-large-stitch-v0.npz --quiet"],
    "mango-data split data/ds": [  # a dataset of more than 100 episodes (subsample --episodes 100)
        "mango-data collect pointmaze-medium-v0 --kind navigate --episodes 120 --episode-steps 10 --val-episodes 0 "
        "--out data/pm.npz --quiet", "mango-data convert data/pm.npz --factorization 2x1 --out data/ds --quiet",
        "cp -r data/lift-barrier data/lift",
                                 "mango-data convert --recipe antmaze-large-stitch-2x4 --out "
                                 "data/antmaze-large-stitch-2x4 --quiet"],
    "mango-data merge data/a data/b": ["cp -r data/parts/train data/a", "cp -r data/parts/val data/b"],
    "mango-learn fit hiql-ctde data/antmaze-medium-navigate-2x4": [
        "mango-data convert data/antmaze-medium-navigate-v0.npz --factorization 2x4 "
        "--out data/antmaze-medium-navigate-2x4 --quiet"],
    "mango-learn fit ihiql data/pm-2x1": [
        "mango-data convert data/pointmaze-large-navigate-v0.npz --factorization 2x1 --out data/pm-2x1 --quiet"],
}


@pytest.mark.slow
def test_readme_examples_run_as_written(tmp_path, sim_root, antsoccer_npz):
    home, sandbox = tmp_path / "home", tmp_path / "sandbox"
    sandbox.mkdir()
    _inputs(home, sandbox, sim_root, antsoccer_npz)
    env = {**os.environ, "HOME": str(home), "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}  # fmt: skip

    def sh(command: str) -> str:
        p = subprocess.run(["bash", "-c", command], cwd=sandbox, env=env, capture_output=True, text=True,
                           timeout=600)  # fmt: skip
        assert p.returncode == 0, f"{command}\n{p.stdout}\n{p.stderr}"
        assert "Traceback" not in p.stderr, p.stderr
        return p.stdout

    ran = []
    for command in commands():
        if skipped(command):
            continue
        for prefix, setup in MADE_BEFORE.items():
            if command.startswith(prefix):
                for s in setup:
                    sh(s)
        sh(" ".join([command, *map(shlex.quote, budget(command))]) if "&&" not in command else command)
        ran.append(command)
    assert len(ran) >= 30

    # What the examples say they do
    assert (sandbox / "data/antmaze-large-stitch-2x4d/manifest.json").is_file()
    assert sorted(p.name for p in (sandbox / "data/parts").iterdir()) == ["train", "val"]
    assert (sandbox / "lift.mcap").stat().st_size > 0 and (sandbox / "coverage.png").stat().st_size > 0
    assert sorted(p.name for p in (sandbox / "lift-dp").iterdir()) == ["LiftBarrier-rf_Agent0_8.zarr",
                                                                      "LiftBarrier-rf_Agent1_8.zarr"]
    table = (sandbox / "table.md").read_text()
    assert "ihiql" in table and "antmaze-large-stitch" in table

    for block in blocks("python"):
        if any(marker in block for marker in PYTHON_SKIPPED):
            continue
        p = subprocess.run([sys.executable, "-c", block], cwd=sandbox, env=env, capture_output=True, text=True)
        assert p.returncode == 0, f"{block}\n{p.stderr}"
