"""The Table 6.3 report, built from committed result files alone (no checkpoints, no datasets).

``write_report(results_dir, plan)`` writes ``report.md``, ``report.csv``, ``report.json`` and the
plots (``report.png`` bars, ``curves.png`` training losses, ``conditioning.png`` achieved return
against target return-to-go) into ``results/<experiment>/``; ``write_index(results_root)`` writes
``results/README.md`` with every experiment's tables and the hand-written ``conclusion.md``, once
every experiment's files have been read and checked (``load_results``), so a damaged file leaves
every report as it was. A root holding none of the plans' experiments is refused.
Beside the Table 6.3 cells, each run's late training loss and return, and their rank correlation:
under an aggressive learning rate whether a run fits at all can decide its return more than its
tokeniser does.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from experiments.recipes import ExperimentPlan
from experiments.runs import (BEST, ResultRequest, RunSpec, check_result, median_seconds_per_step, per_seed_returns, read_reference,
                              read_result, seconds_per_step)
from experiments.stats import bootstrap_mean, paired_difference

LABELS = {("baseline", "standard"): ("Baseline", "PE"), ("baseline", "none"): ("Baseline", "No PE"),
          ("msat", "standard"): ("M-SAT", "PE"), ("msat", "none"): ("M-SAT", "No PE"),
          ("mat", "standard"): ("MAT", "PE"), ("mat", "none"): ("MAT", "No PE"),
          ("mat", "action-fourier"): ("MAT", "Action PE"), ("msat", "action-fourier"): ("M-SAT", "Action PE"),
          ("grouped", "standard"): ("Grouped", "PE"), ("grouped", "none"): ("Grouped", "No PE")}
THESIS = {("Baseline", "PE"): "10.22 ± 3.2", ("Baseline", "No PE"): "3.60 ± 1.5", ("M-SAT", "PE"): "14.88 ± 0.44",
          ("M-SAT", "No PE"): "16.17 ± 0.33", ("MAT", "PE"): "12.28 ± 3.1", ("MAT", "No PE"): "4.68 ± 2.79",
          ("MAT", "Action PE"): "8.0 ± 2.77"}
# (a, b): a - b on shared (seed, episode) pairs, wherever the plan has both
COMPARISONS = (
    (("msat", "standard"), ("baseline", "standard")), (("mat", "standard"), ("baseline", "standard")),
    (("msat", "none"), ("baseline", "none")),
    # the position-encoding ablations, per tokeniser
    (("baseline", "none"), ("baseline", "standard")), (("mat", "none"), ("mat", "standard")),
    (("msat", "none"), ("msat", "standard")), (("mat", "action-fourier"), ("mat", "standard")),
    # grouped action tokens (thesis 6.6): does grouping keep M-SAT's result at a lower cost?
    (("grouped", "standard"), ("msat", "standard")), (("grouped", "standard"), ("baseline", "standard")),
)


LATE_FRACTION = 0.1  # a run's late training loss: the mean logged loss over its last 10% of steps (one batch's is noisy)


def late_loss(result: dict) -> float | None:
    """The mean of the logged training losses over the last ``LATE_FRACTION`` of the run's steps."""
    curve = result.get("curve") or []
    if not curve:
        return result.get("final_loss")
    last = curve[-1][0]
    return float(np.mean([loss for step, loss in curve if step >= last * (1 - LATE_FRACTION)]))


def _vest_rate(evaluation: dict) -> float:
    return float(np.mean([o == "vest" for o in evaluation["outcomes"]]))


def _each_run(runs: dict[tuple[str, str], list[dict]], plan: ExperimentPlan) -> list[dict]:
    """One row per run, in the plan's order: its late training loss beside its return at the data's best return."""
    rows = []
    for variant, pe in plan.combos:
        name, column = LABELS.get((variant, pe), (variant, pe))
        for r in sorted(runs.get((variant, pe), []), key=lambda r: r["train_seed"]):
            ev = r["evaluations"].get(BEST)
            rows.append({"model": name, "pe": column, "seed": r["train_seed"], "late_loss": late_loss(r),
                         "return": float(np.mean(ev["returns"])) if ev else None,
                         "vest_rate": _vest_rate(ev) if ev else None})
    return rows


