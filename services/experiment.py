"""``corridor experiment``: train and evaluate every (variant, PE) combination over seeds and write
a report in the shape of thesis Table 6.3, with the teacher (APPO expert) and random rows.

Every run's result is a file, so an interrupted experiment resumes where it stopped: finished
(variant, pe, seed) runs are not trained again.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
from pathlib import Path
from typing import Callable

import numpy as np

log = logging.getLogger(__name__)

LABELS = {("baseline", "standard"): ("Baseline", "PE"), ("baseline", "none"): ("Baseline", "No PE"),
          ("msat", "standard"): ("M-SAT", "PE"), ("msat", "none"): ("M-SAT", "No PE"),
          ("mat", "standard"): ("MAT", "PE"), ("mat", "none"): ("MAT", "No PE"),
          ("mat", "action-fourier"): ("Action PE", "PE"), ("msat", "action-fourier"): ("M-SAT + Action PE", "PE")}
THESIS = {("Baseline", "PE"): "10.22 ± 3.2", ("Baseline", "No PE"): "3.60 ± 1.5", ("M-SAT", "PE"): "14.88 ± 0.44",
          ("M-SAT", "No PE"): "16.17 ± 0.33", ("MAT", "PE"): "12.28 ± 3.1", ("MAT", "No PE"): "4.68 ± 2.79",
          ("Action PE", "PE"): "8.0 ± 2.77"}


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    data: Path
    out: Path
    variants: tuple[str, ...] = ("baseline", "mat", "msat")
    pes: tuple[str, ...] = ("standard", "none")
    seeds: int = 3
    preset: str = "cpu"
    episodes: int = 100
    action_pe: bool = True
    """add Action-PE on MAT, as the thesis does"""
    teacher: str | None = None
    """exported APPO policy evaluated as the teacher row"""
    target_rtg: float | None = None
    """None: the training data's best episode return"""
    envs: int = 8
    registry: Path | None = None
    """policy registry for the teacher (default: the project's)"""
    train: bool = True
    """False: train nothing, report the runs already finished (of a running or interrupted experiment)"""

    def combos(self) -> list[tuple[str, str]]:
        from training.config import ModelConfig

        out = [(v, pe) for v in self.variants for pe in self.pes if not (v == "baseline" and pe == "action-fourier")]
        if self.action_pe and ("mat", "action-fourier") not in out:
            out.append(("mat", "action-fourier"))
        for v, pe in out:
            ModelConfig(variant=v, pe=pe)  # refuse unknown names before any work
        return out


def run(config: ExperimentConfig, on_event: Callable[[str], None] = log.info) -> dict:
    from datasets import TrajectoryDataset
    from services.policies import PolicySource
    from training.config import preset_config
    from training.train import run as train
    from workers.evaluation import evaluate_parallel
    from workers.policies import PolicyRegistry

    def play(source: PolicySource) -> dict:  # the same seeded episodes for every row
        return evaluate_parallel(source, config.episodes, seed=source.seed, num_envs=config.envs).to_json()

    if config.teacher:
        PolicyRegistry(config.registry).card(config.teacher)  # an unknown teacher fails before any training
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    with TrajectoryDataset.open(config.data) as dataset:
        target = config.target_rtg if config.target_rtg is not None else float(dataset.episode_returns.max())
        # seed-major: an interrupted experiment has one seed of every combination before a second of any
        for seed in range(config.seeds):
            for variant, pe in config.combos():
                run_dir = out / "runs" / f"{variant}__{pe}__{seed}"
                result_file = run_dir / "eval.json"
                if result_file.is_file():
                    results[run_dir.name] = json.loads(result_file.read_text())
                    on_event(f"{run_dir.name}: already done, {results[run_dir.name]['return_mean']:.2f}")
                    continue
                if not config.train:
                    continue
                on_event(f"{run_dir.name}: training")
                cfg = preset_config(config.preset, variant=variant, pe=pe, seed=seed)
                resume = (run_dir / "model.pt").is_file()
                metrics = train(cfg, dataset, run_dir, resume=resume, progress=False) if not _finished(run_dir) else {}
                result = {**play(PolicySource("dt", str(run_dir), seed, target_rtg=target)),
                          "variant": variant, "pe": pe, "train_seed": seed, "target_rtg": target, "train_metrics": metrics}
                result_file.write_text(json.dumps(result, indent=2))
                results[run_dir.name] = result
                on_event(f"{run_dir.name}: return {result['return_mean']:.2f} ± {result['return_std']:.2f}")
    def play_once(name: str, source: PolicySource) -> dict:  # the reference rows are kept too, for resuming
        path = out / f"{name}.json"
        if path.is_file() and json.loads(path.read_text()).get("episodes") == config.episodes:
            return json.loads(path.read_text())
        result = play(source)
        path.write_text(json.dumps(result, indent=2))
        return result

    floor = play_once("random", PolicySource("random", "random", 0))
    teacher = None
    if config.teacher:
        teacher = play_once(f"teacher-{config.teacher}",
                            PolicySource("appo", config.teacher, 0, registry=str(config.registry) if config.registry else None))
    report = summarise(results, floor, teacher, config)
    write_report(report, out)
    return report


