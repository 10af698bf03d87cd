"""The rollout CLI, run as users run it (in-process worker: `--workers 0`)."""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np

from conftest import CORRIDOR, REPO, run_cli
from datasets import TrajectoryDataset, verify_dataset


def test_rollout_writes_whole_episodes_and_is_reproducible(tmp_path):
    for name in ("a", "b"):
        proc = run_cli("rollout", "--workers", 0, "--steps", 400, "--seed", 3, "--shard-steps", 150, "--out", tmp_path / name)
        assert "wrote" in proc.stdout
        assert "written=" in proc.stderr and "committed=" in proc.stderr  # the progress line says both
    c = tmp_path / "c"
    run_cli("rollout", "--workers", 0, "--steps", 400, "--seed", 4, "--out", c)
    with TrajectoryDataset.open(tmp_path / "a") as a, TrajectoryDataset.open(tmp_path / "b") as b, TrajectoryDataset.open(c) as other:
        assert a.num_steps >= 400 and len(a.shards) >= 2
        done = a.read("terminated", 0, a.num_steps) | a.read("truncated", 0, a.num_steps)
        assert done[a.episode_ends - 1].all() and done.sum() == a.num_episodes  # whole episodes only
        assert np.array_equal(a.episode_seeds, b.episode_seeds)
        assert np.array_equal(a.read("action", 0, a.num_steps), b.read("action", 0, b.num_steps))
        assert np.array_equal(a.read("obs", 0, 200), b.read("obs", 0, 200))
        assert np.array_equal(a.episode_returns, b.episode_returns)
        assert not np.array_equal(a.episode_seeds[:3], other.episode_seeds[:3])
    assert verify_dataset(tmp_path / "a").ok


def test_ctrl_c_keeps_every_committed_episode(tmp_path):
    out = tmp_path / "cancelled"
    proc = subprocess.Popen([*CORRIDOR, "rollout", "--workers", "0", "--steps", "10000000", "--shard-steps", "300", "--out", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60  # Ctrl-C once two shards are closed and the next one is being written
    while time.time() < deadline and not (len(list(out.glob("shard-*.h5"))) >= 2 and list(out.glob(".shard-*.h5.tmp"))):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    assert list(out.glob(".shard-*.h5.tmp")), "no shard was being written after 60 s"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    report = verify_dataset(out)
    assert report.ok, report.problems
    assert report.shards_checked >= 2 and report.episodes > 0
    assert not list(out.glob("*.tmp"))


def test_bad_rollout_arguments(tmp_path):
    proc = run_cli("rollout", "--policy", "expert9", "--steps", 10, "--out", tmp_path / "x", "--registry", tmp_path / "reg", check=False)
    assert proc.returncode == 2 and "unknown policy 'expert9'" in proc.stderr and "'random'" in proc.stderr
    proc = run_cli("rollout", "--policy", "../../etc", "--steps", 10, "--out", tmp_path / "x", check=False)
    assert proc.returncode == 2 and "invalid policy name" in proc.stderr
    proc = run_cli("rollout", "--steps", 0, "--out", tmp_path / "y", check=False)
    assert proc.returncode == 2 and "steps must be positive" in proc.stderr
    proc = run_cli("rollout", "--steps", 10, "--epsilon", 2, "--out", tmp_path / "y", check=False)
    assert proc.returncode == 2 and "epsilon must be in [0, 1]" in proc.stderr
    proc = run_cli("rollout", "--steps", 10, "--codec", "brotli", "--out", tmp_path / "z", check=False)
    assert proc.returncode == 2 and "brotli" in proc.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    run_cli("rollout", "--workers", 0, "--steps", 30, "--out", tmp_path / "once")
    proc = run_cli("rollout", "--workers", 0, "--steps", 30, "--out", tmp_path / "once", check=False)
    assert proc.returncode == 2 and "a dataset already exists" in proc.stderr  # a bad --out, as every bad input


def _claim_and_hold(directory, cpus, claimed, all_claimed) -> None:
    import os

    from workers.cores import claim_a_core

    os.sched_setaffinity(0, cpus)  # the machine's cores, not the test worker's share of them (tests/conftest.py)
    core = claim_a_core(directory)
    claimed.put((core, sorted(os.sched_getaffinity(0))))
    all_claimed.wait()  # hold the claim until every process has made its own


def test_rollout_actors_claim_the_cores_evenly_and_a_dead_ones_core_is_free_again(tmp_path, machine_cpus):
    """workers.cores.claim_a_core: processes that claim at once spread evenly over the cores
    they may use, each pinned to its own; the claims of processes that have ended are free again."""
    import fcntl
    import multiprocessing as mp
    from collections import Counter

    cores = sorted(machine_cpus)
    assert len(cores) >= 2, "the claims spread actors over cores: this test needs two"
    ctx = mp.get_context("spawn")
    n = 2 * len(cores)
    claimed, all_claimed = ctx.Queue(), ctx.Barrier(n)
    procs = [ctx.Process(target=_claim_and_hold, args=(tmp_path, cores, claimed, all_claimed)) for _ in range(n)]
    for p in procs:
        p.start()
    got = [claimed.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert all(core is not None and affinity == [core] for core, affinity in got), got
    assert Counter(core for core, _ in got) == {core: 2 for core in cores}, got
    claims = sorted(tmp_path.iterdir())
    assert len(claims) == n
    for path in claims:  # the processes have ended: every claim is free to take again
        with open(path) as fh:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_the_cpu_quota_is_read_from_cgroup_v2_and_v1(tmp_path):
    """claim_a_core pins nothing where a container's CPU quota is below its cores (shared with others)."""
    from workers.cores import cpu_quota

    assert cpu_quota(tmp_path) is None  # no cgroup files: no quota
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cpu_quota(tmp_path) is None
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert cpu_quota(tmp_path) == 1.5
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert cpu_quota(v1) is None
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("400000\n")
    assert cpu_quota(v1) == 4.0
