"""Where an experiment stands, from its folders alone (no Ray, no torch, no dataset needed).

Per run: ``done`` (a result file with every target), ``evaluating`` (trained, some targets
missing), ``running`` or ``stopped`` (a checkpoint folder without a finished training: its step
from ``progress.json``, or from the loss curve of a checkpoint written by an older runner), or
``missing``. Seconds per optimizer step come from this machine's finished runs (same CPU model and
bf16 capability), by variant; runs measured elsewhere are used only where this machine has none,
and said so. The time left adds, for each run not done, its remaining steps at that rate and its
missing evaluations at the measured seconds per evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from pathlib import Path

from experiments.recipes import ExperimentPlan
from experiments.runs import (PROGRESS_FILE, ResultRequest, RunSpec, check_result, median_seconds_per_step, planned_runs,
                              read_reference, read_result, seconds_per_step)

RUNNING_IF_UPDATED_S = 420.0  # a checkpoint older than this (default checkpoint interval 300 s) is a stopped run


def this_machine() -> dict:
    """CPU model and native-bf16 flags from /proc/cpuinfo (what ``training.precision`` records, without torch)."""
    model, flags = "unknown", set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name") and model == "unknown":
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and not flags:
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {"cpu": model, "amx_bf16": "amx_bf16" in flags, "avx512_bf16": "avx512_bf16" in flags}


def _same_machine(machine: dict | None, here: dict) -> bool:
    return bool(machine) and all(machine.get(k) == here[k] for k in ("cpu", "amx_bf16", "avx512_bf16"))


def machine_label(machine: dict) -> str:
    """A machine's CPU model and whether it runs bf16 natively, as the status prints them."""
    native = "AMX-BF16" if machine.get("amx_bf16") else "AVX512-BF16" if machine.get("avx512_bf16") else "no native bf16"
    return f"{machine.get('cpu', 'unknown CPU')}, {native}"


@dataclasses.dataclass
class RunStatus:
    spec: RunSpec
    state: str
    step: int | None = None
    total_steps: int | None = None
    seconds_per_step: float | None = None
    evaluations_left: int = 0


