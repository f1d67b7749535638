"""`mango-data`: the command line. Each command parses, calls one library function and prints."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from mango_data import files, numbers
from mango_data.cli.collect import collect
from mango_data.cli.curate import COMMANDS as CURATION
from mango_data.cli_support import MangoGroup, ProgressBar, quiet_option, require
from mango_data.curation.start_time import START_TIME
from mango_data.errors import MangoError
from mango_data.factorization import factorization_names, load_factorization
from mango_data.relabel import GoalSampling, RewardSpec
from mango_data.sim.examples import EXAMPLES, MANISKILL_EXAMPLE
from mango_data.version import __version__


def _factorization_help() -> str:
    """Every factorization the manifests define, by body: ``2x4, 2x4d or 4x2 (ant); 2x1 (point)``."""
    by_body: dict[str, list[str]] = {}
    for name in factorization_names():
        by_body.setdefault(load_factorization(name).body, []).append(name)
    shipped = "; ".join(f"{', '.join(n[:-1]) + ' or ' + n[-1] if len(n) > 1 else n[0]} ({body})"
                        for body, n in by_body.items())  # fmt: skip
    return f"{shipped}; or FILE.toml:NAME, your own in the same schema"


_FACTORIZATIONS = _factorization_help()
_EXAMPLE_NAMES = [*EXAMPLES, MANISKILL_EXAMPLE]
_GOALS, _REWARD = GoalSampling(), RewardSpec()  # the defaults of goal relabeling and rewards live there, once


@click.group(cls=MangoGroup)
@click.version_option(__version__, prog_name="mango-data")
def cli() -> None:
    """Goal-conditioned multi-agent datasets: convert, inspect, validate."""


@cli.command()
@click.argument("sources", nargs=-1, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, help="Dataset directory (or fsspec URL) to write.")
@click.option("--factorization", "-f", help=f"How agents split the robot (OGBench and Minari ant sources): "
              f"{_FACTORIZATIONS}.")
@click.option("--recipe", help="A MangoBench recipe (see `mango-data recipes`); sets source, factorization, discount.")
@click.option(
    "--source-dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="Where --recipe looks for <dataset>.npz [default: ~/.ogbench/data].",
)
@click.option(
    "--split",
    type=click.Choice(["train", "val"]),
    default="train",
    show_default=True,
    help="With --recipe: the training file or the -val file.",
)
@click.option("--seed", default=0, show_default=True, type=numbers.SEED, help="Seed of the goal relabeling.")
@click.option("--shard-rows", default=1_000_000, show_default=True, type=numbers.COUNT,
              help="At most this many rows per shard.")
@click.option("--workers", type=numbers.Integer(1, 256),
              help="Threads writing [default: one per CPU]; output is identical.")
@click.option("--force", is_flag=True, help="Replace an existing Mango dataset at --out.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted conversion to --out: reuse the shards it finished, once verified.")
@click.option("--neighbour-depth", default=0, show_default=True, type=numbers.Integer(0, 16),
              help="Add joint angles this many edges away.")
@click.option("--p-cur", default=_GOALS.p_cur, show_default=True, type=numbers.PROBABILITY,
              help="Probability the goal is the current state.")
@click.option("--p-traj", default=_GOALS.p_traj, show_default=True, type=numbers.PROBABILITY,
              help="Probability of a future state of the episode.")
@click.option("--p-rand", default=_GOALS.p_rand, show_default=True, type=numbers.PROBABILITY,
              help="Probability of a random dataset state.")
@click.option(
    "--offsets",
    type=click.Choice(["geometric", "uniform"]),
    default="geometric" if _GOALS.geometric else "uniform",
    show_default=True,
    help="How far ahead future goals lie.",
)
@click.option("--discount", type=numbers.DISCOUNT,
              help=f"Discount of geometric offsets [default: {_GOALS.discount}, or the recipe's].")
@click.option(
    "--reward",
    "reward_kind",
    type=click.Choice(["index", "distance"]),
    default=_REWARD.kind,
    show_default=True,
    help="index: hit when the goal is the current row; distance: goal xy within --reward-threshold.",
)
@click.option("--reward-hit", default=_REWARD.hit, show_default=True, type=numbers.REWARD)
@click.option("--reward-miss", default=_REWARD.miss, show_default=True, type=numbers.REWARD)
@click.option("--reward-threshold", default=_REWARD.threshold, show_default=True, type=numbers.Real(0.0, lo_open=True))
@click.option("--image-size", type=numbers.Integer(1, 4096),
              help="Manipulation: camera frames become SxS [default: 64, or the recipe's].")
@click.option("--image-fit", type=click.Choice(["crop", "pad", "stretch"]),
              help="Manipulation: how a non-square frame becomes SxS: crop (the centred square, aspect ratio kept), "
              "pad (the whole frame on black bands) or stretch (aspect ratio not kept) [default: crop].")
@click.option("--goal-stages", help="Manipulation: sequential goals, e.g. 0.2,0.4,0.6,0.8,1 or success.")
@click.option("--mapping", type=click.Path(dir_okay=False, path_type=Path),
              help="MCAP robot logs: the TOML mapping of topics to agents (not needed for Mango's own exports).")
@click.option("--env", help="The simulator the data comes from, e.g. antmaze-large-v0 [default: the recipe's, or "
              "OGBench's pairing by the file name]; eval and plot use it.")
@click.option("--executor", type=click.Choice(["serial", "ray"]),
              help="With a --recipe pattern: convert the recipes one after another, or as Ray tasks.")
@click.option("--address", help="With --executor ray: an existing Ray cluster [default: a local Ray].")
@quiet_option
def convert(quiet: bool, **options) -> None:
    """Convert SOURCES into a Mango dataset at --out: an OGBench .npz, a ManiSkill / RoboFactory trajectory .h5
    (with its .json), RoboFactory's per-agent Diffusion Policy .zarr files given together, an MCAP file (one that
    `mango-data export` wrote, or robot logs, one or more .mcap files, with --mapping), a LeRobotDataset v3
    directory, a Minari dataset directory (the ant with --factorization, else one agent), or a --recipe's file."""
    from mango_data.convert import ConvertRequest, convert_sources

    def log(outcome: dict) -> None:  # a recipe pattern's recipes, one line each as they end
        what = {"done": lambda o: f"{o['rows']:,} rows, content_sha256 {o['content_sha256'][:12]}…",
                "exists": lambda o: "already converted (--force to redo)",
                "failed": lambda o: o["error"]}[outcome["status"]](outcome)  # fmt: skip
        click.echo(f"{outcome['recipe']}: {outcome['status']}: {what}")

    out = options["out"]
    if not options["resume"]:
        _resume_hint(out)
    bar = ProgressBar("converting", "rows", quiet=quiet)
    try:
        result = convert_sources(ConvertRequest(**options), progress=bar, log=log)
    finally:
        bar.close()
    if result.outcomes is not None:
        outcomes = result.outcomes
        failed = sum(o["status"] == "failed" for o in outcomes)
        click.echo(f"{len(outcomes)} recipes into {out}: {sum(o['status'] == 'done' for o in outcomes)} converted, "
                   f"{sum(o['status'] == 'exists' for o in outcomes)} already there, {failed} failed")  # fmt: skip
        if failed:
            sys.exit(1)
        return
    from mango_data.sources import is_robot_recording

    manifest, events = result.manifest, result.shard_events
    agents = len(manifest["agents"])
    click.echo(
        f"wrote {out}: {manifest['rows']:,} rows, {manifest['episodes']:,} episodes, "
        f"{agents} agent{'s' * (agents != 1)}, {len(manifest['shards'])} shard(s)"
    )
    robot = is_robot_recording(manifest["params"].get("layout"))  # no simulator expected: nothing to warn about
    if not (manifest.get("dataset") or {}).get("env") and not robot:
        click.echo(f"warning: no simulator is known for {out} (not a recipe, and its file name is not an OGBench "
                   "dataset's); pass --env so that eval and plot can use it", err=True)  # fmt: skip
    if options["resume"]:
        click.echo(f"resumed: {events.count('reused')} of {len(events)} shard(s) reused (verified by "
                   "their checksums), the rest written")  # fmt: skip
    click.echo(f"content_sha256 {manifest['content_sha256']}")