def _finished(run_dir: Path) -> bool:
    return (run_dir / "metrics.json").is_file()


def summarise(results: dict, floor: dict, teacher: dict | None, config: ExperimentConfig) -> dict:
    rows = []
    for variant, pe in config.combos():
        per_seed = [results[f"{variant}__{pe}__{s}"]["return_mean"] for s in range(config.seeds) if f"{variant}__{pe}__{s}" in results]
        name, column = LABELS.get((variant, pe), (variant, pe))
        rows.append({"model": name, "pe": column, "variant": variant, "pe_mode": pe, "per_seed": per_seed,
                     "mean": float(np.mean(per_seed)) if per_seed else None, "std": float(np.std(per_seed)) if per_seed else None,
                     "thesis": THESIS.get((name, column))})
    return {"rows": rows, "random": floor, "teacher": teacher, "episodes": config.episodes, "seeds": config.seeds,
            "preset": config.preset, "data": str(config.data)}


def _fmt(mean, std, n: int | None = None, of: int | None = None) -> str:
    if mean is None:
        return "—"
    return f"{mean:.2f} ± {std:.2f}" + (f" [{n} of {of} seeds]" if n is not None and of is not None and n < of else "")


def write_report(report: dict, out: Path) -> None:
    rows = report["rows"]
    models = list(dict.fromkeys(r["model"] for r in rows))
    columns = list(dict.fromkeys(r["pe"] for r in rows))
    cell = {(r["model"], r["pe"]): r for r in rows}
    lines = [f"Average evaluation return over {report['episodes']} episodes per seed, mean ± std over {report['seeds']} seeds "
             f"(preset {report['preset']}, data {report['data']}; SF units, rewards ×0.01). Thesis Table 6.3 in brackets.", "",
             "| Model | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for m in models:
        cells = []
        for c in columns:
            r = cell.get((m, c))
            cells.append("" if r is None else _fmt(r["mean"], r["std"], len(r["per_seed"]), report["seeds"]) + (f" ({r['thesis']})" if r["thesis"] else ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    if report["teacher"]:
        t = report["teacher"]
        lines.append(f"| Teacher (APPO {t['policy_id']}) | {t['return_mean']:.2f} ± {t['return_std']:.2f} (over episodes) |" + " |" * (len(columns) - 1))
    f = report["random"]
    lines.append(f"| Random | {f['return_mean']:.2f} ± {f['return_std']:.2f} (over episodes) |" + " |" * (len(columns) - 1))
    (out / "report.md").write_text("\n".join(lines) + "\n")
    with open(out / "report.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["model", "pe", "variant", "pe_mode", "mean", "std", "per_seed", "thesis"])
        for r in rows:
            w.writerow([r["model"], r["pe"], r["variant"], r["pe_mode"], r["mean"], r["std"], " ".join(f"{x:.3f}" for x in r["per_seed"]), r["thesis"]])
        for name, res in (("Teacher", report["teacher"]), ("Random", report["random"])):
            if res:
                w.writerow([name, "", "", "", res["return_mean"], res["return_std"], "", ""])
    (out / "report.json").write_text(json.dumps(report, indent=2))
    _plot(report, out / "report.png")


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["rows"] if r["mean"] is not None]
    labels = [f"{r['model']}\n{r['pe']}" for r in rows]
    means = [r["mean"] for r in rows]
    stds = [r["std"] for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows) + 2), 4))
    ax.bar(labels, means, yerr=stds, capsize=4, color="tab:blue")
    if report["teacher"]:
        ax.axhline(report["teacher"]["return_mean"], color="tab:green", linestyle="--", label="teacher (APPO)")
    ax.axhline(report["random"]["return_mean"], color="tab:red", linestyle=":", label="random")
    ax.set_ylabel("evaluation return (SF units)")
    ax.set_title("Decision Transformer variants on Deadly Corridor")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
