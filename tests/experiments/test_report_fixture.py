"""`corridor experiment report` on hand-written result files: numbers computed by hand."""

from __future__ import annotations

import dataclasses
import json

import pytest

from conftest import run_cli
from experiments.recipes import experiments
from experiments.report import write_index
from training.config import preset_config

RECIPES = """
[regimes.r]
policy = "random"
steps = 10
workers = 0
envs_per_worker = 1
seed = 0

[experiments.fixture]
regime = "r"
combos = ["baseline/standard", "msat/standard", "mat/standard"]
seeds = 2
"""


def _result(variant: str, seed: int, returns: list[float]) -> dict:
    ev = {"policy_id": variant, "episodes": len(returns), "seed": 0, "return_mean": sum(returns) / len(returns), "return_std": 0.0,
          "vest_rate": 0.0, "length_mean": 10.0, "returns": returns, "lengths": [10] * len(returns),
          "outcomes": ["death"] * len(returns), "seeds": [11, 12, 13], "target_rtg": 20.0, "wall_s": 1.0}
    return {"experiment": "fixture", "run": f"{variant}__standard__{seed}", "variant": variant, "pe": "standard", "train_seed": seed,
            "preset": "cpu", "config": dataclasses.asdict(preset_config("cpu", variant=variant, seed=seed)), "dataset": {"manifest_sha256": "ab" * 32, "recipe": None, "steps": 100, "episodes": 5,
                                                        "best_return": 20.0, "return_mean": 10.0},
            "machine": {"cpu": "hand-written"}, "precision": "fp32", "train_wall_s": 1.0, "final_loss": 1.0,
            "checkpoint_sha256": "cd" * 32, "curve": [[10, 2.0], [20, 1.5]], "evaluations": {"best": ev}}


def test_report_numbers_match_a_hand_computation(tmp_path):
    recipes = tmp_path / "regimes.toml"
    recipes.write_text(RECIPES)
    runs = tmp_path / "results" / "fixture" / "runs"
    runs.mkdir(parents=True)
    for variant, seed, returns in (("baseline", 0, [1.0, 1.0, 1.0]), ("baseline", 1, [3.0, 3.0, 3.0]),
                                   ("msat", 0, [2.0, 3.0, 4.0]), ("msat", 1, [3.0, 3.0, 3.0]), ("mat", 0, [5.0, 5.0, 5.0])):
        (runs / f"{variant}__standard__{seed}.json").write_text(json.dumps(_result(variant, seed, returns)))
    run_cli("experiment", "report", "--results", tmp_path / "results", "--recipes", recipes)
    report = json.loads((tmp_path / "results" / "fixture" / "report.json").read_text())
    rows = {r["variant"]: r for r in report["tables"]["best"]}
    # baseline: seed means 1 and 3 -> 2 +- 1; seeds resampled: means 1, 2, 3 -> 95% interval [1, 3]
    assert rows["baseline"]["mean"] == 2.0 and rows["baseline"]["std"] == 1.0
    assert (rows["baseline"]["ci_lo"], rows["baseline"]["ci_hi"]) == (1.0, 3.0)
    assert rows["msat"]["mean"] == 3.0 and rows["msat"]["std"] == 0.0
    assert rows["mat"]["seeds_done"] == 1 and rows["mat"]["mean"] == 5.0
    # M-SAT - Baseline pairs: [1, 2, 3] on seed 0, [0, 0, 0] on seed 1 -> mean 1; exact sign flips: only the
    # patterns giving 1, 2, 3 one sign reach |mean| 1, i.e. 2 of 8 (the zeros' signs do not matter) -> p = 0.25
    msat = next(c for c in report["comparisons"] if c["a"] == ["M-SAT", "PE"])
    assert msat["diff"] == pytest.approx(1.0) and msat["p"] == pytest.approx(0.25) and msat["seeds"] == [0, 1]
    # over the seeds: mean differences 2 (seed 0) and 0 (seed 1); flipping them gives |mean| 1 every time -> p = 1
    assert msat["p_seeds"] == pytest.approx(1.0)
    assert msat["lo"] <= 1.0 <= msat["hi"]
    mat = next(c for c in report["comparisons"] if c["a"] == ["MAT", "PE"])
    assert mat["seeds"] == [0] and mat["diff"] == pytest.approx(4.0) and mat["p"] == pytest.approx(2 / 8)
    md = (tmp_path / "results" / "fixture" / "report.md").read_text()
    assert "| Baseline | PE | 2.00 ± 1.00 | [1.00, 3.00] |" in md and "| MAT | PE | 5.00 ± 0.00 [1 of 2 seeds]" in md
    assert "| best | M-SAT PE − Baseline PE | 2 | +1.00 |" in md and "| 0.25 | 1 |" in md


