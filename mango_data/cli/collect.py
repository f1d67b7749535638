"""``mango-data collect``: new datasets made in a simulator — OGBench mazes by OGBench's procedure (.npz), two-arm
manipulation tasks by a scripted planner in RoboFactory's layout (.h5 + .json)."""

from __future__ import annotations

import re

import click

from mango_data import files, numbers
from mango_data.cli_support import ProgressBar, quiet_option, require
from mango_data.errors import MangoError
from mango_data.sim.maniskill_collect import TASKS

MAZE_ONLY = ("kind", "expert", "episode_steps", "val_episodes")
MANIPULATION_ONLY = ("camera_size", "only_success", "max_attempts", "no_cameras", "gripper_noise")


def _camera_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    match = re.fullmatch(r"(\d{1,5})x(\d{1,5})", text.strip())
    if not match:
        raise MangoError(f"--camera-size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 64x64 or 320x240")
    return int(match[1]), int(match[2])


def _refuse(given: dict, names: tuple[str, ...], env: str, kind: str) -> None:
    wrong = [f"--{n.replace('_', '-')}" for n in names if given[n] not in (None, False)]
    if wrong:
        raise MangoError(f"{', '.join(wrong)}: not an option for {kind} {env}")


@click.command()
@click.argument("env")
@click.option("--kind", type=click.Choice(["navigate", "stitch", "explore"]),
              help="Mazes: OGBench's collection procedure (required for a maze).")
@click.option("--episodes", required=True, type=numbers.COUNT,
              help="Training episodes (OGBench: 1000 navigate, 5000 stitch); demonstrations for a manipulation task.")
@click.option("--out", "-o", required=True, help="FILE.npz for a maze, FILE.h5 (+ FILE.json) for a manipulation task.")
@click.option("--noise", type=numbers.Real(0.0, 100.0),
              help="Mazes: action noise std [default: OGBench's: ant 0.2, explore 1.0, point 0.5]; manipulation: "
                   "std (rad) of noise on every arm joint target of the planner [default: 0].")
@click.option("--expert", help="Mazes: ant expert weights [default: the one Mango ships].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED,
              help="Mazes: the episodes' randomness; manipulation: attempt k resets with seed + k.")
@click.option("--workers", default=1, show_default=True, type=numbers.Integer(1, 256),
              help="Processes (the file does not depend on it).")
@click.option("--episode-steps", type=numbers.Integer(2),
              help="Mazes: rows per episode [default: navigate 1001 (giant 2001), stitch 201, explore 501].")
@click.option("--val-episodes", type=numbers.NON_NEGATIVE,
              help="Mazes: episodes in FILE-val.npz [default: a tenth; 0: no file].")
@click.option("--camera-size", help="Manipulation: WIDTHxHEIGHT of every camera [default: the task's, 320x240].")
@click.option("--gripper-noise", type=numbers.Real(0.0, 100.0),
              help="Manipulation: std of noise on the planner's gripper command, in its [-1, 1] [default: 0].")
@click.option("--no-cameras", is_flag=True,
              help="Manipulation: record proprioception only (no camera rendered; for state-only runs).")
@click.option("--only-success", is_flag=True,
              help="Manipulation: keep only successful attempts, until --episodes of them (RoboFactory's default).")
@click.option("--max-attempts", type=numbers.COUNT,
              help="Manipulation, with --only-success: give up after this many [default: 2 x episodes + 10].")
@click.option("--force", is_flag=True, help="Overwrite the output file(s).")
@quiet_option
def collect(env: str, episodes: int, out: str, seed: int, workers: int, force: bool, quiet: bool,
            **options) -> None:  # fmt: skip
    """Collect a new dataset in ENV: an OGBench maze (e.g. antmaze-medium-v0) by OGBench's procedure, in OGBench's
    file format, or a two-arm manipulation task (MangoLiftBarrier-v1, MangoPlaceFood-v1, TwoRobotStackCube-v1) by
    Mango's scripted planner, in RoboFactory's trajectory layout."""
    if env in TASKS:
        _refuse(options, MAZE_ONLY, env, "the manipulation task")
        _collect_manipulation(env, episodes, out, seed, workers, force, quiet, **options)
        return
    _refuse(options, MANIPULATION_ONLY, env, "the maze")
    if options["kind"] is None:
        raise MangoError(f"--kind: required for the maze {env} (navigate, stitch or explore)")
    _collect_maze(env, episodes, out, seed, workers, force, quiet, **options)


def _collect_maze(env: str, episodes: int, out: str, seed: int, workers: int, force: bool, quiet: bool, *,
                  kind: str, noise: float | None, expert: str | None, episode_steps: int | None,
                  val_episodes: int | None, **_) -> None:  # fmt: skip
    from mango_data.sim.collect import collect as run_collect
    from mango_data.sim.collect import make_spec

    require("sim")
    spec = make_spec(env, kind, episodes, noise, expert, seed, episode_steps, val_episodes)
    bar = ProgressBar(f"collecting {env} {kind}", "episodes", quiet=quiet)
    try:
        result = run_collect(spec, files.local_path(out, "--out"), workers, force, progress=bar)
    finally:
        bar.close()
    val = f" and {result.val_out} ({spec.val_episodes} episodes)" if result.val_out else ""
    reached = f", {result.goals_reached} goals reached" if kind == "navigate" else ""
    click.echo(f"wrote {out} ({spec.episodes} episodes, {result.rows:,} rows{reached}, "
               f"{result.episodes_at_goal} episodes ending at their goal){val} in {result.wall_s:.1f}s")  # fmt: skip


def _collect_manipulation(env: str, episodes: int, out: str, seed: int, workers: int, force: bool, quiet: bool, *,
                          camera_size: str | None, only_success: bool, max_attempts: int | None,
                          noise: float | None, gripper_noise: float | None, no_cameras: bool,
                          **_) -> None:  # fmt: skip
    from mango_data.sim.maniskill_collect import collect_manipulation, make_manipulation_spec

    require("maniskill")
    spec = make_manipulation_spec(env, episodes, seed, _camera_size(camera_size), only_success, max_attempts,
                                  noise or 0.0, gripper_noise or 0.0, not no_cameras)  # fmt: skip
    bar = ProgressBar(f"collecting {env}", "episodes", quiet=quiet)
    try:
        result = collect_manipulation(spec, files.local_path(out, "--out"), workers, force, progress=bar)
    finally:
        bar.close()
    click.echo(f"wrote {out} and {result.out.with_suffix('.json').name} ({episodes} episodes, {result.steps:,} "
               f"steps; {result.successes} of {result.attempts} attempts succeeded, "
               f"{100 * result.success_rate:.0f} %) in {result.wall_s:.1f}s")  # fmt: skip
