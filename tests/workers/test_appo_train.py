"""Sample Factory training through `corridor appo train`: resume really continues, stop is clean."""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from conftest import CORRIDOR, REPO, run_cli

TINY = ["--workers", 1, "--envs-per-worker", 2, "--batch-size", 256, "--rollout", 32, "--device", "cpu", "--seed", 3]


def _checkpoints(out: Path) -> list[tuple[int, int]]:
    """(train_step, env_steps) of every checkpoint_*.pth, sorted."""
    found = []
    for p in (out / "deadly_corridor_appo" / "checkpoint_p0").glob("checkpoint_*.pth"):
        m = re.match(r"checkpoint_(\d+)_(\d+)\.pth", p.name)
        found.append((int(m[1]), int(m[2])))
    return sorted(found)


def test_resume_continues_frames_and_steps(tmp_path):
    out = tmp_path / "appo"
    first = run_cli("appo", "train", "--frames", 2048, "--out", out, *TINY, timeout=400)
    assert "frames" in first.stderr  # progress lines
    before = _checkpoints(out)
    assert before and before[-1][1] >= 2048
    proc = run_cli("appo", "train", "--frames", 2048, "--out", out, *TINY, check=False)
    assert proc.returncode == 2 and "pass --resume" in proc.stderr
    run_cli("appo", "train", "--frames", before[-1][1] + 1500, "--out", out, "--resume", *TINY, timeout=400)
    after = _checkpoints(out)
    # continued from the saved counters, not restarted from 0 over the old checkpoint
    assert after[-1][0] > before[-1][0] and after[-1][1] > before[-1][1] + 1000
    assert all(step >= before[-1][0] for step, _ in after)
    proc = run_cli("appo", "train", "--frames", 99999, "--out", out, "--resume", *TINY[:-4], "--batch-size", 512, "--rollout", 32, check=False)
    assert proc.returncode == 2 and "batch-size=512 but the experiment" in proc.stderr and "256" in proc.stderr


def _session_processes(sid: int) -> list[int]:
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid:  # field 6 of /proc/pid/stat: session id
            pids.append(int(stat.parent.name))
    return pids


def test_stop_saves_a_checkpoint_and_leaves_no_process(tmp_path):
    out = tmp_path / "appo"
    # A background job from a non-interactive shell: SIGINT ignored, in its own session.
    console = open(tmp_path / "console.log", "w")  # a file, not a pipe nobody reads
    proc = subprocess.Popen(
        [*CORRIDOR, "appo", "train", "--frames", "1000000000", "--out", str(out), "--save-every-sec", "100000", *map(str, TINY)],
        cwd=REPO, stdout=console, stderr=subprocess.STDOUT, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        log = out / "deadly_corridor_appo" / "sf_log.txt"
        deadline = time.time() + 180
        while time.time() < deadline and not (log.is_file() and "Fps is" in log.read_text()):
            assert proc.poll() is None, (tmp_path / "console.log").read_text()[-3000:]
            time.sleep(1)
        assert log.is_file() and "Fps is" in log.read_text(), "training did not start in time"
        assert not _checkpoints(out)
        stopped = run_cli("appo", "stop", "--out", out, timeout=300)
        assert "final checkpoint saved" in stopped.stdout
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        console.close()
    assert _checkpoints(out), "the stop saved a final checkpoint"
    deadline = time.time() + 20  # multiprocessing's resource tracker leaves right after its parent
    while _session_processes(proc.pid) and time.time() < deadline:
        time.sleep(0.5)
    assert _session_processes(proc.pid) == [], "no Sample Factory worker or vizdoom engine left behind"
    proc = run_cli("appo", "stop", "--out", out, check=False)
    assert proc.returncode == 2 and "no training is running" in proc.stderr


@pytest.mark.parametrize("args,message", [
    (["--frames", 0], "frames must be positive"),
    (["--frames", 10, "--envs-per-worker", 3], "must be even"),
    (["--frames", 10, "--device", "tpu"], "device must be one of auto, cpu, gpu"),
])
def test_bad_training_arguments(tmp_path, args, message):
    proc = run_cli("appo", "train", "--out", tmp_path / "x", *args, check=False)
    assert proc.returncode == 2 and message in proc.stderr


@pytest.mark.parametrize("field", ["workers", "envs_per_worker", "batch_size", "rollout", "save_every_sec"])
def test_a_count_below_one_is_refused_naming_it(field, tmp_path):
    from workers.appo import AppoTrainConfig

    with pytest.raises(ValueError, match=f"{field} must be >= 1, got 0"):
        AppoTrainConfig(frames=1000, out=tmp_path, **{field: 0})
