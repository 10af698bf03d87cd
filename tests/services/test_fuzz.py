"""Schemathesis against the live OpenAPI spec, bounded in examples and time: no 5xx, no traceback."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_cli
from harness import WRITE, Server

ST = str(Path(sys.executable).with_name("st"))


@pytest.mark.timeout(600)
def test_no_server_error_on_generated_requests(tmp_path, policy_registry, random_dataset):
    """With a dataset and a Decision Transformer in the home, so trainings, sessions and /v1/act are reached too."""
    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.train import run

    home = tmp_path / "home"
    shutil.copytree(random_dataset, home / "datasets" / "fz")
    with TrajectoryDataset.open(random_dataset) as ds:
        run(preset_config("tiny", variant="msat", epochs=1), ds, tmp_path / "run", progress=False)
    run_cli("models", "import", tmp_path / "run", "--name", "fz-msat", "--home", home)
    # small limits, so the valid jobs the fuzzer submits stay tiny and few
    srv = Server(home, policy_registry, max_rollout_steps=50, max_eval_episodes=2, max_queued_jobs=2,
                 max_rollout_workers=1, max_sessions=8).start()
    try:
        proc = subprocess.run([ST, "run", f"{srv.url}/openapi.json", "--checks", "not_a_server_error", "-n", "10",
                               "-H", f"Authorization: Bearer {WRITE}", "--phases", "examples,coverage,fuzzing",
                               "--generation-database", "none", "--seed", "1", "--request-timeout", "30"],
                              capture_output=True, text=True, timeout=420, cwd=tmp_path)
    finally:
        srv.kill()
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    counts = re.search(r"(\d+) generated, (\d+) passed", out)
    assert counts and int(counts[1]) == int(counts[2]) > 200 and "failure" not in out.split("SUMMARY")[-1].lower(), out[-3000:]
    log = srv.log.read_text()
    assert "Traceback" not in log, log[-4000:]
