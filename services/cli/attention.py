"""``corridor attention`` and ``corridor attention compare``: look inside a Decision Transformer
(value contributions, attention rollout, heatmaps) and put several side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from services.cli.options import EvalSeed, Home, Registry, TargetRtg, fail
from services.errors import message

app = typer.Typer(help="Look inside a Decision Transformer: value contributions, attention rollout, heatmaps.",
                  invoke_without_command=True)


def _home() -> Path:
    """CORRIDOR_HOME, as the server reads it; a bad setting exits naming it (not as a bad model)."""
    from services.settings import load_settings  # lazy

    try:
        return load_settings().home
    except ValueError as exc:
        fail(str(exc), 2)


def _decision_transformer(model: str, home: Optional[Path], registry: Optional[Path], target_rtg: str):
    """(run directory, name, target) of a Decision Transformer given as a run, its model.pt or a
    model name the server's catalog knows; exits naming the problem otherwise."""
    # lazy
    from services.policy_factory import DT, resolve

    path = Path(model)
    try:
        if path.exists() or "/" in model:
            source, facts = resolve(model, seed=0, greedy=True, target_rtg=target_rtg, registry=registry)
            name = facts.get("model", path.name)
        else:
            from services.catalog import Catalog

            source, facts = Catalog(home if home is not None else _home(), registry).source(model, target_rtg=target_rtg)
            name = model
    except (KeyError, ValueError, FileNotFoundError) as exc:
        fail(message(exc) + " (a model is a training run directory, its model.pt, or a model name in CORRIDOR_HOME)", 2)
    if source.kind != DT:
        fail(f"{model!r} is {facts.get('kind', source.kind)}: it has no attention to analyse; give a Decision Transformer", 2)
    return Path(source.name), name, float(source.target_rtg)


@app.callback()
def attention(
    ctx: typer.Context,
    model: Annotated[Optional[str], typer.Option(help="a training run directory, its model.pt, or a model name (CORRIDOR_HOME)")] = None,
    out: Annotated[Optional[Path], typer.Option(help="directory to write the analysis to")] = None,
    episodes: Annotated[int, typer.Option(help="seeded episodes to play and analyse")] = 2,
    seed: EvalSeed = 0,
    target_rtg: TargetRtg = "auto",
    heatmap_steps: Annotated[int, typer.Option(help="steps of the last context shown in the heatmaps (at most the context)")] = 4,
    home: Home = None,
    registry: Registry = None,
) -> None:
    """Play seeded episodes and write value contributions, attention rollout and heatmaps (JSON and PNG)."""
    if ctx.invoked_subcommand is not None:
        return
    if model is None or out is None:
        fail("give --model and --out (or the subcommand `compare`; see --help)", 2)
    # lazy
    from training.attention_figures import AttentionConfig, analyse, check_output_directory
    from workers.evaluation import evaluate

    try:
        check_output_directory(out)  # before the model is loaded
    except FileExistsError as exc:
        fail(str(exc), 2)
    run_dir, name, target = _decision_transformer(model, home, registry, target_rtg)
    try:
        summary = analyse(AttentionConfig(run_dir, name, out, target, episodes=episodes, seed=seed, heatmap_steps=heatmap_steps),
                          play=evaluate)
    except (ValueError, FileExistsError) as exc:
        fail(message(exc), 2)
    for ep in summary["episodes"]:
        typer.echo(f"episode {ep['episode']}: return {ep['return']:.2f}, {ep['length']} steps, {ep['outcome']}")
    rollout = dict(zip(summary["types"], summary["rollout"]["values"]))
    typer.echo(f"{name} ({summary['variant']}/{summary['pe']}), rollout by token type: "
               + ", ".join(f"{k} {v:.2f}" for k, v in rollout.items()) + f" -> {out}")


@app.command("compare")
def attention_compare(
    analyses: Annotated[list[Path], typer.Argument(help="analysis directories written by `corridor attention --out`")],
    out: Annotated[Path, typer.Option(help="directory for the side-by-side figures")],
) -> None:
    """Baseline, MAT and M-SAT side by side: one figure per measure (action tokens summed)."""
    # lazy
    from training.attention_figures import compare

    try:
        result = compare(analyses, out)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        fail(str(exc), 2)
    typer.echo(f"compared {', '.join(result['models'])} -> {out}")
