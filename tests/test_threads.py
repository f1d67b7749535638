"""The torch thread count chosen from the CPUs other processes leave free (mango_learn.threads), and where runs
record it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from mango_learn import threads


def test_a_given_count_is_taken_as_given():
    choice = threads.choose(3)
    assert (choice.threads, choice.given, choice.busy) == (3, True, None)
    assert choice.describe() == "3 torch threads (as given)"


def test_the_cgroup_quota_caps_the_cpus(tmp_path):
    proc, root = tmp_path / "proc", tmp_path / "cgroup"
    (proc / "self").mkdir(parents=True)
    (proc / "self" / "cgroup").write_text("0::/box/job\n")
    (root / "box" / "job").mkdir(parents=True)
    (root / "box" / "job" / "cpu.max").write_text("150000 100000\n")
    assert threads.cgroup_quota(proc, root) == 1.5
    assert threads.usable_cpus(proc, root) == min(2, len(os.sched_getaffinity(0)))
    (root / "box" / "job" / "cpu.max").write_text("max 100000\n")
    assert threads.cgroup_quota(proc, root) is None
    (root / "box" / "job" / "cpu.max").write_text("garbage\n")
    assert threads.cgroup_quota(proc, root) is None
    (proc / "self" / "cgroup").write_text("0::/../../etc\n")  # never outside the cgroup tree
    assert threads.cgroup_quota(proc, root) is None
    (proc / "self" / "cgroup").write_text("12:cpu:/v1-only\n")
    assert threads.cgroup_quota(proc, root) is None


def test_this_process_own_work_is_not_counted_as_busy():
    """A busy loop in this very process while sampling: its CPU time is subtracted (measured against the same
    sample without it, so that whatever else the machine runs cancels out)."""
    import threading

    without = threads.busy_elsewhere(0.3)
    stop = time.monotonic() + 0.6

    def spin() -> None:
        while time.monotonic() < stop:
            pass

    worker = threading.Thread(target=spin)
    worker.start()
    busy = threads.busy_elsewhere(0.3)
    worker.join()
    assert busy is not None and without is not None
    assert busy - without < 0.5, (without, busy)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to leave one free")
def test_a_core_kept_busy_by_another_process_takes_one_thread_off():
    cpu = sorted(os.sched_getaffinity(0))[-1]
    spinner = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
                                "end = time.monotonic() + 20\nwhile time.monotonic() < end: pass"])  # fmt: skip
    try:
        time.sleep(0.5)  # the spinner is up
        choice = threads.choose(0, sample_s=0.5)
    finally:
        spinner.kill()
        spinner.wait()
    assert choice.busy is not None and choice.busy >= 0.7, choice
    assert not choice.given
    assert choice.threads == max(1, choice.cpus - 1)
    assert f"{choice.cpus} CPUs, {choice.busy:.1f} busy with other processes" in choice.describe()


def test_fit_records_its_threads(tmp_path, antmaze_2x4):
    """`fit --threads 1` records 1 in config.json and names it on its first line; a resume keeps the recorded
    count; the default (0) is resolved to a count and recorded; a negative count is refused in one line."""
    from click.testing import CliRunner

    from mango_learn.cli import cli

    runner = CliRunner()
    out = tmp_path / "run"
    args = ["fit", "gcmbc", str(antmaze_2x4), "--out", str(out), "--steps", "4", "--batch-size", "16",
            "--hidden", "8,8"]  # fmt: skip
    result = runner.invoke(cli, [*args, "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert "batch 16, 1 torch thread\n" in result.output
    assert "(2 agents, " in result.output
    assert json.loads((out / "config.json").read_text())["train"]["threads"] == 1
    result = runner.invoke(cli, ["fit", "gcmbc", "--out", str(out), "--steps", "6", "--resume"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "config.json").read_text())["train"]["threads"] == 1
    result = runner.invoke(cli, [*args, "--force"])
    assert result.exit_code == 0, result.output
    recorded = json.loads((out / "config.json").read_text())["train"]["threads"]
    assert 1 <= recorded <= threads.usable_cpus()
    result = runner.invoke(cli, [*args, "--force", "--threads", "-1"])
    assert result.exit_code == 2 and "--threads" in result.output and "Traceback" not in result.output


def test_fit_names_one_agent_in_the_singular(tmp_path, sim_root, antmaze_npz):
    """A one-agent (1x8) dataset's first line says `1 agent`, as convert's does."""
    from click.testing import CliRunner

    from mango_learn.cli import cli
    from tests.conftest import _converted

    data = _converted(sim_root, antmaze_npz, "1x8")
    result = CliRunner().invoke(cli, ["fit", "gcmbc", str(data), "--out", str(tmp_path / "run"), "--steps", "2",
                                      "--batch-size", "16", "--hidden", "8,8", "--threads", "1"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "(1 agent, " in result.output