def loss_return_correlation(rows: list[dict], *, n_resamples: int = 20_000) -> dict | None:
    """Spearman's rank correlation between the runs' late losses and returns, with a permutation p-value
    (exact up to 8 runs); None with fewer than 4 runs or a constant column."""
    from scipy import stats

    pts = np.array([(r["late_loss"], r["return"]) for r in rows if r["late_loss"] is not None and r["return"] is not None])
    if len(pts) < 4 or np.ptp(pts[:, 0]) == 0 or np.ptp(pts[:, 1]) == 0:
        return None
    test = stats.permutation_test((pts[:, 0], pts[:, 1]), lambda x, y: stats.spearmanr(x, y).statistic,
                                  permutation_type="pairings", n_resamples=n_resamples, random_state=0)
    return {"n": len(pts), "rho": float(test.statistic), "p": float(test.pvalue)}


def load_results(results_dir: Path, plan: ExperimentPlan) -> tuple[dict[tuple[str, str], list[dict]], dict[str, dict]]:
    """An experiment's run results by (variant, pe) and its reference rows, each file read by
    ``experiments.runs`` (a damaged file or a missing field: ValueError naming the file and the
    field) and checked against the plan and the experiment's first run: the runs of one experiment
    share their dataset, preset, config and evaluation episodes, and at each target the same seeded
    episodes, else they would not compare pair by pair."""
    runs: dict[tuple[str, str], list[dict]] = {}
    request, seeds_at = None, {}
    for path in sorted((results_dir / "runs").glob("*.json")):
        r = read_result(path)
        if r["experiment"] != plan.name:
            raise ValueError(f"{path}: experiment is {r['experiment']!r} there, but it lies in experiment {plan.name!r}'s folder")
        if request is None:
            request = ResultRequest(experiment=plan.name, preset=r["preset"], overrides=plan.overrides,
                                    manifest_sha256=r["dataset"]["manifest_sha256"],
                                    episodes=next((ev["episodes"] for ev in r["evaluations"].values()), None),
                                    asked=f"in {path.name}", hint=": the runs of one experiment must share them")
        check_result(path, r, RunSpec(path.stem, r["variant"], r["pe"], r["train_seed"], ()), request)
        for label, ev in r["evaluations"].items():
            first, seeds = seeds_at.setdefault(label, (path, ev["seeds"]))
            if ev["seeds"] != seeds:
                raise ValueError(f"{path}: evaluations.{label}.seeds differ from {first.name}'s: every run of an experiment "
                                 f"plays the same seeded episodes")
        runs.setdefault((r["variant"], r["pe"]), []).append(r)
    reference = {p.stem: read_reference(p) for p in sorted((results_dir / "reference").glob("*.json"))}
    return runs, reference


def _row(variant: str, pe: str, results: list[dict], label: str, seeds: int) -> dict:
    name, column = LABELS.get((variant, pe), (variant, pe))
    done = [r for r in sorted(results, key=lambda r: r["train_seed"]) if label in r["evaluations"]]
    per_seed = [float(np.mean(r["evaluations"][label]["returns"])) for r in done]
    row = {"model": name, "pe": column, "variant": variant, "pe_mode": pe, "seeds_done": len(done), "seeds": seeds,
           "per_seed": per_seed, "mean": float(np.mean(per_seed)) if per_seed else None,
           "std": float(np.std(per_seed)) if per_seed else None, "thesis": THESIS.get((name, column)),
           "vest_rate": float(np.mean([_vest_rate(r["evaluations"][label]) for r in done])) if done else None}
    if done:
        ci = bootstrap_mean(per_seed_returns(done, label))
        row.update(ci_lo=ci["lo"], ci_hi=ci["hi"])
    return row


