"""Minari both ways (issue 31, item 3): ``mango-data convert`` of Minari datasets recorded by Minari's own
DataCollector on real simulators (the ant in OGBench's layout with a factorization, anything else as one agent),
``mango-data export --format minari`` opened and iterated by ``minari.load_dataset``, and hostile Minari files
refused in one line. Everything through the CLI."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mango_data.cli import cli
from mango_data.format.reader import open_dataset
from tests.minari_fixtures import Recording, record
from tests.test_source_safety_round2 import refuses

if os.environ.get("CI"):  # the dev extra installs them: in CI these tests run, never skip
    import gymnasium_robotics  # noqa: F401
    import minari
else:
    minari = pytest.importorskip("minari")
    pytest.importorskip("gymnasium_robotics")


def run(*args) -> str:
    result = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def refused(*args) -> str:
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    lines = [ln for ln in result.output.splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Recording]:
    root = tmp_path_factory.mktemp("minari")
    return {
        "ant_xy": record(root, "mango/ant-xy-v0", "Ant-v5", exclude_current_positions_from_observation=False),
        "ant_infos": record(root, "mango/ant-infos-v0", "Ant-v5", keep_xy=True, seed=5),
        "ant": record(root, "mango/ant-v0", "Ant-v5", seed=9),
        "antmaze": record(root, "mango/antmaze-umaze-v0", "AntMaze_UMaze-v5", episodes=2, steps=15),
        "ogbench": record(root, "mango/ogbench-antmaze-v0", "antmaze-medium-v0", episodes=2, steps=10),
        "pointmaze": record(root, "mango/pointmaze-v0", "PointMaze_UMaze-v3", episodes=2, steps=8),
    }


def joint_actions(rec: Recording) -> np.ndarray:
    """The actions stepped, one row per observation: zero on each episode's last row (it has no action)."""
    return np.concatenate([np.concatenate([a, np.zeros((1, a.shape[1]), np.float32)]) for a in rec.actions])


@pytest.mark.parametrize(("name", "factorization"), [("ant_xy", "2x4"), ("ant_infos", "2x4d"), ("antmaze", "4x2")])
def test_ant_in_ogbench_layout(recordings, tmp_path, name, factorization):
    rec = recordings[name]
    out = tmp_path / "ds"
    said = run("convert", rec.path, "--factorization", factorization, "--out", out)
    agents = {"2x4": 2, "2x4d": 2, "4x2": 4}[factorization]
    episodes = len(rec.episode_ends)
    assert f"{int(rec.episode_ends[-1])} rows, {episodes} episodes, {agents} agents" in said
    ds = open_dataset(str(out))
    # OGBench's 29 columns, qpos 15 ‖ qvel 14, exactly the simulator's at every observation
    np.testing.assert_array_equal(ds.array("data/state"), rec.qpos_qvel[:, :29].astype(np.float32))
    np.testing.assert_array_equal(ds.array("data/action"), joint_actions(rec))
    np.testing.assert_array_equal(ds.episode_ends, rec.episode_ends)
    valid = np.ones(int(rec.episode_ends[-1]), bool)
    valid[rec.episode_ends - 1] = False
    np.testing.assert_array_equal(ds.array("data/valid"), valid)
    assert ds.manifest["params"]["layout"] == "antmaze" and ds.manifest["params"]["factorization"] == factorization
    assert ds.manifest["dataset"]["env"] == ("AntMaze_UMaze-v5" if name == "antmaze" else "Ant-v5")
    assert [s["name"] for s in ds.manifest["source"]] == ["metadata.json", "main_data.hdf5"]
    # the factorization's columns: leg 1 of 4x2 holds hip_1 / ankle_1's angle (qpos 7, 8) and velocity (dof 6, 7)
    if factorization == "4x2":
        leg = ds.array("data/agents/0/obs")
        names = ds.agents[0].obs_names
        assert leg[:, names.index("hip_1.angle")].tolist() == rec.qpos_qvel[:, 7].astype(np.float32).tolist()
        assert leg[:, names.index("ankle_1.velocity")].tolist() == rec.qpos_qvel[:, 15 + 7].astype(np.float32).tolist()
        np.testing.assert_array_equal(ds.array("data/agents/0/action"), joint_actions(rec)[:, [2, 3]])


