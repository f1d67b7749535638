"""User-defined factorizations: `--factorization FILE.toml:NAME` in the shipped schema, checked key by key, and
recorded whole in the manifest so the dataset is read, validated and trained on without the file."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from mango_data.errors import MangoError
from mango_data.factorization import factorization_from_params, load_factorization

ANT_TOML = Path(__file__).parents[1] / "manifests" / "factorizations" / "ant.toml"
ACTUATORS = ["hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3"]
QPOS_ORDER = ["hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"]


def ant_body() -> str:
    """The shipped ant file's body (joints, actuators, edges, layouts) without its factorizations."""
    text = ANT_TOML.read_text()
    return text[: text.index("# MaMuJoCo Ant partitions")]


def user_file(path: Path, extra: str = "") -> Path:
    agents = "".join(f'    {{ name = "{j}", joints = ["{j}"] }},\n' for j in QPOS_ORDER)
    path.write_text(ant_body() + f"""
[factorizations.8x1]
description = "one agent per joint"
agents = [
{agents}]

[factorizations.3p5]
agents = [
    {{ name = "few", joints = ["hip_1", "ankle_1", "hip_2"] }},
    {{ name = "many", joints = ["ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"] }},
]
{extra}""")
    return path


def mango(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def test_a_user_file_defines_new_partitions(tmp_path):
    path = user_file(tmp_path / "mine.toml")
    eight = load_factorization(f"{path}:8x1")
    agents = eight.agent_columns(eight.layout_for_width(29, "x"))
    assert [list(a.action_columns) for a in agents] == [[ACTUATORS.index(j)] for j in QPOS_ORDER]
    assert [a.obs_columns[-2:] for a in agents] == [(7 + k, 21 + k) for k in range(8)]  # its angle and velocity
    assert all(a.obs_columns[:13] == agents[0].obs_columns[:13] for a in agents)  # the shared torso block
    split = load_factorization(f"{path}:3p5", neighbour_depth=1)
    few, many = split.agent_columns(split.layout_for_width(42, "x"))
    assert sorted(few.action_columns + many.action_columns) == list(range(8))
    assert len(few.action_columns) == 3 and len(many.action_columns) == 5
    # what the manifest records: the body and this factorization only
    assert set(split.definition["factorizations"]) == {"3p5"} and split.definition["actuators"] == ACTUATORS
    again = factorization_from_params({"factorization": "3p5", "neighbour_depth": 1,
                                       "factorization_definition": split.definition})  # fmt: skip
    assert again.agent_columns(again.layouts[1]) == (few, many)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace('"hip_3", "ankle_3", "hip_4", "ankle_4"] }', '"hip_3", "ankle_3", "hip_4"] }'),
     r"factorizations\.3p5\.agents: no agent controls ankle_4; every actuator must be controlled by exactly one"),
    (lambda t: t.replace('"ankle_1", "hip_2"] }', '"ankle_1", "hip_2", "hip_3"] }'),
     r"factorizations\.3p5\.agents\[1\]\.joints: actuator 'hip_3' is controlled by two agents"),
    (lambda t: t.replace('["hip_1", "ankle_1", "hip_2"]', '["hip_1", "ankle_1", "hip_9"]'),
     r"factorizations\.3p5\.agents\[0\]\.joints\[2\]: unknown joint 'hip_9'; known: hip_1, "),
    (lambda t: t.replace('{ name = "hip_1", qpos = 7, dof = 6 }', '{ name = "hip_1", qpos = "7", dof = 6 }'),
     r"joints\[0\]\.qpos: expected an integer in \[0, 65536\], got '7'"),
    (lambda t: t.replace('{ name = "hip_1", qpos = 7, dof = 6 }', '{ name = "hip_1", qpos = 70, dof = 6 }'),
     r"layouts\.antmaze: joint 'hip_1''s angle column 70 is not a qpos column \(nq 15\)"),
    (lambda t: t.replace('["torso_pos", 0, 3]', '["torso_pos", 0, 300]', 1),
     r"layouts\.antmaze\.shared\[0\]\[2\]: expected an integer in \[1, 29\], got 300"),
    (lambda t: t.replace("[factorizations.3p5]", "[factorizations.3p5]\ncolour = 'red'"),
     r"factorizations\.3p5: unknown key 'colour'; expected agents, description"),
    (lambda t: t.replace('{ name = "few",', '{ name = "../few",'),
     r"factorizations\.3p5\.agents\[0\]\.name '\.\./few' must be a single name"),
    (lambda t: t.replace('body = "ant"', 'body = 3'), r"body: expected a name, got 3"),
])  # fmt: skip
def test_a_bad_user_file_is_one_line_naming_the_key(tmp_path, edit, message):
    path = user_file(tmp_path / "mine.toml")
    path.write_text(edit(path.read_text()))
    with pytest.raises(MangoError, match=re.escape(str(path)) + ": " + message):
        load_factorization(f"{path}:3p5")


