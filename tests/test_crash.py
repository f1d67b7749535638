"""Crash safety: killing `mango-data convert` or `mango-learn fit` (SIGKILL) at random moments never leaves a
dataset that looks whole but is not, nor a corrupt last checkpoint; re-running (or --resume) succeeds."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import torch

import mango_data
from tests import helpers

ENV = {**os.environ, "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}


def _kill_after(cmd, delay, once_replaced=None, timeout=300.0):
    """Run ``cmd`` and SIGKILL it ``delay`` seconds after it starts or, with ``once_replaced``, after it first
    replaces that file (a new inode: the atomic rename of a checkpoint), so a kill lands after real progress however
    slowly a loaded machine starts the process."""
    before = once_replaced.stat().st_ino if once_replaced is not None else None
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.monotonic() + timeout
    while before is not None and p.poll() is None and time.monotonic() < deadline:
        try:
            if once_replaced.stat().st_ino != before:
                break
        except FileNotFoundError:  # between unlink and rename on a filesystem that does it that way
            pass
        time.sleep(0.01)
    time.sleep(delay)
    if p.poll() is None:
        os.kill(p.pid, signal.SIGKILL)
    return p.wait()


def test_killed_conversions_leave_nothing_or_a_whole_dataset(tmp_path):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [500] * 200)  # 100k rows
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "mango_data.cli", "convert", str(src), "-f", "2x4", "--out", str(out),
           "--shard-rows", "30000"]  # fmt: skip
    start = time.perf_counter()
    assert subprocess.run(cmd, env=ENV, capture_output=True).returncode == 0
    duration = time.perf_counter() - start
    reference = mango_data.open(str(out)).content_sha256
    rng = np.random.default_rng(0)
    kills = 0
    for _ in range(8):
        subprocess.run([sys.executable, "-c", f"import shutil; shutil.rmtree({str(out)!r}, ignore_errors=True)"])
        rc = _kill_after(cmd, float(rng.uniform(0.0, duration)))
        kills += rc == -signal.SIGKILL
        if out.exists():  # whatever is at --out is complete and valid
            assert mango_data.validate(str(out)).ok and mango_data.open(str(out)).content_sha256 == reference
    assert kills >= 4  # most runs were really killed mid-way
    subprocess.run([sys.executable, "-c", f"import shutil; shutil.rmtree({str(out)!r}, ignore_errors=True)"])
    assert subprocess.run(cmd, env=ENV, capture_output=True).returncode == 0  # re-running succeeds
    assert mango_data.open(str(out)).content_sha256 == reference


def test_killed_training_keeps_the_last_good_checkpoint(antmaze_2x4, tmp_path):
    run = tmp_path / "run"
    fit = [sys.executable, "-m", "mango_learn.cli", "fit", "gcmbc"]
    first = [*fit, str(antmaze_2x4), "--out", str(run), "--steps", "20", "--batch-size", "64", "--hidden", "32,32",
             "--checkpoint-every", "1", "--log-every", "1"]  # fmt: skip
    assert subprocess.run(first, env=ENV, capture_output=True).returncode == 0
    resume = [*fit, "--out", str(run), "--steps", "3000", "--resume"]
    rng = np.random.default_rng(1)
    steps = []
    for _ in range(4):
        rc = _kill_after(resume, float(rng.uniform(0.0, 2.0)), once_replaced=run / "checkpoint.pt")  # mid-save
        assert rc == -signal.SIGKILL
        ckpt = torch.load(run / "checkpoint.pt", weights_only=True)  # never a torn file
        steps.append(int(ckpt["step"]))
    assert steps[-1] > 20 and steps == sorted(steps)  # progress was kept across kills
    r = subprocess.run([*fit, "--out", str(run), "--steps", str(steps[-1] + 5), "--resume"], env=ENV,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == steps[-1] + 5