@cli.command()
@click.argument("path")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def inspect(path: str, as_json: bool) -> None:
    """Summarize the dataset at PATH: agents and their columns, episodes, rows, per-array stats."""
    from mango_data.curation.summary import format_summary, summarize
    from mango_data.format.reader import open_dataset

    s = summarize(open_dataset(path))
    click.echo(json.dumps(s, indent=1) if as_json else format_summary(s))


@cli.command()
@click.argument("path")
@click.option("--deep", is_flag=True,
              help="Also find what was changed: recompute every derived array and name each bad array's first bad row.")
def validate(path: str, deep: bool) -> None:
    """Check the dataset at PATH: structure, shapes, episodes, goals, rewards and every checksum."""
    from mango_data.format.validate import validate as run

    report = run(path, deep=deep)
    for problem in report.problems:
        click.echo(f"invalid: {problem}", err=True)
    if not report.ok:
        sys.exit(1)
    click.echo(f"ok: {path} ({report.arrays_checked} arrays checked)")


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print the recipes as JSON.")
def recipes(as_json: bool) -> None:
    """List the 47 MangoBench recipes (45 locomotion, 2 manipulation)."""
    from dataclasses import asdict

    from mango_data.recipes import recipes as all_recipes

    rs = all_recipes()
    if as_json:
        click.echo(json.dumps([asdict(r) for r in rs.values()], indent=1))
        return
    click.echo(f"{'recipe':34} {'dataset':30} {'env':22} {'family':12} {'rows':>10}")
    for r in rs.values():
        size = f"{r.rows:>10,}" if r.kind == "locomotion" else f"{r.episodes:>6} eps"
        click.echo(f"{r.name:34} {r.dataset:30} {r.env:22} {r.family:12} {size}")