def test_file_reference_errors(tmp_path):
    path = user_file(tmp_path / "mine.toml")
    with pytest.raises(MangoError, match=r"mine\.toml: no factorization '9x9'; it defines 3p5, 8x1"):
        load_factorization(f"{path}:9x9")
    with pytest.raises(MangoError, match=r"gone\.toml"):
        load_factorization(f"{tmp_path / 'gone.toml'}:8x1")
    os.mkfifo(tmp_path / "fifo.toml")
    with pytest.raises(MangoError, match=r"fifo\.toml"):  # refused unopened: a FIFO would block the read
        load_factorization(f"{tmp_path / 'fifo.toml'}:8x1")
    (tmp_path / "bad.toml").write_text("body = [")
    with pytest.raises(MangoError, match=r"bad\.toml: not valid TOML"):
        load_factorization(f"{tmp_path / 'bad.toml'}:8x1")


def test_a_dataset_from_a_user_file_needs_the_file_no_more(antmaze_npz, tmp_path):
    path = user_file(tmp_path / "mine.toml")
    p = mango("convert", antmaze_npz, "--factorization", f"{path}:3p5", "--out", tmp_path / "ds", "--quiet")
    assert p.returncode == 0, p.stderr
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["params"]["factorization"] == "3p5"
    assert manifest["params"]["factorization_definition"]["factorizations"]["3p5"]["agents"][0]["name"] == "few"
    assert [a["name"] for a in manifest["agents"]] == ["few", "many"]
    shutil.move(path, tmp_path / "elsewhere.toml")  # the file is gone: everything reads the manifest's copy
    assert mango("validate", tmp_path / "ds", "--deep").returncode == 0
    assert "3p5" in mango("inspect", tmp_path / "ds").stdout
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", "fit", "gcmbc", tmp_path / "ds", "--out",
                        tmp_path / "run", "--steps", "2", "--batch-size", "16", "--hidden", "16", "--quiet"],
                       capture_output=True, text=True)  # fmt: skip
    assert p.returncode == 0, p.stderr
    # an edited definition no longer matches the agents' columns, and the content hash covers it
    manifest["params"]["factorization_definition"]["factorizations"]["3p5"]["agents"][0]["joints"] = ["hip_1"]
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps(manifest))
    p = mango("validate", tmp_path / "ds")
    assert p.returncode == 1 and "Traceback" not in p.stderr


def test_a_bad_user_file_through_the_cli(antmaze_npz, tmp_path):
    path = user_file(tmp_path / "mine.toml")
    path.write_text(path.read_text().replace('"ankle_1", "hip_2"] }', '"ankle_1", "hip_2", "hip_3"] }'))
    p = mango("convert", antmaze_npz, "--factorization", f"{path}:3p5", "--out", tmp_path / "ds")
    assert p.returncode == 1 and "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1
    assert "controlled by two agents" in p.stderr and str(path) in p.stderr
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds*"))


SHORT = """body = "ant"

[factorizations.3p5]
description = "three joints and five"
agents = [
    { name = "few", joints = ["hip_1", "ankle_1", "hip_2"] },
    { name = "many", joints = ["ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"] },
]
"""


