"""``mango-data split | merge | subsample | filter``: new datasets made of whole episodes of existing ones
(``mango_data.curation.curate``), each written through the one dataset writer."""

from __future__ import annotations

import click

from mango_data import numbers
from mango_data.errors import MangoError


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise MangoError(f"{option} {text!r}: expected comma-separated numbers, e.g. 0.9,0.1") from None


def _wrote(manifest: dict, where: str) -> None:
    parent = manifest["params"]["derived_from"]["parents"]
    click.echo(f"wrote {where}: {manifest['rows']:,} rows, {manifest['episodes']:,} episodes, content_sha256 "
               f"{manifest['content_sha256'][:16]}… (from {', '.join(x['content_sha256'][:12] for x in parent)})")


@click.command()
@click.argument("path")
@click.option("--fractions", required=True, help="Parts' shares of the episodes, e.g. 0.9,0.1.")
@click.option("--out", "-o", required=True, help="Directory for the parts (one dataset each).")
@click.option("--names", help="The parts' names, e.g. train,val [default: part-0, part-1, …].")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED, help="Which episodes go where.")
@click.option("--force", is_flag=True, help="Replace an existing directory of Mango datasets at --out.")
def split(path: str, fractions: str, out: str, names: str | None, seed: int, force: bool) -> None:
    """Split the dataset at PATH by episode into parts, each a valid dataset of its own."""
    from mango_data.curation.curate import split as run

    parts = names.split(",") if names else None
    for m, name in zip(run(path, _floats(fractions, "--fractions"), out, seed, parts, force),
                       parts or [f"part-{i}" for i in range(len(fractions.split(",")))], strict=True):  # fmt: skip
        _wrote(m, f"{out.rstrip('/')}/{name}")


@click.command()
@click.argument("paths", nargs=-1, required=True)
@click.option("--out", "-o", required=True, help="Dataset directory (or fsspec URL) to write.")
@click.option("--force", is_flag=True, help="Replace an existing Mango dataset at --out.")
@click.option("--allow-mixed", is_flag=True, help="Merge datasets of different tasks (each parent's is recorded).")
def merge(paths: tuple[str, ...], out: str, force: bool, allow_mixed: bool) -> None:
    """Merge the episodes of PATHS (same factorization, layout, reward and task) into one dataset."""
    from mango_data.curation.curate import merge as run

    _wrote(run(list(paths), out, force, allow_mixed), out)


@click.command()
@click.argument("path")
@click.option("--out", "-o", required=True)
@click.option("--episodes", type=numbers.COUNT, help="Keep this many episodes.")
@click.option("--fraction", type=numbers.FRACTION, help="Keep this share of the episodes.")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED)
@click.option("--force", is_flag=True)
def subsample(path: str, out: str, episodes: int | None, fraction: float | None, seed: int, force: bool) -> None:
    """Keep a random subset of the episodes of PATH."""
    from mango_data.curation.curate import subsample as run

    _wrote(run(path, out, episodes, fraction, seed, force), out)


@click.command(name="filter")
@click.argument("path")
@click.option("--out", "-o", required=True)
@click.option("--success-only", is_flag=True, help="Keep episodes that reach success (manipulation datasets).")
@click.option("--min-length", type=numbers.COUNT, help="Keep episodes of at least this many rows.")
@click.option("--seed", default=0, show_default=True, type=numbers.SEED, help="Seed of the goals that must be redrawn.")
@click.option("--force", is_flag=True)
def filter_command(path: str, out: str, success_only: bool, min_length: int | None, seed: int, force: bool) -> None:
    """Keep the episodes of PATH that succeed and/or are long enough."""
    from mango_data.curation.curate import filter_episodes

    _wrote(filter_episodes(path, out, success_only, min_length, seed, force), out)


COMMANDS = (split, merge, subsample, filter_command)