@cli.command(help="Write NAME, a small dataset in OGBench's file format, by running the OGBench simulator (or, for "
             f"{MANISKILL_EXAMPLE}, a ManiSkill3 multi-agent .h5 + .json; needs the maniskill extra and Vulkan).\n\n"
             "NAME is one of these (`list` prints them):\n\n\b\n" + "\n".join(f"  {n}" for n in _EXAMPLE_NAMES))
@click.argument("name")
@click.option("--out", "-o", required=True, help="FILE.npz to write.")
@click.option("--episodes", type=numbers.COUNT, help="Number of episodes [default: the example's].")
@click.option("--episode-rows", type=numbers.Integer(2), help="Rows per episode [default: the example's].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED)
@click.option("--force", is_flag=True, help="Overwrite --out.")
@quiet_option
def example(name: str, out: str, episodes: int | None, episode_rows: int | None, seed: int, force: bool,
            quiet: bool) -> None:  # fmt: skip
    from mango_data.sim.examples import make_example

    if name == "list":
        click.echo("\n".join(_EXAMPLE_NAMES))
        return
    if name != MANISKILL_EXAMPLE:
        require("sim")
    bar = ProgressBar(f"simulating {name}", "rows", quiet=quiet)
    try:
        path = make_example(name, files.local_path(out, "--out"), episodes, episode_rows, seed, force, progress=bar)
    finally:
        bar.close()
    click.echo(f"wrote {path}")


@cli.command()
@click.option("--out", "-o", default="mango-demo", show_default=True, help="Directory for the demo's files.")
@click.option("--force", is_flag=True, help="Replace the demo's own files from an earlier run.")
@quiet_option
def demo(out: str, force: bool, quiet: bool) -> None:
    """The embedded default: simulate a small antmaze-medium dataset, convert it (2x4), validate, inspect."""
    from mango_data.curation.summary import format_summary, summarize
    from mango_data.format.reader import open_dataset
    from mango_data.format.validate import validate as check
    from mango_data.sim.demo import run_demo

    require("sim", "learn")  # the simulator, and PyTorch for the shipped ant expert
    bar = ProgressBar(("demo: simulating", "demo: converting"), "rows", quiet=quiet)
    try:
        source, dataset = run_demo(files.local_path(out, "--out"), force=force, progress=bar)
    finally:
        bar.close()
    report = check(str(dataset))
    if not report.ok:
        raise MangoError("; ".join(report.problems))
    click.echo(f"simulated {source}\nconverted and validated {dataset} ({report.arrays_checked} arrays checked)\n")
    click.echo(format_summary(summarize(open_dataset(str(dataset)))))


def _resume_hint(out: str) -> None:
    """Say on stderr that an interrupted conversion to ``out`` left shards ``--resume`` would reuse (this run, without
    it, discards them and starts over)."""
    from mango_data.format.writer import interrupted_shards

    staging, n = interrupted_shards(out)
    if n:
        click.echo(f"{staging}: an interrupted conversion to {out} finished {n} shard(s); --resume "
                   "would reuse them (without it they are discarded and the conversion starts over)", err=True)


@cli.command()
@click.argument("path")
@click.option("--out", "-o", required=True, help="PNG file to write.")
@click.option("--kind", type=click.Choice(["auto", "coverage", "frames", "actions"]), default="auto",
              show_default=True, help="coverage: xy over the maze; frames: cameras; actions: histograms.")  # fmt: skip
@click.option("--episode", default=0, show_default=True, type=numbers.NON_NEGATIVE,
              help="The episode --kind frames shows.")
def plot(path: str, out: str, kind: str, episode: int) -> None:
    """Draw a picture of the dataset at PATH."""
    from mango_data.curation.plots import plot as draw
    from mango_data.format.reader import open_dataset

    drawn = draw(open_dataset(path), out, kind, episode)
    click.echo(f"wrote {out} ({drawn})")


# The clock options each export format takes, and why a format without one has none.
EXPORT_CLOCK = {"mcap": ("--rate", "--start-time"), "dp-zarr": (), "lerobot": ("--rate",), "minari": ()}
NO_CLOCK = {"mcap": "", "lerobot": "a LeRobot dataset's frames start at 0 s",
            "dp-zarr": "a dp-zarr export has no clock", "minari": "a Minari dataset has no clock"}  # fmt: skip


@cli.command()
@click.argument("path")
@click.option("--format", "fmt_name", type=click.Choice(list(EXPORT_CLOCK)), default="mcap",
              show_default=True, help="mcap: one MCAP file for Foxglove; dp-zarr: RoboFactory's Diffusion Policy "
              "zarr, one per agent; lerobot: a LeRobotDataset v3 directory; minari: a Minari dataset directory.")
@click.option("--out", "-o", required=True, help="FILE.mcap to write, or (dp-zarr) the directory of per-agent zarrs, "
              "or (lerobot) the LeRobot dataset directory, or (minari) the Minari dataset directory, named "
              "<name>-v<N>.")
@click.option("--episodes", help="Comma-separated episode indices [default: all].")
@click.option("--rate", default=10.0, show_default=True, type=numbers.Real(0.0, 1e6, lo_open=True),
              help="Control rate (Hz): row r is logged at --start-time + r / rate s (lerobot: the fps, an integer).")
@click.option("--start-time", type=START_TIME,
              help="When row 0 is logged: ISO-8601 (2026-01-02T03:04:05Z; no offset: UTC) or unix seconds "
                   "[default: now].")  # fmt: skip
@click.option("--force", is_flag=True, help="Replace an existing --out (dp-zarr, lerobot: only a previous export of "
              "that format).")
def export(path: str, fmt_name: str, out: str, episodes: str | None, rate: float, start_time: int | None,
           force: bool) -> None:  # fmt: skip
    """Export the dataset at PATH (or some episodes of it) as an MCAP file that Foxglove shows, as RoboFactory's
    per-agent Diffusion Policy zarr files (--format dp-zarr), or as a LeRobotDataset v3 directory (--format lerobot:
    --rate is its fps)."""
    from mango_data.curation.export import export_mcap
    from mango_data.format.reader import open_dataset

    rate_given = click.get_current_context().get_parameter_source("rate") != click.core.ParameterSource.DEFAULT
    for flag, given in (("--rate", rate_given), ("--start-time", start_time is not None)):
        if given and flag not in EXPORT_CLOCK[fmt_name]:
            takes = " and ".join(f for f, flags in EXPORT_CLOCK.items() if flag in flags)
            raise MangoError(f"{flag} applies to --format {takes}{' only' if ' and ' not in takes else ''}; "
                             f"{NO_CLOCK[fmt_name]}")  # fmt: skip
    chosen = None
    if episodes:
        try:
            chosen = [numbers.parse_int(x, "--episodes entry", 0) for x in episodes.split(",") if x.strip()]
        except MangoError as exc:
            raise MangoError(f"--episodes {episodes!r}: expected comma-separated episode indices ({exc})") from None
    if fmt_name == "lerobot":
        from mango_data.curation.lerobot_export import export_lerobot

        require("lerobot")
        result = export_lerobot(open_dataset(path), files.local_path(out, "--out"), chosen, force, fps=rate)
        videos = f", {len(result['videos'])} video(s) ({result['codec']})" if result["videos"] else ""
        click.echo(f"wrote {out}: {result['rows']:,} frames of {result['episodes']} episode(s) at {result['fps']} "
                   f"fps{videos}")  # fmt: skip
        return
    if fmt_name == "minari":
        from mango_data.curation.minari_export import export_minari

        result = export_minari(open_dataset(path), files.local_path(out, "--out"), chosen, force)
        click.echo(f"wrote {out}: {result['episodes']} episode(s), {result['steps']:,} steps; open it with "
                   f"MINARI_DATASETS_PATH={Path(out).parent} and minari.load_dataset({Path(out).name!r})")  # fmt: skip
        return
    if fmt_name == "dp-zarr":
        from mango_data.curation.dp_export import export_dp_zarr

        result = export_dp_zarr(open_dataset(path), files.local_path(out, "--out"), chosen, force)
        dropped = ("; each episode's final observation (no action) left out, as RoboFactory's pipeline does"
                   if result["dropped_rows"] else "")  # fmt: skip
        click.echo(f"wrote {out}: {', '.join(result['files'])} ({result['rows']:,} rows of {result['episodes']} "
                   f"episode(s){dropped})")  # fmt: skip
        return
    result = export_mcap(open_dataset(path), files.local_path(out, "--out"), chosen, rate, force, start_time)
    click.echo(f"wrote {out}: {result['rows']:,} rows of {result['episodes']} episode(s), "
               f"{result['messages']:,} messages")  # fmt: skip


@cli.command()
@click.argument("path")
@click.option("--lock", "lock_file", help="Append the entry to this lock file (made if missing), its path relative "
              "to the lock file's directory [default: print it, its path relative to the directory of the file "
              "standard output is redirected to, else the current directory].")  # fmt: skip
def lock(path: str, lock_file: str | None) -> None:
    """Pin the dataset at PATH: print a lock entry (append it to mango.lock), or append it to --lock FILE."""
    from mango_data.format.lock import append_lock, lock_entry, printed_lock_dir

    if lock_file is not None:
        from mango_data import files

        pin = files.parse_toml(append_lock(path, lock_file), lock_file)["dataset"][0]
        click.echo(f"pinned {pin['name']} {pin['content_sha256'][:16]}… at {pin['path']} in {lock_file}")
        return
    click.echo(lock_entry(path, printed_lock_dir()), nl=False)


@cli.command()
@click.argument("path")
@click.option("--lock", "lock_file", required=True, help="The lock file (mango.lock).")
@click.option("--name", help="The pinned name to check against [default: the dataset's name].")
def verify(path: str, lock_file: str, name: str | None) -> None:
    """Check that the dataset at PATH is the version the lock file pins; exit 1 if not."""
    from mango_data.format.lock import verify as run

    verdict = run(path, lock_file, name)
    if not verdict.ok:
        click.echo(f"mismatch: {verdict.message}", err=True)
        sys.exit(1)
    click.echo(f"ok: {verdict.message}")


cli.add_command(collect)
for _command in CURATION:
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="mango-data")