def test_ogbench_env_recorded_by_minari(recordings, tmp_path):
    """OGBench's own antmaze env, recorded by Minari: its observation already is the layout, and Mango knows the
    simulator (no --env needed)."""
    rec = recordings["ogbench"]
    said = run("convert", rec.path, "-f", "2x4", "--out", tmp_path / "ds")
    assert "warning" not in said
    ds = open_dataset(str(tmp_path / "ds"))
    assert ds.manifest["dataset"]["env"] == "antmaze-medium-v0"
    np.testing.assert_array_equal(ds.array("data/state"), rec.qpos_qvel.astype(np.float32))


def test_ant_without_xy(recordings, tmp_path):
    """Ant-v5's default observation (Minari's own mujoco/ant datasets) leaves the torso's x, y out: factorized, it is
    the 27-column gymnasium_ant layout (qpos[2:] ‖ qvel, each joint's columns where the simulator has them), which
    has no position for a distance reward; as one agent it holds every column Minari stored."""
    rec = recordings["ant"]
    run("convert", rec.path, "-f", "4x2", "--out", tmp_path / "ds")
    ds = open_dataset(str(tmp_path / "ds"))
    assert ds.manifest["params"]["layout"] == "gymnasium_ant"
    np.testing.assert_array_equal(ds.array("data/state"), rec.qpos_qvel[:, 2:].astype(np.float32))
    leg = ds.array("data/agents/3/obs")  # leg 4: hip_4 qpos 13 / dof 12, ankle_4 qpos 14 / dof 13
    names = ds.agents[3].obs_names
    for column, simulator in (("hip_4.angle", 13), ("ankle_4.angle", 14), ("hip_4.velocity", 15 + 12),
                              ("torso_z[0]", 2), ("torso_angvel[2]", 15 + 5)):  # fmt: skip
        assert leg[:, names.index(column)].tolist() == rec.qpos_qvel[:, simulator].astype(np.float32).tolist()
    np.testing.assert_array_equal(ds.array("data/agents/3/action"), joint_actions(rec)[:, [0, 1]])
    line = refused("convert", rec.path, "-f", "2x4", "--reward", "distance", "--out", tmp_path / "d2")
    assert "the gymnasium_ant layout has no position columns (goal_xy), so --reward distance does not apply" in line
    said = run("convert", rec.path, "--out", tmp_path / "one")
    assert "1 agent," in said
    one = open_dataset(str(tmp_path / "one"))
    state = one.array("data/state")
    assert state.shape == (int(rec.episode_ends[-1]), 105)
    np.testing.assert_array_equal(state[:, :27], rec.qpos_qvel[:, 2:].astype(np.float32))
    np.testing.assert_array_equal(one.array("data/action"), joint_actions(rec))


def test_other_env_is_one_agent(recordings, tmp_path):
    """A Dict observation (PointMaze) is one agent: its keys' columns in order, named by key."""
    rec = recordings["pointmaze"]
    line = refused("convert", rec.path, "-f", "2x4", "--out", tmp_path / "ds")
    assert "environment PointMaze_UMaze-v3 is not the ant" in line
    run("convert", rec.path.parent / rec.path.name / "data", "--out", tmp_path / "one")  # the data/ dir works too
    ds = open_dataset(str(tmp_path / "one"))
    assert ds.agents[0].obs_names == ("achieved_goal[0]", "achieved_goal[1]", "desired_goal[0]", "desired_goal[1]",
                                      "observation[0]", "observation[1]", "observation[2]", "observation[3]")
    with h5py.File(rec.path / "data" / "main_data.hdf5") as f:
        first = np.concatenate([f[f"episode_0/observations/{k}"][0] for k in ("achieved_goal", "desired_goal",
                                                                              "observation")])  # fmt: skip
    np.testing.assert_array_equal(ds.array("data/state")[0], first.astype(np.float32))
    assert ds.manifest["dataset"]["env"] == "PointMaze_UMaze-v3"


