"""The runs of an experiment's plan and what their result files say: one place for the runner, its
status and its report.

A run is a (variant, PE, seed) of the plan (``planned_runs``, seed-major; ``parse_combos`` reads a
``--combos`` subset) with the return-to-go targets it is evaluated at (``targets_for``). Its result
file, ``results/<experiment>/runs/<name>.json``, is read by ``read_result`` (a damaged file or a
missing field is a ValueError naming the file and the field) and counts for a request only if it was
made by the same one (``check_result``: experiment, dataset manifest, preset, training config,
evaluation episodes; a mismatch is a ValueError naming the file and the field, old against new).
It is done once it holds every target's evaluation (``is_done``), and it records what the run's
steps cost (``seconds_per_step``). Reference rows (``reference/<label>.json``) are read by
``read_reference``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from pathlib import Path

from experiments.recipes import ExperimentPlan
from training.progress import cpu_seconds_per_step

BEST = "best"  # the target label of "the training data's best episode return"
PROGRESS_FILE = "progress.json"  # in a run's checkpoint folder, rewritten while it trains


def parse_combos(text: str | None) -> tuple[tuple[str, str], ...] | None:
    """'msat/standard,baseline/none' -> (('msat', 'standard'), ('baseline', 'none'))."""
    if not text:
        return None
    out = []
    for item in text.split(","):
        variant, sep, pe = item.strip().partition("/")
        if not sep or not variant or not pe:
            raise ValueError(f"--combos takes comma-separated VARIANT/PE pairs such as msat/standard, got {item.strip()!r}")
        out.append((variant, pe))
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One planned run: a (variant, pe, seed) and the targets it is evaluated at."""
    name: str
    variant: str
    pe: str
    seed: int
    targets: tuple[tuple[str, float], ...]


def run_name(variant: str, pe: str, seed: int) -> str:
    return f"{variant}__{pe}__{seed}"


def targets_for(plan: ExperimentPlan, variant: str, pe: str, seed: int, best: float) -> dict[str, float]:
    """Label -> initial return-to-go: the data's best, the plan's extra targets, and on seed 0 PE
    runs of the three tokenisers the return-conditioning targets."""
    out = {BEST: best}
    for t in plan.extra_targets:
        out[f"{t:g}"] = t
    if seed == 0 and pe == "standard":
        for t in plan.conditioning_targets:
            out[f"{t:g}"] = t
    return out


def planned_runs(plan: ExperimentPlan, best: float = math.nan, combos=None, max_seeds: int | None = None) -> list[RunSpec]:
    """Every run of the plan (or of ``combos``, in their order), seed-major."""
    seeds = plan.seeds if max_seeds is None else min(plan.seeds, max_seeds)
    return [RunSpec(run_name(v, pe, seed), v, pe, seed, tuple(targets_for(plan, v, pe, seed, best).items()))
            for seed in range(seeds) for v, pe in (combos or plan.combos)]


RESULT_FIELDS = ("experiment", "variant", "pe", "train_seed", "preset", "config", "dataset", "evaluations", "curve")
EVALUATION_FIELDS = ("episodes", "returns", "outcomes", "seeds", "target_rtg")
REFERENCE_FIELDS = ("policy_id", "episodes", "return_mean", "return_std", "vest_rate", "returns")


def _read_object(path: Path, what: str, fields: tuple[str, ...]) -> dict:
    try:
        obj = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a readable {what} ({exc})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a {what} (a JSON object), got {type(obj).__name__}")
    missing = [k for k in fields if k not in obj]
    if missing:
        raise ValueError(f"{path}: no field {', '.join(missing)} (a {what} has {', '.join(fields)})")
    return obj


def read_result(path: Path) -> dict:
    """A run's result file, with the fields the runner, the status and the report read; ValueError
    naming the file and the field when it is not valid JSON or lacks one."""
    result = _read_object(path, "result file", RESULT_FIELDS)
    if not isinstance(result["dataset"], dict) or "manifest_sha256" not in result["dataset"]:
        raise ValueError(f"{path}: no field dataset.manifest_sha256")
    if not isinstance(result["config"], dict) or not isinstance(result["config"].get("model"), dict):
        raise ValueError(f"{path}: no field config.model")
    if not isinstance(result["evaluations"], dict):
        raise ValueError(f"{path}: evaluations must map each target to its evaluation, got {result['evaluations']!r}")
    for label, ev in result["evaluations"].items():
        missing = [k for k in EVALUATION_FIELDS if k not in ev] if isinstance(ev, dict) else list(EVALUATION_FIELDS)
        if missing:
            raise ValueError(f"{path}: no field evaluations.{label}.{missing[0]}")
    curve = result["curve"]
    if not isinstance(curve, list) or not curve or not all(isinstance(p, list) and len(p) == 2 for p in curve):
        raise ValueError(f"{path}: curve must be a non-empty list of [step, loss] pairs")
    return result


