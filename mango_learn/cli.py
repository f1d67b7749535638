"""`mango-learn`: training and evaluation (the commands arrive with the learner)."""

import click

from mango_learn import __version__


@click.group()
@click.version_option(__version__, prog_name="mango-learn")
def cli() -> None:
    """Train and evaluate goal-conditioned multi-agent baselines on Mango datasets."""


def main() -> None:
    cli(prog_name="mango-learn")
