"""Evaluation: task selection, episode counts and success bookkeeping against scripted policies."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import mango_learn
from mango_data.errors import MangoError
from mango_data.sim.examples import oracle_action
from mango_learn.evaluation.env_pool import EpisodeEnvs, make_env
from mango_learn.evaluation.multi_goal import run_tasks


class Oracle:
    """Steers the point mass along the maze's shortest path to the goal: known to reach every PointMaze goal."""

    state_dim = 2

    def __init__(self, env_id: str) -> None:
        self.env = make_env(env_id)
        self.rng = np.random.default_rng(0)

    def act_from_state(self, state, goal_state):
        pairs = zip(state, goal_state, strict=True)
        return np.stack([oracle_action(self.env, s[:2], g[:2], self.rng, noise=0.0) for s, g in pairs])


class Still:
    state_dim = 2

    def act_from_state(self, state, goal_state):
        return np.zeros((len(state), 2), np.float32)


def test_an_oracle_reaches_every_goal_and_standing_still_none():
    results = run_tasks(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", tasks=(1, 3, 5), episodes=3)
    assert [r.task_id for r in results] == [1, 3, 5] and all(r.episodes == 3 for r in results)
    assert all(r.success == 1.0 for r in results)
    assert all(10 < r.mean_length < 1000 for r in results)  # terminated at the goal, before the time limit
    assert all(r.min_distance <= r.final_distance <= 1.0 for r in results)  # within OGBench's point tolerance
    still = run_tasks(Still(), "pointmaze-medium-v0", tasks=(2,), episodes=2)
    assert still[0].success == 0.0 and still[0].mean_length == 1000.0  # ran to the time limit
    assert still[0].final_distance > 5.0 and abs(still[0].min_distance - still[0].final_distance) < 0.5


def test_evaluation_is_seeded():
    a = run_tasks(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", tasks=(4,), episodes=2, seed=3)
    b = run_tasks(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", tasks=(4,), episodes=2, seed=3)
    assert a == b


def test_the_episodes_do_not_depend_on_the_number_of_workers():
    """Each episode's reset is seeded on its own, so splitting the simulators over processes changes nothing: the
    same starts and goals, the same steps, the same scores."""
    views = {}
    for workers in (1, 2):
        with EpisodeEnvs("pointmaze-medium-v0", 3, workers) as envs:
            obs, goals = envs.reset(4, seed=3)
            stepped = envs.step(np.array([0, 2]), np.array([[1.0, 0.0], [0.0, -1.0]], np.float32))
            views[workers] = (obs, goals, stepped.obs)
    for a, b in zip(views[1], views[2], strict=True):
        np.testing.assert_array_equal(a, b)
    obs = views[1][0]
    assert not np.array_equal(obs[0], obs[1])  # the start noise differs between episodes
    goals = []  # the ant's goal observation holds joint angles from random steps OGBench's reset takes
    for workers in (1, 2):
        with EpisodeEnvs("antmaze-medium-v0", 2, workers) as envs:
            goals.append(envs.reset(2, seed=1)[1])
    np.testing.assert_array_equal(goals[0], goals[1])
    one = run_tasks(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", tasks=(4, 5), episodes=3, seed=3)
    two = run_tasks(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", tasks=(4, 5), episodes=3, seed=3,
                    workers=2)  # fmt: skip
    assert one == two and all(r.success == 1.0 for r in one)


def test_layout_and_task_errors():
    with pytest.raises(MangoError, match="observations have 29 columns, but the run's factorization was built for 2"):
        run_tasks(Still(), "antmaze-medium-v0", episodes=1)
    with pytest.raises(MangoError, match=r"no task 6; tasks are 1\.\.5"):
        run_tasks(Still(), "pointmaze-medium-v0", tasks=(6,), episodes=1)
    with pytest.raises(MangoError, match="not an environment"):
        make_env("pointmaze-huge-v9")


@pytest.mark.parametrize("algo", sorted(mango_learn.agents.AGENTS))
def test_every_algorithm_evaluates(algo, pointmaze_2x1, tmp_path):
    mango_learn.fit(algo, str(pointmaze_2x1), tmp_path / "run", steps=2, batch_size=16, sets={"hidden": "16"})
    out = tmp_path / "result.json"
    result = mango_learn.evaluate(tmp_path / "run", tasks=(1, 2), episodes=2, out=out)
    assert json.loads(out.read_text()) == result
    assert result["env"] == "pointmaze-medium-v0" and result["algo"] == algo and result["step"] == 2
    assert [t["task_id"] for t in result["tasks"]] == [1, 2] and all(t["episodes"] == 2 for t in result["tasks"])
    assert result["overall_success"] == np.mean([t["success"] for t in result["tasks"]])
    assert len(result["checkpoint_sha256"]) == 64 and result["dataset"]["factorization"] == "2x1"


def test_eval_cli(pointmaze_2x1, tmp_path):
    mango_learn.fit("gcmbc", str(pointmaze_2x1), tmp_path / "run", steps=2, batch_size=16, sets={"hidden": "16"})
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    args = ["eval", str(tmp_path / "run"), "--tasks", "3", "--episodes", "2", "--out", str(tmp_path / "r.json")]
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", *args], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert "task 3: success" in p.stdout and "overall success" in p.stdout
    first = json.loads((tmp_path / "r.json").read_text())
    assert first["tasks"][0]["task_id"] == 3
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", *args[:-1], str(tmp_path / "r2.json"), "--workers",
                        "2"], capture_output=True, text=True, env=env)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert json.loads((tmp_path / "r2.json").read_text())["tasks"] == first["tasks"]  # simulators in 2 processes
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", *args, "--workers", "0"], capture_output=True,
                       text=True, env=env)  # fmt: skip
    assert p.returncode == 2 and "--workers" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", "eval", str(tmp_path / "run"), "--env",
                        "antmaze-medium-v0", "--episodes", "1"], capture_output=True, text=True, env=env)  # fmt: skip
    assert p.returncode == 1 and "observations have 29 columns" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", *args, "--goal-stages", "success"],
                       capture_output=True, text=True, env=env)  # fmt: skip
    assert p.returncode == 1 and "--goal-stages: only for manipulation runs" in p.stderr
    assert "Traceback" not in p.stderr


