"""Context windows: float returns-to-go, the two window rules, and in-memory == streaming."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import synthetic_episode, write_synthetic
from datasets import ContextWindowSampler, DatasetError, TrajectoryDataset


@pytest.fixture()
def short_episodes(tmp_path):
    # episodes shorter and longer than K=8, across three shards
    return write_synthetic(tmp_path / "d", [[3, 12, 5], [20, 2], [9, 7, 15]])


def test_returns_to_go_are_float_sums_to_episode_end(tmp_path):
    rewards = [0.01, -0.02, 0.035, 0.5, -1.0]
    from datasets import DatasetWriter

    w = DatasetWriter.create(tmp_path / "d", env={}, policy={"id": "p"}, seeds={})
    s = w.shard_writer(0)
    s.add_episode(synthetic_episode(5, seed=0, rewards=rewards))
    s.add_episode(synthetic_episode(3, seed=1, rewards=[0.25, 0.25, 0.25]))
    w.commit(s.close())
    with TrajectoryDataset.open(tmp_path / "d") as ds:
        expected = np.concatenate([np.cumsum(rewards[::-1])[::-1], [0.75, 0.5, 0.25]])
        assert np.allclose(ds.returns_to_go, expected, atol=1e-6)
        assert ds.returns_to_go.dtype == np.float32 and ds.returns_to_go[0] != int(ds.returns_to_go[0])
        assert ds.timesteps.tolist() == [0, 1, 2, 3, 4, 0, 1, 2]


def _boundaries(ds):
    return set(ds.episode_starts.tolist()[1:])


def test_dt_atari_windows(short_episodes):
    K = 8
    with TrajectoryDataset.open(short_episodes) as ds:
        sampler = ContextWindowSampler(ds, K, batch_size=256, mode="dt-atari", seed=0)
        batch = sampler.sample()
        assert batch.obs.shape == (256, K, 3, 72, 128) and batch.returns_to_go.shape == (256, K, 1)
        assert batch.timesteps.shape == (256, 1) and batch.mask.all()
        ends = set(ds.episode_ends.tolist())
        crossing = 0
        for b, s in enumerate(batch.starts.tolist()):
            assert 0 <= s and s + K <= ds.num_steps
            assert np.array_equal(batch.actions[b], ds.read("action", s, s + K))
            assert np.allclose(batch.returns_to_go[b, :, 0], ds.returns_to_go[s : s + K])
            assert batch.timesteps[b, 0] == ds.timesteps[s]
            # synthetic frame t is filled with t % 251: the frames are the steps of the window
            assert np.array_equal(batch.obs[b, :, 0, 0, 0], ds.read("obs", s, s + K)[:, 0, 0, 0])
            inside = [x for x in _boundaries(ds) if s < x < s + K]
            if inside:
                crossing += 1
                # the original rule: a window that holds the previous episode's tail ends at an episode end
                assert s + K in ends, (s, inside)
        assert crossing > 0, "short episodes must produce windows with the previous episode's tail"


def test_episode_windows_never_cross_and_are_left_padded(short_episodes):
    K = 8
    with TrajectoryDataset.open(short_episodes) as ds:
        batch = ContextWindowSampler(ds, K, batch_size=256, mode="episode", seed=1).sample()
        assert batch.timesteps.shape == (256, K)
        padded = 0
        for b, s in enumerate(batch.starts.tolist()):
            n = int(batch.mask[b].sum())
            assert batch.mask[b, K - n :].all() and not batch.mask[b, : K - n].any()
            padded += n < K
            assert not [x for x in _boundaries(ds) if s < x < s + n]
            assert np.array_equal(batch.timesteps[b, K - n :], ds.timesteps[s : s + n])
            assert np.array_equal(batch.timesteps[b, K - n :], np.arange(n) + ds.timesteps[s])
            assert not batch.obs[b, : K - n].any() and not batch.returns_to_go[b, : K - n].any()
        assert padded > 0


@pytest.mark.parametrize("mode", ["dt-atari", "episode"])
def test_in_memory_and_streaming_give_the_same_windows(random_dataset, mode):
    with TrajectoryDataset.open(random_dataset) as streaming, TrajectoryDataset.open(random_dataset) as memory:
        a = ContextWindowSampler(streaming, 60, batch_size=8, mode=mode, seed=3)
        b = ContextWindowSampler(memory, 60, batch_size=8, mode=mode, seed=3, in_memory=True)
        assert memory.in_memory == ("obs", "action") and streaming.in_memory == ()
        for _ in range(3):
            x, y = a.sample(), b.sample()
            for field in ("returns_to_go", "obs", "actions", "timesteps", "mask", "starts"):
                assert np.array_equal(getattr(x, field), getattr(y, field)), field
        assert x.obs.any()


def test_bad_sampler_arguments(short_episodes):
    with TrajectoryDataset.open(short_episodes) as ds:
        with pytest.raises(ValueError, match="unknown sampler mode 'gym'; choose one of dt-atari, episode"):
            ContextWindowSampler(ds, 8, 4, mode="gym")
        with pytest.raises(DatasetError, match="too few for windows of 500 steps"):
            ContextWindowSampler(ds, 500, 4)
