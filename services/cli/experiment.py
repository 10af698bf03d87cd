"""``corridor experiment data | run | status | report``: the Table 6.3 study of experiments/regimes.toml
(a regime's dataset, every run of an experiment, how far the study has come, the report from the
result files alone).

As ``rollout`` does, each command first builds and checks its request (the recipe file, the
dataset, the result files already there) and maps what is wrong with it to one line and exit code
2 (1 for a dataset that cannot be read); the work itself is outside that handler, so an error
there is not worded as a bad input."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from experiments.recipes import RECIPES
from services.cli.options import CheckpointEvery, EvalEnvs, NewDataset, Preset, RayAddress, Recipes, Registry, Results, fail
from services.errors import message

app = typer.Typer(help="The Table 6.3 study: data regimes, runs, report (the recipe file, default experiments/regimes.toml).",
                  no_args_is_help=True)


@app.command("data")
def experiment_data(
    regime: Annotated[str, typer.Argument(help="a regime of the recipe file (--recipes; see its [regimes.NAME] tables)")],
    out: NewDataset,
    address: RayAddress = None,
    registry: Registry = None,
    recipes: Recipes = None,
) -> None:
    """Make a regime's dataset with one command; its manifest records the recipe (same recipe, same manifest hash)."""
    # lazy
    from datasets import DatasetError, DatasetExists, TrajectoryDataset
    from experiments.recipes import regime as find_regime
    from workers.policy_registry import PolicyRegistry
    from workers.rollout_config import RolloutConfig

    try:
        r = find_regime(regime, recipes or RECIPES)
        config = RolloutConfig.from_knobs(out=out, steps=r.steps, policy=r.policy, workers=r.workers, envs_per_worker=r.envs_per_worker,
                                          seed=r.seed, address=address, episode_epsilons=r.episode_epsilons, recipe=r.recipe())
        reg = PolicyRegistry(registry)
        if r.policy != "random":
            reg.card(r.policy)
    except (ValueError, KeyError, OSError) as exc:
        fail(message(exc), 2)
    from workers.rollout import roll_out  # lazy: torch and Ray, once the recipe is known to be good

    try:
        result = roll_out(config, registry=reg)
        with TrajectoryDataset.open(out) as ds:
            digest = ds.manifest.sha256()
    except (ConnectionError, DatasetExists) as exc:  # --address: no cluster answers there; --out: a dataset already (before Ray)
        fail(str(exc), 2)
    except DatasetError as exc:
        fail(str(exc))
    typer.echo(f"regime {regime}: {result.episodes} episodes, {result.steps} steps -> {out} (manifest sha256 {digest})")


def _runner_config(name: str, data: Optional[Path], runs: Optional[Path], results: Path, recipes: Optional[Path], **kw):
    # lazy
    from experiments.recipes import experiment as find_experiment
    from experiments.report import one_experiment_folder
    from experiments.runner import RunnerConfig

    plan = find_experiment(name, recipes or RECIPES)
    if why := one_experiment_folder(results):
        raise ValueError(f"--results: {why}")
    return RunnerConfig(plan=plan, data=data, runs_dir=runs or Path("runs") / "experiments" / name,
                        results_dir=results / name, **kw)


ExperimentName = Annotated[str, typer.Argument(help="an experiment of the recipe file (--recipes; see its [experiments.NAME] tables)")]
Runs = Annotated[Optional[Path], typer.Option(help="checkpoints (default runs/experiments/<name>; not committed)")]
Combos = Annotated[Optional[str], typer.Option(
    help="run only these of the experiment's combinations, in this order: comma-separated VARIANT/PE, e.g. msat/standard,baseline/standard")]
Parallel = Annotated[Optional[int], typer.Option(
    help="runs at once here, each with cores/N torch threads (N > 1: Ray tasks on an embedded Ray); "
         "default: one per core as memory allows (measured fastest: 2 one-thread runs beat 1 two-thread run on 2 cores)")]