def _shared(a: list[dict], b: list[dict], label: str) -> tuple[list[list[float]], list[list[float]], list[int]]:
    sa = {r["train_seed"]: r for r in a if label in r["evaluations"]}
    sb = {r["train_seed"]: r for r in b if label in r["evaluations"]}
    seeds = sorted(set(sa) & set(sb))
    for s in seeds:
        if sa[s]["evaluations"][label]["seeds"] != sb[s]["evaluations"][label]["seeds"]:
            raise ValueError(f"runs {sa[s]['run']} and {sb[s]['run']} played other episodes at target {label}: "
                             f"a paired comparison needs the same seeded episodes")
    return [sa[s]["evaluations"][label]["returns"] for s in seeds], [sb[s]["evaluations"][label]["returns"] for s in seeds], seeds


def _summary(plan: ExperimentPlan, runs: dict[tuple[str, str], list[dict]], reference: dict[str, dict]) -> dict:
    labels = [BEST] + [f"{t:g}" for t in plan.extra_targets]
    tables = {label: [_row(v, pe, runs.get((v, pe), []), label, plan.seeds) for v, pe in plan.combos] for label in labels}
    comparisons = []
    for label in labels:
        for a, b in COMPARISONS:
            if a in plan.combos and b in plan.combos:
                ra, rb, seeds = _shared(runs.get(a, []), runs.get(b, []), label)
                if seeds:
                    comparisons.append({"target": label, "a": LABELS[a], "b": LABELS[b], "seeds": seeds,
                                        **paired_difference(ra, rb)})
    conditioning = {}
    for variant, pe in plan.combos:
        r0 = [r for r in runs.get((variant, pe), []) if r["train_seed"] == 0 and pe == "standard"]
        if r0 and len(r0[0]["evaluations"]) > 2:
            points = sorted((ev["target_rtg"], float(np.mean(ev["returns"]))) for ev in r0[0]["evaluations"].values())
            conditioning[LABELS.get((variant, pe), (variant, pe))[0]] = points
    some = next((r for rs in runs.values() for r in rs), None)
    each_run = _each_run(runs, plan)
    return {"experiment": plan.name, "about": plan.about, "regime": plan.regime, "tables": tables, "comparisons": comparisons,
            "runs": each_run, "loss_return": loss_return_correlation(each_run),
            "conditioning": conditioning, "reference": {k: {"return_mean": v["return_mean"], "return_std": v["return_std"],
                                                            "vest_rate": v["vest_rate"], "policy_id": v["policy_id"],
                                                            "episodes": v["episodes"]} for k, v in reference.items()},
            "dataset": some["dataset"] if some else (next(iter(reference.values()))["dataset"] if reference else None),
            "preset": some["preset"] if some else None, "overrides": dict(plan.overrides),
            "episodes": some["evaluations"][BEST]["episodes"] if some and BEST in some["evaluations"] else None,
            "machines": sorted({f"{r['machine']['cpu']} ({r['precision']})" for rs in runs.values() for r in rs if r.get("machine")}),
            "cost": [_cost(v, pe, runs.get((v, pe), [])) for v, pe in plan.combos if runs.get((v, pe))]}


def _machine_kind(r: dict) -> str:
    m = r.get("machine") or {}
    return f"{m.get('cpu', '?')}, {'AMX' if m.get('amx_bf16') else 'no AMX'}, {r.get('precision')}, {m.get('threads', '?')} thread(s)"


def _cost(variant: str, pe: str, results: list[dict]) -> dict:
    """Tokens per step (from the run's own model config) and measured seconds per optimizer step, per machine kind."""
    from training.config import ModelConfig

    name, column = LABELS.get((variant, pe), (variant, pe))
    model = results[0].get("config", {}).get("model")
    tokens = ModelConfig(**model).tokens_per_step if model else None
    per_kind: dict[str, list[dict]] = {}
    cpu_time = False
    for r in results:
        seconds, by_cpu = seconds_per_step(r)
        cpu_time = cpu_time or by_cpu
        if seconds:
            per_kind.setdefault(_machine_kind(r), []).append(r)
    return {"model": name, "pe": column, "variant": variant, "pe_mode": pe, "tokens_per_step": tokens,
            "seconds_per_step": {k: float(median_seconds_per_step(v)) for k, v in sorted(per_kind.items())},
            "cpu_time": cpu_time}


