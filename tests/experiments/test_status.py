"""`experiment_status`: the state of every planned run and the time left, from the two folders alone."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

from experiments.recipes import ExperimentPlan
from experiments.runner import RunnerConfig
from experiments.runs import PROGRESS_FILE, parse_combos, planned_runs
from experiments.status import experiment_status, format_status, this_machine
from training.config import preset_config

PLAN = ExperimentPlan(name="demo", regime="expert", combos=(("baseline", "standard"), ("msat", "standard")), seeds=2,
                      extra_targets=(29.0,))
DATASET_STEPS = 6_400  # cpu preset: batch 64, 1 epoch -> 100 optimizer steps per run


def _result(variant: str, seed: int, labels, wall_s: float, machine: dict, preset: str = "cpu") -> dict:
    config = dataclasses.asdict(preset_config(preset, variant=variant, pe="standard", seed=seed))
    return {"experiment": "demo", "run": f"{variant}__standard__{seed}", "variant": variant, "pe": "standard", "train_seed": seed,
            "preset": preset, "config": config, "train_wall_s": wall_s, "curve": [[10, 1.0], [100, 0.5]],
            "machine": machine, "dataset": {"steps": DATASET_STEPS, "manifest_sha256": "ab" * 32},
            "evaluations": {label: {"wall_s": 20.0, "returns": [1.0], "episodes": 1, "outcomes": ["death"], "seeds": [7],
                                    "target_rtg": 20.0} for label in labels}}


def test_states_rates_and_time_left(tmp_path):
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "runs").mkdir(parents=True)
    here = this_machine()
    elsewhere = {**here, "cpu": "Some Other CPU"}
    # baseline seed 0: done on this machine at 0.5 s/step; seed 1: trained elsewhere, one evaluation missing
    (results / "runs" / "baseline__standard__0.json").write_text(json.dumps(
        _result("baseline", 0, ["best", "29"], 50.0, here)))
    (results / "runs" / "baseline__standard__1.json").write_text(json.dumps(
        _result("baseline", 1, ["best"], 400.0, elsewhere)))
    # msat seed 0: running at step 40 (a fresh progress file); msat seed 1: an old runner's stale checkpoint at step 30
    (runs / "msat__standard__0").mkdir(parents=True)
    (runs / "msat__standard__0" / PROGRESS_FILE).write_text(json.dumps(
        {"step": 40, "total_steps": 100, "steps_per_second": 2.0, "updated": time.time(), "stopped": False}))
    (runs / "msat__standard__1").mkdir()
    curve = runs / "msat__standard__1" / "losses.csv"
    curve.write_text("step,loss,lr,grad_norm\n10,1.0,0.001,1.0\n30,0.9,0.001,1.0\n")
    old = time.time() - 3600
    import os

    os.utime(curve, (old, old))

    status = experiment_status(PLAN, results, runs, dataset_steps=DATASET_STEPS, parallel=2)
    states = {row.spec.name: (row.state, row.step, row.evaluations_left) for row in status["rows"]}
    assert states == {"baseline__standard__0": ("done", 100, 0), "baseline__standard__1": ("evaluating", 100, 1),
                      "msat__standard__0": ("running", 40, 2), "msat__standard__1": ("stopped", 30, 2)}
    assert status["counts"] == {"done": 1, "evaluating": 1, "running": 1, "stopped": 1, "missing": 0}
    # baseline's rate is this machine's (0.5), not the other machine's (4.0); msat has none, so baseline's stands in
    assert status["seconds_per_step"]["baseline"] == (0.5, "this machine")
    assert status["seconds_per_step"]["msat"] == (0.5, "this machine, another variant")
    # left: 1 evaluation (20 s) + msat s0 60 steps and 2 evaluations + msat s1 70 steps and 2 evaluations
    assert status["time_left_s"] == pytest.approx(20 + (60 * 0.5 + 2 * 20) + (70 * 0.5 + 2 * 20))
    text = format_status(status)
    assert "1 of 4 runs done" in text and "msat__standard__0" in text and "running    40/100 (0.50 s/step now)" in text
    assert "with 2 at once" in text


def test_a_rate_measured_only_on_another_kind_of_cpu_names_that_cpu(tmp_path):
    """A study resumed on a machine of another kind (an EPYC after a Sapphire Rapids, say) has no rate of
    its own yet: the estimate stands on the other machine's, and says whose, as it may be several times off."""
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "runs").mkdir(parents=True)
    elsewhere = {"cpu": "Some Other CPU", "amx_bf16": not this_machine()["amx_bf16"], "avx512_bf16": False}
    (results / "runs" / "baseline__standard__0.json").write_text(json.dumps(
        _result("baseline", 0, ["best", "29"], 300.0, elsewhere)))
    status = experiment_status(PLAN, results, runs, dataset_steps=DATASET_STEPS)
    native = "AMX-BF16" if elsewhere["amx_bf16"] else "no native bf16"
    assert status["seconds_per_step"]["baseline"] == (3.0, f"measured on Some Other CPU, {native}")
    text = format_status(status)
    assert f"baseline 3.00 (measured on Some Other CPU, {native}); msat ?" in text, text
    assert f"seconds per step for a run on this machine ({this_machine()['cpu']}, " in text, text


