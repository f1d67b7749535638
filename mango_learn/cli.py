"""`mango-learn`: the command line. Each command parses, calls one library function and prints."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import click

from mango_data import numbers
from mango_data.cli_support import MangoGroup, ProgressBar, TrainingBar, quiet_option, require
from mango_data.errors import MangoError
from mango_data.numbers import COUNT, NON_NEGATIVE, POSITIVE, SEED
from mango_learn import ExpertConfig, TrainConfig
from mango_learn.version import __version__


def _default(name: str, settings: type = TrainConfig) -> str:
    """The default of a settings field (``TrainConfig``'s, or ``settings``'s) for a help text (1,000,000 for
    1000000)."""
    value = settings.default(name)
    return f"{value:,}" if isinstance(value, int) and value >= 10_000 else str(value)


def per_algorithm_default(field: str) -> str:
    """Each algorithm's default of its Config ``field``, grouped by value: ``0.0003 (gcmbc, icrl, ...), 0.0005
    (gcomiga)``, read from the agents' Configs (``AlgorithmDefaultOption``, when a help text is shown)."""
    import mango_learn

    try:
        registry = mango_learn.agents.AGENTS
    except ImportError:  # a data-only install: no torch, so no agents to ask
        return "its Config's"
    by_value: dict[str, list[str]] = {}
    for name, agent in registry.items():
        by_value.setdefault(f"{getattr(agent.Config, field):g}", []).append(name)
    return ", ".join(f"{value} ({', '.join(names)})" for value, names in by_value.items())


