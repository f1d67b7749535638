"""Progress without a terminal: long commands print a compact line to stderr every MANGO_PROGRESS_INTERVAL seconds
(steps/s, losses and ETA for fit; episodes for collect and eval; rows for convert), a tqdm bar on a terminal, nothing
with --quiet. And the smaller CLI items of issue 20: help texts that list the names, convert's --resume hint, the
overrides line that names only what took effect, and fit --resume accepting its original command line."""

import json
import os
import pty
import re
import shutil
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner

from mango_data.cli import cli as data_cli
from mango_data.cli_support import INTERVAL_ENV, ProgressBar, TrainingBar, duration, losses
from mango_learn.cli import cli as learn_cli
from mango_learn.config import TrainConfig, build_config

FIT_LINE = re.compile(r"training: step (\d+)/50 \((\d+)%\)(, [\d.,]+ steps/s)?(, actor_loss=[-\d.e+]+)?(, ETA \w+)?")
ROWS_LINE = re.compile(r"converting: ([\d,]+)/([\d,]+) rows \((\d+)%\)(, [\d.,]+ rows/s, ETA \w+)?")


def _env(interval):
    env = {**os.environ, "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}
    env.pop(INTERVAL_ENV, None)
    if interval is not None:
        env[INTERVAL_ENV] = str(interval)
    return env


def data(*args, interval=None, **kw):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env=_env(interval), **kw)  # fmt: skip


def invoke(cli, *args, interval="1e6"):
    """``cli`` in this process (its stderr is not a terminal either), progress lines off unless ``interval``."""
    return CliRunner().invoke(cli, [str(a) for a in args], env={INTERVAL_ENV: interval})


def learn(*args, interval=None):
    return subprocess.run([sys.executable, "-m", "mango_learn.cli", *map(str, args)], capture_output=True, text=True,
                          env=_env(interval))  # fmt: skip


def _lines(stderr, prefix):
    return [line for line in stderr.splitlines() if line.startswith(prefix)]


def _fit(dataset, out, *more, interval=0):
    return learn("fit", "gcmbc", dataset, "--out", out, "--steps", 50, "--batch-size", 16, "--hidden", "16,16",
                 "--log-every", 10, *more, interval=interval)  # fmt: skip


# --- fit, convert, collect, eval through the CLI (stderr is a pipe: not a terminal) ---


def test_fit_prints_steps_per_second_losses_and_eta_at_each_interval(antmaze_2x4, tmp_path):
    p = _fit(antmaze_2x4, tmp_path / "run")  # interval 0: a line at every progress update (every 10 steps)
    assert p.returncode == 0, p.stderr
    lines = _lines(p.stderr, "training:")
    matches = [FIT_LINE.fullmatch(line) for line in lines]
    assert all(matches), lines
    assert [(int(m[1]), int(m[2])) for m in matches] == [(10, 20), (20, 40), (30, 60), (40, 80), (50, 100)]
    assert all(m[4] for m in matches)  # the loss is logged every 10 steps, so every line has it
    assert matches[0][3] is None and matches[0][5] is None  # no rate (nor ETA) before a second update
    assert all(m[3] and m[5] for m in matches[1:]) and matches[-1][5] == ", ETA 0s"
    assert "\r" not in p.stderr and "trained gcmbc to step 50" in p.stdout


def test_fit_with_quiet_prints_no_progress(antmaze_2x4, tmp_path):
    r = invoke(learn_cli, "fit", "gcmbc", antmaze_2x4, "--out", tmp_path / "run", "--steps", 50, "--batch-size", 16,
               "--hidden", "16,16", "--log-every", 10, "--quiet", interval="0")  # fmt: skip
    assert r.exit_code == 0, r.output
    assert _lines(r.stderr, "training:") == [] and "\r" not in r.stderr and "trained gcmbc to step 50" in r.stdout


def test_lines_are_at_most_one_per_interval(antmaze_npz, tmp_path):
    args = ["convert", antmaze_npz, "-f", "2x4", "--shard-rows", 61]  # 6 shards: 6 updates
    for interval, name in ((0.25, "a"), (1e6, "b")):
        start = time.monotonic()
        p = data(*args, "--out", tmp_path / name, interval=interval)
        wall = time.monotonic() - start
        assert p.returncode == 0, p.stderr
        assert len(_lines(p.stderr, "converting:")) <= wall / interval  # the first after one interval, then apart
    assert _lines(p.stderr, "converting:") == []
    assert len(_lines(data(*args, "--out", tmp_path / "c", interval=0).stderr, "converting:")) == 6