def read_reference(path: Path) -> dict:
    """A reference row (the teacher, the random floor); ValueError naming the file and the field."""
    return _read_object(path, "reference row", REFERENCE_FIELDS)


@dataclasses.dataclass(frozen=True)
class ResultRequest:
    """What a result file must have been made with to count for a request. ``None``: not known to
    this request (``experiment status`` without ``--data`` knows no dataset, nor the episodes)."""
    experiment: str
    preset: str
    overrides: tuple[tuple[str, object], ...] = ()
    manifest_sha256: str | None = None
    episodes: int | None = None
    asked: str = "requested"
    """how the message names the new side: 'requested', or the file it is compared with"""
    hint: str = ": that result belongs to another request (run with its settings, or use another --results)"


def _config_fields(result: dict, requested: dict) -> dict:
    """The recorded config as the requested one's fields: a field the result does not record (added
    to the config since) takes that field's default, and a grouped run's groups are the ones asked
    for ('auto'), not the ones training read from the data. A recorded setting the config no longer
    has is not compared."""
    from training.config import ModelConfig, TrainConfig

    recorded = dict(result["config"])
    model = dict(recorded.pop("model"))
    if "groups_requested" in result:
        model["groups"] = result["groups_requested"]
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    model_defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    out = {f"config.{k}": recorded.get(k, defaults.get(k)) for k in requested if k != "model"}
    out.update({f"config.model.{k}": model.get(k, model_defaults.get(k)) for k in requested["model"]})
    return out


def check_result(path: Path, result: dict, spec: RunSpec, request: ResultRequest) -> None:
    """Refuse a result file that another request made (other data, preset, config or episode count),
    naming the file and the first differing field, old against new: mixed in, it would be reported
    as a run of this one."""
    from training.config import preset_config

    try:
        cfg = preset_config(request.preset, variant=spec.variant, pe=spec.pe, seed=spec.seed, **dict(request.overrides))
    except ValueError as exc:  # a run of a variant or PE mode that is not there, or a preset the overrides do not fit
        raise ValueError(f"{path}: {exc}") from None
    requested = json.loads(json.dumps(dataclasses.asdict(cfg)))  # tuples as lists, as the result file has them
    want = {"experiment": request.experiment, "dataset.manifest_sha256": request.manifest_sha256, "preset": request.preset}
    got = {"experiment": result["experiment"], "dataset.manifest_sha256": result["dataset"]["manifest_sha256"],
           "preset": result["preset"]}
    flat = {f"config.{k}": v for k, v in requested.items() if k != "model"}
    flat.update({f"config.model.{k}": v for k, v in requested["model"].items()})
    want.update(flat)
    got.update(_config_fields(result, requested))
    for label, ev in result["evaluations"].items():
        want[f"evaluations.{label}.episodes"], got[f"evaluations.{label}.episodes"] = request.episodes, ev["episodes"]
    for field, new in want.items():
        old = got.get(field)
        if new is not None and old != new:
            raise ValueError(f"{path}: {field} is {old!r} there, {new!r} {request.asked}{request.hint}")


def is_done(result: dict | None, spec: RunSpec) -> bool:
    return result is not None and {label for label, _ in spec.targets} <= set(result["evaluations"])


def seconds_per_step(result: dict) -> tuple[float | None, bool]:
    """What an optimizer step of a finished run cost on its machine, and whether that is CPU time:
    its training process's CPU seconds per thread per step where the result records them (time the
    run spent paused, as a study lane is while the test suite runs, is not in it), else wall seconds
    per step (older results: pauses included, so an overestimate)."""
    if not result.get("curve"):
        return None, False
    steps = result["curve"][-1][0]
    if result.get("train_cpu_s"):
        return cpu_seconds_per_step(result["train_cpu_s"], (result.get("machine") or {}).get("threads") or 1, steps), True
    return (result["train_wall_s"] / steps, False) if result.get("train_wall_s") else (None, False)


def median_seconds_per_step(results: list[dict]) -> float | None:
    """The median step cost of these runs: over those measured in CPU time when there are any (wall
    times count pauses, so the two are not mixed), else over their wall times."""
    costs = [seconds_per_step(r) for r in results]
    cpu = [v for v, by_cpu in costs if v and by_cpu]
    values = cpu or [v for v, _ in costs if v]
    return statistics.median(values) if values else None


def per_seed_returns(results: list[dict], label: str = BEST) -> list[list[float]]:
    return [r["evaluations"][label]["returns"] for r in sorted(results, key=lambda r: r["train_seed"]) if label in r["evaluations"]]