def test_a_user_file_may_name_a_shipped_body_and_give_only_its_partitions(antmaze_npz, tmp_path):
    """``body = "ant"`` and ``[factorizations.*]`` alone: the shipped ant's actuators, joints, edges and layouts,
    recorded whole in the manifest, so the dataset is the one a full copy of ant.toml makes, hash for hash."""
    short = tmp_path / "short.toml"
    short.write_text(SHORT)
    full = user_file(tmp_path / "full.toml")
    full.write_text(full.read_text().replace("[factorizations.3p5]\n", '[factorizations.3p5]\ndescription = '
                                             '"three joints and five"\n'))  # fmt: skip
    for path, out in ((short, "ds-short"), (full, "ds-full")):
        p = mango("convert", antmaze_npz, "--factorization", f"{path}:3p5", "--out", tmp_path / out, "--quiet")
        assert p.returncode == 0, p.stderr
    a, b = (json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("ds-short", "ds-full"))
    definition = a["params"]["factorization_definition"]
    shipped = tomllib.loads(ANT_TOML.read_text())
    assert definition == {**{k: v for k, v in shipped.items() if k != "factorizations"},
                          "factorizations": {"3p5": tomllib.loads(SHORT)["factorizations"]["3p5"]}}  # fmt: skip
    assert definition["actuators"] == ACTUATORS
    assert sorted(definition["layouts"]) == ["antmaze", "antsoccer", "gymnasium_ant"]
    assert a["content_sha256"] == b["content_sha256"] and a["agents"] == b["agents"]
    assert [len(x["obs_columns"]) for x in a["agents"]] == [13 + 3 + 3, 13 + 5 + 5]
    short.unlink()  # the manifest's copy is complete: validated and inspected without the file
    assert mango("validate", tmp_path / "ds-short", "--deep").returncode == 0
    assert "3p5 on the antmaze layout" in mango("inspect", tmp_path / "ds-short").stdout


def test_a_user_file_extends_the_point_mass_too(tmp_path):
    path = tmp_path / "swap.toml"
    path.write_text('body = "point"\n[factorizations.yx]\nagents = [{ name = "y", joints = ["bally"] }, '
                    '{ name = "x", joints = ["ballx"] }]\n')  # fmt: skip
    fact = load_factorization(f"{path}:yx")
    assert [list(a.action_columns) for a in fact.agent_columns(fact.layout_for_width(2, "x"))] == [[1], [0]]
    assert fact.definition["layouts"]["pointmaze"]["width"] == 2 and set(fact.definition["factorizations"]) == {"yx"}


@pytest.mark.parametrize(("text", "message"), [
    ('body = "spider"\n[factorizations.a]\nagents = []\n',
     r": body: 'spider' is not a shipped body \(ant, point\); a file that gives only body and \[factorizations\] "
     r"extends a shipped body, otherwise give actuators, joints and layouts too"),
    (SHORT.replace('body = "ant"', 'body = "ant"\njoints = []'), r": actuators: missing"),
    (SHORT.replace('"hip_2"] }', '"hip_9"] }'),
     r": factorizations\.3p5\.agents\[0\]\.joints\[2\]: unknown joint 'hip_9'; known: hip_1, "),
    (SHORT.replace('"ankle_4"] }', '"hip_1"] }'),
     r": factorizations\.3p5\.agents\[1\]\.joints: actuator 'hip_1' is controlled by two agents"),
])  # fmt: skip
def test_a_bad_extending_file_is_one_line_through_the_cli(antmaze_npz, tmp_path, text, message):
    path = tmp_path / "mine.toml"
    path.write_text(text)
    name = "a" if "spider" in text else "3p5"
    p = mango("convert", antmaze_npz, "--factorization", f"{path}:{name}", "--out", tmp_path / "ds")
    assert p.returncode == 1 and "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1, p.stderr
    assert re.search("^Error: " + re.escape(str(path)) + message, p.stderr), p.stderr
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds*"))