def test_each_run_shows_its_late_loss_beside_its_return_and_their_rank_correlation(tmp_path):
    """The per-run table: late loss = the mean logged loss over the last 10% of steps (hand-computed
    from the curves), and Spearman's rho of late loss against return with its exact permutation p."""
    recipes = tmp_path / "regimes.toml"
    recipes.write_text(RECIPES)
    runs = tmp_path / "results" / "fixture" / "runs"
    runs.mkdir(parents=True)
    # steps 0..100 every 10: the last 10% is steps 90 and 100, so the late loss is the mean of the last two points
    fits = {("baseline", 0): (0.9, 0.7, 1.0), ("baseline", 1): (0.6, 0.4, 4.0), ("msat", 0): (0.8, 0.6, 2.0),
            ("msat", 1): (0.5, 0.3, 5.0), ("mat", 0): (0.7, 0.5, 3.0)}  # (loss at step 90, at 100, return)
    for (variant, seed), (l90, l100, ret) in fits.items():
        r = _result(variant, seed, [ret] * 3)
        r["curve"] = [[s, 2.0] for s in range(10, 90, 10)] + [[90, l90], [100, l100]]
        (runs / f"{variant}__standard__{seed}.json").write_text(json.dumps(r))
    run_cli("experiment", "report", "--results", tmp_path / "results", "--recipes", recipes)
    report = json.loads((tmp_path / "results" / "fixture" / "report.json").read_text())
    late = {(r["model"], r["seed"]): (r["late_loss"], r["return"]) for r in report["runs"]}
    assert late[("Baseline", 0)] == (pytest.approx(0.8), 1.0) and late[("M-SAT", 1)] == (pytest.approx(0.4), 5.0)
    assert [(r["model"], r["seed"]) for r in report["runs"]] == [("Baseline", 0), ("Baseline", 1), ("M-SAT", 0), ("M-SAT", 1), ("MAT", 0)]
    # late losses 0.8, 0.5, 0.7, 0.4, 0.6 against returns 1, 4, 2, 5, 3: ranks exactly reversed, rho = -1;
    # of the 5! = 120 pairings only this one reaches rho = -1 (and one rho = +1): two-sided p = 2/120
    assert report["loss_return"] == {"n": 5, "rho": pytest.approx(-1.0), "p": pytest.approx(2 / 120)}
    md = (tmp_path / "results" / "fixture" / "report.md").read_text()
    assert "over these 5 runs: ρ = -1.00, permutation p = 0.017." in md and "| Baseline | PE | 0 | 0.800 | 1.00 | 0% |" in md


def test_too_few_runs_or_a_constant_loss_give_no_correlation(tmp_path):
    from experiments.report import loss_return_correlation

    rows = [{"late_loss": 0.5 + i / 10, "return": float(i)} for i in range(3)]
    assert loss_return_correlation(rows) is None  # 3 runs: too few for a rank correlation
    rows.append({"late_loss": 0.9, "return": None})  # a run without its evaluation does not count
    assert loss_return_correlation(rows) is None
    assert loss_return_correlation([{"late_loss": 0.5, "return": float(i)} for i in range(6)]) is None  # constant loss