def test_a_run_s_cpu_seconds_give_its_rate_and_its_pauses_are_left_out(tmp_path):
    """A study lane paused (SIGSTOP) around the test suite: its wall time counts the pause, its CPU
    time does not. A result with train_cpu_s gives CPU seconds per thread per step; a progress
    file with cpu_seconds_per_step gives the running run's rate."""
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "runs").mkdir(parents=True)
    here = {**this_machine(), "threads": 2}
    paused = {**_result("baseline", 0, ["best", "29"], 900.0, here), "train_cpu_s": 80.0}  # 100 steps, 2 threads
    (results / "runs" / "baseline__standard__0.json").write_text(json.dumps(paused))
    older = _result("baseline", 1, ["best", "29"], 900.0, here)  # wall time only: not mixed in with the CPU figure
    (results / "runs" / "baseline__standard__1.json").write_text(json.dumps(older))
    (runs / "msat__standard__0").mkdir(parents=True)
    (runs / "msat__standard__0" / PROGRESS_FILE).write_text(json.dumps(
        {"step": 40, "total_steps": 100, "steps_per_second": 0.1, "cpu_seconds_per_step": 0.7, "updated": time.time()}))
    status = experiment_status(PLAN, results, runs, dataset_steps=DATASET_STEPS)
    assert status["seconds_per_step"]["baseline"] == (0.4, "this machine")  # 80 / 2 / 100, not 900 / 100 nor a median with it
    assert "running    40/100 (0.70 s/step now)" in format_status(status)
    (runs / "msat__standard__1").mkdir()  # just started: a folder, no step written yet
    (runs / "msat__standard__1" / "data.json").write_text("{}")
    text = format_status(experiment_status(PLAN, results, runs, dataset_steps=DATASET_STEPS))
    assert "msat__standard__1            running    starting (of 100 steps), 2 evaluation(s) left" in text, text


def test_training_records_cpu_seconds_that_leave_out_time_it_did_not_compute(random_dataset, tmp_path):
    """The real training loop: a step callback that sleeps 1.5 s (as a paused process would)
    adds to wall_s, not to cpu_s."""
    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.train import train

    slept = []

    def sleep_once(metrics):
        if not slept:
            time.sleep(1.5)
            slept.append(metrics["step"])

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: a wall-clock cpu_s would be off by the whole sleep
    try:
        with TrajectoryDataset.open(random_dataset) as ds:
            metrics = train(preset_config("tiny", variant="baseline", max_timesteps=320), ds, tmp_path / "run",
                            progress=False, on_step=sleep_once)
    finally:
        torch.set_num_threads(threads)
    assert slept and metrics["machine"]["threads"] == 1 and metrics["cpu_s"] > 0
    assert metrics["wall_s"] - metrics["cpu_s"] > 1.4, metrics