def iterate(path: Path) -> list:
    """Every episode of the Minari dataset at ``path``, as ``minari.load_dataset`` opens it by its local path rules."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path.parent)
    try:
        data = minari.load_dataset(path.name)
        episodes = list(data.iterate_episodes())
        assert data.total_episodes == len(episodes)
        assert data.total_steps == sum(len(e.actions) for e in episodes)
        return episodes
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def test_export_round_trip(recordings, tmp_path):
    """Minari → Mango → Minari → Mango: minari.load_dataset iterates the export, whose episodes, observations,
    actions, rewards, terminations and truncations are Mango's; converting it again gives the same arrays."""
    rec = recordings["antmaze"]
    run("convert", rec.path, "-f", "2x4", "--out", tmp_path / "ds", "--reward", "distance")
    ds = open_dataset(str(tmp_path / "ds"))
    out = tmp_path / "minari" / "antmaze-mango-v0"
    said = run("export", tmp_path / "ds", "--format", "minari", "--out", out)
    assert "2 episode(s), 30 steps" in said
    episodes = iterate(out)
    state, action, reward = ds.array("data/state"), ds.array("data/action"), ds.array("data/reward")
    starts = np.concatenate([[0], ds.episode_ends[:-1]])
    assert len(episodes) == ds.num_episodes
    for e, (lo, hi) in enumerate(zip(starts, ds.episode_ends, strict=True)):
        ep = episodes[e]
        assert ep.id == e
        np.testing.assert_array_equal(ep.observations, state[lo:hi])
        np.testing.assert_array_equal(ep.actions, action[lo : hi - 1])
        np.testing.assert_array_equal(ep.rewards, reward[lo : hi - 1])
        assert ep.terminations.tolist() == [False] * (hi - lo - 1)  # Mango keeps no termination: the end truncates
        assert ep.truncations.tolist() == [False] * (hi - lo - 2) + [True]
    run("convert", out, "-f", "2x4", "--out", tmp_path / "back", "--reward", "distance")
    back = open_dataset(str(tmp_path / "back"))
    for name in ("data/state", "data/action", "data/valid", "data/goal_index", "data/reward", "data/agents/1/obs"):
        np.testing.assert_array_equal(back.array(name), ds.array(name))
    assert back.manifest["dataset"]["env"] == "AntMaze_UMaze-v5"  # the export records the env


def test_export_of_an_ogbench_conversion(antmaze_npz, tmp_path):
    """An OGBench .npz converted by Mango, exported to Minari and converted back with a factorization: the export
    records OGBench's env and layout, so the ant comes back in its columns; each episode's last action (which has no
    successor) is the one thing a Minari episode cannot hold."""
    run("convert", antmaze_npz, "-f", "2x4d", "--out", tmp_path / "ds")
    ds = open_dataset(str(tmp_path / "ds"))
    out = tmp_path / "m" / "antmaze-medium-navigate-v0"
    run("export", tmp_path / "ds", "--format", "minari", "--out", out)
    episodes = iterate(out)
    action, ends = ds.array("data/action"), ds.episode_ends
    assert [len(e.observations) for e in episodes] == np.diff(ends, prepend=0).tolist()
    run("convert", out, "-f", "2x4d", "--out", tmp_path / "back")
    back = open_dataset(str(tmp_path / "back"))
    assert back.manifest["dataset"]["env"] == "antmaze-medium-v0" and back.manifest["params"]["layout"] == "antmaze"
    for name in ("data/state", "data/valid", "data/goal_index", "data/reward", "data/agents/0/obs",
                 "meta/episode_ends"):
        np.testing.assert_array_equal(back.array(name), ds.array(name))
    last = np.zeros(len(action), bool)
    last[ends - 1] = True
    np.testing.assert_array_equal(back.array("data/action")[~last], action[~last])
    assert not back.array("data/action")[last].any()


