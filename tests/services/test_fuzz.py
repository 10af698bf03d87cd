"""Schemathesis against the live OpenAPI spec, bounded in examples and time: no 5xx, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from harness import WRITE, Server

ST = str(Path(sys.executable).with_name("st"))


@pytest.mark.timeout(600)
def test_no_server_error_on_generated_requests(tmp_path, policy_registry):
    # small limits, so the valid jobs the fuzzer submits stay tiny and few
    srv = Server(tmp_path / "home", policy_registry, max_rollout_steps=50, max_eval_episodes=2, max_queued_jobs=2,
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
    assert "generated" in out and " failed" not in out.split("Test cases:")[-1].splitlines()[1], out[-2000:]
    log = srv.log.read_text()
    assert "Traceback" not in log, log[-4000:]
