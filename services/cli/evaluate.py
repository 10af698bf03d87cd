"""``corridor eval``: play a Decision Transformer, the APPO expert or the random policy in the real
environment, optionally keeping the first episodes as videos."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from services.cli.options import EvalEnvs, EvalSeed, Episodes, Greedy, Registry, TargetRtg, fail
from services.errors import message
from services.limits import machine_cores

app = typer.Typer()


@app.command("eval")
def eval_cmd(
    model: Annotated[str, typer.Option(help="a training run directory, 'random', or an exported APPO policy name")],
    episodes: Episodes = 100,
    target_rtg: TargetRtg = "auto",
    seed: EvalSeed = 0,
    workers: Annotated[int, typer.Option(min=1, help="processes playing episodes in parallel (up to the core count)")] = 1,
    envs: EvalEnvs = 8,
    greedy: Greedy = False,
    out: Annotated[Optional[Path], typer.Option(help="write the JSON result here too")] = None,
    registry: Registry = None,
    summary: Annotated[bool, typer.Option(help="print one line instead of the JSON")] = False,
    record: Annotated[int, typer.Option(help="keep the first K episodes as videos (step, sub-actions, running return)")] = 0,
    record_to: Annotated[Path, typer.Option(help="directory for the videos of --record")] = Path("replays"),
) -> None:
    """Play a Decision Transformer, the APPO expert or the random policy in the real environment (JSON result)."""
    # lazy
    from services.policy_factory import resolve

    if not 0 <= record <= episodes:
        fail(f"--record must be between 0 and the {episodes} episodes, got {record}", 2)
    if out is not None:  # found out before the episodes are played, not after
        why = ("a directory" if out.is_dir() else "its directory does not exist" if not out.parent.is_dir()
               else "its directory is not writable" if not os.access(out.parent, os.W_OK) else None)
        if why:
            fail(f"--out {out}: {why}; give a file in an existing directory this user may write", 2)
    if record and record_to.exists() and not record_to.is_dir():
        fail(f"--record-to {record_to}: a file, not a directory; give a directory for the videos", 2)
    try:
        source, extra = resolve(model, seed=seed, greedy=greedy, target_rtg=target_rtg, registry=registry)
        from workers.evaluation import evaluate_parallel  # lazy: torch and ViZDoom, once the model is known

        result = evaluate_parallel(source, episodes, seed=seed, workers=min(workers, machine_cores()), num_envs=envs,
                                   record=record)
    except KeyError as exc:  # no such model
        fail(message(exc) + " (a model is a training run directory, 'random' or an exported policy name)", 2)
    except ValueError as exc:
        fail(message(exc), 2)
    if record:
        from workers.replay import write_recordings  # lazy

        extra["recordings"] = [str(record_to / name) for name in write_recordings(result.recordings, record_to)]
    text = json.dumps({**result.to_json(), **extra, "greedy": greedy}, indent=2)
    if out is not None:
        out.write_text(text)
    if summary:
        typer.echo(f"{result.policy_id:28s} return {result.mean:6.2f} ± {result.std:5.2f} over {result.episodes} episodes, "
                   f"vest reached {result.vest_rate:.0%}")
    else:
        typer.echo(text)