def _cell(row: dict) -> str:
    if row["mean"] is None:
        return "—"
    text = f"{row['mean']:.2f} ± {row['std']:.2f}"
    if row["seeds_done"] < row["seeds"]:
        text += f" [{row['seeds_done']} of {row['seeds']} seeds]"
    return text


def markdown(summary: dict) -> str:
    ds = summary["dataset"] or {}
    lines = [f"## Experiment `{summary['experiment']}` (regime `{summary['regime']}`)", ""]
    if summary["about"]:
        lines += [summary["about"], ""]
    lines.append(f"Preset `{summary['preset']}`{', overrides ' + json.dumps(summary['overrides']) if summary['overrides'] else ''}; "
                 f"{summary['episodes']} paired evaluation episodes per run; data: {ds.get('steps')} steps, {ds.get('episodes')} episodes, "
                 f"best return {ds.get('best_return', float('nan')):.2f}, manifest `{str(ds.get('manifest_sha256'))[:16]}…`. "
                 f"Machines: {', '.join(summary['machines']) or '—'}.")
    for label, rows in summary["tables"].items():
        target = "the data's best return" if label == BEST else label
        lines += ["", f"**Target return-to-go: {target}.** Mean ± std over seeds of each run's average return (SF units); "
                  "95% bootstrap interval over seeds × episodes; thesis Table 6.3 beside.", "",
                  "| Model | PE | return | 95% CI | vest | thesis |", "|---|---|---|---|---|---|"]
        for r in rows:
            ci = f"[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]" if r["mean"] is not None else "—"
            vest = f"{r['vest_rate']:.0%}" if r["vest_rate"] is not None else "—"
            lines.append(f"| {r['model']} | {r['pe']} | {_cell(r)} | {ci} | {vest} | {r['thesis'] or ''} |")
        if ds.get("return_mean") is not None:
            lines.append(f"| Data (mean episode return) | | {ds['return_mean']:.2f} | | | |")
        for key, name in (("teacher", "Teacher (APPO)"), ("random", "Random")):
            ref = summary["reference"].get(key)
            if ref:
                lines.append(f"| {name} | | {ref['return_mean']:.2f} ± {ref['return_std']:.2f} (over episodes) | | {ref['vest_rate']:.0%} | |")
    if summary["comparisons"]:
        lines += ["", "**Paired comparisons** on shared (seed, episode) pairs: difference of means, 95% bootstrap interval "
                  "(seeds, then episodes), and two sign-flip permutation p-values: over the pairs (do these trained models "
                  "differ?) and over the seeds' mean differences (does the recipe differ, each training seed one observation? "
                  "it cannot go below 2/2^seeds: 0.25 at 3 seeds).", "",
                  "| target | comparison | seeds | difference | 95% CI | p (episodes) | p (seeds) |", "|---|---|---|---|---|---|---|"]
        for c in summary["comparisons"]:
            lines.append(f"| {c['target']} | {' '.join(c['a'])} − {' '.join(c['b'])} | {len(c['seeds'])} | {c['diff']:+.2f} | "
                         f"[{c['lo']:+.2f}, {c['hi']:+.2f}] | {c['p']:.3g} | {c['p_seeds']:.3g} |")
    if summary.get("runs"):
        lr = summary.get("loss_return")
        lines += ["", f"**Each run** at the data's best return: its late training loss (the mean logged loss over its last "
                  f"{LATE_FRACTION:.0%} of steps) beside its return."
                  + (f" Spearman's rank correlation of the two over these {lr['n']} runs: ρ = {lr['rho']:+.2f}, permutation "
                     f"p = {lr['p']:.2g}." if lr else ""), "", "| Model | PE | seed | late loss | return | vest |", "|---|---|---|---|---|---|"]
        for r in summary["runs"]:
            ret = f"{r['return']:.2f}" if r["return"] is not None else "—"
            vest = f"{r['vest_rate']:.0%}" if r["vest_rate"] is not None else "—"
            loss = f"{r['late_loss']:.3f}" if r["late_loss"] is not None else "—"
            lines.append(f"| {r['model']} | {r['pe']} | {r['seed']} | {loss} | {ret} | {vest} |")
    if summary.get("cost"):
        timed = ("the training process's CPU seconds per thread where the result records them, else the wall time of the "
                 "whole training, so an older run that was paused or shared its cores reads slower"
                 if any(c.get("cpu_time") for c in summary["cost"]) else
                 "the wall time of the whole training: no result here records its CPU time, so a run that was paused or "
                 "shared its cores reads slower")
        lines += ["", f"**Cost**: tokens per step and measured seconds per optimizer step (median over runs; {timed}).", "",
                  "| Model | PE | tokens per step | s/step | machine |", "|---|---|---|---|---|"]
        for c in summary["cost"]:
            for kind, sec in (c["seconds_per_step"].items() or [("—", None)]):
                lines.append(f"| {c['model']} | {c['pe']} | {c['tokens_per_step'] or '—'} | {f'{sec:.2f}' if sec else '—'} | {kind} |")
    if summary["conditioning"]:
        lines += ["", "**Return conditioning** (seed 0, PE): achieved return at each target return-to-go.", "",
                  "| Model | " + " | ".join(f"{t:.2f}" for t, _ in next(iter(summary['conditioning'].values()))) + " |",
                  "|---|" + "---|" * len(next(iter(summary["conditioning"].values())))]
        for model, points in summary["conditioning"].items():
            lines.append(f"| {model} | " + " | ".join(f"{v:.2f}" for _, v in points) + " |")
    return "\n".join(lines) + "\n"


