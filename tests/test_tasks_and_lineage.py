"""What a dataset says it is, through the CLI: its env (from the recipe, the file name or --env), merges of different
tasks (refused unless --allow-mixed, then every parent recorded), lineage in inspect, and URL back-ends."""

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import mango_data
from tests import helpers

ENV = {**os.environ, "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}
ROOT = Path(__file__).resolve().parent.parent


def mango(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env=ENV, cwd=cwd, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory):
    """The same rows as two OGBench datasets (antmaze-medium and antmaze-large navigate), converted under 2x4."""
    root = tmp_path_factory.mktemp("tasks")
    medium = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [40, 60, 50])
    large = root / "antmaze-large-navigate-v0.npz"
    shutil.copy(medium, large)
    out = {}
    for name, src in (("medium", medium), ("large", large)):
        out[name] = root / name
        p = mango("convert", src, "-f", "2x4", "--out", out[name])
        assert p.returncode == 0 and "warning" not in p.stderr, p.stderr
    return out


def test_env_comes_from_the_file_name_or_env_and_a_missing_one_is_warned(two_tasks, tmp_path):
    assert mango_data.open(str(two_tasks["medium"])).manifest["dataset"] == {
        "name": "antmaze-medium-navigate-v0", "split": "train", "env": "antmaze-medium-v0"}  # fmt: skip
    src = tmp_path / "am.npz"
    shutil.copy(two_tasks["medium"].parent / "antmaze-medium-navigate-v0.npz", src)
    p = mango("convert", src, "-f", "2x4", "--out", tmp_path / "a")
    assert p.returncode == 0, p.stderr
    assert p.stderr.strip() == (f"warning: no simulator is known for {tmp_path / 'a'} (not a recipe, and its file "
                                "name is not an OGBench dataset's); pass --env so that eval and plot can use it")
    assert mango_data.open(str(tmp_path / "a")).manifest["dataset"]["env"] is None
    p = mango("convert", src, "-f", "2x4", "--out", tmp_path / "b", "--env", "antmaze-large-v0")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    b = mango_data.open(str(tmp_path / "b")).manifest
    assert b["dataset"] == {"name": "am", "split": "train", "env": "antmaze-large-v0"}
    assert b["content_sha256"] != mango_data.open(str(tmp_path / "a")).content_sha256  # the env is pinned too
    p = mango("convert", src, "-f", "2x4", "--out", tmp_path / "c", "--env", "../x")
    assert p.returncode == 1 and "--env '../x' must be a single name" in p.stderr and not (tmp_path / "c").exists()


def test_merging_different_tasks_is_refused_unless_allowed(two_tasks, tmp_path):
    medium, large = two_tasks["medium"], two_tasks["large"]
    p = mango("merge", medium, large, "--out", tmp_path / "m")
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert (f"{large}: its task (antmaze-large-navigate-v0, env antmaze-large-v0) differs from {medium}'s "
            "(antmaze-medium-navigate-v0, env antmaze-medium-v0); pass --allow-mixed") in p.stderr
    assert not (tmp_path / "m").exists()
    p = mango("merge", medium, large, "--out", tmp_path / "m", "--allow-mixed")
    assert p.returncode == 0, p.stderr
    m = mango_data.open(str(tmp_path / "m")).manifest
    assert m["dataset"] == {"name": None, "split": "train", "env": None}  # what the parents share
    parents = m["params"]["derived_from"]["parents"]
    assert [x["dataset"]["name"] for x in parents] == ["antmaze-medium-navigate-v0", "antmaze-large-navigate-v0"]
    assert [x["content_sha256"] for x in parents] == [mango_data.open(str(d)).content_sha256 for d in (medium, large)]
    assert [s["name"] for s in m["source"]] == ["antmaze-medium-navigate-v0.npz", "antmaze-large-navigate-v0.npz"]
    assert mango_data.validate(str(tmp_path / "m")).ok
    p = mango("merge", medium, medium, "--out", tmp_path / "same")  # one task: no flag needed, the task is kept
    assert p.returncode == 0, p.stderr
    assert mango_data.open(str(tmp_path / "same")).manifest["dataset"]["env"] == "antmaze-medium-v0"


def test_inspect_shows_lineage(two_tasks, tmp_path):
    medium, large = two_tasks["medium"], two_tasks["large"]
    assert mango("merge", medium, large, "--out", tmp_path / "m", "--allow-mixed").returncode == 0
    p = mango("split", medium, "--fractions", "0.5,0.5", "--names", "train,val", "--out", tmp_path / "p")
    assert p.returncode == 0, p.stderr
    shas = [mango_data.open(str(d)).content_sha256[:12] for d in (medium, large)]
    lines = mango("inspect", tmp_path / "m").stdout.splitlines()
    assert (f"lineage         merge of medium {shas[0]} [antmaze-medium-navigate-v0], large {shas[1]} "
            "[antmaze-large-navigate-v0]") in lines
    lines = mango("inspect", tmp_path / "p" / "train").stdout.splitlines()
    assert f"lineage         split (fractions [0.5, 0.5], seed 0, part train) of medium {shas[0]}" in lines
    as_json = json.loads(mango("inspect", tmp_path / "p" / "val", "--json").stdout)
    assert as_json["params"]["derived_from"]["part"] == "val"
    assert "lineage" not in mango("inspect", medium).stdout  # a conversion has none


def test_a_url_without_its_backend_is_one_line_naming_the_extra(two_tasks, tmp_path):
    pytest.importorskip("fsspec")
    try:
        import s3fs  # noqa: F401

        pytest.skip("s3fs is installed here, so s3:// has its back-end")
    except ImportError:
        pass
    p = mango("inspect", "s3://bucket/ds")
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip().endswith("pip install 'mango[s3]'") and p.stderr.startswith("Error: s3://bucket/ds:")
    p = mango("validate", "nosuchscheme://x")
    assert p.returncode == 1 and "nosuchscheme://x: cannot be opened" in p.stderr


def test_the_license_is_the_one_pyproject_names():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    text = (ROOT / "LICENSE").read_text()
    assert meta["license"] == "MIT" and text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text
    extras = meta["optional-dependencies"]
    assert any(d.startswith("s3fs") for d in extras["s3"]) and any(d.startswith("gcsfs") for d in extras["gcs"])