def test_eval_on_another_env_keeps_the_runs_own_result(pointmaze_2x1, tmp_path):
    from mango_learn.report import report

    run = tmp_path / "run"
    mango_learn.fit("gcmbc", str(pointmaze_2x1), run, steps=2, batch_size=16, sets={"hidden": "16"})
    own = mango_learn.evaluate(run, episodes=1)
    assert own["dataset"]["env"] == own["env"] == "pointmaze-medium-v0"
    own_bytes = (run / "eval-step-2.json").read_bytes()
    env = {**os.environ, "MANGO_OFFLINE": "1"}
    p = subprocess.run([sys.executable, "-m", "mango_learn.cli", "eval", str(run), "--episodes", "1", "--env",
                        "pointmaze-large-v0", "--tasks", "2"], capture_output=True, text=True, env=env)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert (run / "eval-step-2.json").read_bytes() == own_bytes  # the run's own result, untouched
    other = json.loads((run / "eval-step-2-pointmaze-large-v0.json").read_text())
    assert other["env"] == "pointmaze-large-v0" and [t["task_id"] for t in other["tasks"]] == [2]
    table = report([str(run)], None, None)  # the run's own result: five goals, under the dataset's name
    assert "| task 5 |" in table and " on pointmaze" not in table
    labelled = report([str(run / "eval-step-2-pointmaze-large-v0.json")], None, None)
    assert "on pointmaze-large-v0" in labelled and "| task 1 |" not in labelled
    mango_learn.fit("gcmbc", str(pointmaze_2x1), run, steps=2, batch_size=16, sets={"hidden": "16"}, force=True)
    assert not list(run.glob("eval-step-*.json"))  # --force replaced the run with all its evaluations


def test_periodic_evaluation_is_logged_and_keeps_resume_exact(pointmaze_2x1, tmp_path):
    import torch

    settings = dict(batch_size=16, sets={"hidden": "16"}, eval_every=3, eval_episodes=1, log_every=3)
    a = mango_learn.fit("gcmbc", str(pointmaze_2x1), tmp_path / "a", steps=6, **settings)
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    evals = [x for x in lines if "eval/overall_success" in x]
    assert [x["step"] for x in evals] == [3, 6]
    assert all(set(x) == {"step", "eval/overall_success", *(f"eval/task_{k}" for k in range(1, 6))} for x in evals)
    mango_learn.fit("gcmbc", str(pointmaze_2x1), tmp_path / "b", steps=3, **settings)
    b = mango_learn.fit("gcmbc", "", tmp_path / "b", steps=6, resume_run=True)
    assert all(torch.equal(v, b.agent.state_dict()[k]) for k, v in a.agent.state_dict().items())
    assert (tmp_path / "a" / "metrics.jsonl").read_text() == (tmp_path / "b" / "metrics.jsonl").read_text()


def test_the_training_loop_calls_the_evaluator_it_is_given(pointmaze_2x1, tmp_path):
    from mango_data.errors import MangoError
    from mango_learn.config import TrainConfig
    from mango_learn.training.loop import start, train

    config = TrainConfig(steps=4, batch_size=16, eval_every=2, log_every=2)
    run = start("gcmbc", str(pointmaze_2x1), tmp_path / "a", config, {"hidden": "16"})
    try:
        with pytest.raises(MangoError, match="eval_every 2: give the training loop an evaluator"):
            train(run)  # the loop knows no simulator
        assert run.step == 0
        seen = []
        last = train(run, evaluator=lambda r: seen.append(r.step) or {"eval/score": float(r.step)})
    finally:
        run.release()
    assert seen == [2, 4] and last["eval/score"] == 4.0
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [x["eval/score"] for x in lines if "eval/score" in x] == [2.0, 4.0]


