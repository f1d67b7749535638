"""``convert --image-fit crop|pad|stretch``: how a non-square camera frame becomes S×S (crop by default), recorded
in the manifest (``params.image_fit``, hashed) where it decides the frames, shown by ``inspect``, kept by ``fit`` for
the evaluation's frames; through the real command line, on ManiSkill / RoboFactory trajectories and MCAP robot logs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from PIL import Image

import mango_data
from mango_data.images import RESIZE
from tests import helpers
from tests import robot_logs as logs

FITS = ("crop", "pad", "stretch")
BOX = Image.Resampling.BOX


def mango(*args, module="mango_data.cli"):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def ok(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    return p.stdout


def expected(frames: np.ndarray, size: int, fit: str) -> np.ndarray:
    """The fit done by hand: numpy slicing and padding around PIL's area-average resize."""
    h, w = frames.shape[1:3]
    out = []
    for f in frames:
        if fit == "crop":
            side = min(h, w)
            top, left = (h - side) // 2, (w - side) // 2
            out.append(np.asarray(Image.fromarray(f[top : top + side, left : left + side]).resize((size, size), BOX)))
        elif fit == "pad":
            nh, nw = round(h * size / max(h, w)), round(w * size / max(h, w))
            canvas = np.zeros((size, size, 3), np.uint8)
            top, left = (size - nh) // 2, (size - nw) // 2
            canvas[top : top + nh, left : left + nw] = np.asarray(Image.fromarray(f).resize((nw, nh), BOX))
            out.append(canvas)
        else:
            out.append(np.asarray(Image.fromarray(f).resize((size, size), BOX)))
    return np.stack(out)


def images_line(path) -> str:
    return next(x for x in ok(mango("inspect", path)).splitlines() if x.startswith("images "))


def test_each_fit_of_a_4_by_3_trajectory_round_trips_through_the_cli(tmp_path):
    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[3, 4], height=24, width=32)
    manifests = {}
    for fit in (*FITS, None):
        out = tmp_path / (fit or "default")
        ok(mango("convert", h5, "--out", out, "--image-size", 16, "--quiet", *(("--image-fit", fit) if fit else ())))
        manifests[fit] = json.loads((out / "manifest.json").read_text())
        ds = mango_data.open(str(out))
        assert mango_data.validate(str(out)).ok
        with h5py.File(h5) as f:
            for k, camera in enumerate(("head_camera_agent0", "head_camera_agent1")):
                source = np.concatenate([f[f"traj_{e}/obs/sensor_data/{camera}/rgb"][...] for e in range(2)])
                np.testing.assert_array_equal(ds.array(f"data/agents/{k}/image"), expected(source, 16, fit or "crop"))
            source = np.concatenate([f[f"traj_{e}/obs/sensor_data/head_camera_global/rgb"][...] for e in range(2)])
            want = expected(source, 16, fit or "crop")
            np.testing.assert_array_equal(ds.array("data/images/head_camera_global"), want)
    described = {"crop": "centred square crop, aspect ratio kept", "pad": "whole frame centred on black bands, "
                 "aspect ratio kept", "stretch": "full frame, aspect ratio not kept"}  # fmt: skip
    for fit in FITS:
        params = manifests[fit]["params"]
        assert params["image_fit"] == fit
        assert params["image_resize"] == f"PIL Image.resize, Resampling.BOX (area average), {described[fit]}"
        assert images_line(tmp_path / fit) == (f"images          16x16: per agent camera, global head_camera_global; "
                                               f"fit {fit} ({params['image_resize']})")  # fmt: skip
    assert manifests["stretch"]["params"]["image_resize"] == RESIZE  # the text every earlier dataset has
    # the default is crop, and the three fits are three datasets
    assert manifests[None]["content_sha256"] == manifests["crop"]["content_sha256"]
    assert len({manifests[fit]["content_sha256"] for fit in FITS}) == 3
    # pad's black bands: 24 of 32 rows scale to 12 of 16, centred, so rows 0-1 and 14-15 are black
    image = mango_data.open(str(tmp_path / "pad")).array("data/agents/0/image")
    assert not image[:, :2].any() and not image[:, 14:].any() and image[:, 2:14].any()


def test_square_frames_record_no_fit_and_hash_the_same_whatever_the_fit(tmp_path):
    """Where every camera is square the three fits agree, so the fit is not recorded: the same bytes, the same
    content_sha256 (and the same as before --image-fit existed: the resize text is the one it was)."""
    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[3, 4], height=24, width=24)
    hashes = set()
    for fit in FITS:
        manifest = json.loads(ok(mango("inspect", _converted(h5, tmp_path / fit, fit), "--json")))
        assert "image_fit" not in manifest["params"] and manifest["params"]["image_resize"] == RESIZE
        hashes.add(manifest["content_sha256"])
        line = f"images          16x16: per agent camera, global head_camera_global ({RESIZE})"
        assert images_line(tmp_path / fit) == line
    assert len(hashes) == 1


