"""What several ``corridor`` commands share: option types written once (``Annotated`` aliases),
the choices each option offers, and how a command fails.

The choices come from the package that owns them (codecs from ``datasets.schema``, sampler modes
from ``datasets.sampler``, variants, PE modes, presets, bf16 modes, warmup units and devices from
``training.config``, the expert's inference modes from ``workers.policy_knobs``), so a new tokeniser or codec shows up here without an edit. Importing those
constants costs numpy and h5py (~0.1 s), not torch.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from datasets.sampler import SAMPLER_MODES
from datasets.schema import CODECS
from training.config import BF16_MODES, DEVICES, PE_MODES, PRESETS, VARIANTS, WARMUP_UNITS, given_target_rtg
from workers.policy_knobs import INFERENCE_MODES

Codec = Literal[CODECS]  # type: ignore[valid-type]
Variant = Literal[VARIANTS]  # type: ignore[valid-type]
PeMode = Literal[PE_MODES]  # type: ignore[valid-type]
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
Bf16Mode = Literal[BF16_MODES]  # type: ignore[valid-type]
WarmupUnit = Literal[WARMUP_UNITS]  # type: ignore[valid-type]
SamplerMode = Literal[SAMPLER_MODES]  # type: ignore[valid-type]
Device = Literal[DEVICES]  # type: ignore[valid-type]
InferenceMode = Literal[INFERENCE_MODES]  # type: ignore[valid-type]

# paths
Registry = Annotated[Optional[Path], typer.Option(help="policy registry directory (default: CORRIDOR_POLICY_REGISTRY or the committed models/policies)")]
Home = Annotated[Optional[Path], typer.Option(
    help="the server's data root: datasets/, models/, the database (default: CORRIDOR_HOME or ./var)")]
Recipes = Annotated[Optional[Path], typer.Option(help="recipe file (default experiments/regimes.toml)")]
DatasetDir = Annotated[Path, typer.Argument(help="dataset directory (holds manifest.json)")]
NewDataset = Annotated[Path, typer.Option(help="dataset directory to create")]
Results = Annotated[Path, typer.Option(help="results root: one JSON per run under <results>/<experiment>/runs/")]

# playing episodes
RayAddress = Annotated[Optional[str], typer.Option(help="join this Ray cluster instead of starting a local one")]
Greedy = Annotated[bool, typer.Option(help="argmax sub-actions instead of sampling")]
Episodes = Annotated[int, typer.Option(min=1, help="episodes to play")]
EvalSeed = Annotated[int, typer.Option(help="evaluation seed (fixes every episode's engine seed; "
                                            "the same episodes as `corridor eval --seed`)")]
EvalEnvs = Annotated[int, typer.Option(min=1, help="environments stepped together per evaluation process")]


def _target_rtg(value: str) -> str:
    try:
        given_target_rtg(value)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    return value


TargetRtg = Annotated[str, typer.Option(callback=_target_rtg, help="initial return-to-go, or 'auto' (the training data's best return)")]

# training
Preset = Annotated[PresetName, typer.Option(help="hyperparameter preset (README: Decision Transformers)")]


def _finite(value: float) -> float:
    """NaN passes Click's bounds (every comparison with it is false), infinity a lower one: refused here."""
    if not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


CheckpointEvery = Annotated[float, typer.Option(min=0, callback=_finite,
                                                help="seconds of wall time between training checkpoints (0: epoch ends only)")]


def fail(message: str, code: int = 1) -> None:
    """Print the message in red on stderr and exit with ``code`` (2: bad input)."""
    typer.secho(message, fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def floats(text: str | None, flag: str) -> tuple[float, ...]:
    """'0,0.25,1' -> (0.0, 0.25, 1.0); a bad item is refused naming the flag."""
    if not text:
        return ()
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated numbers, got {text!r}") from None
