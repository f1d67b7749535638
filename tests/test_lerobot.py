"""``mango-data export --format lerobot`` and ``mango-data convert`` of a LeRobotDataset v3 directory: the round trip
through the command line, the layout, bad input refused in one line, and (marked ``lerobot``) LeRobot's own
``LeRobotDataset`` loading the export, and writing a dataset Mango converts, in a virtual environment of its own per
LeRobot version (0.4.4: ``MANGO_LEROBOT_PYTHON``; the newest, 0.7.1: ``MANGO_LEROBOT_NEW_PYTHON``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import mango_data
from mango_data.cli import cli
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.curation import lerobot_export
from mango_data.errors import MangoError
from mango_data.relabel import GoalStages
from mango_data.sources.base import Camera, FrameReader, MultiEntitySource, SourceFile

if os.environ.get("MANGO_LEROBOT_PYTHON"):  # CI: the lerobot extra is installed, so these never skip
    import av  # noqa: F401
    import pyarrow as pa
    import pyarrow.parquet as pq
else:
    pa, pq, _ = (pytest.importorskip(m) for m in ("pyarrow", "pyarrow.parquet", "av"))

LENGTHS = (6, 8, 5)
FRAME_TOLERANCE = (16, 2.5)  # AV1 at crf 23, yuv420p, 64x64 frames: max and mean absolute error per channel (0-255)


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def fails(says: str, *args) -> str:
    """The command fails with one line naming the problem, and no traceback."""
    r = run(*args)
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit), (r.output, r.exception)
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and says in lines[0], r.output
    return lines[0]


@dataclass(frozen=True)
class SmoothFrames(FrameReader):
    """64x64 frames that change smoothly in space and time, a different pattern per camera and episode."""

    lengths: tuple[int, ...]

    def read(self, camera: str, episode: int) -> np.ndarray:
        c = {"wrist_0": 0, "wrist_1": 1, "overhead": 2}[camera]
        yy, xx = np.mgrid[0:64, 0:64] / 64
        t = np.arange(self.lengths[episode])[:, None, None] * 0.3 + 2.1 * episode + c
        rgb = [128 + 90 * np.sin(3 * xx + t), 128 + 90 * np.cos(2 * yy - t), 128 + 60 * np.sin(xx + yy + t / 2)]
        return np.stack(rgb, -1).astype(np.uint8)


def entity_source() -> MultiEntitySource:
    rng = np.random.default_rng(0)
    n, ends = sum(LENGTHS), np.cumsum(LENGTHS)
    valid, success = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    valid[ends - 1] = False
    success[ends - 2] = True
    return MultiEntitySource(
        files=(SourceFile("synthetic", "0" * 64, 0, "synthetic"),), agent_names=("left", "right"),
        obs=tuple(rng.normal(size=(n, 4)).astype(np.float32) for _ in range(2)),
        obs_names=tuple(tuple(f"{a}/q{j}" for j in range(4)) for a in ("left", "right")),
        actions=tuple(rng.uniform(-1, 1, (n, 3)).astype(np.float32) for _ in range(2)), valid=valid, success=success,
        episode_ends=ends, cameras=(Camera("wrist_0", 0, 64, 64), Camera("wrist_1", 1, 64, 64),
                                    Camera("overhead", None, 64, 64)),
        frames=SmoothFrames(LENGTHS), env_id="LiftBarrier-rf", name="twoarms", format="synthetic", where="synthetic",
    )  # fmt: skip


@pytest.fixture(scope="module")
def entity_ds(tmp_path_factory):
    """Two arms, a camera each and a global one (64x64), goal stages: 3 episodes of 6, 8 and 5 rows."""
    out = tmp_path_factory.mktemp("lerobot") / "twoarms"
    convert_entities(entity_source(), out, EntityOptions(image_size=64, workers=1,
                                                         goal_stages=GoalStages.parse("success")))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def small_ds(tmp_path_factory):
    """The same at 16x16: small frames, which go to H.264."""
    out = tmp_path_factory.mktemp("lerobot-small") / "small"
    convert_entities(entity_source(), out, EntityOptions(image_size=16, workers=1))
    return out


@pytest.fixture(scope="module")
def entity_export(entity_ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot-export") / "lr"
    r = run("export", entity_ds, "--format", "lerobot", "--out", out)
    assert r.exit_code == 0, r.output
    assert "19 frames of 3 episode(s) at 10 fps, 3 video(s) (av1)" in r.output
    return out


def info(root: Path) -> dict:
    return json.loads((root / "meta/info.json").read_text())


def mark(root: Path) -> dict:
    return json.loads((root / "meta/mango.json").read_text())


# LeRobot 0.7.1's DatasetInfo fields (src/lerobot/datasets/utils.py) less its optional storage_format and tools: any
# other top-level key of info.json makes it warn "Unknown fields in DatasetInfo"
LEROBOT_INFO = {"codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits"}


def non_image(ds) -> list[str]:
    return [n for n in ds.array_names if not (n.endswith("/image") or n.startswith("data/images/"))]


def test_a_joint_control_dataset_round_trips_exactly(antmaze_2x4, tmp_path):
    r = run("export", antmaze_2x4, "--format", "lerobot", "--out", tmp_path / "lr", "--rate", 20)
    assert r.exit_code == 0 and "366 frames of 6 episode(s) at 20 fps" in r.output, r.output
    meta = info(tmp_path / "lr")
    assert meta["codebase_version"] == "v3.0" and meta["fps"] == 20 and meta["video_path"] is None
    assert (meta["total_episodes"], meta["total_frames"], meta["splits"]) == (6, 366, {"train": "0:6"})
    ft = meta["features"]
    assert ft["observation.state"]["shape"] == [29] and ft["action"]["shape"] == [8]
    assert ft["observation.state"]["names"][:2] == ["torso_pos[0]", "torso_pos[1]"]
    assert {"observation.agent_0.state", "action.agent_1", "observation.agent_1.goal", "goal_index"} <= set(ft)
    assert list(ft)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    src = mango_data.open(str(antmaze_2x4))
    assert set(meta) == LEROBOT_INFO  # Mango's own metadata is in meta/mango.json
    own = mark(tmp_path / "lr")
    assert (own["export"], own["episodes"], own["source_content_sha256"]) == ("lerobot", "all", src.content_sha256)
    assert own["manifest"]["content_sha256"] == src.content_sha256 and own["features"]["data/state"] == (
        "observation.state")  # fmt: skip
    table = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    assert table.schema.field("observation.state").type == pa.list_(pa.field("element", pa.float32()), 29)
    np.testing.assert_array_equal(table.column("timestamp").to_numpy()[:3], np.array([0, 0.05, 0.1], np.float32))

    r = run("convert", tmp_path / "lr", "--out", tmp_path / "back")
    assert r.exit_code == 0, r.output
    back = mango_data.open(str(tmp_path / "back"))
    assert back.content_sha256 == src.content_sha256  # the same arrays, params and description
    assert back.manifest["agents"] == src.manifest["agents"] and back.manifest["source"] == src.manifest["source"]
    assert run("validate", tmp_path / "back").exit_code == 0


def test_entities_keep_agents_goals_episodes_and_frames(entity_ds, entity_export, tmp_path):
    a = mango_data.open(str(entity_ds))
    ft = info(entity_export)["features"]
    assert ft["observation.images.wrist_0"]["shape"] == [64, 64, 3]
    assert ft["observation.images.overhead"]["info"]["video.codec"] == "av1"
    assert ft["reward"]["names"] == ["left", "right"] and ft["stage_goal_index"]["shape"] == [5]
    assert ft["success"]["dtype"] == "bool" and ft["observation.agent_1.state"]["names"][0] == "right/q0"
    episodes = pq.read_table(entity_export / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["dataset_from_index"] == [0, 6, 14] and episodes["dataset_to_index"] == [6, 14, 19]
    assert episodes["videos/observation.images.wrist_1/from_timestamp"] == [0.0, 0.6, 1.4]
    assert episodes["tasks"] == [["LiftBarrier-rf"]] * 3

    r = run("convert", entity_export, "--out", tmp_path / "back")
    assert r.exit_code == 0, r.output
    b = mango_data.open(str(tmp_path / "back"))
    assert b.manifest["params"] == a.manifest["params"] and b.manifest["agents"] == a.manifest["agents"]
    assert b.array_names == a.array_names
    for name in non_image(a):  # state, actions, goals, goal rows, stages, rewards, per agent: bit for bit
        np.testing.assert_array_equal(b.array(name), a.array(name), err_msg=name)
    for name in ("data/agents/0/image", "data/agents/1/image", "data/images/overhead"):
        src, got = a.array(name).astype(int), b.array(name).astype(int)
        err = np.abs(got - src)
        assert err.max() <= FRAME_TOLERANCE[0] and err.mean() <= FRAME_TOLERANCE[1], (name, err.max(), err.mean())
        for lo, hi in ((0, 6), (6, 14), (14, 19)):  # each frame is nearer its own source than its episode's others
            near = np.abs(got[lo:hi, None] - src[None, lo:hi]).mean(axis=(2, 3, 4)).argmin(axis=1)
            assert (near == np.arange(hi - lo)).all(), (name, near)
    assert b.content_sha256 != a.content_sha256  # the frames went through a lossy codec
    assert run("validate", tmp_path / "back").exit_code == 0


def test_small_frames_go_to_h264(small_ds, tmp_path):
    r = run("export", small_ds, "--format", "lerobot", "--out", tmp_path / "lr")
    assert r.exit_code == 0 and "3 video(s) (h264)" in r.output, r.output
    assert info(tmp_path / "lr")["features"]["observation.images.wrist_0"]["info"]["video.codec"] == "h264"
    assert run("convert", tmp_path / "lr", "--out", tmp_path / "back").exit_code == 0
    a, b = mango_data.open(str(small_ds)), mango_data.open(str(tmp_path / "back"))
    err = np.abs(b.array("data/agents/1/image").astype(int) - a.array("data/agents/1/image"))
    assert err.max() <= 40 and err.mean() <= 6, (err.max(), err.mean())  # 16x16: yuv420p's halved colour weighs
    odd = tmp_path / "odd"
    convert_entities(entity_source(), odd, EntityOptions(image_size=15, workers=1))
    fails("odd side", "export", odd, "--format", "lerobot", "--out", tmp_path / "odd-lr")
    assert not (tmp_path / "odd-lr").exists()


def test_stats_are_lerobots(entity_ds, entity_export):
    a = mango_data.open(str(entity_ds))
    stats = json.loads((entity_export / "meta/stats.json").read_text())
    state = a.array("data/state").astype(np.float64)
    s = stats["observation.state"]
    np.testing.assert_allclose(s["mean"], state.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"], state.std(0), rtol=1e-12)
    np.testing.assert_allclose(s["q10"], np.quantile(state, 0.1, axis=0), rtol=1e-12)
    assert s["count"] == [19] and sorted(s) == sorted(["min", "max", "mean", "std", "count", "q01", "q10", "q50",
                                                        "q90", "q99"])  # fmt: skip
    img = a.array("data/agents/0/image").astype(np.float64) / 255
    im = stats["observation.images.wrist_0"]
    assert np.asarray(im["mean"]).shape == (3, 1, 1) and im["count"] == [19]
    np.testing.assert_allclose(np.asarray(im["mean"]).ravel(), img.mean(axis=(0, 1, 2)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(im["q50"]).ravel(), np.quantile(img.reshape(-1, 3), 0.5, axis=0))
    assert stats["frame_index"]["max"] == [7] and stats["index"]["mean"] == [9.0]
    episodes = pq.read_table(entity_export / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    np.testing.assert_allclose(episodes["stats/action/mean"][1], a.array("data/action")[6:14].mean(0, dtype=np.float64),
                               rtol=1e-12)  # fmt: skip
    assert episodes["stats/observation.images.overhead/count"] == [[6], [8], [5]]
    tasks = pq.read_table(entity_export / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "__index_level_0__": ["LiftBarrier-rf"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


def test_some_episodes_and_several_files(entity_ds, tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot_export, "DATA_FILE_BYTES", 1000)  # a data file (and video files) per episode
    r = run("export", entity_ds, "--format", "lerobot", "--out", tmp_path / "lr", "--episodes", "0,2")
    assert r.exit_code == 0 and "11 frames of 2 episode(s)" in r.output, r.output
    assert sorted(p.name for p in (tmp_path / "lr/data/chunk-000").iterdir()) == ["file-000.parquet",
                                                                                 "file-001.parquet"]  # fmt: skip
    assert (tmp_path / "lr/videos/observation.images.overhead/chunk-000/file-001.mp4").is_file()
    episodes = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["data/file_index"] == [0, 1] and episodes["videos/observation.images.wrist_0/from_timestamp"] == [
        0.0, 0.0]  # fmt: skip
    assert run("convert", tmp_path / "lr", "--out", tmp_path / "back").exit_code == 0
    a, b = mango_data.open(str(entity_ds)), mango_data.open(str(tmp_path / "back"))
    rows = np.r_[0:6, 14:19]
    np.testing.assert_array_equal(b.episode_ends, [6, 11])
    for name in ("data/state", "data/action", "data/agents/1/obs", "data/success"):
        np.testing.assert_array_equal(b.array(name), a.array(name)[rows])
    assert b.manifest["params"]["derived_from"]["episodes"] == [0, 2]
    assert np.abs(b.array("data/images/overhead").astype(int) - a.array("data/images/overhead")[rows]).mean() < 4


def test_a_generic_lerobot_dataset_converts_as_one_robot(entity_export, entity_ds, tmp_path):
    """A LeRobot dataset Mango did not make (here: the export without its mark, meta/mango.json): observation.state
    and action become one agent, every video feature a global camera."""
    shutil.copytree(entity_export, tmp_path / "lr")
    (tmp_path / "lr/meta/mango.json").unlink()
    _edit_info(tmp_path / "lr", lambda m: m.update(robot_type="bimanual"))
    r = run("convert", tmp_path / "lr", "--out", tmp_path / "ds", "--image-size", 32)
    assert r.exit_code == 0 and "19 rows, 3 episodes, 1 agent, " in r.output, r.output
    b, a = mango_data.open(str(tmp_path / "ds")), mango_data.open(str(entity_ds))
    assert [x.name for x in b.agents] == ["bimanual"] and b.manifest["params"]["layout"] == "lerobot-v3"
    assert b.manifest["params"]["global_cameras"] == ["wrist_0", "wrist_1", "overhead"]
    np.testing.assert_array_equal(b.array("data/state"), a.array("data/state"))
    np.testing.assert_array_equal(b.episode_ends, a.episode_ends)
    assert b.agents[0].obs_names[:2] == ("left/q0", "left/q1")
    assert b.manifest["source"][0]["format"] == "lerobot-v3" and len(b.manifest["source"][0]["sha256"]) == 64


def test_a_lerobot_import_reads_as_robot_data_in_convert_and_inspect(entity_export, tmp_path):
    """What a new user saw after importing a LeRobot dataset: "1 agents", the simulator warning, ``env None`` and
    "per agent camera" beside an agent with no camera. One robot, no simulator (and no warning about it), its videos
    global cameras, and inspect saying so in the images line and the camera column alike."""
    shutil.copytree(entity_export, tmp_path / "lr")
    (tmp_path / "lr/meta/mango.json").unlink()
    _edit_info(tmp_path / "lr", lambda m: m.update(robot_type="so100"))
    r = CliRunner().invoke(cli, ["convert", str(tmp_path / "lr"), "--out", str(tmp_path / "ds"), "--image-size", "32",
                                 "--quiet"])  # fmt: skip
    assert r.exit_code == 0 and r.stderr == "", r.output
    sha = mango_data.open(str(tmp_path / "ds")).manifest["content_sha256"]
    assert r.stdout == f"wrote {tmp_path / 'ds'}: 19 rows, 3 episodes, 1 agent, 1 shard(s)\ncontent_sha256 {sha}\n"
    lines = run("inspect", tmp_path / "ds").output.splitlines()
    assert lines[2].endswith("  [lr/train, no simulator (real-robot data)]"), lines[2]
    images = next(x for x in lines if x.startswith("images "))
    assert images.startswith("images          32x32: no agent camera, global wrist_0, wrist_1, overhead ("), images
    header = next(i for i, x in enumerate(lines) if x.startswith("#  agent"))
    assert lines[header].split()[:3] == ["#", "agent", "camera"] and lines[header + 2].split()[:3] == ["0", "so100",
                                                                                                     "-"]  # fmt: skip
    # the Mango export it came from: two arms with a camera each, and a simulator
    lines = run("inspect", _imported(entity_export, tmp_path)).output.splitlines()
    assert lines[2].endswith(", env LiftBarrier-rf]"), lines[2]
    images = next(x for x in lines if x.startswith("images "))
    assert images.startswith("images          64x64: per agent camera, global overhead ("), images
    rows = [x.split()[:3] for x in lines[lines.index(next(x for x in lines if x.startswith("#  agent"))) + 2:][:2]]
    assert rows == [["0", "left", "wrist_0"], ["1", "right", "wrist_1"]]


def _imported(export: Path, tmp_path: Path) -> Path:
    r = run("convert", export, "--out", tmp_path / "mango", "--quiet")
    assert r.exit_code == 0 and r.stderr == "", r.output
    return tmp_path / "mango"


def test_robot_logs_convert_without_a_simulator_warning_and_one_agent_is_singular(tmp_path):
    from tests import helpers

    log = helpers.robot_log_mcap(tmp_path / "robot.mcap")
    mapping = tmp_path / "map.toml"
    one = helpers.ROBOT_MAPPING.format(by="topic")
    mapping.write_text(one[: one.index('[[agents]]\nname = "right"')])  # the left arm alone
    r = CliRunner().invoke(cli, ["convert", str(log), "--mapping", str(mapping), "--out", str(tmp_path / "ds"),
                                 "--quiet"])  # fmt: skip
    assert r.exit_code == 0 and r.stderr == "", r.output
    assert r.stdout.startswith(f"wrote {tmp_path / 'ds'}: ") and ", 2 episodes, 1 agent, 1 shard(s)\n" in r.stdout
    assert run("inspect", tmp_path / "ds").output.splitlines()[2].endswith(", no simulator (real-robot data)]")
    # an OGBench-shaped file whose name pairs with no simulator still gets the warning: there --env helps
    npz = helpers.uneven_episodes(tmp_path / "mine.npz", [20, 30])
    r = CliRunner().invoke(cli, ["convert", str(npz), "-f", "2x4", "--out", str(tmp_path / "am"), "--quiet"])
    assert r.exit_code == 0 and r.stderr.startswith(f"warning: no simulator is known for {tmp_path / 'am'} ("), r.output
    assert ", 2 agents, " in r.stdout
    assert run("inspect", tmp_path / "am").output.splitlines()[2].endswith(", no simulator known]")


def _rewrite_data(root: Path, edit) -> None:
    path = root / "data/chunk-000/file-000.parquet"
    pq.write_table(edit(pq.read_table(path)), path)


def _edit_info(root: Path, edit) -> None:
    meta = info(root)
    edit(meta)
    (root / "meta/info.json").write_text(json.dumps(meta))


def _legacy(root: Path) -> None:
    """An export of the layout Mango wrote before meta/mango.json (docs/lerobot.md, "Earlier exports"): the same mark
    as info.json's last, top-level ``mango`` entry."""
    own = mark(root)
    (root / "meta/mango.json").unlink()
    _edit_info(root, lambda m: m.update(mango=own))