def test_convert_prints_rows_once_per_shard_and_nothing_with_quiet(antmaze_npz, tmp_path):
    p = data("convert", antmaze_npz, "-f", "2x4", "--out", tmp_path / "ds", "--shard-rows", 130, interval=0)
    assert p.returncode == 0, p.stderr
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    matches = [ROWS_LINE.fullmatch(line) for line in _lines(p.stderr, "converting:")]
    assert all(matches) and len(matches) == len(manifest["shards"]) == 3  # one block per shard
    done = [int(m[1].replace(",", "")) for m in matches]
    assert done == [sum(s["rows"] for s in manifest["shards"][: i + 1]) for i in range(3)]
    assert {int(m[2].replace(",", "")) for m in matches} == {manifest["rows"]} and matches[-1][3] is not None
    assert "--resume" not in p.stderr  # nothing interrupted: no hint
    p = data("convert", antmaze_npz, "-f", "2x4", "--out", tmp_path / "q", "--shard-rows", 130, "-q", interval=0)
    assert p.returncode == 0 and _lines(p.stderr, "converting:") == [] and "wrote" in p.stdout


def test_collect_prints_episodes(tmp_path):
    out = tmp_path / "c.npz"
    args = ["collect", "pointmaze-medium-v0", "--kind", "navigate", "--episodes", 3, "--episode-steps", 21,
            "--val-episodes", 0, "--out", out]  # fmt: skip
    p = data(*args, interval=0)
    assert p.returncode == 0, p.stderr
    lines = _lines(p.stderr, "collecting pointmaze-medium-v0 navigate:")
    assert [line.split(", ")[0] for line in lines] == [
        f"collecting pointmaze-medium-v0 navigate: {k}/3 episodes ({round(100 * k / 3)}%)" for k in (1, 2, 3)
    ]
    p = data(*args, "--force", "--quiet", interval=0)
    assert p.returncode == 0 and _lines(p.stderr, "collecting") == [] and "wrote" in p.stdout


def test_eval_prints_episodes(pointmaze_2x1, tmp_path):
    import mango_learn

    mango_learn.fit("gcmbc", str(pointmaze_2x1), tmp_path / "run", steps=2, batch_size=16, sets={"hidden": "16"})
    r = invoke(learn_cli, "eval", tmp_path / "run", "--tasks", "1", "--episodes", 3, interval="0")
    assert r.exit_code == 0, r.output
    lines = _lines(r.stderr, "evaluating:")
    assert [line.split(" (")[0] for line in lines] == [f"evaluating: {k}/3 episodes" for k in (1, 2, 3)]
    assert "overall success" in r.stdout


def test_a_terminal_gets_a_bar_not_lines(antmaze_npz, tmp_path):
    leader, follower = pty.openpty()
    try:
        p = subprocess.Popen([sys.executable, "-m", "mango_data.cli", "convert", str(antmaze_npz), "-f", "2x4",
                              "--out", str(tmp_path / "ds"), "--shard-rows", "130"], stdout=subprocess.PIPE,
                             stderr=follower, env=_env(0))  # fmt: skip
        os.close(follower)
        chunks = []
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        assert p.wait(timeout=120) == 0
    finally:
        os.close(leader)
    shown = b"".join(chunks).decode()
    assert "\rconverting:" in shown and "100%|" in shown and "366/366" in shown and "rows/s" in shown
    assert ROWS_LINE.search(shown) is None  # no plain progress lines on a terminal
    assert b"wrote" in p.stdout.read()


# --- the reporters themselves, on a clock the test controls ---


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_lines_come_once_per_interval_with_rate_and_eta(monkeypatch, capsys):
    monkeypatch.setenv(INTERVAL_ENV, "10")
    clock = Clock()
    bar = ProgressBar("collecting", "episodes", clock=clock)
    for k in range(1, 96):  # an episode a second for 95 s
        clock.now = float(k)
        bar(k, 100)
    lines = capsys.readouterr().err.splitlines()
    assert bar.lines == len(lines) == 9  # at 10, 20, ..., 90 s
    assert lines[0] == "collecting: 10/100 episodes (10%), 1.0 episodes/s, ETA 1m30s"
    assert lines[-1] == "collecting: 90/100 episodes (90%), 1.0 episodes/s, ETA 10s"


def test_training_lines_name_the_losses_only(monkeypatch, capsys):
    monkeypatch.setenv(INTERVAL_ENV, "0")
    clock = Clock()
    bar = TrainingBar(clock=clock)
    bar(100, 10_000, {})
    clock.now = 4.0
    bar(500, 10_000, {"actor/actor_loss": 0.123456, "value/value_loss": 2.0, "value/v_mean": -3.0})
    assert capsys.readouterr().err.splitlines() == [
        "training: step 100/10,000 (1%)",
        "training: step 500/10,000 (5%), 100.0 steps/s, actor_loss=0.1235 value_loss=2, ETA 1m35s",
    ]


