"""Ray rollout actors on an embedded Ray: determinism, a killed actor, cancellation."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest
import ray

from datasets import TrajectoryDataset, verify_dataset
from workers.appo_policy import ActionMixing
from workers.policies import PolicyRegistry
from workers.rollout import RolloutConfig, run


@pytest.fixture(scope="module", autouse=True)
def embedded_ray():
    ray.init(num_cpus=2, object_store_memory=128 * 1024**2, include_dashboard=False, log_to_driver=False)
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
    a = run(RolloutConfig(out=tmp_path / "a", **common), registry=reg)
    b = run(RolloutConfig(out=tmp_path / "b", **common), registry=reg)
    assert a.steps >= 300 and a.shards >= 2 and a.restarts == 0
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
    killed = []

    def kill_worker_1(progress):
        if not killed and 1 in progress.worker_pids and progress.steps_written > 100:
            os.kill(progress.worker_pids[1], signal.SIGKILL)
            killed.append(progress.worker_pids[1])

    result = run(RolloutConfig(out=tmp_path / "d", steps=600, workers=2, envs_per_worker=2, seed=1, shard_steps=100),
                 on_progress=kill_worker_1)
    assert killed and result.restarts >= 1
    assert result.steps >= 600
    report = verify_dataset(tmp_path / "d")
    assert report.ok, report.problems
    with TrajectoryDataset.open(tmp_path / "d") as ds:
        assert ds.num_steps == result.steps and len(set(ds.episode_ids.tolist())) == ds.num_episodes
        # the replacement worker plays new episodes (a new seed stream), never repeats old ones
        assert len(set(ds.episode_seeds.tolist())) == ds.num_episodes


def test_cancel_commits_whole_episodes_only(tmp_path):
    stop = threading.Event()

    def cancel_soon(progress):
        if progress.steps_written > 150:
            stop.set()

    result = run(RolloutConfig(out=tmp_path / "c", steps=100_000, workers=2, envs_per_worker=2, shard_steps=10_000),
                 on_progress=cancel_soon, stop=stop)
    assert result.cancelled and 0 < result.steps < 100_000
    report = verify_dataset(tmp_path / "c")
    assert report.ok, report.problems
    assert report.steps == result.steps and report.shards_checked >= 1