def test_export_one_agent_keeps_terminations(recordings, tmp_path):
    """A one-agent dataset converted from Minari: a terminated last step comes back as a termination (Mango's
    success flag), every other end as a truncation; an episode subset; the same bytes wherever it is written."""
    rec = recordings["ant"]
    run("convert", rec.path, "--out", tmp_path / "one")
    ds = open_dataset(str(tmp_path / "one"))
    success = ds.array("data/success")
    a, b = tmp_path / "a" / "ant-v3", tmp_path / "b" / "ant-v3"
    for out in (a, b):
        run("export", tmp_path / "one", "--format", "minari", "--out", out, "--episodes", "0,2")
    for name in ("main_data.hdf5", "metadata.json"):
        assert (a / "data" / name).read_bytes() == (b / "data" / name).read_bytes()
    episodes = iterate(a)
    ends = ds.episode_ends
    for ep, e in zip(episodes, (0, 2), strict=True):
        assert ep.terminations[-1] == success[ends[e] - 1] and ep.truncations[-1] != ep.terminations[-1]
        np.testing.assert_array_equal(ep.observations, ds.array("data/state")[(ends[e - 1] if e else 0) : ends[e]])
    meta = json.loads((a / "data" / "metadata.json").read_text())
    assert meta["mango"]["content_sha256"] == ds.content_sha256 and meta["mango"]["episodes"] == [0, 2]


def test_export_refusals(recordings, tmp_path):
    rec = recordings["ant"]
    run("convert", rec.path, "--out", tmp_path / "one")
    assert "named by its id, <name>-v<version> (e.g. my_ant-v0)" in refused(
        "export", tmp_path / "one", "--format", "minari", "--out", tmp_path / "my ant")
    foreign = tmp_path / "x-v0"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert "already exists and is not empty" in refused("export", tmp_path / "one", "--format", "minari", "--out",
                                                        foreign)  # fmt: skip
    assert "is not part of a Mango Minari export" in refused("export", tmp_path / "one", "--format", "minari",
                                                             "--out", foreign, "--force")  # fmt: skip
    assert (foreign / "notes.txt").read_text() == "mine"
    out = tmp_path / "ant-v1"
    run("export", tmp_path / "one", "--format", "minari", "--out", out)
    run("export", tmp_path / "one", "--format", "minari", "--out", out, "--force", "--episodes", "1")
    assert len(iterate(out)) == 1
    assert "a Minari dataset has no clock" in refused("export", tmp_path / "one", "--format", "minari", "--out",
                                                      tmp_path / "c-v0", "--rate", "5")  # fmt: skip


# ---- hostile files: one line naming the file, nothing written ----


def hostile(recordings, tmp_path: Path, edit) -> Path:
    """A copy of the Ant-v5 recording with ``edit(h5py.File)`` applied to its main_data.hdf5."""
    root = tmp_path / "in"
    shutil.copytree(recordings["ant_xy"].path, root / "bad-v0")
    with h5py.File(root / "bad-v0" / "data" / "main_data.hdf5", "a") as f:
        edit(f)
    return root / "bad-v0"


def _replace(f: h5py.File, key: str, **dataset) -> None:
    del f[key]
    f.create_dataset(key, **dataset)


