"""`mango-data`: the command line. Each command parses, calls one library function and prints."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from mango_data import __version__, files, numbers
from mango_data.cli_support import MangoGroup, ProgressBar
from mango_data.errors import MangoError


@click.group(cls=MangoGroup)
@click.version_option(__version__, prog_name="mango-data")
def cli() -> None:
    """Goal-conditioned multi-agent datasets: convert, inspect, validate."""


@cli.command()
@click.argument("sources", nargs=-1, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, help="Dataset directory (or fsspec URL) to write.")
@click.option("--factorization", "-f", help="How agents split the robot: 2x4, 2x4d or 4x2 (OGBench sources).")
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
@click.option("--p-cur", default=0.2, show_default=True, type=numbers.PROBABILITY,
              help="Probability the goal is the current state.")
@click.option("--p-traj", default=0.5, show_default=True, type=numbers.PROBABILITY,
              help="Probability of a future state of the episode.")
@click.option("--p-rand", default=0.3, show_default=True, type=numbers.PROBABILITY,
              help="Probability of a random dataset state.")
@click.option(
    "--offsets",
    type=click.Choice(["geometric", "uniform"]),
    default="geometric",
    show_default=True,
    help="How far ahead future goals lie.",
)
@click.option("--discount", type=numbers.DISCOUNT,
              help="Discount of geometric offsets [default: 0.99, or the recipe's].")
@click.option(
    "--reward",
    "reward_kind",
    type=click.Choice(["index", "distance"]),
    default="index",
    show_default=True,
    help="index: hit when the goal is the current row; distance: goal xy within --reward-threshold.",
)
@click.option("--reward-hit", default=0.0, show_default=True, type=numbers.REWARD)
@click.option("--reward-miss", default=-1.0, show_default=True, type=numbers.REWARD)
@click.option("--reward-threshold", default=0.5, show_default=True, type=numbers.Real(0.0, lo_open=True))
@click.option("--image-size", type=numbers.Integer(1, 4096),
              help="Manipulation: camera frames become SxS [default: 64, or the recipe's].")
@click.option("--goal-stages", help="Manipulation: sequential goals, e.g. 0.2,0.4,0.6,0.8,1 or success.")
@click.option("--mapping", type=click.Path(dir_okay=False, path_type=Path),
              help="MCAP robot logs: the TOML mapping of topics to agents (not needed for Mango's own exports).")
@click.option("--executor", type=click.Choice(["serial", "ray"]),
              help="With a --recipe pattern: convert the recipes one after another, or as Ray tasks.")
@click.option("--address", help="With --executor ray: an existing Ray cluster [default: a local Ray].")
def convert(
    sources,
    out,
    factorization,
    recipe,
    source_dir,
    split,
    seed,
    shard_rows,
    workers,
    force,
    resume,
    neighbour_depth,
    p_cur,
    p_traj,
    p_rand,
    offsets,
    discount,
    reward_kind,
    reward_hit,
    reward_miss,
    reward_threshold,
    image_size,
    goal_stages,
    mapping,
    executor,
    address,
) -> None:
    """Convert SOURCES into a Mango dataset at --out: an OGBench .npz, a ManiSkill / RoboFactory trajectory .h5
    (with its .json), RoboFactory's per-agent Diffusion Policy .zarr files given together, or a --recipe's file."""
    from mango_data.convert import ConvertOptions
    from mango_data.convert import convert as run
    from mango_data.recipes import find_source, get_recipe
    from mango_data.relabel import GoalSampling, GoalStages, RewardSpec
    from mango_data.sources import is_manipulation_source

    if recipe and (executor or any(c in recipe for c in "*?[")):
        given = dict(sources=sources, factorization=factorization, neighbour_depth=neighbour_depth,
                     p_cur=p_cur != 0.2, p_traj=p_traj != 0.5, p_rand=p_rand != 0.3, offsets=offsets != "geometric",
                     discount=discount, reward=reward_kind != "index", reward_hit=reward_hit != 0.0,
                     reward_miss=reward_miss != -1.0, image_size=image_size, goal_stages=goal_stages,
                     mapping=mapping)  # fmt: skip
        extra = [k for k, v in given.items() if v]
        if extra:
            raise MangoError(f"--recipe {recipe!r} converts each recipe with its own settings; drop "
                             f"{', '.join('SOURCES' if k == 'sources' else '--' + k.replace('_', '-') for k in extra)}")
        _convert_recipes(recipe, out, source_dir, split, seed, shard_rows, workers, force, resume,
                         executor or "serial", address)  # fmt: skip
        return
    if executor or address:
        raise MangoError("--executor and --address apply to a --recipe pattern, e.g. --recipe 'antmaze-*'")
    rec = None
    if recipe:
        rec = get_recipe(recipe)
        if factorization and factorization != rec.factorization:
            raise MangoError(f"recipe {rec.name} uses factorization {rec.factorization}, not {factorization}")
        factorization = rec.factorization
        if not sources:
            sources = (find_source(rec, source_dir, split),)
    if not sources:
        raise MangoError("give a SOURCE file or --recipe NAME")
    goals = GoalSampling(p_cur, p_traj, p_rand, offsets == "geometric",
                         discount if discount is not None else (rec.discount if rec else 0.99))  # fmt: skip
    reward = RewardSpec(reward_kind, reward_hit, reward_miss, reward_threshold)
    bar = ProgressBar("converting")
    shard_events: list[str] = []

    def on_shard(index: int, event: str) -> None:
        shard_events.append(event)
    if any(Path(s).suffix == ".mcap" for s in sources):
        from mango_data.curate import write_arrays
        from mango_data.entities import EntityOptions, convert_entities
        from mango_data.sources.mcap import read_mango_mcap, read_mapped_mcap

        paths = [Path(s) for s in sources]
        if mapping is None:
            if len(paths) != 1:
                raise MangoError("import one Mango-exported .mcap at a time (or give --mapping for robot logs)")
            if resume:
                raise MangoError(f"{paths[0]}: --resume applies to conversions, not to importing a Mango export")
            base, arrays, ends = read_mango_mcap(paths[0])
            manifest = write_arrays(out, arrays, ends, base, force=force)
        else:
            entity_options = EntityOptions(image_size=0, seed=seed, goals=goals, reward=reward, shard_rows=shard_rows,
                                           workers=workers, force=force, resume=resume)  # fmt: skip
            manifest = convert_entities(read_mapped_mcap(paths, mapping), out, entity_options, progress=bar,
                                        on_shard=on_shard)  # fmt: skip
        bar.close()
    elif (rec is not None and rec.kind == "manipulation") or any(is_manipulation_source(s) for s in sources):
        from mango_data.entities import FACTORIZATION, EntityOptions, convert_entities

        if factorization not in (None, FACTORIZATION):
            raise MangoError(f"manipulation sources have one agent per robot; drop --factorization {factorization}")
        stages = goal_stages or (rec.goal_stages if rec else None)
        entity_options = EntityOptions(
            image_size=image_size if image_size is not None else (rec.image_size if rec else 64),
            seed=seed, goals=goals, reward=reward, goal_stages=GoalStages.parse(stages) if stages else None,
            shard_rows=shard_rows, workers=workers, force=force, resume=resume,
        )  # fmt: skip
        try:
            manifest = convert_entities(list(sources), out, entity_options, recipe=rec, progress=bar,
                                        on_shard=on_shard)  # fmt: skip
        finally:
            bar.close()
    else:
        if image_size is not None or goal_stages:
            raise MangoError("--image-size and --goal-stages apply to manipulation sources (.h5, .zarr)")
        if len(sources) != 1:
            raise MangoError(f"{', '.join(map(str, sources))}: convert one OGBench .npz file at a time")
        if not factorization:
            raise MangoError("give --factorization (2x4, 2x4d or 4x2) or --recipe NAME")
        options = ConvertOptions(factorization=factorization, neighbour_depth=neighbour_depth, seed=seed,
                                 goals=goals, reward=reward, shard_rows=shard_rows, workers=workers,
                                 force=force, resume=resume)  # fmt: skip
        try:
            manifest = run(sources[0], out, options, recipe=rec, progress=bar, on_shard=on_shard)
        finally:
            bar.close()
    click.echo(
        f"wrote {out}: {manifest['rows']:,} rows, {manifest['episodes']:,} episodes, "
        f"{len(manifest['agents'])} agents, {len(manifest['shards'])} shard(s)"
    )
    if resume:
        click.echo(f"resumed: {shard_events.count('reused')} of {len(shard_events)} shard(s) reused (verified by "
                   "their checksums), the rest written")  # fmt: skip
    click.echo(f"content_sha256 {manifest['content_sha256']}")


def _convert_recipes(pattern, out, source_dir, split, seed, shard_rows, workers, force, resume, executor, address):
    from mango_data.batch import RecipeJob, convert_many, match_recipes

    names = match_recipes(pattern)
    jobs = [RecipeJob(name, f"{str(out).rstrip('/')}/{name}", source_dir, split, seed, shard_rows, workers, force,
                      resume) for name in names]  # fmt: skip

    def log(outcome: dict) -> None:
        what = {"done": lambda o: f"{o['rows']:,} rows, content_sha256 {o['content_sha256'][:12]}…",
                "exists": lambda o: "already converted (--force to redo)",
                "failed": lambda o: o["error"]}[outcome["status"]](outcome)  # fmt: skip
        click.echo(f"{outcome['recipe']}: {outcome['status']}: {what}")

    outcomes = convert_many(jobs, executor, address, log=log)
    failed = sum(o["status"] == "failed" for o in outcomes)
    click.echo(f"{len(outcomes)} recipes into {out}: {sum(o['status'] == 'done' for o in outcomes)} converted, "
               f"{sum(o['status'] == 'exists' for o in outcomes)} already there, {failed} failed")  # fmt: skip
    if failed:
        sys.exit(1)


@cli.command()
@click.argument("path")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def inspect(path: str, as_json: bool) -> None:
    """Summarize the dataset at PATH: agents and their columns, episodes, rows, per-array stats."""
    from mango_data.dataset import open_dataset
    from mango_data.summary import format_summary, summarize

    s = summarize(open_dataset(path))
    click.echo(json.dumps(s, indent=1) if as_json else format_summary(s))


@cli.command()
@click.argument("path")
@click.option("--deep", is_flag=True,
              help="Also find what was changed: recompute every derived array and name each bad array's first bad row.")
def validate(path: str, deep: bool) -> None:
    """Check the dataset at PATH: structure, shapes, episodes, goals, rewards and every checksum."""
    from mango_data.dataset import validate as run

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


@cli.command()
@click.argument("name")
@click.option("--out", "-o", required=True, help="FILE.npz to write.")
@click.option("--episodes", type=numbers.COUNT, help="Number of episodes [default: the example's].")
@click.option("--episode-rows", type=numbers.Integer(2), help="Rows per episode [default: the example's].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED)
@click.option("--force", is_flag=True, help="Overwrite --out.")
def example(name: str, out: str, episodes: int | None, episode_rows: int | None, seed: int, force: bool) -> None:
    """Write NAME, a small dataset in OGBench's file format, by running the OGBench simulator (or, for
    maniskill-two-robot, a ManiSkill3 multi-agent .h5 + .json; needs the maniskill extra and Vulkan)."""
    from mango_data.examples import EXAMPLES, MANISKILL_EXAMPLE, make_example

    if name == "list":
        click.echo("\n".join([*EXAMPLES, MANISKILL_EXAMPLE]))
        return
    bar = ProgressBar(f"simulating {name}")
    try:
        path = make_example(name, files.local_path(out, "--out"), episodes, episode_rows, seed, force, progress=bar)
    finally:
        bar.close()
    click.echo(f"wrote {path}")


@cli.command()
@click.option("--out", "-o", default="mango-demo", show_default=True, help="Directory for the demo's files.")
@click.option("--force", is_flag=True, help="Replace the demo's own files from an earlier run.")
def demo(out: str, force: bool) -> None:
    """The embedded default: simulate a small antmaze-medium dataset, convert it (2x4), validate, inspect."""
    from mango_data.dataset import open_dataset
    from mango_data.dataset import validate as check
    from mango_data.demo import run_demo
    from mango_data.summary import format_summary, summarize

    bar = ProgressBar("demo")
    try:
        source, dataset = run_demo(files.local_path(out, "--out"), force=force, progress=bar)
    finally:
        bar.close()
    report = check(str(dataset))
    if not report.ok:
        raise MangoError("; ".join(report.problems))
    click.echo(f"simulated {source}\nconverted and validated {dataset} ({report.arrays_checked} arrays checked)\n")
    click.echo(format_summary(summarize(open_dataset(str(dataset)))))


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise MangoError(f"{option} {text!r}: expected comma-separated numbers, e.g. 0.9,0.1") from None


def _wrote(manifest: dict, where: str) -> None:
    parent = manifest["params"]["derived_from"]["parents"]
    click.echo(f"wrote {where}: {manifest['rows']:,} rows, {manifest['episodes']:,} episodes, content_sha256 "
               f"{manifest['content_sha256'][:16]}… (from {', '.join(x['content_sha256'][:12] for x in parent)})")


@cli.command()
@click.argument("path")
@click.option("--fractions", required=True, help="Parts' shares of the episodes, e.g. 0.9,0.1.")
@click.option("--out", "-o", required=True, help="Directory for the parts (one dataset each).")
@click.option("--names", help="The parts' names, e.g. train,val [default: part-0, part-1, …].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED, help="Which episodes go where.")
@click.option("--force", is_flag=True, help="Replace an existing directory of Mango datasets at --out.")
def split(path: str, fractions: str, out: str, names: str | None, seed: int, force: bool) -> None:
    """Split the dataset at PATH by episode into parts, each a valid dataset of its own."""
    from mango_data.curate import split as run

    parts = names.split(",") if names else None
    for m, name in zip(run(path, _floats(fractions, "--fractions"), out, seed, parts, force),
                       parts or [f"part-{i}" for i in range(len(fractions.split(",")))], strict=True):  # fmt: skip
        _wrote(m, f"{out.rstrip('/')}/{name}")


@cli.command()
@click.argument("paths", nargs=-1, required=True)
@click.option("--out", "-o", required=True, help="Dataset directory (or fsspec URL) to write.")
@click.option("--force", is_flag=True, help="Replace an existing Mango dataset at --out.")
def merge(paths: tuple[str, ...], out: str, force: bool) -> None:
    """Merge the episodes of PATHS (same factorization, layout and reward) into one dataset."""
    from mango_data.curate import merge as run

    _wrote(run(list(paths), out, force), out)


@cli.command()
@click.argument("path")
@click.option("--out", "-o", required=True)
@click.option("--episodes", type=numbers.COUNT, help="Keep this many episodes.")
@click.option("--fraction", type=numbers.FRACTION, help="Keep this share of the episodes.")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED)
@click.option("--force", is_flag=True)
def subsample(path: str, out: str, episodes: int | None, fraction: float | None, seed: int, force: bool) -> None:
    """Keep a random subset of the episodes of PATH."""
    from mango_data.curate import subsample as run

    _wrote(run(path, out, episodes, fraction, seed, force), out)


@cli.command(name="filter")
@click.argument("path")
@click.option("--out", "-o", required=True)
@click.option("--success-only", is_flag=True, help="Keep episodes that reach success (manipulation datasets).")
@click.option("--min-length", type=numbers.COUNT, help="Keep episodes of at least this many rows.")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED, help="Seed of the goals that must be redrawn.")
@click.option("--force", is_flag=True)
def filter_command(path: str, out: str, success_only: bool, min_length: int | None, seed: int, force: bool) -> None:
    """Keep the episodes of PATH that succeed and/or are long enough."""
    from mango_data.curate import filter_episodes

    _wrote(filter_episodes(path, out, success_only, min_length, seed, force), out)


@cli.command()
@click.argument("path")
@click.option("--out", "-o", required=True, help="PNG file to write.")
@click.option("--kind", type=click.Choice(["auto", "coverage", "frames", "actions"]), default="auto",
              show_default=True, help="coverage: xy over the maze; frames: cameras; actions: histograms.")  # fmt: skip
@click.option("--episode", default=0, show_default=True, type=numbers.NON_NEGATIVE,
              help="The episode --kind frames shows.")
def plot(path: str, out: str, kind: str, episode: int) -> None:
    """Draw a picture of the dataset at PATH."""
    from mango_data.dataset import open_dataset
    from mango_data.plots import plot as draw

    drawn = draw(open_dataset(path), out, kind, episode)
    click.echo(f"wrote {out} ({drawn})")


@cli.command()
@click.argument("path")
@click.option("--format", "fmt_name", type=click.Choice(["mcap"]), default="mcap", show_default=True)
@click.option("--out", "-o", required=True, help="FILE.mcap to write.")
@click.option("--episodes", help="Comma-separated episode indices [default: all].")
@click.option("--rate", default=10.0, show_default=True, type=numbers.Real(0.0, 1e6, lo_open=True),
              help="Control rate (Hz): row r is logged at r / rate s.")
@click.option("--force", is_flag=True, help="Replace an existing --out file.")
def export(path: str, fmt_name: str, out: str, episodes: str | None, rate: float, force: bool) -> None:
    """Export the dataset at PATH (or some episodes of it) as an MCAP file that Foxglove shows."""
    from mango_data.dataset import open_dataset
    from mango_data.sources.mcap import export_mcap

    chosen = None
    if episodes:
        try:
            chosen = [numbers.parse_int(x, "--episodes entry", 0) for x in episodes.split(",") if x.strip()]
        except MangoError as exc:
            raise MangoError(f"--episodes {episodes!r}: expected comma-separated episode indices ({exc})") from None
    result = export_mcap(open_dataset(path), files.local_path(out, "--out"), chosen, rate, force)
    click.echo(f"wrote {out}: {result['rows']:,} rows of {result['episodes']} episode(s), "
               f"{result['messages']:,} messages")  # fmt: skip


@cli.command()
@click.argument("path")
def lock(path: str) -> None:
    """Print a lock entry pinning the dataset at PATH (append it to mango.lock)."""
    from mango_data.lock import lock_entry

    click.echo(lock_entry(path), nl=False)


@cli.command()
@click.argument("path")
@click.option("--lock", "lock_file", required=True, help="The lock file (mango.lock).")
@click.option("--name", help="The pinned name to check against [default: the dataset's name].")
def verify(path: str, lock_file: str, name: str | None) -> None:
    """Check that the dataset at PATH is the version the lock file pins; exit 1 if not."""
    from mango_data.lock import verify as run

    verdict = run(path, lock_file, name)
    if not verdict.ok:
        click.echo(f"mismatch: {verdict.message}", err=True)
        sys.exit(1)
    click.echo(f"ok: {verdict.message}")


@cli.command()
@click.argument("env")
@click.option("--kind", required=True, type=click.Choice(["navigate", "stitch", "explore"]),
              help="OGBench's collection procedure.")
@click.option("--episodes", required=True, type=numbers.COUNT,
              help="Training episodes (OGBench: 1000 navigate, 5000 stitch).")
@click.option("--out", "-o", required=True, help="FILE.npz")
@click.option("--noise", type=numbers.Real(0.0, 100.0),
              help="Action noise std [default: OGBench's: ant 0.2, explore 1.0, point 0.5].")
@click.option("--expert", help="Ant expert weights [default: the one Mango ships].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED)
@click.option("--workers", default=1, show_default=True, type=numbers.Integer(1, 256),
              help="Processes (the file does not depend on it).")
@click.option("--episode-steps", type=numbers.Integer(2),
              help="Rows per episode [default: navigate 1001 (giant 2001), stitch 201, explore 501].")
@click.option("--val-episodes", type=numbers.NON_NEGATIVE,
              help="Episodes in FILE-val.npz [default: a tenth; 0: no file].")
@click.option("--force", is_flag=True, help="Overwrite FILE.npz and FILE-val.npz.")
def collect(env: str, kind: str, episodes: int, out: str, noise: float | None, expert: str | None, seed: int,
            workers: int, episode_steps: int | None, val_episodes: int | None, force: bool) -> None:  # fmt: skip
    """Collect a new maze dataset in ENV (e.g. antmaze-medium-v0) by OGBench's procedure, in OGBench's file format."""
    from mango_data.collect import collect as run_collect
    from mango_data.collect import make_spec

    spec = make_spec(env, kind, episodes, noise, expert, seed, episode_steps, val_episodes)
    bar = ProgressBar(f"collecting {env} {kind}")
    try:
        result = run_collect(spec, files.local_path(out, "--out"), workers, force, progress=bar)
    finally:
        bar.close()
    val = f" and {result.val_out} ({spec.val_episodes} episodes)" if result.val_out else ""
    reached = f", {result.goals_reached} goals reached" if kind == "navigate" else ""
    click.echo(f"wrote {out} ({spec.episodes} episodes, {result.rows:,} rows{reached}, "
               f"{result.episodes_at_goal} episodes ending at their goal){val} in {result.wall_s:.1f}s")  # fmt: skip


def main() -> None:
    cli(prog_name="mango-data")


if __name__ == "__main__":
    main()