TWO = RECIPES + """
[experiments.later]
regime = "r"
combos = ["baseline/standard"]
seeds = 1
"""


def _two_experiments(tmp_path, cli: bool = True):
    recipes = tmp_path / "regimes.toml"
    recipes.write_text(TWO)
    results = tmp_path / "results"
    for experiment in ("fixture", "later"):
        (results / experiment / "runs").mkdir(parents=True)
        r = {**_result("baseline", 0, [1.0, 2.0, 3.0]), "experiment": experiment}
        (results / experiment / "runs" / "baseline__standard__0.json").write_text(json.dumps(r))
    if cli:
        run_cli("experiment", "report", "--results", results, "--recipes", recipes)
    else:
        write_index(results, experiments(recipes))
    return recipes, results


def _damage_the_later_experiment(results, damage):
    bad = results / "later" / "runs" / "msat__standard__0.json"
    bad.write_text(damage(json.dumps({**_result("msat", 0, [1.0, 2.0, 3.0]), "experiment": "later"})))
    (results / "fixture" / "report.md").write_text("as it was\n")
    (results / "README.md").write_text("as it was\n")
    return bad


def test_a_damaged_result_is_one_line_exit_2_and_no_report_is_rewritten(tmp_path):
    """A truncated file printed only the JSON error; and the reports of the experiments before the bad
    one were rewritten."""
    recipes, results = _two_experiments(tmp_path)
    bad = _damage_the_later_experiment(results, lambda text: text[: len(text) // 2])
    proc = run_cli("experiment", "report", "--results", results, "--recipes", recipes, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith(f"{bad}: not a readable result file"), proc.stderr
    assert (results / "fixture" / "report.md").read_text() == "as it was\n"
    assert (results / "README.md").read_text() == "as it was\n"


@pytest.mark.parametrize("damage, field", [
    (lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "evaluations"}), "no field evaluations"),
    (lambda text: json.dumps({**json.loads(text), "preset": "tiny"}), "preset is 'tiny' there, 'cpu' in baseline__standard__0.json"),
    (lambda text: json.dumps({**json.loads(text), "dataset": {**json.loads(text)["dataset"], "manifest_sha256": "ef" * 32}}),
     "dataset.manifest_sha256 is"),
    (lambda text: text.replace("[11, 12, 13]", "[11, 12, 14]"), "evaluations.best.seeds differ from baseline__standard__0.json's"),
])
def test_a_mismatched_result_is_named_with_its_field_and_no_report_is_rewritten(tmp_path, damage, field):
    """A missing key printed only `evaluations`, other episodes an assertion's traceback (in process: the
    CLI's mapping of this ValueError to one line and exit 2 is the test above)."""
    _, results = _two_experiments(tmp_path, cli=False)
    bad = _damage_the_later_experiment(results, damage)
    with pytest.raises(ValueError) as exc:
        write_index(results, experiments(tmp_path / "regimes.toml"))
    assert str(exc.value).startswith(f"{bad}: {field}"), exc.value
    assert (results / "fixture" / "report.md").read_text() == "as it was\n"
    assert (results / "README.md").read_text() == "as it was\n"


def test_a_results_root_holding_no_experiment_is_refused_and_an_experiment_folder_points_to_its_parent(tmp_path):
    """An empty folder gave an empty README and exit 0; an experiment's folder a stray README in it."""
    recipes, results = _two_experiments(tmp_path)
    (tmp_path / "empty").mkdir()
    proc = run_cli("experiment", "report", "--results", tmp_path / "empty", "--recipes", recipes, check=False)
    assert proc.returncode == 2 and f"{tmp_path / 'empty'} holds none of the experiments fixture, later" in proc.stderr, proc.stderr
    assert not (tmp_path / "empty" / "README.md").exists()
    proc = run_cli("experiment", "report", "--results", results / "fixture", "--recipes", recipes, check=False)
    assert proc.returncode == 2 and f"the results root is the folder above it, {results}" in proc.stderr, proc.stderr
    assert not (results / "fixture" / "README.md").exists()
