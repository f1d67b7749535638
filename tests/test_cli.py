import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import mango_data
from mango_data.cli import cli
from mango_data.recipes import get_recipe, recipes
from tests.helpers import load_arrays


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def mango_data_cmd(*args, cwd=None):
    """The real console script in a subprocess: what a user sees, tracebacks included."""
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    return subprocess.run(
        [sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True, env=env, cwd=cwd
    )


def test_convert_inspect_validate(antmaze_npz, tmp_path):
    r = run("convert", antmaze_npz, "-f", "2x4d", "--out", tmp_path / "ds", "--shard-rows", 150, "--workers", 2)
    assert r.exit_code == 0, r.output
    assert "366 rows, 6 episodes, 2 agents, 3 shard(s)" in r.output
    sha = mango_data.open(str(tmp_path / "ds")).content_sha256
    assert f"content_sha256 {sha}" in r.output

    r = run("inspect", tmp_path / "ds")
    assert r.exit_code == 0
    assert "diag_a  hip_1, ankle_1, hip_4, ankle_4  [2, 3, 0, 1]" in r.output
    assert "21: 0-6,15-20,7-8,13-14,21-22,27-28" in r.output
    assert "data/agents/1/goal" in r.output and sha in r.output

    r = run("inspect", tmp_path / "ds", "--json")
    s = json.loads(r.output)
    assert s["rows"] == 366 and s["episodes"] == 6 and s["valid_rows"] == 360 and s["shards"] == 3
    assert s["agents"][1]["action_columns"] == [4, 5, 6, 7]
    assert s["arrays"]["data/state"]["shape"] == [366, 29]
    obs = load_arrays(antmaze_npz)["observations"]
    assert s["arrays"]["data/state"]["stats"]["max"] == pytest.approx(float(obs.max()))

    r = run("validate", tmp_path / "ds")
    assert r.exit_code == 0 and "ok:" in r.output


def test_errors_are_one_line_without_traceback(antmaze_npz, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(antmaze_npz.read_bytes()[:1000])
    p = mango_data_cmd("convert", bad, "-f", "2x4", "--out", tmp_path / "ds")
    assert p.returncode == 1
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("Error: ") and str(bad) in p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    assert not (tmp_path / "ds").exists()

    p = mango_data_cmd("convert", antmaze_npz, "-f", "9x9", "--out", tmp_path / "ds")
    assert p.returncode == 1 and "unknown factorization '9x9'" in p.stderr and "Traceback" not in p.stderr

    p = mango_data_cmd("inspect", tmp_path)
    assert p.returncode == 1 and "not a Mango dataset (no manifest.json)" in p.stderr

    assert run("convert", antmaze_npz, "--out", tmp_path / "x").exit_code == 1  # no factorization


def test_validate_exit_status(antmaze_npz, tmp_path):
    assert run("convert", antmaze_npz, "-f", "4x2", "--out", tmp_path / "ds").exit_code == 0
    ends = tmp_path / "ds" / "shards" / "shard-00000.zarr" / "data" / "reward"
    shutil.rmtree(ends)
    p = mango_data_cmd("validate", tmp_path / "ds")
    assert p.returncode == 1 and "data/reward" in p.stderr and "Traceback" not in p.stderr


def test_recipes():
    rs = recipes()
    assert len(rs) == 47
    locomotion = [r for r in rs.values() if r.kind == "locomotion"]
    assert len(locomotion) == 45 and {r.factorization for r in locomotion} == {"2x4", "2x4d", "4x2"}
    assert len({r.dataset for r in locomotion}) == 15
    assert sorted(r.name for r in rs.values() if r.kind == "manipulation") == ["lift-barrier", "place-food"]
    giant = get_recipe("antmaze-giant-stitch-4x2")
    assert giant.discount == 0.995 and giant.env == "antmaze-giant-v0" and giant.rows == 5000 * 201
    assert get_recipe("antmaze-large-explore-2x4").learner["actor_p_randomgoal"] == 1.0
    assert get_recipe("antsoccer-medium-stitch-2x4d").learner["crl_alpha"] == 0.3
    r = run("recipes")
    assert r.exit_code == 0 and len(r.output.strip().splitlines()) == 48
    assert len(json.loads(run("recipes", "--json").output)) == 47


def test_convert_by_recipe(antmaze_npz, tmp_path):
    src_dir = tmp_path / "ogbench"
    src_dir.mkdir()
    shutil.copyfile(antmaze_npz, src_dir / "antmaze-medium-navigate-v0.npz")
    r = run("convert", "--recipe", "antmaze-medium-navigate-4x2", "--source-dir", src_dir, "--out", tmp_path / "ds")
    assert r.exit_code == 0, r.output
    m = mango_data.open(str(tmp_path / "ds")).manifest
    assert m["recipe"] == m["name"] == "antmaze-medium-navigate-4x2"
    assert m["dataset"]["env"] == "antmaze-medium-v0" and m["params"]["factorization"] == "4x2"

    p = mango_data_cmd(
        "convert", "--recipe", "antmaze-giant-navigate-2x4", "--source-dir", src_dir, "--out", tmp_path / "g"
    )
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert f"{src_dir}/antmaze-giant-navigate-v0.npz: not found" in p.stderr
    assert "place OGBench's antmaze-giant-navigate-v0.npz" in p.stderr and str(src_dir) in p.stderr
    assert run("convert", "--recipe", "antmaze-huge-navigate-2x4", "--out", tmp_path / "h").exit_code == 1
    r = run(
        "convert",
        "--recipe",
        "antmaze-medium-navigate-4x2",
        "-f",
        "2x4",
        "--source-dir",
        src_dir,
        "--out",
        tmp_path / "z",
    )
    assert r.exit_code == 1 and "uses factorization 4x2" in r.output


def test_example_is_ogbench_format(tmp_path):
    from ogbench.utils import load_dataset

    out = tmp_path / "antsoccer-arena-navigate-v0.npz"
    r = run("example", "antsoccer-arena-navigate-v0", "--out", out, "--episodes", 2, "--episode-rows", 30)
    assert r.exit_code == 0, r.output
    raw = load_arrays(out)
    assert {k: (v.dtype.name, v.shape) for k, v in raw.items()} == {
        "observations": ("float32", (60, 42)),
        "actions": ("float32", (60, 8)),
        "terminals": ("bool", (60,)),
        "qpos": ("float32", (60, 22)),
        "qvel": ("float32", (60, 20)),
    }
    assert np.flatnonzero(raw["terminals"]).tolist() == [29, 59]
    np.testing.assert_array_equal(raw["observations"], np.concatenate([raw["qpos"], raw["qvel"]], axis=1))
    assert np.abs(raw["actions"]).max() <= 1.0
    compact = load_dataset(str(out), compact_dataset=True)  # OGBench's own loader reads it
    assert compact["valids"].sum() == 58
    regular = load_dataset(str(out), compact_dataset=False)
    assert regular["observations"].shape == (58, 42)

    again = run("example", "antsoccer-arena-navigate-v0", "--out", out, "--episodes", 2, "--episode-rows", 30)
    assert again.exit_code == 1 and "already exists; pass --force" in again.output
    assert run("example", "humanoid", "--out", tmp_path / "h.npz").exit_code == 1


def test_examples_are_deterministic(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for p in (a, b):
        assert (
            run("example", "antmaze-medium-navigate-v0", "--out", p, "--episodes", 1, "--episode-rows", 40).exit_code
            == 0
        )
    for k, v in load_arrays(a).items():
        np.testing.assert_array_equal(v, load_arrays(b)[k])


def test_demo(tmp_path):
    r = run("demo", "--out", tmp_path / "demo")
    assert r.exit_code == 0, r.output
    assert "converted and validated" in r.output and "front  hip_1, ankle_1, hip_2, ankle_2" in r.output
    ds = mango_data.open(str(tmp_path / "demo" / "antmaze-medium-navigate-2x4"))
    assert ds.num_rows == 8 * 201 and ds.manifest["dataset"]["env"] == "antmaze-medium-v0"
    assert run("demo", "--out", tmp_path / "demo").exit_code == 1
    assert run("demo", "--out", tmp_path / "demo", "--force").exit_code == 0


def test_mango_learn_stub():
    from mango_learn.cli import cli as learn

    r = CliRunner().invoke(learn, ["--version"])
    assert r.exit_code == 0 and "mango-learn" in r.output


def test_progress_bar_only_on_a_terminal(antmaze_npz, tmp_path, monkeypatch, capsys):
    import io

    from mango_data.cli_support import ProgressBar
    from mango_data.convert.joint import ConvertOptions, convert

    class Tty(io.StringIO):
        def isatty(self):
            return True

    quiet = ProgressBar("converting")
    convert(antmaze_npz, tmp_path / "a", ConvertOptions("2x4", shard_rows=130), progress=quiet)
    quiet.close()
    assert quiet.bar is None and capsys.readouterr().err == ""

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = ProgressBar("converting")
    convert(antmaze_npz, tmp_path / "b", ConvertOptions("2x4", shard_rows=130), progress=bar)
    bar.close()
    assert bar.terminal and bar.lines == 0 and bar.done == bar.total and bar.bar is None  # drawn, then closed
    assert "converting" in tty.getvalue() and "100%" in tty.getvalue() and tty.getvalue().endswith("\n")
