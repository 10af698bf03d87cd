"""The rollout CLI, run as users run it (in-process worker: `--workers 0`)."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
import pytest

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


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_keeps_every_committed_episode(tmp_path, sig):
    """Ctrl-C as a terminal sends it, to the whole process group (the vizdoom engines too), and SIGTERM
    as `kill` sends it, to the process: both stop cleanly, committing every whole episode written."""
    out = tmp_path / "cancelled"
    proc = subprocess.Popen([*CORRIDOR, "rollout", "--workers", "0", "--steps", "300000", "--shard-steps", "300", "--out", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 60  # Ctrl-C once two shards are closed and the next one is being written
        while time.time() < deadline and not (len(list(out.glob("shard-*.h5"))) >= 2 and list(out.glob(".shard-*.h5.tmp"))):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        assert list(out.glob(".shard-*.h5.tmp")), "no shard was being written after 60 s"
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # its own session: the group is the CLI and its engines
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + sig, err
        assert "interrupted" in err
        assert _group_ends(proc.pid), "a vizdoom engine outlived the CLI"
    finally:
        if not _group_ends(proc.pid, timeout=0):
            os.killpg(proc.pid, signal.SIGKILL)
    report = verify_dataset(out)
    assert report.ok, report.problems
    assert report.shards_checked >= 2 and report.episodes > 0
    assert not list(out.glob("*.tmp"))


def _group_ends(pgid: int, timeout: float = 10) -> bool:
    """Whether every process of group ``pgid`` has exited within ``timeout`` seconds."""
    deadline = time.time() + timeout
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        if time.time() >= deadline:
            return False
        time.sleep(0.2)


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


def test_a_failing_step_commits_the_shards_closed_before_it_and_the_mean_return_is_of_committed_episodes(tmp_path, monkeypatch):
    """In process: an engine step that raises (the one thing faked here) ends the rollout with the error;
    the shards closed in the chunk it raised in hold whole episodes and are committed, and the returns
    reported are those of the committed episodes (none of the dropped open shard's)."""
    import workers.doom as doom
    from datasets.manifest import Manifest
    from workers.rollout import RolloutConfig, roll_out

    step, calls = doom.DeadlyCorridor.step, [0]

    def failing_step(self, action):
        calls[0] += 1
        if calls[0] == 510:
            raise RuntimeError("engine failure")
        return step(self, action)

    monkeypatch.setattr(doom.DeadlyCorridor, "step", failing_step)
    out, seen = tmp_path / "failed", []
    config = RolloutConfig(out=out, steps=10_000, workers=0, envs_per_worker=1, shard_steps=100, chunk_steps=128)
    with pytest.raises(RuntimeError, match="engine failure"):
        roll_out(config, on_progress=lambda p: seen.append((p, p.shards)))
    progress, reported = seen[-1]
    listed = [s.file for s in Manifest.load(out).shards]
    assert len(listed) > reported  # the scenario: a shard was closed during the chunk that raised
    assert sorted(p.name for p in out.glob("shard-*.h5")) == sorted(listed) and not list(out.glob("*.tmp"))
    report = verify_dataset(out)
    assert report.ok, report.problems
    with TrajectoryDataset.open(out) as data:
        assert progress.episodes == data.num_episodes
        assert sorted(progress.returns) == pytest.approx(sorted(data.episode_returns.tolist()))


def test_a_rollout_config_refuses_what_it_could_not_write():
    """In process, as the CLI and the REST job build it: a seed out of range, more workers than seed
    streams, more shards than a worker incarnation has slots for, and mixing knobs for the random
    policy (it would ignore them)."""
    from datasets.schema import MAX_SEED
    from workers.rollout_config import RolloutConfig

    for seed in (-1, MAX_SEED + 1):
        with pytest.raises(ValueError, match=rf"seed must be in \[0, {MAX_SEED}\], got {seed}"):
            RolloutConfig(out="x", steps=10, seed=seed)
    RolloutConfig(out="x", steps=10, seed=MAX_SEED)
    with pytest.raises(ValueError, match=r"workers must be in \[0, 1000\], got 1001"):  # worker 1000's stream: worker 0's next
        RolloutConfig(out="x", steps=10_000, workers=1001, shard_steps=16)
    RolloutConfig(out="x", steps=10_000, workers=1000, shard_steps=16)
    with pytest.raises(ValueError, match="shard-steps 1000 is too small .* give shard-steps >= 1001"):
        RolloutConfig(out="x", steps=1_000_001, workers=0, shard_steps=1000)
    with pytest.raises(ValueError, match="give shard-steps >= 500"):  # ceil(N / W) steps per worker
        RolloutConfig(out="x", steps=1_000_000, workers=2, shard_steps=499)
    RolloutConfig(out="x", steps=1_000_000, workers=2, shard_steps=500)
    for knob in (dict(greedy=True), dict(temperature=0.5), dict(epsilon=0.25), dict(episode_epsilons=[0, 1])):
        with pytest.raises(ValueError, match=r"policy 'random' .* no mixing knobs \(greedy, temperature, epsilon, episode-epsilons\)"):
            RolloutConfig.from_knobs(out="x", steps=10, **knob)
        RolloutConfig.from_knobs(out="x", steps=10, policy="deadly-corridor-appo", **knob)