def _converted(h5, out, fit):
    ok(mango("convert", h5, "--out", out, "--image-size", 16, "--image-fit", fit, "--quiet"))
    return out


def test_robot_logs_are_fitted_too(tmp_path):
    log = logs.ros2_log(tmp_path / "log.mcap", episodes=2, compressed="PNG", size=(6, 8))
    mapping = tmp_path / "map.toml"
    mapping.write_text(logs.ROS2_MAPPING.format(by="topic"))
    ok(mango("convert", log.path, "--mapping", mapping, "--out", tmp_path / "ds", "--image-size", 8, "--image-fit",
             "pad", "--quiet"))  # fmt: skip
    ds = mango_data.open(str(tmp_path / "ds"))
    assert ds.manifest["params"]["image_fit"] == "pad"
    topics = ["/arm/joint_states", "/arm/command", "/arm/wrist/image_raw", "/overhead/image/compressed"]
    lo = 0
    for e, hi in enumerate(ds.episode_ends.tolist()):
        clock = logs.clock(log, e, 10.0, topics, log.episodes[e + 1] if e + 1 < len(log.episodes) else None)
        for name, topic in (("data/agents/0/image", "/arm/wrist/image_raw"),
                            ("data/images/overhead", "/overhead/image/compressed")):  # fmt: skip
            want = expected(logs.hold(log.frames[topic], clock), 8, "pad")  # 6x8 -> 6x8 inside 8x8: rows 1..6
            np.testing.assert_array_equal(ds.array(name)[lo:hi], want)
        lo = hi
    assert "; fit pad (" in images_line(tmp_path / "ds")


def test_a_run_keeps_its_datasets_fit_for_evaluation(tmp_path):
    """The evaluation's frames are fitted as the training frames were: fit records the dataset's fit, and the
    held-out demonstrations' goal frames made with it are the converter's frames."""
    from mango_learn.evaluation.manipulation import demo_goals

    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[5, 6], height=24, width=32)
    out = _converted(h5, tmp_path / "ds", "pad")
    ok(mango("fit", "gcmbc", out, "--out", tmp_path / "run", "--steps", 2, "--batch-size", 8, "--hidden", 8,
             "--quiet", module="mango_learn.cli"))  # fmt: skip
    record = json.loads((tmp_path / "run" / "config.json").read_text())["dataset"]
    assert record["image_fit"] == "pad" and record["image_size"] == 16
    uids, cameras = ("panda-0", "panda-1"), ("head_camera_agent0", "head_camera_agent1")
    goals, _ = demo_goals(h5, uids, cameras, 16, episodes=1, image_fit=record["image_fit"])
    ds = mango_data.open(str(out))
    row = goals[0].frames[0].step  # the success frame of episode 0, which starts at row 0
    for k in range(2):
        np.testing.assert_array_equal(goals[0].frames[0].images[k], ds.array(f"data/agents/{k}/image")[row])


@pytest.mark.parametrize(("args", "message"), [
    (["--factorization", "2x4", "--image-fit", "crop"],
     "Error: --image-size, --image-fit and --goal-stages apply to manipulation sources (.h5, .zarr, MCAP robot logs, "
     "LeRobot datasets)"),
])  # fmt: skip
def test_image_fit_elsewhere_is_one_line(antmaze_npz, tmp_path, args, message):
    p = mango("convert", antmaze_npz, "--out", tmp_path / "ds", *args)
    assert p.returncode == 1 and p.stderr.strip() == message, p.stderr
    assert not (tmp_path / "ds").exists()


def test_a_bad_fit_is_refused_before_anything_is_written(tmp_path):
    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", steps=[3], height=24, width=32)
    p = mango("convert", h5, "--out", tmp_path / "ds", "--image-fit", "zoom")
    assert p.returncode == 2 and "Invalid value for '--image-fit': 'zoom' is not one of 'crop', 'pad', 'stretch'" in (
        p.stderr) and not (tmp_path / "ds").exists()  # fmt: skip
    out = _converted(h5, tmp_path / "ds", "crop")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["params"]["image_fit"] = "zoom"
    (out / "manifest.json").write_text(json.dumps(manifest))
    p = mango("inspect", out)
    assert p.returncode == 1 and len(p.stderr.splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "params.image_fit is not one of crop, pad, stretch" in p.stderr
