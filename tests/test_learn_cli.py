"""`mango-learn fit` from the command line, the run directory, errors, and the per-dataset overrides."""

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from click.testing import CliRunner

from mango_data.errors import MangoError
from mango_data.format.spec import manifest_content_sha256
from mango_learn.agents import AGENTS
from mango_learn.agents.ihiql import IHIQL
from mango_learn.cli import cli
from mango_learn.config import TrainConfig, build_config, dataset_overrides


def learn(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mango_learn.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def test_fit_writes_a_run_directory(antmaze_4x2, tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(cli, ["fit", "igcivl", str(antmaze_4x2), "--out", str(run), "--steps", "6", "--batch-size",
                                 "16", "--hidden", "16,16", "--lr", "1e-3", "--seed", "4", "--log-every", "2",
                                 "--set", "expectile=0.8", "--set", "sampler.subgoal_steps=5"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "trained igcivl to step 6" in r.output
    config = json.loads((run / "config.json").read_text())
    assert config["algo"] == "igcivl" and config["agent"]["hidden"] == [16, 16] and config["agent"]["lr"] == 1e-3
    assert config["agent"]["expectile"] == 0.8 and config["sampler"]["subgoal_steps"] == 5
    assert config["train"]["seed"] == 4 and config["train"]["batch_size"] == 16
    assert config["dataset"]["content_sha256"] and config["dataset"]["factorization"] == "4x2"
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 6 and set(ckpt) == {"step", "algo", "agent", "optimizers", "sampler_rng"}

    r = CliRunner().invoke(cli, ["fit", "igcivl", "--out", str(run), "--steps", "8", "--resume"])
    assert r.exit_code == 0 and "to step 8" in r.output
    r = CliRunner().invoke(cli, ["fit", "igcivl", str(antmaze_4x2), "--out", str(run), "--steps", "2"])
    assert r.exit_code == 1 and "already holds a run" in r.output
    r = CliRunner().invoke(cli, ["fit", "gcmbc", str(antmaze_4x2), "--out", str(run), "--steps", "2", "--force",
                                 "--hidden", "8"])  # fmt: skip
    assert r.exit_code == 0 and json.loads((run / "config.json").read_text())["algo"] == "gcmbc"
    assert not (run / "checkpoints").exists() or not any((run / "checkpoints").iterdir())


def test_fit_help_reads_each_algorithms_learning_rate_from_its_config(monkeypatch):
    """``--lr``'s default is the algorithm's Config.lr; the help shows each algorithm's, read when it is shown."""

    def help_text() -> str:  # without the spaces and line breaks of click's wrapping (which breaks at hyphens)
        return "".join(CliRunner().invoke(cli, ["fit", "--help"]).output.split())

    assert ("[default:thealgorithm'sConfig.lr:0.0003(gcmbc,icrl,ihiql,hiql-ctde,gcomar,igcivl,gcivl-ctde),"
            "0.0005(gcomiga)]") in help_text()
    monkeypatch.setattr(AGENTS["gcmbc"].Config, "lr", 1e-3)
    assert "Config.lr:0.001(gcmbc),0.0003(icrl," in help_text()


def test_errors_are_one_line(antmaze_2x4, tmp_path):
    cases = [
        (["fit", "hiql", str(antmaze_2x4), "--out", tmp_path / "a"], "unknown algorithm 'hiql'; known: gcmbc"),
        (["fit", "gcmbc", tmp_path / "nowhere", "--out", tmp_path / "b"], "not a Mango dataset"),
        (["fit", "gcmbc", str(antmaze_2x4), "--out", tmp_path / "c", "--set", "nonsense=1"], "unknown setting"),
        (["fit", "gcmbc", str(antmaze_2x4), "--out", tmp_path / "d", "--set", "hidden=wide"], "comma-separated"),
        (["fit", "ihiql", str(antmaze_2x4), "--out", tmp_path / "e", "--set", "discount=2"],
         "--set agent.discount=2: must be in (0, 1)"),
        (["fit", "gcmbc", "--out", tmp_path / "f", "--resume"], "no run to resume"),
    ]
    for args, message in cases:
        p = learn(*args)
        assert p.returncode == 1, (args, p.stderr)
        assert message in p.stderr and p.stderr.startswith("Error: ") and "Traceback" not in p.stderr, p.stderr
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    p = learn("fit", "gcmbc", antmaze_2x4, "--out", tmp_path / "notes", "--force")
    assert p.returncode == 1 and "holds no mango-learn run" in p.stderr
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"


def test_a_dataset_of_another_kind_is_refused(antmaze_2x4, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(antmaze_2x4, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["kind"] = "point-cloud"  # a kind this mango-learn does not know (re-pinned, so only the kind is off)
    manifest["content_sha256"] = manifest_content_sha256(manifest)
    (other / "manifest.json").write_text(json.dumps(manifest))
    p = learn("fit", "gcmbc", other, "--out", tmp_path / "run", "--steps", "2")
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    # refused by the learner, or already by the manifest's structural check (mango_data.format.manifest)
    assert "'point-cloud' dataset" in p.stderr or "kind is not joint-control or multi-entity" in p.stderr, p.stderr


def test_ogbench_overrides_follow_the_dataset():
    def manifest(name):
        return {"dataset": {"name": name}}

    assert dataset_overrides("gcmbc", manifest("antmaze-large-explore-v0")) == {}
    explore = dataset_overrides("ihiql", manifest("antmaze-large-explore-v0"))
    assert explore["agent.high_alpha"] == explore["agent.low_alpha"] == 10.0
    assert explore["sampler.actor_p_rand"] == 1.0 and explore["sampler.actor_p_traj"] == 0.0
    giant = dataset_overrides("igcivl", manifest("antmaze-giant-stitch-v0"))
    assert giant["agent.discount"] == giant["sampler.discount"] == 0.995 and giant["sampler.actor_p_rand"] == 0.5
    assert dataset_overrides("icrl", manifest("antsoccer-arena-navigate-v0"))["agent.alpha"] == 0.3
    assert dataset_overrides("icrl", manifest("antmaze-medium-explore-v0"))["agent.alpha"] == 0.003
    assert dataset_overrides("ihiql", manifest("my-own-robot")) == {}
    cfg = build_config("ihiql", IHIQL, manifest("antmaze-giant-navigate-v0"), {"high_alpha": "5"}, TrainConfig())
    assert cfg.agent.discount == 0.995 and cfg.agent.high_alpha == 5.0 and cfg.agent.low_alpha == 3.0
    ctde = dataset_overrides("hiql-ctde", manifest("antmaze-large-explore-v0"))
    assert ctde["agent.high_alpha"] == 10.0 and ctde["sampler.actor_p_rand"] == 1.0
    omiga = dataset_overrides("gcomiga", manifest("antmaze-giant-navigate-v0"))
    assert omiga["agent.discount"] == 0.995 and "agent.high_alpha" not in omiga
    assert set(AGENTS) == {"gcmbc", "icrl", "ihiql", "hiql-ctde", "gcomiga", "gcomar", "igcivl", "gcivl-ctde"}


def test_setting_part_of_a_goal_mix_rescales_the_rest():
    from mango_learn.agents.icrl import ICRL

    soccer = {"dataset": {"name": "antsoccer-arena-navigate-v0"}}  # navigate: actor goals 100 % future states
    cfg = build_config("icrl", ICRL, soccer, {"sampler.actor_p_rand": "0.5"}, TrainConfig())
    assert (cfg.sampler.actor_p_traj, cfg.sampler.actor_p_rand) == (0.5, 0.5)  # the README's example
    explore = {"dataset": {"name": "antmaze-large-explore-v0"}}  # explore: actor goals 100 % random
    cfg = build_config("ihiql", IHIQL, explore, {"actor_p_traj": "0.25"}, TrainConfig())
    assert (cfg.sampler.actor_p_traj, cfg.sampler.actor_p_rand) == (0.25, 0.75)
    cfg = build_config("ihiql", IHIQL, explore, {"value_p_rand": "0.6"}, TrainConfig())  # 0.2 : 0.5 kept
    assert cfg.sampler.value_p_rand == 0.6 and cfg.sampler.value_p_cur == pytest.approx(0.4 * 2 / 7, abs=1e-12)
    assert cfg.sampler.value_p_traj == pytest.approx(0.4 * 5 / 7, abs=1e-12)
    whole = {"value_p_cur": "0.5", "value_p_traj": "0.5", "value_p_rand": "0.5"}  # given whole: not rescaled
    with pytest.raises(MangoError, match=r"p_cur=0\.5, p_traj=0\.5, p_rand=0\.5 must each lie in"):
        build_config("ihiql", IHIQL, explore, whole, TrainConfig()).sampler.value_sampling()
    with pytest.raises(MangoError, match="already sum to more than 1"):
        build_config("ihiql", IHIQL, explore, {"value_p_cur": "0.7", "value_p_rand": "0.6"}, TrainConfig())


def test_training_progress_bar_on_a_terminal(monkeypatch):
    import io

    from mango_data.cli_support import TrainingBar as _TrainingBar

    class Tty(io.StringIO):
        def isatty(self):
            return True

    quiet = io.StringIO()
    monkeypatch.setattr(sys, "stderr", quiet)
    _TrainingBar()(10, 20, {"value/value_loss": 1.0})
    assert quiet.getvalue() == ""
    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = _TrainingBar()
    for step in (10, 20):
        bar(step, 20, {"value/value_loss": 0.25, "value/v_mean": -3.0, "actor/actor_loss": 1.5})
    out = tty.getvalue()
    assert "20/20" in out and "steps/s" in out and "value_loss=0.25" in out and "actor_loss=1.5" in out
    assert "v_mean" not in out and out.endswith("\n")


def test_episode_bar_only_on_a_terminal(monkeypatch):
    import io

    from mango_data.cli_support import ProgressBar

    class Tty(io.StringIO):
        def isatty(self):
            return True

    quiet = io.StringIO()
    monkeypatch.setattr(sys, "stderr", quiet)
    ProgressBar("evaluating", "episodes")(1, 4)
    assert quiet.getvalue() == ""  # not a terminal: a line only once the interval (10 s) has passed
    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = ProgressBar("evaluating", "episodes")
    bar(3, 4)
    bar(4, 4)
    out = tty.getvalue()
    assert out.startswith("\revaluating:") and "4/4" in out and "episodes/s" in out and out.endswith("\n")