def test_a_new_total_starts_a_new_phase_with_its_own_label(monkeypatch, capsys):
    monkeypatch.setenv(INTERVAL_ENV, "0")
    clock = Clock()
    bar = ProgressBar(("demo: simulating", "demo: converting"), clock=clock)
    for done in (100, 200):  # simulated rows
        clock.now += 1
        bar(done, 200)
    for done in (50, 200):  # then converted rows: done went back, so a new phase (its rate measured afresh)
        clock.now += 1
        bar(done, 200)
    clock.now += 1
    bar(200, 200)  # a third phase done in one update (a dataset of one block): the total was already reached
    assert capsys.readouterr().err.splitlines() == [
        "demo: simulating: 100/200 rows (50%)",
        "demo: simulating: 200/200 rows (100%), 100.0 rows/s, ETA 0s",
        "demo: converting: 50/200 rows (25%)",
        "demo: converting: 200/200 rows (100%), 150.0 rows/s, ETA 0s",
        "demo: converting: 200/200 rows (100%)",
    ]


def test_quiet_reporters_write_nothing_even_on_a_terminal(monkeypatch):
    import io

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    monkeypatch.setenv(INTERVAL_ENV, "0")
    ProgressBar("converting", quiet=True)(5, 10)
    TrainingBar(quiet=True)(5, 10, {"actor_loss": 1.0})
    assert tty.getvalue() == ""


def test_durations_and_losses_are_compact():
    assert [duration(s) for s in (0, 42.4, 185, 7620)] == ["0s", "42s", "3m05s", "2h07m"]
    assert losses({"a/actor_loss": 1.23456, "alpha": 0.2, "critic_loss": 10.0}) == "actor_loss=1.235 critic_loss=10"
    two = {"value/value_loss": 0.5, "low_actor/actor_loss": 1.0, "low_actor/adv": 0.1, "high_actor/actor_loss": 2.0}
    assert losses(two) == "value_loss=0.5 low_actor/actor_loss=1 high_actor/actor_loss=2"  # IHIQL's two actors


def test_ihiql_lines_name_both_actors_losses(antmaze_2x4, tmp_path):
    """IHIQL's low and high actor both log ``actor_loss``: the line keeps them apart by their prefixes."""
    p = learn("fit", "ihiql", antmaze_2x4, "--out", tmp_path / "run", "--steps", 10, "--batch-size", 16, "--hidden",
              "16,16", "--log-every", 10, interval=0)  # fmt: skip
    assert p.returncode == 0, p.stderr
    line = _lines(p.stderr, "training: step 10/")[-1]
    shown = re.findall(r"([\w/]+_loss)=", line)
    assert shown == ["value_loss", "low_actor/actor_loss", "high_actor/actor_loss"], line


def test_a_bad_interval_is_a_one_line_error(antmaze_npz, tmp_path):
    r = CliRunner().invoke(data_cli, ["convert", str(antmaze_npz), "-f", "2x4", "--out", str(tmp_path / "ds")],
                           env={INTERVAL_ENV: "soon"})  # fmt: skip
    assert r.exit_code == 1 and f"Error: {INTERVAL_ENV}='soon': expected the seconds" in r.output
    assert not (tmp_path / "ds").exists()


# --- help texts ---


def _help(cli, *args):
    r = CliRunner().invoke(cli, [*args, "--help"])
    assert r.exit_code == 0, r.output
    return " ".join(r.output.split())


def test_help_lists_the_example_names_and_every_factorization():
    from mango_data.factorization import factorization_names
    from mango_data.sim.examples import EXAMPLES, MANISKILL_EXAMPLE

    example = _help(data_cli, "example")
    assert all(f" {name} " in example for name in [*EXAMPLES, MANISKILL_EXAMPLE])
    convert = _help(data_cli, "convert")
    assert "2x4, 2x4d, 4x2 or 1x8 (ant); 2x1 or 1x2 (point); or FILE.toml:NAME" in convert
    assert all(name in convert for name in factorization_names())


def test_convert_help_lists_every_source_format():
    text = _help(data_cli, "convert")
    for source in ("OGBench .npz", "ManiSkill / RoboFactory trajectory .h5", "Diffusion Policy .zarr", "MCAP file",
                   "--mapping", "LeRobotDataset v3 directory", "--recipe"):  # fmt: skip
        assert source in text, source