def test_a_missing_run_without_any_measurement_is_named_not_guessed(tmp_path):
    status = experiment_status(PLAN, tmp_path / "results", tmp_path / "runs", dataset_steps=DATASET_STEPS)
    assert status["counts"]["missing"] == 4 and status["time_left_unknown_runs"] == 4
    assert status["time_left_unknown"] == {"length": 0, "rate": 4}
    assert "4 run(s) without any measured rate not counted" in format_status(status)


def test_runs_whose_dataset_size_is_unknown_say_so_not_that_a_rate_is_missing(tmp_path):
    status = experiment_status(PLAN, tmp_path / "results", tmp_path / "runs", dataset_steps=None)
    assert status["time_left_unknown"] == {"length": 4, "rate": 0}
    text = format_status(status)
    assert "4 run(s) of unknown length not counted" in text and f"corridor experiment data {PLAN.regime}" in text
    assert "without any measured rate" not in text


def test_combos_pick_and_order_the_runs_and_an_unknown_one_names_the_valid_ones(tmp_path):
    combos = parse_combos("msat/standard")
    names = [s.name for s in planned_runs(PLAN, combos=combos)]
    assert names == ["msat__standard__0", "msat__standard__1"]
    with pytest.raises(ValueError, match="has no combination mat/none; its combinations are baseline/standard, msat/standard"):
        RunnerConfig(plan=PLAN, data=tmp_path, runs_dir=tmp_path, results_dir=tmp_path, combos=parse_combos("mat/none"))
    with pytest.raises(ValueError, match="VARIANT/PE pairs"):
        parse_combos("msat")


def test_a_recipe_file_that_is_missing_or_not_toml_is_named(tmp_path):
    from experiments.recipes import experiments

    with pytest.raises(ValueError, match=f"{tmp_path / 'none.toml'}: no such recipe file"):
        experiments(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("x = [\n")
    with pytest.raises(ValueError, match=f"{tmp_path / 'bad.toml'}: not a valid recipe file"):
        experiments(tmp_path / "bad.toml")


def test_a_result_of_another_request_is_refused_naming_the_file_and_the_field(tmp_path):
    """`status --preset tiny` over cpu results counted them all as done; so did the runner, over another dataset."""
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "runs").mkdir(parents=True)
    path = results / "runs" / "baseline__standard__0.json"
    path.write_text(json.dumps(_result("baseline", 0, ["best", "29"], 50.0, this_machine())))
    assert experiment_status(PLAN, results, runs, preset="cpu")["counts"]["done"] == 1
    with pytest.raises(ValueError, match=f"^{path}: preset is 'cpu' there, 'tiny' requested"):
        experiment_status(PLAN, results, runs, preset="tiny")
    with pytest.raises(ValueError, match=f"^{path}: dataset.manifest_sha256 is '{'ab' * 32}' there, '{'cd' * 32}' requested"):
        experiment_status(PLAN, results, runs, manifest_sha256="cd" * 32)
    other = ExperimentPlan(name="demo", regime="expert", combos=PLAN.combos, seeds=2, overrides=(("learning_rate", 5e-3),))
    with pytest.raises(ValueError, match=f"^{path}: config.learning_rate is 0.001 there, 0.005 requested"):
        experiment_status(other, results, runs)


@pytest.mark.parametrize("damage, field", [
    (lambda text: text[: len(text) // 2], "not a readable result file"),
    (lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "evaluations"}), "no field evaluations"),
    (lambda text: json.dumps({**json.loads(text), "evaluations": {"best": {"returns": [1.0]}}}), "no field evaluations.best.episodes"),
])
def test_a_damaged_result_file_is_named_with_its_field(tmp_path, damage, field):
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "runs").mkdir(parents=True)
    path = results / "runs" / "baseline__standard__0.json"
    path.write_text(damage(json.dumps(_result("baseline", 0, ["best"], 50.0, this_machine()))))
    with pytest.raises(ValueError, match=f"^{path}: {field}"):
        experiment_status(PLAN, results, runs)