def write_report(results_dir: Path, plan: ExperimentPlan) -> dict:
    results_dir = Path(results_dir)
    runs, reference = load_results(results_dir, plan)
    summary = _summary(plan, runs, reference)
    _write_report(results_dir, summary, runs)
    return summary


def _write_report(results_dir: Path, summary: dict, runs: dict[tuple[str, str], list[dict]]) -> None:
    (results_dir / "report.md").write_text(markdown(summary))
    (results_dir / "report.json").write_text(json.dumps(summary, indent=1))
    with open(results_dir / "report.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["target", "model", "pe", "variant", "pe_mode", "mean", "std", "ci_lo", "ci_hi", "seeds_done", "per_seed", "thesis"])
        for label, rows in summary["tables"].items():
            for r in rows:
                w.writerow([label, r["model"], r["pe"], r["variant"], r["pe_mode"], r["mean"], r["std"], r.get("ci_lo"), r.get("ci_hi"),
                            r["seeds_done"], " ".join(f"{x:.3f}" for x in r["per_seed"]), r["thesis"]])
        for key, ref in summary["reference"].items():
            w.writerow(["", key, "", "", "", ref["return_mean"], ref["return_std"], "", "", "", "", ""])
    _plots(results_dir, summary, runs)


def _plots(results_dir: Path, summary: dict, runs: dict[tuple[str, str], list[dict]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in summary["tables"][BEST] if r["mean"] is not None]
    if rows:
        fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows) + 2), 4))
        ax.bar([f"{r['model']}\n{r['pe']}" for r in rows], [r["mean"] for r in rows], yerr=[r["std"] for r in rows], capsize=4)
        for key, style in (("teacher", ("tab:green", "--")), ("random", ("tab:red", ":"))):
            if key in summary["reference"]:
                ax.axhline(summary["reference"][key]["return_mean"], color=style[0], linestyle=style[1], label=key)
        ax.set_ylabel("evaluation return (SF units)")
        ax.set_title(f"{summary['experiment']}: target = data's best return")
        if ax.get_legend_handles_labels()[0]:  # the reference lines, when the experiment has its rows
            ax.legend()
        fig.tight_layout()
        fig.savefig(results_dir / "report.png", dpi=100)
        plt.close(fig)
    if runs:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        colours = plt.get_cmap("tab10")
        for i, ((variant, pe), rs) in enumerate(sorted(runs.items())):
            for j, r in enumerate(sorted(rs, key=lambda r: r["train_seed"])):  # one colour per model, one line per seed
                steps, losses = zip(*r["curve"])
                label = f"{' '.join(LABELS.get((variant, pe), (variant, pe)))} ({len(rs)} seed{'s' if len(rs) > 1 else ''})"
                ax.plot(steps, losses, lw=0.8, color=colours(i % 10), alpha=0.85, label=label if j == 0 else None)
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("action loss (sum of 4 cross-entropies)")
        ax.set_title(f"{summary['experiment']}: training curves")
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(results_dir / "curves.png", dpi=100)
        plt.close(fig)
    if summary["conditioning"]:
        fig, ax = plt.subplots(figsize=(6, 4))
        for model, points in summary["conditioning"].items():
            ax.plot(*zip(*points), marker="o", label=model)
        lim = max(t for pts in summary["conditioning"].values() for t, _ in pts)
        ax.plot([0, lim], [0, lim], color="grey", lw=0.6, linestyle=":", label="achieved = target")
        ds = summary["dataset"] or {}
        if ds.get("return_mean") is not None:
            ax.axhline(ds["return_mean"], color="tab:purple", lw=0.8, linestyle="-.", label="data's mean return")
        if "teacher" in summary["reference"]:
            ax.axhline(summary["reference"]["teacher"]["return_mean"], color="tab:green", lw=0.8, linestyle="--", label="teacher")
        ax.set_xlabel("target return-to-go")
        ax.set_ylabel("achieved return")
        ax.set_title(f"{summary['experiment']}: return conditioning (seed 0, PE)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(results_dir / "conditioning.png", dpi=100)
        plt.close(fig)


def one_experiment_folder(root: Path) -> str | None:
    """Why ``root`` is not a results root but one experiment's folder (it holds ``runs/`` itself), or None."""
    root = Path(root)
    if (root / "runs").is_dir():
        return f"{root} holds runs/ itself: it is one experiment's folder; the results root is the folder above it, {root.parent}"
    return None


def experiments_held(results_root: Path, plans: dict[str, ExperimentPlan]) -> list[str]:
    """The experiments of ``plans`` that ``results_root`` holds (``<experiment>/runs/`` or
    ``reference/``); ValueError naming them when it holds none."""
    root = Path(results_root)
    held = [name for name in plans if (root / name / "runs").is_dir() or (root / name / "reference").is_dir()]
    if not held:
        hint = one_experiment_folder(root)
        raise ValueError(f"{root} holds none of the experiments {', '.join(plans)} (each as <results>/<experiment>/runs/)"
                         + (f"; {hint}" if hint else ""))
    return held


def write_index(results_root: Path, plans: dict[str, ExperimentPlan]) -> Path:
    """results/README.md: every experiment's report that has results, then the conclusion. Every
    experiment's files are read and checked before any report is written."""
    results_root = Path(results_root)
    loaded = {name: load_results(results_root / name, plans[name]) for name in experiments_held(results_root, plans)}
    summaries = {name: _summary(plans[name], runs, reference) for name, (runs, reference) in loaded.items()}
    parts = ["# Results: Table 6.3 and the data regimes", "",
             "Generated by `corridor experiment report` from the result files in this folder (one JSON per run, "
             "`<experiment>/runs/`); checkpoints and datasets are not committed. Regenerate a dataset with "
             "`corridor experiment data REGIME --out DIR` (the recipe is in `experiments/regimes.toml` and in each "
             "result's `dataset.recipe`; the manifest hash identifies it).", ""]
    for name, summary in summaries.items():
        d = results_root / name
        _write_report(d, summary, loaded[name][0])
        parts.append((d / "report.md").read_text())
        for png in ("report.png", "curves.png", "conditioning.png"):
            if (d / png).is_file():
                parts.append(f"![{name} {png[:-4]}]({name}/{png})")
        parts.append("")
    conclusion = results_root / "conclusion.md"
    if conclusion.is_file():
        parts.append(conclusion.read_text())
    out = results_root / "README.md"
    out.write_text("\n".join(parts) + "\n")
    return out
