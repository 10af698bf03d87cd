"""Ray rollout actors on an embedded Ray: determinism, a killed actor, cancellation."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

import numpy as np
import pytest
import ray

from datasets import TrajectoryDataset, verify_dataset
from datasets.manifest import Manifest
from workers.policy_knobs import ActionMixing
from workers.policy_registry import PolicyRegistry
from workers.rollout import RolloutConfig, roll_out
from workers.rollout_worker import STREAMS_PER_INCARNATION

from shard_files import committed, stream_of, worker_of  # tests/workers: the shards a test reads back


@pytest.fixture(scope="module", autouse=True)
def embedded_ray(machine_cpus):
    # Ray's processes (its workers, the actors) may use the machine's cores, not only this test worker's
    # share of them (tests/conftest.py): the actors claim one each (workers.cores.claim_a_core)
    own = os.sched_getaffinity(0)
    os.sched_setaffinity(0, machine_cpus)
    try:
        ray.init(num_cpus=2, object_store_memory=128 * 1024**2, include_dashboard=False, log_to_driver=False)
    finally:
        os.sched_setaffinity(0, own)
    yield
    ray.shutdown()


def _episodes(path):
    """{engine seed: (actions, return)} of a dataset."""
    with TrajectoryDataset.open(path) as ds:
        return {ep.seed: (ep.actions.copy(), ep.episode_return) for ep in ds.iter_episodes()}


def test_same_seed_and_greedy_policy_give_the_same_episodes(tmp_path, policy_registry):
    reg = PolicyRegistry(policy_registry)
    common = dict(steps=300, policy="tiny-expert", workers=2, envs_per_worker=2, seed=5,
                  mixing=ActionMixing(greedy=True), shard_steps=100)
    pinned: dict[int, set] = {}  # worker -> the cores of the actor and of each of its engines (child processes)

    def cores_of(progress) -> None:
        import psutil

        for w, pid in progress.worker_pids.items():
            with contextlib.suppress(psutil.Error):
                actor = psutil.Process(pid)
                pinned.setdefault(w, set()).update(tuple(p.cpu_affinity()) for p in (actor, *actor.children(recursive=True)))

    a = roll_out(RolloutConfig(out=tmp_path / "a", **common), registry=reg, on_progress=cores_of)
    b = roll_out(RolloutConfig(out=tmp_path / "b", **common), registry=reg)
    assert a.steps >= 300 and a.shards >= 2 and a.restarts == 0
    # each actor and its engines on one core (workers.cores.claim_a_core; that claims spread over the
    # cores is tests/workers/test_rollout.py's claims test: one full run here saw both actors on core 0)
    assert sorted(pinned) == [0, 1] and all(len(cores) == 1 and len(next(iter(cores))) == 1 for cores in pinned.values()), pinned
    assert (b.steps, b.episodes, b.shards) == (a.steps, a.episodes, a.shards)
    ea, eb = _episodes(tmp_path / "a"), _episodes(tmp_path / "b")
    assert ea.keys() == eb.keys() and len(ea) == a.episodes
    for seed in ea:
        assert np.array_equal(ea[seed][0], eb[seed][0]) and ea[seed][1] == eb[seed][1]
    with TrajectoryDataset.open(tmp_path / "a") as ds:
        policy = ds.manifest.policy
        assert policy["id"] == "tiny-expert" and policy["sha256"] == reg.card("tiny-expert")["sha256"]
        assert policy["mixing"] == {"greedy": True, "temperature": 1.0, "epsilon": 0.0, "episode_epsilons": []}
        assert set(ds.episode_policy_ids) == {"tiny-expert"}
        with TrajectoryDataset.open(tmp_path / "b") as other:  # two Ray workers commit in any order: same content hash
            assert other.manifest.sha256() == ds.manifest.sha256()
    assert verify_dataset(tmp_path / "a").ok


def test_a_killed_actor_loses_only_uncommitted_episodes(tmp_path):
    out = tmp_path / "d"
    before_kill = {}
    killed = []

    def kill_worker_1(progress):
        # once worker 1 has committed a shard and is still playing (worker_pids holds live workers
        # only: under load one worker can play its whole quota before the other commits anything,
        # so worker 0 may have no shard yet; whatever either had committed must survive)
        if killed or 1 not in progress.worker_pids:
            return
        now = committed(out)
        if 1 in {worker_of(f) for f in now}:
            before_kill.update(now)
            os.kill(progress.worker_pids[1], signal.SIGKILL)
            killed.append(progress.worker_pids[1])

    result = roll_out(RolloutConfig(out=out, steps=1000, workers=2, envs_per_worker=2, seed=1, shard_steps=100),
                 on_progress=kill_worker_1)
    assert killed and result.restarts == 1
    assert result.steps >= 1000
    report = verify_dataset(out)
    assert report.ok, report.problems
    after = committed(out)
    assert 1 in {worker_of(f) for f in before_kill}
    for file, digest in before_kill.items():  # every shard committed before the kill, byte for byte
        assert after.get(file) == digest, file
    assert result.to_json()["lost_steps"] == result.lost_steps >= 0
    with TrajectoryDataset.open(out) as ds:
        assert ds.num_steps == result.steps and len(set(ds.episode_ids.tolist())) == ds.num_episodes
        # the replacement worker plays new episodes (a new seed stream), never repeats old ones
        assert len(set(ds.episode_seeds.tolist())) == ds.num_episodes
        assert {worker_of(f) for f in after} == {0, 1}
        assert any(stream_of(f) >= STREAMS_PER_INCARNATION for f in after)  # the replacement's shards


def test_a_shard_closed_by_a_dying_worker_before_it_reported_it_is_committed(tmp_path):
    """A worker reports the shards it closed at the end of a call; one killed in between must not
    leave a whole shard outside the manifest (the CI failure of an earlier version)."""
    out = tmp_path / "d"
    stop_watching = threading.Event()
    kills = []

    def watch(pids):
        # kill worker 1 the moment a shard of its appears on disk that the manifest does not list
        while not stop_watching.is_set() and len(kills) < 2:
            pid = pids.get(1)
            manifest = out / "manifest.json"
            if pid is not None and pid not in kills and manifest.is_file():
                listed = {e.file for e in Manifest.load(out).shards}
                closed = [p.name for p in out.glob("shard-*.h5") if worker_of(p.name) == 1 and p.name not in listed]
                if closed:
                    os.kill(pid, signal.SIGKILL)
                    kills.append(pid)
            time.sleep(0.005)

    pids: dict[int, int] = {}
    watcher = threading.Thread(target=watch, args=(pids,), daemon=True)
    watcher.start()
    try:
        # long calls (256 batched steps) and small shards: shards close well before a call reports them
        result = roll_out(RolloutConfig(out=out, steps=1200, workers=2, envs_per_worker=2, seed=2, shard_steps=40, chunk_steps=256),
                     on_progress=lambda p: pids.update(p.worker_pids))
    finally:
        stop_watching.set()
        watcher.join()
    assert kills and result.restarts == len(kills)
    assert result.adopted_shards >= 1
    report = verify_dataset(out)
    assert report.ok, report.problems
    assert result.steps >= 1200 and report.steps == result.steps
    assert result.steps_written == result.steps  # adopted steps count as written once, lost ones not at all
    with TrajectoryDataset.open(out) as ds:  # the mean return is of the committed episodes: adopted ones in, lost ones out
        assert sorted(result.returns) == pytest.approx(sorted(ds.episode_returns.tolist()))


def test_cancel_commits_whole_episodes_only(tmp_path):
    stop = threading.Event()

    def cancel_soon(progress):
        if progress.steps_written > 150:
            stop.set()

    result = roll_out(RolloutConfig(out=tmp_path / "c", steps=100_000, workers=2, envs_per_worker=2, shard_steps=10_000),
                 on_progress=cancel_soon, stop=stop)
    assert result.cancelled and 0 < result.steps < 100_000
    report = verify_dataset(tmp_path / "c")
    assert report.ok, report.problems
    assert report.steps == result.steps and report.shards_checked >= 1
