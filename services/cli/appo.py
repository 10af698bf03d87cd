"""``corridor appo train | stop | export`` and ``corridor policies``: the APPO expert (Sample
Factory 2.1.1) and the registry of exported policies."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from services.cli.options import EvalSeed, Registry, fail
from services.errors import message

app = typer.Typer(help="Train the APPO expert with Sample Factory.", no_args_is_help=True)
policies_app = typer.Typer()


@app.command("train")
def appo_train(
    frames: Annotated[int, typer.Option(help="train until this many env frames (4 per agent step)")],
    out: Annotated[Path, typer.Option(help="Sample Factory train_dir")],
    resume: Annotated[bool, typer.Option(help="continue the experiment in --out")] = False,
    workers: Annotated[int, typer.Option(help="rollout worker processes")] = 2,
    envs_per_worker: Annotated[int, typer.Option(help="environments per worker (even)")] = 8,
    batch_size: Annotated[int, typer.Option(help="learner batch size")] = 1024,
    rollout: Annotated[int, typer.Option(help="rollout length")] = 32,
    save_every_sec: Annotated[int, typer.Option(help="periodic checkpoint interval")] = 120,
    device: Annotated[str, typer.Option(help="auto, cpu or gpu")] = "auto",
    seed: Annotated[Optional[int], typer.Option(help="Sample Factory seed")] = None,
) -> None:
    """Train APPO on doom_deadly_corridor with Sample Factory 2.1.1."""
    # lazy
    from workers.appo import AppoTrainConfig, train

    try:
        config = AppoTrainConfig(frames=frames, out=out, resume=resume, workers=workers,
                                 envs_per_worker=envs_per_worker, batch_size=batch_size, rollout=rollout,
                                 save_every_sec=save_every_sec, device=device, seed=seed)
        status = train(config)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        fail(str(exc), 2)
    raise typer.Exit(status)


@app.command("stop")
def appo_stop(
    out: Annotated[Path, typer.Option(help="the --out of the running training")],
    timeout: Annotated[float, typer.Option(help="seconds to wait for the final checkpoint")] = 120.0,
) -> None:
    """Stop a running training: final checkpoint, then no process left behind."""
    # lazy
    from workers.appo import stop

    try:
        clean = stop(out, timeout=timeout)
    except FileNotFoundError as exc:
        fail(str(exc), 2)
    typer.echo("stopped (final checkpoint saved)" if clean else "killed after the timeout (no final checkpoint)")
    if not clean:
        raise typer.Exit(1)


@app.command("export")
def appo_export(
    checkpoint: Annotated[Path, typer.Argument(help="Sample Factory checkpoint (.pth) inside an experiment's checkpoint_p0/")],
    name: Annotated[str, typer.Option(help="registry name (lower-case letters, digits, '_' and '-')")],
    episodes: Annotated[int, typer.Option(help="evaluation episodes for the card (>= 50 for a published card)")] = 50,
    seed: EvalSeed = 0,
    envs: Annotated[int, typer.Option(help="environments stepped together during evaluation")] = 8,
    registry: Registry = None,
) -> None:
    """Export a checkpoint as a policy (weights + config + card, no optimizer state) and evaluate it."""
    # lazy
    from workers.policy_registry import PolicyRegistry, export_checkpoint

    try:
        card = export_checkpoint(checkpoint, name, registry=PolicyRegistry(registry), episodes=episodes, seed=seed, num_envs=envs)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        fail(str(exc), 2)
    ev = card["evaluation"]
    typer.echo(f"exported {name}: {card['frames_trained']:,} frames, return {ev['return_mean']:.2f} ± {ev['return_std']:.2f} "
               f"over {ev['episodes']} episodes, vest {ev['vest_rate']:.0%}, sha256 {card['sha256'][:16]}…")


@policies_app.command("policies")
def policies(registry: Registry = None) -> None:
    """List exported policies with their evaluation."""
    # lazy
    from workers.policy_registry import PolicyRegistry

    reg = PolicyRegistry(registry)
    if not reg.root.is_dir():
        fail(f"{reg.root}: no such policy registry (a folder of exported policies, each with its card.json)", 2)
    if not reg.names():
        typer.echo(f"no exported policies in {reg.root}", err=True)
    try:
        cards = reg.cards()
    except ValueError as exc:  # a card that is not JSON, or lacks a field: named, not a traceback
        fail(message(exc), 2)
    for card in cards:
        ev = card["evaluation"]
        try:
            typer.echo(f"{card['name']:24s} {card['frames_trained']:>12,} frames   return {ev['return_mean']:6.2f} ± "
                       f"{ev['return_std']:5.2f} ({ev['episodes']} episodes)")
        except (KeyError, TypeError, ValueError) as exc:  # a card that lacks a field it prints, or holds text for a number
            fail(f"{reg.root / card['name'] / 'card.json'}: malformed policy card ({type(exc).__name__}: {exc})", 2)