def test_quiet_is_offered_by_every_long_command():
    for cli, args in ((data_cli, ["convert"]), (data_cli, ["collect"]), (data_cli, ["demo"]), (data_cli, ["example"]),
                      (learn_cli, ["fit"]), (learn_cli, ["eval"]), (learn_cli, ["expert", "train"])):  # fmt: skip
        assert "-q, --quiet No progress output" in _help(cli, *args), args


# --- convert: the hint that --resume would reuse an interrupted conversion's shards ---


def _interrupted(source, out):
    """A conversion to ``out`` interrupted (as by Ctrl-C) once its first shard is finished."""
    from mango_data.convert.joint import ConvertOptions, convert

    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) == 2:  # shard 0 is finished (its record written), shard 1 is being written
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        convert(source, out, ConvertOptions("2x4", shard_rows=130), progress=progress)


def test_a_rerun_without_resume_says_what_resume_would_reuse(antmaze_npz, tmp_path):
    out = tmp_path / "ds"
    _interrupted(antmaze_npz, out)
    p = data("convert", antmaze_npz, "-f", "2x4", "--out", out, "--shard-rows", 130)
    assert p.returncode == 0, p.stderr
    hint = [line for line in p.stderr.splitlines() if "--resume" in line]
    assert hint == [f"{tmp_path / '.ds.partial'}: an interrupted conversion to {out} finished 1 shard(s); --resume "
                    "would reuse them (without it they are discarded and the conversion starts over)"]  # fmt: skip
    assert "resumed" not in p.stdout and "3 shard(s)" in p.stdout  # it started over, as before
    shutil.rmtree(out)
    _interrupted(antmaze_npz, out)
    p = data("convert", antmaze_npz, "-f", "2x4", "--out", out, "--shard-rows", 130, "--resume")
    assert p.returncode == 0 and "finished 1 shard" not in p.stderr and "resumed: 1 of 3 shard(s) reused" in p.stdout


# --- fit: the overrides line and --resume with the original command ---


def test_the_overrides_line_names_only_the_overrides_that_took_effect(antmaze_npz, antmaze_2x4, tmp_path):
    from mango_data.convert.joint import ConvertOptions, convert

    src = shutil.copyfile(antmaze_npz, tmp_path / "antmaze-large-explore-v0.npz")
    convert(src, tmp_path / "explore", ConvertOptions("2x4"))
    args = ["--steps", 1, "--batch-size", 8, "--hidden", "16,16"]
    r = invoke(learn_cli, "fit", "ihiql", tmp_path / "explore", "--out", tmp_path / "a", *args, "--set", "high_alpha=5")
    assert r.exit_code == 0, r.output
    assert _lines(r.stderr, "overrides") == [
        "overrides from the dataset's recipe: sampler.actor_p_traj=0.0, sampler.actor_p_rand=1.0, agent.low_alpha=10.0"
    ]  # high_alpha: the user's 5 won; the discount: 0.99 is the default, nothing changed
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["agent"]["high_alpha"] == 5.0 and "agent.high_alpha" not in saved["overrides"]
    r = invoke(learn_cli, "fit", "ihiql", antmaze_2x4, "--out", tmp_path / "b", *args)  # medium navigate: defaults
    assert r.exit_code == 0 and _lines(r.stderr, "overrides") == [] and "OGBench overrides" not in r.stderr


def test_manipulation_recipes_apply_no_overrides():
    from mango_learn.agents.ihiql import IHIQL

    for name in ("LiftBarrier-rf", "PlaceFood-rf"):
        assert build_config("ihiql", IHIQL, {"dataset": {"name": name}}, {}, TrainConfig()).overrides == {}


def test_fit_resume_accepts_the_original_command_and_names_what_differs(antmaze_2x4, tmp_path):
    run = tmp_path / "run"
    first = ["fit", "gcmbc", antmaze_2x4, "--out", run, "--batch-size", 16, "--hidden", "16,16", "--lr", "1e-3",
             "--seed", 3, "--log-every", 5]  # fmt: skip
    assert invoke(learn_cli, *first, "--steps", 10).exit_code == 0
    r = invoke(learn_cli, *first, "--steps", 20, "--resume")  # the same command line, a new --steps
    assert r.exit_code == 0, r.output
    assert "trained gcmbc to step 20" in r.stdout
    changed = ["fit", "gcmbc", antmaze_2x4, "--out", run, "--batch-size", 32, "--hidden", "16,32", "--lr", "1e-3",
               "--seed", 3, "--steps", 30, "--resume"]  # fmt: skip
    r = invoke(learn_cli, *changed)
    assert r.exit_code == 1 and r.stderr.startswith("Error: ") and len(r.stderr.splitlines()) == 1
    assert "batch_size" in r.stderr and "hidden" in r.stderr and "lr (" not in r.stderr and "seed" not in r.stderr
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 20  # refused before anything changed