def total_steps_of(plan: ExperimentPlan, preset: str, variant: str, pe: str, dataset_steps: int) -> int:
    from training.config import preset_config

    cfg = preset_config(preset, variant=variant, pe=pe, **dict(plan.overrides))
    return max(1, min(dataset_steps, cfg.max_timesteps) // cfg.batch_size) * cfg.epochs


def _last_curve_step(path: Path) -> int | None:
    try:
        lines = path.read_text().strip().splitlines()
    except OSError:
        return None
    return int(lines[-1].split(",")[0]) if len(lines) > 1 else None


def experiment_status(plan: ExperimentPlan, results_dir: Path, runs_dir: Path, *, preset: str = "cpu",
                      dataset_steps: int | None = None, manifest_sha256: str | None = None, parallel: int = 1,
                      now: float | None = None) -> dict:
    """Where ``plan`` stands at ``preset``. A result file of the plan made by another request (another
    experiment, preset or config; another dataset where ``manifest_sha256`` is given) is refused,
    as the runner refuses it, naming the file and the field (``experiments.runs.check_result``)."""
    now = time.time() if now is None else now
    here = this_machine()
    request = ResultRequest(experiment=plan.name, preset=preset, overrides=plan.overrides, manifest_sha256=manifest_sha256,
                            hint=": that result belongs to another request (pass its --preset, or another --results)")
    specs = {spec.name: spec for spec in planned_runs(plan)}
    results = {}
    for path in sorted((Path(results_dir) / "runs").glob("*.json")):
        results[path.stem] = read_result(path)
        if path.stem in specs:
            check_result(path, results[path.stem], specs[path.stem], request)
    # finished runs per variant whose step cost can stand in for a run still to do
    rates: dict[str, list[dict]] = {}
    rates_sibling: dict[str, list[dict]] = {}  # this machine, the other experiments under the same results root
    rates_elsewhere: dict[str, list[dict]] = {}
    eval_s: list[float] = []
    siblings = [read_result(p) for p in sorted(Path(results_dir).parent.glob("*/runs/*.json"))
                if p.parent.parent != Path(results_dir)]
    if dataset_steps is None:  # this experiment's results, or those of another experiment on the same regime
        references = [read_reference(p) for p in sorted(Path(results_dir).glob("reference/*.json"))]
        same_regime = [r for r in siblings if (r["dataset"].get("recipe") or {}).get("regime") == plan.regime]
        dataset_steps = next((r["dataset"]["steps"] for r in [*results.values(), *references, *same_regime]
                              if (r.get("dataset") or {}).get("steps")), None)
    for r, own in [(r, True) for r in results.values()] + [(r, False) for r in siblings]:
        same = _same_machine(r.get("machine"), here)
        if seconds_per_step(r)[0]:
            bucket = (rates if own else rates_sibling) if same else rates_elsewhere
            bucket.setdefault(r["variant"], []).append(r)
        if same:
            eval_s += [ev["wall_s"] for ev in r["evaluations"].values() if "wall_s" in ev]
    rows = []
    for spec in specs.values():
        result = results.get(spec.name)
        labels = {label for label, _ in spec.targets}
        total = total_steps_of(plan, preset, spec.variant, spec.pe, dataset_steps) if dataset_steps else None
        row = RunStatus(spec, "missing", total_steps=total, evaluations_left=len(labels))
        run_dir = Path(runs_dir) / spec.name
        if result is not None:
            row.evaluations_left = len(labels - set(result["evaluations"]))
            row.state = "done" if not row.evaluations_left else "evaluating"
            row.step = row.total_steps = result["curve"][-1][0] if result.get("curve") else total
        elif (run_dir / "metrics.json").is_file():
            row.state, row.step = "evaluating", total
        elif run_dir.is_dir():
            progress = run_dir / PROGRESS_FILE
            if progress.is_file():
                p = json.loads(progress.read_text())
                row.step, row.total_steps = p.get("step"), p.get("total_steps") or total
                updated = p.get("updated", 0)
                if p.get("cpu_seconds_per_step"):  # this session's steps, pauses left out
                    row.seconds_per_step = p["cpu_seconds_per_step"]
                elif p.get("steps_per_second"):
                    row.seconds_per_step = 1.0 / p["steps_per_second"]
                row.state = "stopped" if p.get("stopped") or now - updated > RUNNING_IF_UPDATED_S else "running"
            else:  # an older runner: the loss curve is written at each checkpoint, TensorBoard events all along
                row.step = _last_curve_step(run_dir / "losses.csv")
                newest = max((f.stat().st_mtime for f in run_dir.rglob("*") if f.is_file()), default=0.0)
                row.state = "running" if now - newest < RUNNING_IF_UPDATED_S else ("stopped" if row.step else "missing")
        rows.append(row)

    def rate(variant: str) -> tuple[float | None, str]:
        if rates.get(variant):
            return median_seconds_per_step(rates[variant]), "this machine"
        if rates_sibling.get(variant):
            return median_seconds_per_step(rates_sibling[variant]), "this machine, another experiment"
        if rates or rates_sibling:
            return median_seconds_per_step([r for rs in (rates or rates_sibling).values() for r in rs]), "this machine, another variant"
        if rates_elsewhere.get(variant):  # named: a CPU of another kind trains at another speed (bf16 or not)
            machines = sorted({machine_label(r.get("machine") or {}) for r in rates_elsewhere[variant]})
            return median_seconds_per_step(rates_elsewhere[variant]), f"measured on {'; '.join(machines)}"
        return None, "no measurement"

    per_eval = statistics.median(eval_s) if eval_s else None
    left_s, unknown_length, unknown_rate = 0.0, 0, 0
    for row in rows:
        if row.state == "done":
            continue
        per_step, _ = rate(row.spec.variant)
        if row.state == "evaluating":
            steps_left = 0
        elif row.total_steps is None:  # no dataset size known: the run's length is unknown
            unknown_length += 1
            continue
        else:
            steps_left = max(0, row.total_steps - (row.step or 0))
        if steps_left and per_step is None:
            unknown_rate += 1
            continue
        left_s += steps_left * (per_step or 0) + row.evaluations_left * (per_eval or 30.0)
    counts = {s: sum(r.state == s for r in rows) for s in ("done", "evaluating", "running", "stopped", "missing")}
    return {"experiment": plan.name, "regime": plan.regime, "runs": len(rows), "counts": counts, "machine": here,
            "rows": rows, "seconds_per_step": {v: rate(v) for v in sorted({s.variant for s in planned_runs(plan)})},
            "seconds_per_evaluation": per_eval, "time_left_s": left_s,
            "time_left_unknown_runs": unknown_length + unknown_rate,
            "time_left_unknown": {"length": unknown_length, "rate": unknown_rate},
            "parallel": parallel}


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def format_status(status: dict) -> str:
    c = status["counts"]
    lines = [f"experiment {status['experiment']} (regime {status['regime']}): {c['done']} of {status['runs']} runs done"
             + "".join(f", {c[s]} {s}" for s in ("evaluating", "running", "stopped") if c[s]) + f", {c['missing']} missing"]
    for row in status["rows"]:
        step = f"{row.step}/{row.total_steps}" if row.step is not None and row.state != "done" else ""
        if row.state == "running" and row.step is None:  # started, no step written yet
            step = f"starting (of {row.total_steps} steps)" if row.total_steps else "starting"
        extra = f" ({row.seconds_per_step:.2f} s/step now)" if row.seconds_per_step and row.state == "running" else ""
        evals = f", {row.evaluations_left} evaluation(s) left" if row.evaluations_left and row.state != "missing" else ""
        lines.append(f"  {row.spec.name:<28} {row.state:<10} {step}{extra}{evals}")
    m = status["machine"]
    by_source: dict[str, list[str]] = {}  # the variants whose rates come from one source, said once after them
    for v, (r, src) in status["seconds_per_step"].items():
        by_source.setdefault(src if r else "no measurement", []).append(f"{v} {r:.2f}" if r else f"{v} ?")
    rates = "; ".join(", ".join(figures) + ("" if src in ("this machine", "no measurement") else f" ({src})")
                      for src, figures in by_source.items())
    lines.append(f"seconds per step for a run on this machine ({machine_label(m)}): {rates}")
    if status["seconds_per_evaluation"]:
        lines.append(f"seconds per evaluation (100 episodes at one target): {status['seconds_per_evaluation']:.0f}")
    left = status["time_left_s"]
    par = max(1, status["parallel"])
    text = f"time left: ~{_duration(left)} one run at a time"
    if par > 1:
        text += f", ~{_duration(left / par)} with {par} at once (if they keep their rate)"
    unknown = status["time_left_unknown"]
    if unknown["length"]:
        text += (f"; {unknown['length']} run(s) of unknown length not counted (the dataset's size is unknown: "
                 f"`corridor experiment data {status['regime']}`, or --data, gives it)")
    if unknown["rate"]:
        text += f"; {unknown['rate']} run(s) without any measured rate not counted"
    lines.append(text)
    return "\n".join(lines)