@app.command("run")
def experiment_run(
    name: ExperimentName,
    data: Annotated[Path, typer.Option(help="the regime's dataset (`corridor experiment data REGIME`)")],
    results: Results = Path("results"),
    runs: Runs = None,
    preset: Preset = "cpu",
    episodes: Annotated[int, typer.Option(help="paired evaluation episodes per run and target")] = 100,
    eval_workers: Annotated[int, typer.Option(help="processes playing evaluation episodes")] = 2,
    envs: EvalEnvs = 8,
    teacher: Annotated[Optional[str], typer.Option(help="exported APPO policy for the teacher row ('' for none)")] = "deadly-corridor-appo",
    registry: Registry = None,
    max_seeds: Annotated[Optional[int], typer.Option(help="run at most this many seeds now")] = None,
    checkpoint_every: CheckpointEvery = 300.0,
    recipes: Recipes = None,
    combos: Combos = None,
    parallel: Parallel = None,
    address: Annotated[Optional[str], typer.Option(help="run each training plus its evaluations as a Ray task on this cluster")] = None,
    threads: Annotated[Optional[int], typer.Option(help="torch threads (and Ray CPUs) per run (default: cores / --parallel)")] = None,
    gpus_per_run: Annotated[float, typer.Option(help="GPUs per Ray task where the cluster has them (0.5: two runs per GPU)")] = 0.0,
) -> None:
    """Train and evaluate every run of an experiment (resumable: stopped runs continue, finished ones are kept), then report."""
    # lazy
    from datasets import DatasetError
    from experiments.recipes import experiments
    from experiments.report import write_index
    from experiments.runner import ClusterCannotRun, default_parallel, prepare_experiment, run_experiment
    from experiments.runs import parse_combos

    try:
        config = _runner_config(name, data, runs, results, recipes, preset=preset, episodes=episodes, eval_workers=eval_workers,
                                envs=envs, teacher=teacher or None, registry=registry, max_seeds=max_seeds,
                                checkpoint_every=checkpoint_every, combos=parse_combos(combos),
                                parallel=parallel if parallel is not None else (1 if address else default_parallel()),
                                address=address, threads=threads, gpus_per_run=gpus_per_run)
        plans = experiments(recipes or RECIPES)
        prepared = prepare_experiment(config)  # the dataset, the result files and reference rows there, the teacher
    except (ValueError, KeyError, OSError) as exc:
        fail(message(exc), 2)
    except DatasetError as exc:
        fail(str(exc))
    try:
        outcome = run_experiment(config, on_event=lambda msg: typer.echo(msg), prepared=prepared)
    except (ConnectionError, ClusterCannotRun) as exc:  # --address: no running cluster there, or one without the GPUs asked for
        fail(message(exc), 2)
    try:
        write_index(results, plans)
    except ValueError as exc:  # another experiment's result file is damaged: named, and no report is rewritten
        fail(message(exc), 2)
    typer.echo((results / name / "report.md").read_text())
    if outcome["failed"]:
        fail(f"{len(outcome['failed'])} run(s) failed: " + "; ".join(f"{k}: {v}" for k, v in outcome["failed"].items()))
    if outcome["stopped"]:
        raise typer.Exit(130)


@app.command("status")
def experiment_status(
    name: Annotated[Optional[str], typer.Argument(help="one experiment (default: every experiment of the recipe file)")] = None,
    results: Results = Path("results"),
    runs: Annotated[Optional[Path], typer.Option(help="checkpoints root (default runs/experiments; a run's folder is <runs>/<name>/<run>)")] = None,
    preset: Preset = "cpu",
    parallel: Annotated[int, typer.Option(min=1, help="runs at once, for the time left")] = 1,
    recipes: Recipes = None,
    data: Annotated[Optional[Path], typer.Option(help="the regime's dataset, for the runs' length where no result of "
                                                      "the regime says it yet, and the one the results must come from "
                                                      "(one experiment only)")] = None,
) -> None:
    """Runs done, running (with their step) and missing; seconds per step measured on this machine; the time left."""
    # lazy
    from datasets import DatasetError
    from datasets.manifest import Manifest
    from experiments.recipes import experiment as find_experiment
    from experiments.recipes import experiments
    from experiments.status import experiment_status as status_of
    from experiments.status import format_status

    try:
        plans = [find_experiment(name, recipes or RECIPES)] if name else list(experiments(recipes or RECIPES).values())
        if data is not None and len(plans) != 1:
            raise ValueError("--data is one regime's dataset: name the experiment too")
        manifest = Manifest.load(data) if data is not None else None
        for plan in plans:
            status = status_of(plan, results / plan.name, (runs or Path("runs") / "experiments") / plan.name, preset=preset,
                               parallel=parallel, dataset_steps=manifest.total_steps if manifest else None,
                               manifest_sha256=manifest.sha256() if manifest else None)
            typer.echo(format_status(status) + "\n")
    except (ValueError, KeyError, OSError) as exc:
        fail(message(exc), 2)
    except DatasetError as exc:  # as every command words a dataset it cannot read: exit code 1
        fail(str(exc))


@app.command("report")
def experiment_report(
    results: Results = Path("results"),
    recipes: Recipes = None,
) -> None:
    """Rebuild every experiment's report and results/README.md from the committed result files alone."""
    # lazy
    from experiments.recipes import experiments
    from experiments.report import write_index

    if not results.is_dir():
        fail(f"{results}: no such results folder (it holds <experiment>/runs/*.json)", 2)
    try:
        index = write_index(results, experiments(recipes or RECIPES))
    except (ValueError, KeyError) as exc:
        fail(message(exc), 2)
    typer.echo(index.read_text())
