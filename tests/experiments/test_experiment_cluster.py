"""`corridor experiment run --address` on a live two-node Ray cluster (tests/ray_cluster.py), at the tiny preset.

What must match a sequential run exactly, and what may differ. Training and evaluation are
deterministic on one machine for a given thread count, so with one torch thread per run both ways
every field that describes the model and its evaluations is equal: the config, the dataset facts,
the loss curve and final loss, and every evaluation's returns, lengths, outcomes and engine seeds
-- and so the report's tables, paired comparisons and conditioning curve. What may differ is where
and how long: ``node``, ``code`` (the tree may change between the two runs), wall and CPU times (``train_wall_s``, ``train_cpu_s``,
``train_session_s``, each evaluation's ``wall_s``) and so the report's cost table, and ``checkpoint_sha256`` (the checkpoint stores its
wall time).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import CORRIDOR, REPO, run_cli

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ray_cluster import two_node_cluster  # noqa: E402

pytestmark = [pytest.mark.cluster, pytest.mark.timeout(600)]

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
combos = ["baseline/standard", "msat/standard"]
seeds = 1
overrides = { epochs = 3 }   # 75 optimizer steps (~10 s on one EPYC thread): long enough to kill a node in the middle of one
"""
MAY_DIFFER = {"node", "train_wall_s", "train_cpu_s", "train_session_s", "checkpoint_sha256", "code"}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with two_node_cluster(tmp_path_factory.mktemp("cluster")) as c:
        yield c


@pytest.fixture(scope="module")
def study(tmp_path_factory, policy_registry):
    """The recipe, its dataset and a sequential run of it (one torch thread, as each cluster task has)."""
    root = tmp_path_factory.mktemp("study")
    recipes = root / "regimes.toml"
    recipes.write_text(RECIPES)
    data = root / "tinymix"
    run_cli("experiment", "data", "tinymix", "--out", data, "--recipes", recipes, "--registry", policy_registry)
    common = ["--data", data, "--recipes", recipes, "--preset", "tiny", "--episodes", 3, "--envs", 3, "--eval-workers", 1,
              "--teacher", "tiny-expert", "--registry", policy_registry, "--threads", 1]
    run_cli("experiment", "run", "tiny", *common, "--parallel", 1, "--results", root / "sequential", "--runs", root / "runs-sequential",
            timeout=600)
    return root, common


def _results(results: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((results / "tiny" / "runs").glob("*.json"))}


def _comparable(result: dict) -> dict:
    out = {k: v for k, v in result.items() if k not in MAY_DIFFER}
    out["evaluations"] = {label: {k: v for k, v in ev.items() if k != "wall_s"} for label, ev in result["evaluations"].items()}
    return out


def _report(results: Path) -> dict:
    summary = json.loads((results / "tiny" / "report.json").read_text())
    return {k: summary[k] for k in ("tables", "comparisons", "conditioning", "reference", "dataset")}


def test_runs_land_on_both_nodes_and_report_as_a_sequential_run_does(cluster, study):
    root, common = study
    out = root / "cluster"
    proc = run_cli("experiment", "run", "tiny", *common, "--address", cluster.address, "--results", out,
                   "--runs", root / "runs-cluster", timeout=600)
    assert "2 runs submitted" in proc.stdout, proc.stdout
    on_cluster, sequential = _results(out), _results(root / "sequential")
    assert set(on_cluster) == set(sequential) == {"baseline__standard__0", "msat__standard__0"}
    assert {r["node"]["ray_node_id"] for r in on_cluster.values()} == {cluster.head_id, cluster.node_b_id}
    assert all("ray_node_id" not in r["node"] for r in sequential.values())  # the sequential run used no Ray
    for name in sequential:
        assert _comparable(on_cluster[name]) == _comparable(sequential[name]), name
    assert _report(out) == _report(root / "sequential")


def test_a_run_whose_node_dies_is_retried_and_every_result_is_written(cluster, study):
    """Node B's raylet is SIGKILLed while a run trains there (runs last: node B stays dead). Ray
    retries the run on the head; the nodes share this disk, so it resumes from its checkpoint, and
    its result equals the sequential run's."""
    root, common = study
    out, runs = root / "cluster-kill", root / "runs-kill"
    driver = subprocess.Popen([*CORRIDOR, "experiment", "run", "tiny", *map(str, common), "--address", cluster.address,
                               "--results", str(out), "--runs", str(runs), "--checkpoint-every", "0.5"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    raylet = cluster.raylet_of(cluster.node_b)
    victim = None
    try:
        deadline = time.time() + 300
        while victim is None and driver.poll() is None and time.time() < deadline:
            for progress in runs.glob("*/progress.json"):
                p = json.loads(progress.read_text())
                if p["node"].get("ray_node_id") == cluster.node_b_id and (progress.parent / "model.pt").is_file():
                    raylet.send_signal(signal.SIGKILL)
                    victim = (progress.parent.name, p["step"])
                    break
            time.sleep(0.05)
        stdout, _ = driver.communicate(timeout=400)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert victim is not None, "no run was seen training on node B before the experiment ended"
    assert driver.returncode == 0, stdout
    name, step_at_kill = victim
    assert f"{name}: resuming" in stdout, stdout  # the retry found the checkpoint on the shared disk
    results, sequential = _results(out), _results(root / "sequential")
    assert set(results) == set(sequential)
    assert results[name]["node"]["ray_node_id"] == cluster.head_id  # retried on the survivor
    for run in results:
        assert _comparable(results[run]) == _comparable(sequential[run]), run
    print(f"node B killed while {name} was at step {step_at_kill}; retried on the head and resumed")
