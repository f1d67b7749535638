"""`mango-data convert --recipe PATTERN --out DIR`: every matching recipe with its own settings, serially or as Ray
tasks on a local Ray with 2 CPUs; the same datasets as one-at-a-time conversions; failures reported, others done."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from mango_data.cli import cli
from tests.helpers import simulated_npz


@pytest.fixture
def source_dir(sim_root, tmp_path):
    d = tmp_path / "ogbench"
    simulated_npz(sim_root, "antmaze-medium-navigate-v0", episodes=3, episode_rows=41,
                  dest=d / "antmaze-medium-navigate-v0.npz")  # fmt: skip
    return d


def _hash(path):
    return json.loads((path / "manifest.json").read_text())["content_sha256"]


def test_a_pattern_converts_each_recipe_like_a_single_conversion(source_dir, tmp_path):
    runner = CliRunner()
    args = ["convert", "--recipe", "antmaze-medium-navigate-*", "--source-dir", str(source_dir)]
    r = runner.invoke(cli, [*args, "--out", str(tmp_path / "all")])
    assert r.exit_code == 0, r.output
    assert "3 recipes into" in r.output and "3 converted" in r.output
    names = ["antmaze-medium-navigate-2x4", "antmaze-medium-navigate-2x4d", "antmaze-medium-navigate-4x2"]
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == names
    single = tmp_path / "single"
    r = runner.invoke(cli, ["convert", "--recipe", names[1], "--source-dir", str(source_dir), "--out", str(single)])
    assert r.exit_code == 0, r.output
    assert _hash(tmp_path / "all" / names[1]) == _hash(single)
    again = runner.invoke(cli, [*args, "--out", str(tmp_path / "all")])
    assert again.exit_code == 0 and "0 converted, 3 already there" in again.output


def test_missing_sources_fail_in_one_line_and_the_rest_converts(source_dir, tmp_path):
    r = CliRunner().invoke(cli, ["convert", "--recipe", "antmaze-medium-*-2x4", "--source-dir", str(source_dir),
                                 "--out", str(tmp_path / "all")])  # fmt: skip
    assert r.exit_code == 1
    assert "1 converted, 0 already there, 2 failed" in r.output and "Traceback" not in r.output
    assert "antmaze-medium-stitch-v0.npz: not found" in r.output or "antmaze-medium-stitch-v0.npz" in r.output
    assert (tmp_path / "all" / "antmaze-medium-navigate-2x4" / "manifest.json").exists()
    assert not (tmp_path / "all" / "antmaze-medium-stitch-2x4").exists()


def test_pattern_refuses_per_conversion_options(source_dir, tmp_path):
    r = CliRunner().invoke(cli, ["convert", "--recipe", "antmaze-*", "--p-cur", "0.5", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "drop --p-cur" in r.output
    r = CliRunner().invoke(cli, ["convert", "--recipe", "nothing-*", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "matches no recipe" in r.output
    r = CliRunner().invoke(cli, ["convert", "x.npz", "--factorization", "2x4", "--executor", "ray", "--out", "y"])
    assert r.exit_code == 1 and "apply to a --recipe pattern" in r.output


def test_recipes_as_ray_tasks_on_a_local_ray(source_dir, tmp_path, local_ray):
    r = CliRunner().invoke(cli, ["convert", "--recipe", "antmaze-medium-navigate-*", "--source-dir", str(source_dir),
                                 "--out", str(tmp_path / "ray"), "--executor", "ray"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert local_ray.is_initialized()  # the conversion used the running Ray and left it running
    serial = tmp_path / "serial"
    assert CliRunner().invoke(cli, ["convert", "--recipe", "antmaze-medium-navigate-*", "--source-dir",
                                    str(source_dir), "--out", str(serial)]).exit_code == 0  # fmt: skip
    for name in ("antmaze-medium-navigate-2x4", "antmaze-medium-navigate-2x4d", "antmaze-medium-navigate-4x2"):
        assert _hash(tmp_path / "ray" / name) == _hash(serial / name)