def _mark_as(make):
    def edit(root: Path) -> None:
        p = root / "meta/mango.json"
        p.unlink()
        make(p)

    return edit


def _linked_mark(p: Path) -> None:
    (p.parent / "elsewhere.json").write_text(json.dumps({"export": "lerobot", "manifest": {}}))
    p.symlink_to("elsewhere.json")


def _deep_mark(p: Path) -> None:
    p.write_text('{"export": "lerobot", "manifest": {}, "x": ' + "[" * 100 + "]" * 100 + "}")


def _nan_state(t):
    values = t.column("observation.state").combine_chunks()
    flat = values.flatten().to_numpy().copy()
    flat[40] = np.nan
    arr = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=values.type)
    return t.set_column(t.schema.get_field_index("observation.state"), "observation.state", arr)


def _tampered_agent(t):
    i = t.schema.get_field_index("observation.agent_0.state")
    col = t.column(i).combine_chunks()
    flat = col.flatten().to_numpy().copy()
    flat[0] += 1
    return t.set_column(i, "observation.agent_0.state", pa.FixedSizeListArray.from_arrays(pa.array(flat),
                                                                                         type=col.type))  # fmt: skip


def _truncate(rel: str):
    def edit(root: Path) -> None:
        p = root / rel
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])

    return edit


