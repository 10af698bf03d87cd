"""`corridor experiment report` on hand-written result files: numbers computed by hand."""

from __future__ import annotations

import json

import pytest

from conftest import run_cli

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
            "preset": "cpu", "config": {}, "dataset": {"manifest_sha256": "ab" * 32, "recipe": None, "steps": 100, "episodes": 5,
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
    assert msat["lo"] <= 1.0 <= msat["hi"]
    mat = next(c for c in report["comparisons"] if c["a"] == ["MAT", "PE"])
    assert mat["seeds"] == [0] and mat["diff"] == pytest.approx(4.0) and mat["p"] == pytest.approx(2 / 8)
    md = (tmp_path / "results" / "fixture" / "report.md").read_text()
    assert "| Baseline | PE | 2.00 ± 1.00 | [1.00, 3.00] |" in md and "| MAT | PE | 5.00 ± 0.00 [1 of 2 seeds]" in md
    assert "| best | M-SAT PE − Baseline PE | 2 | +1.00 |" in md and "| 0.25 |" in md