def _result(name, algo, successes):
    tasks = [{"task_id": k + 1, "episodes": 10, "success": s, "mean_length": 100.0} for k, s in enumerate(successes)]
    return {"tasks": tasks, "overall_success": float(np.mean(successes)), "algo": algo,
            "dataset": {"name": name, "factorization": "2x4", "content_sha256": "0" * 64}}  # fmt: skip


def test_report_aggregates_seeds(tmp_path):
    from PIL import Image

    from mango_learn.report import report

    files = []
    for i, (algo, s) in enumerate([("ihiql", [1.0, 0.5]), ("ihiql", [0.8, 0.3]), ("gcmbc", [0.2, 0.0])]):
        run = tmp_path / f"run{i}"
        run.mkdir()
        (run / "eval-step-10.json").write_text(json.dumps(_result("antmaze-medium-navigate-2x4", algo, [0.0, 0.0])))
        (run / "eval-step-200.json").write_text(json.dumps(_result("antmaze-medium-navigate-2x4", algo, s)))
        files.append(run)
    text = report(files, tmp_path / "t.md", tmp_path / "bars.png")
    assert "| task | gcmbc | ihiql |" in text
    assert "| antmaze-medium-navigate-2x4 (2x4) | 10.0 ± 0.0 | 65.0 ± 10.0 |" in text  # overall: 75 and 55 → 65 ± 10
    assert "| ihiql | 90.0 ± 10.0 | 40.0 ± 10.0 | 65.0 ± 10.0 |" in text  # per goal: the latest evaluation of each run
    assert (tmp_path / "t.md").read_text().startswith("| task |")
    report(files, tmp_path / "t.csv")
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0] == "task,algo,goal,success_mean,success_std,runs" and len(rows) == 1 + 2 * 3
    assert "antmaze-medium-navigate-2x4 (2x4),ihiql,task 1,90.00,10.00,2" in rows
    assert Image.open(tmp_path / "bars.png").size[0] == 800  # 8 in at 100 dpi (report.figure)
    with pytest.raises(MangoError, match="no evaluation yet"):
        report([tmp_path])
    with pytest.raises(MangoError, match=r"must end in \.md or \.csv"):
        report(files, tmp_path / "t.txt")


def test_video_of_one_episode_per_task(tmp_path):
    from PIL import Image

    from mango_learn.evaluation.multi_goal import record_videos

    try:
        paths = record_videos(Oracle("pointmaze-medium-v0"), "pointmaze-medium-v0", (2,), tmp_path / "v", size=48)
    except MangoError as exc:
        pytest.skip(str(exc))  # no OpenGL on this machine
    assert [p.name for p in paths] == ["task-2.gif"]
    gif = Image.open(paths[0])
    assert gif.size == (48, 48) and gif.n_frames > 5


@pytest.mark.parametrize(("env_id", "width"), [("antmaze-medium-v0", 29), ("antsoccer-arena-v0", 42)])
def test_ant_envs_run_the_protocol(env_id, width):
    class StillAnt:
        state_dim = width

        def act_from_state(self, state, goal_state):
            assert state.shape == goal_state.shape == (2, width)
            return np.zeros((len(state), 8), np.float32)

    [result] = run_tasks(StillAnt(), env_id, tasks=(3,), episodes=2)
    assert result.task_id == 3 and result.episodes == 2
    assert result.success == 0.0 and result.mean_length == 1000.0


@pytest.mark.parametrize("algo", ["hiql-ctde", "gcivl-ctde", "gcomiga", "gcomar"])
def test_ctde_and_offline_marl_baselines_from_the_command_line(algo, pointmaze_2x1, tmp_path):
    """fit → eval → report through the CLI; the offline-MARL baselines bring their reference batch size."""
    from click.testing import CliRunner

    from mango_learn.cli import cli

    run = tmp_path / algo
    r = CliRunner().invoke(cli, ["fit", algo, str(pointmaze_2x1), "--out", str(run), "--steps", "3", "--hidden", "16"])
    assert r.exit_code == 0, r.output
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["batch_size"] == {"gcomiga": 128, "gcomar": 256}.get(algo, 1024)
    r = CliRunner().invoke(cli, ["eval", str(run), "--tasks", "2", "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert "task 2: success" in r.output
    r = CliRunner().invoke(cli, ["report", str(run), "--out", str(tmp_path / "table.csv")])
    assert r.exit_code == 0, r.output
    assert algo in (tmp_path / "table.csv").read_text()
