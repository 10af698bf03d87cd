"""The runs of an experiment's plan and what their result files say: one place for the runner, its
status and its report.

A run is a (variant, PE, seed) of the plan (``planned_runs``, seed-major; ``parse_combos`` reads a
``--combos`` subset) with the return-to-go targets it is evaluated at (``targets_for``). Its result
file, ``results/<experiment>/runs/<name>.json``, is done once it holds every target's evaluation
(``is_done``), and it records what the run's steps cost (``seconds_per_step``).
"""

from __future__ import annotations

import dataclasses
import math
import statistics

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