def _link_out(root: Path) -> None:
    p = root / "data/chunk-000/file-000.parquet"
    outside = root.parent / "elsewhere.parquet"
    shutil.copyfile(p, outside)
    p.unlink()
    p.symlink_to(outside)


BAD = {
    "no info.json": (lambda r: (r / "meta/info.json").unlink(), "meta/info.json: no such file"),
    "v2.1": (lambda r: _edit_info(r, lambda m: m.update(codebase_version="v2.1")), "convert_dataset_v21_to_v30"),
    "missing column": (lambda r: _rewrite_data(r, lambda t: t.drop_columns(["action"])), "has no column 'action'"),
    "truncated parquet": (_truncate("data/chunk-000/file-000.parquet"), "truncated or corrupt"),
    "truncated mp4": (_truncate("videos/observation.images.overhead/chunk-000/file-000.mp4"), "file-000.mp4"),
    "shape": (lambda r: _edit_info(r, lambda m: m["features"]["action"].update(shape=[7])), "hold 7 value(s) a row"),
    "nan": (lambda r: _rewrite_data(r, _nan_state), "'observation.state' holds NaN or inf"),
    "template": (lambda r: _edit_info(r, lambda m: m.update(data_path="../{chunk_index}/{file_index}.parquet")),
                 "leaves the dataset directory"),
    "format attack": (lambda r: _edit_info(r, lambda m: m.update(data_path="{chunk_index.__class__}.parquet")),
                      "has field {chunk_index.__class__}"),
    "link out": (_link_out, "leads out of the dataset directory"),
    "tampered": (lambda r: _rewrite_data(r, _tampered_agent), "the export was edited"),
    "frames": (lambda r: _edit_info(r, lambda m: m.update(total_frames=20)), "total_frames say 3 and 20"),
    "mark a link": (_mark_as(_linked_mark), "meta/mango.json: is a symbolic link; a Mango export's "
                    "meta/mango.json is a regular file"),
    "mark a FIFO": (_mark_as(os.mkfifo), "meta/mango.json: is not a regular file (a FIFO); refusing to read it"),
    "mark a directory": (_mark_as(Path.mkdir), "meta/mango.json: is a directory; expected a file"),
    "mark too deep": (_mark_as(_deep_mark), "meta/mango.json: nested more than 64 levels deep"),
    "mark not JSON": (_mark_as(lambda p: p.write_text('{"export": "lerobot"')), "meta/mango.json: not valid JSON"),
    "mark of another": (_mark_as(lambda p: p.write_text('{"export": "mcap", "manifest": {}}')),
                        "meta/mango.json: is not a Mango LeRobot export's mark"),
    "mark twice": (lambda r: _edit_info(r, lambda m: m.update(mango=mark(r))), "has a 'mango' entry beside "
                   "meta/mango.json"),
    "legacy mark not a mark": (lambda r: (_legacy(r), _edit_info(r, lambda m: m.update(mango=[1]))),
                               "meta/info.json: its 'mango' entry: is not a Mango LeRobot export's mark"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_refused_in_one_line(entity_export, tmp_path, case):
    edit, says = BAD[case]
    shutil.copytree(entity_export, tmp_path / "lr")
    edit(tmp_path / "lr")
    fails(says, "convert", tmp_path / "lr", "--out", tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def test_a_mark_swapped_for_a_link_after_the_check_is_refused(entity_export, tmp_path, monkeypatch):
    """The race: meta/mango.json is a regular file when find_mark looks, and a link to a file outside when it is
    read (simulated by the look answering 'not a link'). The read itself refuses to follow it (O_NOFOLLOW)."""
    shutil.copytree(entity_export, tmp_path / "lr")
    _mark_as(_linked_mark)(tmp_path / "lr")
    monkeypatch.setattr(Path, "is_symlink", lambda self: False)
    from mango_data.sources.mango_lerobot import find_mark

    with pytest.raises(MangoError, match=r"meta/mango\.json: is a symbolic link; refusing to read it as Mango "
                                         r"meta/mango\.json$"):
        find_mark(tmp_path / "lr")


def test_the_mark_is_bounded_in_size(entity_export, tmp_path, monkeypatch):
    from mango_data.sources import mango_lerobot

    monkeypatch.setattr(mango_lerobot, "MARK_BYTES", 1000)
    line = fails("meta/mango.json: ", "convert", entity_export, "--out", tmp_path / "ds")
    size = (entity_export / "meta/mango.json").stat().st_size
    assert line.endswith(f": {size:,} bytes, more than the 1,000 a Mango meta/mango.json may have"), line
    assert not (tmp_path / "ds").exists()


def test_an_export_of_the_earlier_layout_still_converts(entity_ds, entity_export, tmp_path):
    """Exports Mango wrote before meta/mango.json kept the mark in info.json's ``mango`` entry: they import as they
    did (the same dataset as the new layout gives, same content_sha256), and ``--force`` replaces one."""
    shutil.copytree(entity_export, tmp_path / "old")
    _legacy(tmp_path / "old")
    assert info(tmp_path / "old")["mango"]["export"] == "lerobot"
    new, old = _imported(entity_export, tmp_path), tmp_path / "old-back"
    assert run("convert", tmp_path / "old", "--out", old, "--quiet").exit_code == 0
    assert mango_data.open(str(old)).content_sha256 == mango_data.open(str(new)).content_sha256
    fails("a Mango export keeps its own", "convert", tmp_path / "old", "-o", tmp_path / "x", "--image-size", 8)
    r = run("export", entity_ds, "--format", "lerobot", "-o", tmp_path / "old", "--force")
    assert r.exit_code == 0, r.output
    assert set(info(tmp_path / "old")) == LEROBOT_INFO and mark(tmp_path / "old")["export"] == "lerobot"


def test_export_options_and_force(entity_ds, entity_export, tmp_path):
    out = tmp_path / "lr"
    fails("expected an integer, got 12.5", "export", entity_ds, "--format", "lerobot", "-o", out, "--rate", 12.5)
    fails("--start-time applies to --format mcap only", "export", entity_ds, "--format", "lerobot", "-o", out,
          "--start-time", 0)  # fmt: skip
    assert not out.exists()
    shutil.copytree(entity_export, out)
    fails("already exists and is not empty; pass --force", "export", entity_ds, "--format", "lerobot", "-o", out)
    assert run("export", entity_ds, "--format", "lerobot", "-o", out, "--force", "--rate", 5).exit_code == 0
    assert info(out)["fps"] == 5  # a previous export is replaced
    (out / "notes.txt").write_text("mine")
    fails("notes.txt: is not part of a Mango LeRobot export", "export", entity_ds, "--format", "lerobot", "-o",
          out, "--force")  # fmt: skip
    other = tmp_path / "other"
    other.mkdir()
    (other / "x").write_text("keep")
    fails("refusing to replace it, even with --force", "export", entity_ds, "--format", "lerobot", "-o", other,
          "--force")  # fmt: skip
    assert (other / "x").read_text() == "keep" and (out / "notes.txt").exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]  # no staging left behind
    fails("a Mango export keeps its own", "convert", entity_export, "-o", tmp_path / "ds", "--image-size", 8)


def test_without_the_extra_one_line_says_what_to_install(entity_ds, entity_export, tmp_path, monkeypatch):
    for module in ("pyarrow", "pyarrow.parquet", "av"):
        monkeypatch.setitem(sys.modules, module, None)  # as if not installed
    fails("pip install 'mango[lerobot]'", "export", entity_ds, "--format", "lerobot", "-o", tmp_path / "lr")
    fails("pip install 'mango[lerobot]'", "convert", entity_export, "-o", tmp_path / "ds")
    assert not (tmp_path / "lr").exists() and not (tmp_path / "ds").exists()


# -- LeRobot itself ------------------------------------------------------------------------------------------------

# LeRobot reads the directory: LeRobotDataset (offline), every frame (videos decoded by torchcodec), its metadata and
# stats. With 0.4.4's CPU torch, PyPI's torchvision 0.28 (a CUDA build) cannot load its C ops, and `import
# torchvision` fails registering fakes for the two ops it does not guard; declaring those two (no kernels) lets it
# import. LeRobotDataset uses no torchvision op (torchcodec decodes the videos). 0.7.1's torch and torchvision are
# PyPI's matching builds, which need nothing of the kind. argv[1] is the LeRobot version the venv must have.
LEROBOT_READER = r"""
import importlib.metadata, json, sys
if importlib.metadata.version("lerobot") != sys.argv[1]:
    sys.exit(f"lerobot {importlib.metadata.version('lerobot')} is installed, not {sys.argv[1]}")
import torch
if torch.version.cuda is None:
    lib = torch.library.Library("torchvision", "DEF")
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, items_out = sys.argv[2], sys.argv[3]
ds = LeRobotDataset(repo_id="local/x", root=root)
items = {}
for i in range(len(ds)):
    for k, v in ds[i].items():
        if isinstance(v, torch.Tensor):
            items.setdefault(k, []).append(v.numpy())
np.savez(items_out, **{k: np.stack(v) for k, v in items.items()})
print(json.dumps({
    "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "task": ds[0]["task"],
    "backend": getattr(ds, "video_backend", getattr(ds, "_video_backend", None)),
    "shapes": {k: list(v["shape"]) for k, v in ds.features.items()}, "video_keys": ds.meta.video_keys,
    "bounds": [[int(e["dataset_from_index"]), int(e["dataset_to_index"])] for e in ds.meta.episodes],
    "stats": {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in ds.meta.stats.items()},
}))
"""

# A dataset LeRobot's own writer makes (LeRobotDataset.create, add_frame, save_episode, finalize): two episodes of
# 5 and 7 frames, a 3-value state, a 2-value action, one 32x32 camera (SVT-AV1 3.x, in LeRobot's PyAV 15, crashes on
# smaller frames).
LEROBOT_WRITER = LEROBOT_READER.split("root, items_out")[0] + r"""
root = sys.argv[2]
features = {"observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
            "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
            "observation.images.cam": {"dtype": "video", "shape": (32, 32, 3),
                                       "names": ["height", "width", "channels"]}}
ds = LeRobotDataset.create("local/made", fps=10, features=features, root=root, use_videos=True)
rng = np.random.default_rng(0)
for e, n in enumerate([5, 7]):
    for i in range(n):
        yy, xx = np.mgrid[0:32, 0:32]
        img = np.stack([xx * 7, yy * 7, np.full((32, 32), 20 * i)], -1).astype(np.uint8)
        ds.add_frame({"observation.state": rng.normal(size=3).astype(np.float32),
                      "action": rng.normal(size=2).astype(np.float32), "observation.images.cam": img,
                      "task": "pick"})
    ds.save_episode()
ds.finalize()
"""

# The LeRobot versions tested, each in a virtual environment of its own that .ci/run makes: 0.4.4 (Python 3.11, the
# CPU torch) and the newest, 0.7.1 (Python >= 3.12, PyPI's torch)
LEROBOTS = {"0.4.4": "MANGO_LEROBOT_PYTHON", "0.7.1": "MANGO_LEROBOT_NEW_PYTHON"}
UNKNOWN_FIELDS = "Unknown fields in DatasetInfo"  # LeRobot 0.6+ logs it for a top-level key of info.json it lacks


@dataclass(frozen=True)
class LeRobot:
    version: str
    python: str


@pytest.fixture(scope="session", params=list(LEROBOTS))
def lerobot(request) -> LeRobot:
    """A Python with that LeRobot (and no Mango), named by its variable (``LEROBOTS``), which ``.ci/run`` sets, so in
    CI this never skips; unset (a developer's machine without it) the tests skip."""
    var = LEROBOTS[request.param]
    given = os.environ.get(var)
    if not given:
        pytest.skip(f"{var} is unset; .ci/run makes a virtual environment with LeRobot {request.param}")
    return LeRobot(request.param, given)


def in_lerobot(lr: LeRobot, script: str, *args, home: Path, unknown: str | None = None) -> str:
    """``script``'s stdout, run by ``lr``'s Python (offline, its caches in ``home``); LeRobot's log (stderr) has no
    "Unknown fields" warning, or (``unknown``) this one."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(HF_HUB_OFFLINE="1", HF_HOME=str(home / "hf"), HF_LEROBOT_HOME=str(home / "lerobot"), SVT_LOG="1")
    p = subprocess.run([lr.python, "-c", script, lr.version, *map(str, args)], capture_output=True, text=True,
                       timeout=600, env=env)  # fmt: skip
    assert p.returncode == 0, p.stderr[-4000:]
    warned = [x for x in p.stderr.splitlines() if UNKNOWN_FIELDS in x]
    assert (warned and unknown in warned[0]) if unknown else not warned, p.stderr[-4000:]
    return p.stdout


@pytest.mark.lerobot
def test_lerobot_loads_the_export(entity_ds, small_ds, tmp_path, lerobot, monkeypatch):
    monkeypatch.setattr(lerobot_export, "DATA_FILE_BYTES", 4000)  # two data files (episodes 0-1, 2), two mp4s
    out = tmp_path / "lr"
    result = lerobot_export.export_lerobot(mango_data.open(str(entity_ds)), out)
    assert result["files"] == 2
    got = json.loads(in_lerobot(lerobot, LEROBOT_READER, out, tmp_path / "items.npz", home=tmp_path))  # no warning
    items = np.load(tmp_path / "items.npz")
    a = mango_data.open(str(entity_ds))
    assert (got["len"], got["episodes"], got["fps"], got["task"]) == (19, 3, 10, "LiftBarrier-rf")
    assert got["bounds"] == [[0, 6], [6, 14], [14, 19]] and got["backend"] == "torchcodec"
    assert got["shapes"]["observation.state"] == [8] and got["shapes"]["observation.images.wrist_1"] == [64, 64, 3]
    np.testing.assert_array_equal(items["episode_index"], np.repeat([0, 1, 2], LENGTHS))
    for name, key in mark(out)["features"].items():
        if name.endswith("/image") or name.startswith("data/images/"):  # (C, H, W) floats in [0, 1]
            frames = np.rint(items[key] * 255).astype(int).transpose(0, 2, 3, 1)
            err = np.abs(frames - a.array(name))
            assert err.max() <= FRAME_TOLERANCE[0] and err.mean() <= FRAME_TOLERANCE[1], (key, err.max(), err.mean())
        else:
            want = a.array(name)
            np.testing.assert_array_equal(items[key].reshape(want.shape), want, err_msg=key)
    ours = json.loads((out / "meta/stats.json").read_text())
    assert got["stats"].keys() == ours.keys()
    for key, st in ours.items():
        for stat, value in st.items():
            np.testing.assert_allclose(np.asarray(got["stats"][key][stat], dtype=float), np.asarray(value, dtype=float),
                                       err_msg=f"{key}/{stat}")  # fmt: skip
    mean = a.manifest["stats"]["data/state"]["mean"]
    np.testing.assert_allclose(got["stats"]["observation.state"]["mean"], mean, rtol=1e-9)

    r = run("convert", out, "--out", tmp_path / "back")  # what LeRobot read, Mango reads back
    assert r.exit_code == 0, r.output
    back = mango_data.open(str(tmp_path / "back"))
    frames = np.rint(items["observation.images.overhead"] * 255).astype(np.uint8).transpose(0, 2, 3, 1)
    assert np.abs(back.array("data/images/overhead").astype(int) - frames).max() <= 2  # PyAV vs torchcodec decoders

    lerobot_export.export_lerobot(mango_data.open(str(small_ds)), tmp_path / "small")  # H.264
    _legacy(tmp_path / "small")  # and the earlier layout, which the newest LeRobot warns about (0.4.4 does not)
    got = json.loads(in_lerobot(lerobot, LEROBOT_READER, tmp_path / "small", tmp_path / "small.npz", home=tmp_path,
                                unknown=None if lerobot.version == "0.4.4" else f"{UNKNOWN_FIELDS}: ['mango']"))
    frames = np.rint(np.load(tmp_path / "small.npz")["observation.images.wrist_0"] * 255).astype(int)
    err = np.abs(frames.transpose(0, 2, 3, 1) - mango_data.open(str(small_ds)).array("data/agents/0/image"))
    assert got["len"] == 19 and err.max() <= 40 and err.mean() <= 6, (err.max(), err.mean())


@pytest.mark.lerobot
def test_a_dataset_lerobot_wrote_converts(tmp_path, lerobot):
    made = tmp_path / "made"
    in_lerobot(lerobot, LEROBOT_WRITER, made, home=tmp_path)
    in_lerobot(lerobot, LEROBOT_READER, made, tmp_path / "items.npz", home=tmp_path)
    items = np.load(tmp_path / "items.npz")
    r = run("convert", made, "--out", tmp_path / "ds", "--image-size", 32)
    assert r.exit_code == 0 and "12 rows, 2 episodes, 1 agent, " in r.output, r.output
    ds = mango_data.open(str(tmp_path / "ds"))
    np.testing.assert_array_equal(ds.episode_ends, [5, 12])
    np.testing.assert_array_equal(ds.array("data/state"), items["observation.state"])
    np.testing.assert_array_equal(ds.array("data/action"), items["action"])
    assert ds.agents[0].obs_names == ("a", "b", "c") and ds.manifest["params"]["global_cameras"] == ["cam"]
    frames = np.rint(items["observation.images.cam"] * 255).astype(int).transpose(0, 2, 3, 1)
    assert np.abs(ds.array("data/images/cam").astype(int) - frames).max() <= 2
