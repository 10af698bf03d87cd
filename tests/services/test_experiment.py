"""`corridor experiment` at tiny size: runs, resumes, and writes the Table 6.3-shaped report."""

from __future__ import annotations

import csv
import json

from conftest import run_cli


def test_experiment_report_and_resume(random_dataset, tmp_path, policy_registry):
    args = ["experiment", "--data", random_dataset, "--out", tmp_path / "exp", "--variants", "baseline,msat", "--pe", "standard",
            "--seeds", 1, "--preset", "tiny", "--episodes", 2, "--envs", 2, "--no-action-pe",
            "--teacher", "tiny-expert", "--registry", policy_registry]
    first = run_cli(*args, timeout=900)
    assert "baseline__standard__0: training" in first.stdout and "msat__standard__0: training" in first.stdout
    report = json.loads((tmp_path / "exp" / "report.json").read_text())
    rows = {(r["model"], r["pe"]): r for r in report["rows"]}
    assert set(rows) == {("Baseline", "PE"), ("M-SAT", "PE")}
    for r in rows.values():
        assert len(r["per_seed"]) == 1 and r["mean"] == r["per_seed"][0] and r["thesis"]
        run = json.loads((tmp_path / "exp" / "runs" / f"{r['variant']}__standard__0" / "eval.json").read_text())
        assert run["return_mean"] == r["mean"] and run["episodes"] == 2
    assert report["teacher"]["policy_id"] == "tiny-expert" and report["random"]["policy_id"] == "random"
    md = (tmp_path / "exp" / "report.md").read_text()
    assert "| Baseline |" in md and "| M-SAT |" in md and "Teacher" in md and "Random" in md and "(14.88 ± 0.44)" in md
    with open(tmp_path / "exp" / "report.csv") as fh:
        assert [row["model"] for row in csv.DictReader(fh)] == ["Baseline", "M-SAT", "Teacher", "Random"]
    assert (tmp_path / "exp" / "report.png").read_bytes()[:4] == b"\x89PNG"
    again = run_cli(*args, timeout=900)  # resumes: nothing is trained twice
    assert "training" not in again.stdout and again.stdout.count("already done") == 2
    partial = run_cli("experiment", "--data", random_dataset, "--out", tmp_path / "exp", "--variants", "baseline,msat,mat",
                      "--pe", "standard", "--seeds", 2, "--preset", "tiny", "--episodes", 2, "--envs", 2, "--no-action-pe",
                      "--report-only", timeout=900)  # a report of what is finished, nothing trained
    assert "training" not in partial.stdout and "[1 of 2 seeds]" in partial.stdout
    assert not (tmp_path / "exp" / "runs" / "mat__standard__0").exists()
    rows = {r["model"]: r for r in json.loads((tmp_path / "exp" / "report.json").read_text())["rows"]}
    assert rows["MAT"]["per_seed"] == [] and rows["MAT"]["mean"] is None and len(rows["M-SAT"]["per_seed"]) == 1
    bad = run_cli("experiment", "--data", random_dataset, "--out", tmp_path / "bad", "--variants", "gato", check=False)
    assert bad.returncode == 2 and "unknown variant 'gato'" in bad.stderr