class AlgorithmDefaultOption(click.Option):
    """An option whose default is the algorithm's own (a field of its Config): the help text ends with each
    algorithm's value, read from the Configs when the help is shown, never restated here."""

    def __init__(self, *args, config_field: str, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.config_field = config_field

    def get_help_record(self, ctx: click.Context) -> tuple[str, str] | None:
        record = super().get_help_record(ctx)
        if record is None:
            return None
        defaults = per_algorithm_default(self.config_field)
        return record[0], f"{record[1]} [default: the algorithm's Config.{self.config_field}: {defaults}]"


@click.group(cls=MangoGroup)
@click.version_option(__version__, prog_name="mango-learn")
def cli() -> None:
    """Train and evaluate goal-conditioned multi-agent baselines on Mango datasets."""


@cli.command()
@click.argument("algo")
@click.argument("dataset", required=False)
@click.option("--out", "-o", required=True, help="Run directory.")
@click.option("--steps", type=COUNT, help=f"Gradient steps in all [default: {_default('steps')}].")
@click.option("--batch-size", type=COUNT,
              help=f"Rows per batch [default: {_default('batch_size')}, or the algorithm's own: its Config.train].")
@click.option("--hidden", help="MLP widths, e.g. 512,512,512.")
@click.option("--lr", type=POSITIVE, cls=AlgorithmDefaultOption, config_field="lr", help="Adam learning rate.")
@click.option("--seed", type=SEED, help=f"Seed [default: {_default('seed')}].")
@click.option("--device", type=click.Choice(TrainConfig.choices("device")), help=f"[default: {_default('device')}]")
@click.option("--precision", type=click.Choice(TrainConfig.choices("precision")),
              help=f"bf16 autocast [default: {_default('precision')}].")
@click.option("--goals", type=click.Choice(["relabel", "stored"]), help="Relabel each batch, or the shards' goals.")
@click.option("--log-every", type=COUNT, help=f"Log metrics every N steps [default: {_default('log_every')}].")
@click.option("--checkpoint-every", type=COUNT,
              help=f"Keep a checkpoint every N steps [default: {_default('checkpoint_every')}].")
@click.option("--eval-every", type=NON_NEGATIVE, help="Evaluate in the simulator every N steps [default: never].")
@click.option("--eval-episodes", type=COUNT,
              help=f"Episodes per task in those evaluations [default: {_default('eval_episodes')}].")
@click.option("--threads", type=numbers.Integer(0, 4096),
              help="torch threads [default: 0, one per CPU that other processes leave free when the run starts; "
                   "recorded, a resume keeps it].")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Any agent/sampler/train field.")
@click.option("--resume", is_flag=True, help="Continue the run at --out to --steps.")
@click.option("--force", is_flag=True, help="Replace an existing run at --out.")
@quiet_option
def fit(algo, dataset, out, steps, batch_size, hidden, lr, seed, device, precision, goals, log_every,
        checkpoint_every, eval_every, eval_episodes, threads, sets, resume, force, quiet) -> None:  # fmt: skip
    """Train ALGO on the Mango dataset DATASET into the run directory --out.

    ALGO: gcmbc, icrl, ihiql, hiql-ctde, gcomiga, gcomar, igcivl or gcivl-ctde."""
    require("learn", *(("sim",) if eval_every else ()))
    from mango_learn import fit as run_fit
    from mango_learn import parse_sets

    overrides = parse_sets(sets)
    for key, value in (("hidden", hidden), ("lr", lr), ("goals", goals)):
        if value is not None:
            overrides[key] = str(value)
    given = dict(batch_size=batch_size, seed=seed, device=device, precision=precision, log_every=log_every,
                 checkpoint_every=checkpoint_every, eval_every=eval_every, eval_episodes=eval_episodes,
                 threads=threads)  # fmt: skip
    train = {k: v for k, v in given.items() if v is not None}
    if not resume and dataset is None:
        raise MangoError("give the DATASET to train on (or --resume an existing run)")
    bar = TrainingBar(quiet=quiet)
    try:
        run = run_fit(algo, dataset or "", out, steps=steps, resume_run=resume, force=force, sets=overrides,
                      progress=bar, announce=lambda text: click.echo(text, err=True), words="cli", **train)  # fmt: skip
    finally:
        bar.close()
    click.echo(f"trained {run.config.algo} to step {run.step} in {out} "
               f"(dataset {run.dataset['name']}, {run.dataset['content_sha256'][:12]}…)")  # fmt: skip


@cli.command("eval")
@click.argument("run")
@click.option("--env", "env_id", help="Simulator id [default: the run's dataset's, e.g. antmaze-large-v0].")
@click.option("--tasks", default="1,2,3,4,5", show_default=True, help="Task ids to evaluate.")
@click.option("--episodes", type=COUNT, default=50, show_default=True, help="Episodes per task.")
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--out", help="Write the result here as JSON.")
@click.option("--video", help="Also render one unscored episode per task into this directory (task-<k>.gif).")
@click.option("--demos", help="Manipulation runs: held-out demonstrations (FILE.h5 + .json) giving seeds and goals.")
@click.option("--workers", type=numbers.Integer(1, 256), default=1, show_default=True,
              help="Simulator processes the episodes are split over (the result does not depend on it).")
@click.option("--max-steps", type=COUNT,
              help="Manipulation runs: steps per episode [default: twice its demonstration's, at most the limit].")
@click.option("--goal-stages", metavar="SPEC",
              help="Manipulation runs: feed each demonstration's goal stages one after another (the paper's "
                   "multi-goal evaluation), spelled as for convert: 'success' (five equal steps to its success "
                   "frame), 'success:0.5,1', '0.2,0.4,0.6,0.8,1' [default: its success frame alone].")
@click.option("--threads", type=numbers.Integer(0, 4096), default=0, show_default=True,
              help="torch threads of the policy; 0: one per CPU that other processes leave free (mango_learn.threads).")
@quiet_option
def evaluate(run: str, env_id: str | None, tasks: str, episodes: int, seed: int, out: str | None,
             video: str | None, demos: str | None, workers: int, max_steps: int | None, goal_stages: str | None,
             threads: int, quiet: bool) -> None:  # fmt: skip
    """Evaluate RUN in the simulator and print the success rates: a locomotion run on each task's goal (OGBench's
    protocol), a manipulation run closed loop on held-out demonstrations' goals (--demos; docs/evaluation.md)."""
    require("learn", "maniskill" if demos or _is_manipulation_run(run) else "sim")
    from mango_learn import evaluate as run_eval

    task_ids = tuple(numbers.parse_int(t, f"--tasks {tasks!r}", 1, 1 << 20) for t in tasks.split(",") if t.strip())
    if not task_ids or len(set(task_ids)) != len(task_ids):
        raise MangoError(f"--tasks {tasks!r}: expected distinct comma-separated task ids, e.g. 1,2,3,4,5")
    bar = ProgressBar("evaluating", "episodes", quiet=quiet)
    try:
        result = run_eval(run, env_id, task_ids, episodes, seed, out, progress=bar, video=video, demos=demos,
                          workers=workers, max_steps=max_steps, goal_stages=goal_stages,
                          threads=threads)  # fmt: skip
    finally:
        bar.close()
    for t in result["tasks"]:
        distance = "" if math.isnan(t["final_distance"]) else f", final distance to goal {t['final_distance']:.2f}"
        click.echo(f"task {t['task_id']}: success {t['success']:.3f} over {t['episodes']} episodes, "
                   f"mean length {t['mean_length']:.1f}{distance}")  # fmt: skip
    matching = result.get("scenes_matching_demos")
    if matching is not None and matching < 1.0:
        click.echo(f"warning: {1 - matching:.0%} of the resets did not show their demonstration's first frame: those "
                   "episodes' goals come from another scene (docs/evaluation.md, 'Scenes')", err=True)  # fmt: skip
    if result.get("goal_stages"):
        click.echo(f"goal stages reached {result['goals_reached']:.3f} (fraction of the "
                   f"{len(result['goal_stages']['fractions'])} per episode, pursued one after another)")  # fmt: skip
    click.echo(f"overall success {result['overall_success']:.3f} on {result['env']} ({result['algo']}, step "
               f"{result['step']}, {result['wall_s']:.1f}s, {result['threads']} torch "
               f"thread{'s' * (result['threads'] != 1)})")  # fmt: skip


def _is_manipulation_run(run: str) -> bool:
    """Whether RUN was trained on a manipulation dataset (its ``config.json`` records a per-robot dataset), so that
    its evaluation needs ManiSkill (the maniskill extra), not OGBench's simulators; read without importing torch.
    False where the config cannot be read: ``eval`` then says why, once the extras are there."""
    from mango_data import files
    from mango_data.factorization import PER_ROBOT

    try:
        config = files.read_json(Path(run) / "config.json", "run config", limit=16 << 20)
    except (MangoError, OSError, ValueError):
        return False
    dataset = config.get("dataset") if isinstance(config, dict) else None
    return isinstance(dataset, dict) and dataset.get("factorization") == PER_ROBOT


@cli.command()
@click.argument("runs", nargs=-1, required=True)
@click.option("--out", help="Write the table: .md (the paper's layout) or .csv.")
@click.option("--plot", "plot_path", help="Draw per-goal success bars to this .png.")
def report(runs: tuple[str, ...], out: str | None, plot_path: str | None) -> None:
    """Aggregate the latest evaluations of RUNS (mean ± std over seeds, per goal and overall) and print the table."""
    from mango_learn.report import report as run_report

    click.echo(run_report(list(runs), out, plot_path))


@cli.command()
@click.argument("spec")
@click.option("--executor", type=click.Choice(["ray", "serial"]), default="ray", show_default=True,
              help="Ray (local, or the spec's [ray] address) or one run after another in this process.")
@click.option("--address", help="Ray cluster address (overrides the spec's [ray] address).")
@click.option("--dry-run", is_flag=True, help="List the runs and whether each is new, partial or finished.")
def sweep(spec: str, executor: str, address: str | None, dry_run: bool) -> None:
    """Train and evaluate every task × algorithm × seed of the sweep SPEC (TOML), skipping finished runs, then
    print the report (also written to <out>/report.md)."""
    require("learn", "sim", *(("ray",) if executor == "ray" and not dry_run else ()))
    from dataclasses import replace

    from mango_learn.sweep import load_spec, status
    from mango_learn.sweep import sweep as run_sweep

    plan = load_spec(spec)
    if address:
        plan = replace(plan, address=address)
    if dry_run:
        for run in plan.runs:
            click.echo(f"{status(run):8} {run.task} {run.algo} seed {run.seed} -> {run.out}")
        return
    summaries, table = run_sweep(plan, executor)
    click.echo(table)
    failed = [s for s in summaries if s["status"] == "failed"]
    counts = {k: sum(s["status"] == k for s in summaries) for k in ("done", "skipped", "failed")}
    click.echo(f"{len(summaries)} runs: {counts['done']} trained, {counts['skipped']} already finished, "
               f"{counts['failed']} failed; report in {plan.out / 'report.md'}")  # fmt: skip
    if failed:
        sys.exit(1)


@cli.group()
def expert() -> None:
    """The directional ant expert that collects OGBench-style ant data (SAC on online-ant-xy-v0)."""


@expert.command("train")
@click.option("--env", "env_id", default=ExpertConfig.default("env"), show_default=True, help="Online environment.")
@click.option("--steps", type=COUNT,
              help=f"Environment steps, one SAC update each [default: {_default('steps', ExpertConfig)}].")
@click.option("--out", "-o", required=True, help="Run directory (expert.pt is written there).")
@click.option("--seed", type=SEED, help=f"Seed [default: {_default('seed', ExpertConfig)}].")
@click.option("--envs", type=COUNT, help=f"Environments stepped together [default: {_default('envs', ExpertConfig)}].")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Any expert or SAC config field.")
@click.option("--resume", is_flag=True, help="Continue the run at --out from its checkpoint (to --steps).")
@click.option("--force", is_flag=True, help="Replace an existing run at --out.")
@quiet_option
def expert_train(env_id, steps, out, seed, envs, sets, resume, force, quiet) -> None:  # fmt: skip
    """Train the ant expert with SAC (OGBench's main_sac.py recipe) into --out."""
    require("learn", "sim")
    from mango_learn import parse_sets
    from mango_learn.expert import parse_config, train_expert

    given = {k: v for k, v in dict(env=env_id, steps=steps, seed=seed, envs=envs).items() if v is not None}
    config, sac = parse_config(parse_sets(sets), ExpertConfig(**given))
    bar = TrainingBar("training the expert", quiet=quiet)
    try:
        run = train_expert(out, config if (steps is not None or not resume) else None, sac, resume=resume,
                           force=force, progress=bar)
    finally:
        bar.close()
    click.echo(f"trained the expert to step {run.step} in {out} (expert weights: {out}/expert.pt)")


def main() -> None:
    cli(prog_name="mango-learn")


if __name__ == "__main__":
    main()