HOSTILE = {
    "external link": (lambda f: (f["episode_0"].__delitem__("actions"),
                                 f["episode_0"].__setitem__("actions", h5py.ExternalLink("/etc/passwd", "/x"))),
                      "'/episode_0/actions' is an external link to /etc/passwd:/x; refusing to read other files"),
    "soft link": (lambda f: (f["episode_1"].__delitem__("rewards"),
                             f["episode_1"].__setitem__("rewards", h5py.SoftLink("/elsewhere"))),
                  "'/episode_1/rewards' is a SoftLink, not an array stored in the file"),
    "huge shape": (lambda f: _replace(f, "episode_0/rewards", shape=(10**12,), dtype="f8", chunks=(4096,)),
                   "'/episode_0/rewards' declares shape (1000000000000,) float64"),
    "complex": (lambda f: _replace(f, "episode_2/actions", data=np.zeros((12, 8), np.complex64)),
                "'/episode_2/actions'"),
    "strings": (lambda f: _replace(f, "episode_0/observations", data=np.array([["x"] * 107] * 13, dtype="S3")),
                "'/episode_0/observations'"),
    "missing key": (lambda f: f["episode_1"].__delitem__("terminations"), "'/episode_1/terminations' is missing"),
    "missing episode": (lambda f: f.move("episode_2", "episode_7"), "has no 'episode_2' (total_episodes is 3)"),
    "foreign group": (lambda f: f.create_group("extra"), "holds 'extra'; a Minari file holds only episode_<i> groups"),
    "short observations": (lambda f: _replace(f, "episode_0/observations", data=np.zeros((12, 107))),
                           "length mismatch: '/episode_0/observations' has 12 rows, expected 13"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_hdf5(recordings, tmp_path, case):
    edit, says = HOSTILE[case]
    path = hostile(recordings, tmp_path, edit)
    line = refuses(tmp_path / "in", ["convert", path, "-f", "2x4", "--out", tmp_path / "out"],
                   f"{path / 'data' / 'main_data.hdf5'}: ", out=tmp_path / "out")  # fmt: skip
    assert says in line, line
    if case in ("complex", "strings"):
        assert "complex" in line or "bytes" in line


def test_hostile_metadata_and_truncation(recordings, tmp_path):
    root = tmp_path / "in"
    shutil.copytree(recordings["ant_xy"].path, root / "bad-v0")
    meta_path = root / "bad-v0" / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    args = ["convert", root / "bad-v0", "-f", "2x4", "--out", tmp_path / "out"]
    meta_path.write_text(json.dumps({**meta, "deep": json.loads("[" * 100 + "]" * 100)}))
    refuses(root, args, f"{meta_path}: nested more than 64 levels deep", out=tmp_path / "out")
    meta_path.write_text(json.dumps(meta) + " " * (17 << 20))
    refuses(root, args, "bytes, more than the 16,777,216 a Minari metadata.json may have", out=tmp_path / "out")
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "action_space"}))
    refuses(root, args, f"{meta_path}: missing key(s) action_space", out=tmp_path / "out")
    meta_path.write_text(json.dumps({**meta, "total_episodes": 10**12}))
    refuses(root, args, f"{meta_path}: total_episodes 1000000000000 is not a count", out=tmp_path / "out")
    meta_path.write_text(json.dumps({**meta, "observation_space": json.dumps({"type": "Box", "shape": [4, 4]})}))
    refuses(root, args, "'observation_space' has shape [4, 4]; Mango reads vectors", out=tmp_path / "out")
    meta_path.write_text(json.dumps({**meta, "action_space": json.dumps({"type": "Discrete", "n": 4})}))
    refuses(root, args, "'action_space' is a Discrete space; Mango reads Box actions", out=tmp_path / "out")
    meta_path.write_text(json.dumps({**meta, "data_format": "arrow"}))
    refuses(root, args, f"{meta_path}: data_format 'arrow'; Mango reads Minari's hdf5 storage", out=tmp_path / "out")
    meta_path.write_text(json.dumps(meta))
    h5 = root / "bad-v0" / "data" / "main_data.hdf5"
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
    refuses(root, args, f"{h5}: ", out=tmp_path / "out")


def test_convert_gives_the_same_bytes_wherever_it_runs(recordings, tmp_path):
    """The same Minari dataset copied into two folders, converted (the ant factorized, and one agent) from two
    working directories: every file of the two outputs is the same, and the manifest names no folder."""
    from tests.test_reproducible import assert_same_tree, mango, ok

    rec = recordings["antmaze"]
    for where in ("a/in", "b/deeper/in"):
        shutil.copytree(rec.path, tmp_path / where / rec.path.name)
        (tmp_path / where / ".." / "work").mkdir()
    for args in (["-f", "2x4"], []):
        ok(mango("convert", f"../in/{rec.path.name}", *args, "--out", "../out/ds", "--force", cwd=tmp_path / "a/work"))
        ok(mango("convert", tmp_path / "b/deeper/in" / rec.path.name, *args, "--out", tmp_path / "b/deeper/out/ds",
                 "--force", cwd=tmp_path / "b/deeper/work"))  # fmt: skip
        assert_same_tree(tmp_path / "a/out/ds", tmp_path / "b/deeper/out/ds")
        assert str(tmp_path) not in (tmp_path / "a/out/ds/manifest.json").read_text()


def test_a_baseline_trains_on_converted_antmaze(recordings, tmp_path):
    """What a Minari user gets: D4RL-style antmaze data, factorized, trains a MangoBench baseline (a few steps)."""
    import subprocess
    import sys

    run("convert", recordings["antmaze"].path, "-f", "2x4", "--out", tmp_path / "ds")
    args = ["fit", "ihiql", tmp_path / "ds", "--out", tmp_path / "run", "--steps", 4, "--batch-size", 16, "--hidden",
            "16,16", "--log-every", 2, "--threads", 1]
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "trained ihiql to step 4" in p.stdout
