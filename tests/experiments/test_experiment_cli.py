"""`corridor experiment data | run | report` at tiny size, with a recipe file of the test's own."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from conftest import run_cli

RECIPES = """
[regimes.tinymix]
policy = "tiny-expert"
steps = 400
workers = 0
envs_per_worker = 2
seed = 5
episode_epsilons = [0.0, 1.0]

[experiments.tiny]
regime = "tinymix"
combos = ["baseline/standard", "msat/standard", "grouped/standard"]
seeds = 2
extra_targets = [3.0]
conditioning_targets = [0.5]
"""


@pytest.fixture(scope="module")
def recipes(tmp_path_factory):
    path = tmp_path_factory.mktemp("recipes") / "regimes.toml"
    path.write_text(RECIPES)
    return path


@pytest.fixture(scope="module")
def regime_data(tmp_path_factory, recipes, policy_registry):
    out = tmp_path_factory.mktemp("regime") / "tinymix"
    proc = run_cli("experiment", "data", "tinymix", "--out", out, "--recipes", recipes, "--registry", policy_registry)
    return out, proc.stdout.rsplit("manifest sha256 ", 1)[1].strip(" )\n")


def test_a_regime_is_one_command_and_the_same_recipe_gives_the_same_manifest(regime_data, recipes, policy_registry, tmp_path):
    out, digest = regime_data
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["extra"]["recipe"]["regime"] == "tinymix" and manifest["extra"]["recipe"]["episode_epsilons"] == [0.0, 1.0]
    info = json.loads(run_cli("dataset", "info", out, "--json").stdout)
    by_eps = info["return_by_epsilon"]
    assert set(by_eps) <= {"0", "1"} and sum(v["episodes"] for v in by_eps.values()) == info["episodes"]
    assert sum(v["steps"] for v in by_eps.values()) == info["steps"]
    again = run_cli("experiment", "data", "tinymix", "--out", tmp_path / "again", "--recipes", recipes, "--registry", policy_registry)
    assert again.stdout.rsplit("manifest sha256 ", 1)[1].strip(" )\n") == digest
    bad = run_cli("experiment", "data", "nope", "--out", tmp_path / "x", "--recipes", recipes, check=False)
    assert bad.returncode == 2 and "unknown regime 'nope'; regimes are tinymix" in bad.stderr


def test_per_episode_epsilon_plays_as_recorded(policy_registry):
    """Greedy play with episode epsilons {0, 1}: an epsilon-0 episode is the argmax, an epsilon-1 one uniform."""
    from workers.appo_policy import BatchedAppoPolicy
    from workers.policy_knobs import ActionMixing
    from workers.policy_registry import PolicyRegistry

    net, _ = PolicyRegistry(policy_registry).load_net("tiny-expert")
    policy = BatchedAppoPolicy(net, 16, ActionMixing(greedy=True, episode_epsilons=(0.0, 1.0)), seed=3)
    plain = BatchedAppoPolicy(net, 16, ActionMixing(greedy=True), seed=3)
    for i in range(16):
        policy.reset(i)
        plain.reset(i)
    eps = np.array([policy.episode_epsilon(i) for i in range(16)])
    assert set(eps) == {0.0, 1.0}
    obs = np.random.default_rng(0).integers(0, 256, (16, 3, 72, 128), dtype=np.uint8)
    differs = np.zeros(16)
    for _ in range(30):
        differs += (policy.act(obs, np.arange(16)) != plain.act(obs, np.arange(16))).any(axis=1)
    assert (differs[eps == 0.0] == 0).all()  # never replaced
    assert (differs[eps == 1.0] > 15).all()  # uniform sub-actions: the whole action matches the argmax 1 time in 54


def test_run_resume_and_report_from_result_files_alone(regime_data, recipes, policy_registry, tmp_path):
    data, digest = regime_data
    results, runs = tmp_path / "results", tmp_path / "runs"
    args = ["experiment", "run", "tiny", "--data", data, "--results", results, "--runs", runs, "--recipes", recipes,
            "--preset", "tiny", "--episodes", 3, "--envs", 3, "--eval-workers", 1, "--teacher", "tiny-expert",
            "--registry", policy_registry, "--max-seeds", 1]
    first = run_cli(*args, timeout=900)
    assert "baseline__standard__0: training" in first.stdout and "msat__standard__0: target best" in first.stdout
    r = json.loads((results / "tiny" / "runs" / "msat__standard__0.json").read_text())
    assert r["dataset"]["manifest_sha256"] == digest and r["dataset"]["recipe"]["regime"] == "tinymix"
    assert set(r["evaluations"]) == {"best", "3", "0.5"} and r["machine"]["cpu"] and r["precision"] in ("bf16", "fp32")
    assert len(r["checkpoint_sha256"]) == 64 and r["train_wall_s"] > 0 and r["curve"][-1][0] == r["dataset"]["steps"] // r["config"]["batch_size"]
    best = r["evaluations"]["best"]
    assert best["target_rtg"] == pytest.approx(r["dataset"]["best_return"]) and len(best["returns"]) == 3
    baseline = json.loads((results / "tiny" / "runs" / "baseline__standard__0.json").read_text())
    assert baseline["evaluations"]["best"]["seeds"] == best["seeds"], "every run plays the same episodes"
    grouped = json.loads((results / "tiny" / "runs" / "grouped__standard__0.json").read_text())
    groups = grouped["config"]["model"]["groups"]  # 'auto' as training resolved it from the dataset: a partition
    assert len(r["code"]["commit"]) == 40  # the code that made it
    assert grouped["groups_requested"] == "auto" and sorted(d for g in groups for d in g) == ["attack", "move", "strafe", "turn"]
    assert grouped["evaluations"]["best"]["seeds"] == best["seeds"]
    again = run_cli(*args, timeout=900)
    assert ": training" not in again.stdout and again.stdout.count("already done") == 3
    _another_request_is_refused(args, results, recipes, policy_registry, tmp_path)

    # the report needs only the result files: remove every checkpoint first
    for ckpt in runs.rglob("model.pt"):
        ckpt.unlink()
    run_cli("experiment", "report", "--results", results, "--recipes", recipes)
    md = (results / "tiny" / "report.md").read_text()
    expected = np.mean(best["returns"])
    assert f"| M-SAT | PE | {expected:.2f} ± 0.00 [1 of 2 seeds]" in md and "(14.88 ± 0.44)" not in md and "14.88 ± 0.44" in md
    assert "M-SAT PE − Baseline PE" in md and "Teacher (APPO)" in md and "Random" in md
    with open(results / "tiny" / "report.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {row["model"] for row in rows} >= {"Baseline", "M-SAT", "teacher", "random"}
    for png in ("report.png", "curves.png", "conditioning.png"):
        assert (results / "tiny" / png).read_bytes()[:4] == b"\x89PNG"
    assert "Experiment `tiny`" in (results / "README.md").read_text()


def _with(args: list, flag: str, value) -> list:
    out = list(args)
    out[out.index(flag) + 1] = value
    return out


def _another_request_is_refused(args, results, recipes, policy_registry, tmp_path):
    """Over results made by one request, another (other data, preset, episodes, teacher) was told
    "already done" for every run, exit 0, and would have trained a missing run on its own terms and
    mixed it in (or overwritten the reference rows). Refused, naming the file and the field, before
    anything is written."""
    import shutil

    other_recipes = tmp_path / "other.toml"  # the same regime name, another seed: another dataset
    other_recipes.write_text(recipes.read_text().replace("seed = 5", "seed = 6"))
    other = tmp_path / "other-data"
    run_cli("experiment", "data", "tinymix", "--out", other, "--recipes", other_recipes, "--registry", policy_registry)
    registry = tmp_path / "registry"
    shutil.copytree(policy_registry, registry)
    shutil.copytree(registry / "tiny-expert", registry / "tiny-other")
    before = {p: p.read_bytes() for p in results.rglob("*") if p.is_file()}
    first = results / "tiny" / "runs" / "baseline__standard__0.json"
    for flag, value, field in (("--data", other, "dataset.manifest_sha256 is '"), ("--preset", "cpu", "preset is 'tiny' there, 'cpu'"),
                               ("--episodes", 4, "evaluations.best.episodes is 3 there, 4 requested"),
                               ("--registry", registry, None)):
        refused = _with(args, flag, value)
        if field is None:  # the results match; the committed teacher row does not
            refused = _with(refused, "--teacher", "tiny-other")
            field = "policy_id is 'tiny-expert' there, 'tiny-other' requested (--teacher)"
            path = results / "tiny" / "reference" / "teacher.json"
        else:
            path = first
        proc = run_cli(*refused, check=False)
        assert proc.returncode == 2 and "already done" not in proc.stdout and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.startswith(f"{path}: {field}"), proc.stderr
    status = ["experiment", "status", "tiny", "--recipes", recipes, "--results", results, "--runs", tmp_path / "runs"]
    assert "3 of 6 runs done" in run_cli(*status, "--preset", "tiny").stdout
    proc = run_cli(*status, check=False)  # the default preset, cpu
    assert proc.returncode == 2 and f"{first}: preset is 'tiny' there, 'cpu' requested" in proc.stderr, proc.stderr
    proc = run_cli(*status, "--preset", "tiny", "--data", other, check=False)
    assert proc.returncode == 2 and f"{first}: dataset.manifest_sha256 is" in proc.stderr, proc.stderr
    # the reference rows alone: a different --episodes was played again over the committed rows
    alone = tmp_path / "alone"
    shutil.copytree(results / "tiny" / "reference", alone / "tiny" / "reference")
    proc = run_cli(*_with(_with(args, "--results", alone), "--episodes", 4), check=False)
    assert proc.returncode == 2 and proc.stderr.startswith(
        f"{alone / 'tiny' / 'reference' / 'random.json'}: episodes is 3 there, 4 requested (--episodes)"), proc.stderr
    assert not (alone / "tiny" / "runs").exists()
    for path in (alone / "tiny" / "reference").iterdir():
        assert path.read_bytes() == before[results / "tiny" / "reference" / path.name]
    assert {p: p.read_bytes() for p in results.rglob("*") if p.is_file()} == before


def test_a_request_is_checked_before_any_work(regime_data, recipes, policy_registry, tmp_path):
    """An altered teacher was found only after the random row had been played, and worded as a bad
    input like any error of the work; a dataset that records no recipe was run on."""
    import shutil

    from conftest import write_synthetic

    data, _ = regime_data
    registry = tmp_path / "registry"
    shutil.copytree(policy_registry, registry)
    with open(registry / "tiny-expert" / "policy.pt", "ab") as fh:
        fh.write(b"altered")
    results = tmp_path / "results"
    args = ["experiment", "run", "tiny", "--data", data, "--results", results, "--runs", tmp_path / "runs", "--recipes", recipes,
            "--preset", "tiny", "--episodes", 3, "--envs", 3, "--eval-workers", 1, "--teacher", "tiny-expert", "--registry", registry]
    proc = run_cli(*args, check=False)
    assert proc.returncode == 2 and proc.stderr.startswith(f"{registry / 'tiny-expert' / 'policy.pt'}: SHA-256"), proc.stderr
    assert not results.exists() and not (tmp_path / "runs").exists()
    plain = write_synthetic(tmp_path / "plain", [[40, 40]])  # a dataset, but not made by a recipe
    proc = run_cli(*_with(_with(args, "--data", plain), "--registry", policy_registry), check=False)
    assert proc.returncode == 2 and proc.stderr.startswith(f"{plain} records no recipe in its manifest: experiment 'tiny' needs "
                                                           f"the dataset of regime 'tinymix'"), proc.stderr
    assert not results.exists()
    (tmp_path / "exp" / "runs").mkdir(parents=True)  # --results naming one experiment's folder, not the root above it
    proc = run_cli(*_with(args, "--results", tmp_path / "exp"), check=False)
    assert proc.returncode == 2 and f"{tmp_path / 'exp'} holds runs/ itself: it is one experiment's folder" in proc.stderr


def test_status_takes_the_runs_length_from_the_regime_s_dataset(regime_data, recipes, tmp_path):
    data, _ = regime_data
    args = ["experiment", "status", "tiny", "--recipes", recipes, "--results", tmp_path / "r", "--runs", tmp_path / "runs"]
    assert "6 run(s) of unknown length not counted" in run_cli(*args).stdout  # no result of the regime yet
    known = run_cli(*args, "--data", data).stdout  # the length is known now; no rate is measured yet
    assert "unknown length" not in known and "6 run(s) without any measured rate not counted" in known, known
    bad = run_cli("experiment", "status", "--data", data, "--results", tmp_path / "r", check=False)  # the repository's 4 experiments
    assert bad.returncode == 2 and "--data is one regime's dataset: name the experiment too" in bad.stderr
    missing = run_cli(*args, "--data", tmp_path / "none", check=False)  # a dataset error, as every command's: 1
    assert missing.returncode == 1 and f"{tmp_path / 'none' / 'manifest.json'}: no manifest" in missing.stderr, missing.stderr


def test_a_run_of_zero_runs_at_once_is_refused_before_anything_starts(recipes, tmp_path):
    """--parallel 0 read as 'not given' and started the experiment on the default; a report of a results folder
    that is not there was a traceback."""
    proc = run_cli("experiment", "run", "tiny", "--recipes", recipes, "--data", tmp_path / "none", "--results", tmp_path / "r",
                   "--runs", tmp_path / "runs", "--parallel", "0", check=False)
    assert proc.returncode == 2 and "parallel must be >= 1, got 0" in proc.stderr and not (tmp_path / "runs").exists(), proc.stderr
    proc = run_cli("experiment", "report", "--recipes", recipes, "--results", tmp_path / "nowhere", check=False)
    assert proc.returncode == 2 and f"{tmp_path / 'nowhere'}: no such results folder" in proc.stderr and "Traceback" not in proc.stderr


def test_more_gpus_per_run_than_the_cluster_has_is_refused_naming_the_count(tmp_path):
    """Ray would hold every run for GPUs that never come: the experiment waited forever on this CPU machine."""
    from experiments.recipes import ExperimentPlan
    from experiments.runner import RunnerConfig, _run_on_ray

    plan = ExperimentPlan(name="demo", regime="expert", combos=(("baseline", "standard"),), seeds=1)
    config = RunnerConfig(plan=plan, data=tmp_path, runs_dir=tmp_path / "runs", results_dir=tmp_path, parallel=2, gpus_per_run=1)
    (tmp_path / "runs").mkdir()
    with pytest.raises(ValueError, match=r"gpus-per-run 1, but the Ray cluster has 0 GPU\(s\) here; pass --gpus-per-run 0"):
        _run_on_ray(config, [], land=None, outcome={}, on_event=lambda msg: None)
    import ray

    assert not ray.is_initialized()  # the embedded Ray it started is shut down
