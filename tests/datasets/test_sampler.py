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


def _accepted_draws(ends: list[int], n: int, K: int) -> list[int]:
    """The dt-atari draws i in [0, N - K) that are not refused, by the rule itself: the window ends at the
    first episode end after i or at i + K, whichever is first, and must not start before step 0."""
    return [i for i in range(n - K) if min(min(e for e in ends if e > i), i + K) - K >= 0]


@pytest.mark.parametrize("lengths, longest", [([3, 8], 7), ([5, 5, 20], 19), ([3, 12, 5, 2, 9], 15), ([1, 1, 1, 6], 5)])
def test_dt_atari_refuses_exactly_the_contexts_that_no_draw_can_serve(tmp_path, lengths, longest):
    """Episodes of 3 and 8 steps with K = 10 (or 5, 5, 20 with K = 20) passed the old check (an episode
    ends after step K) and then sample() drew forever: every draw's window started before step 0."""
    directory = write_synthetic(tmp_path / "d", [lengths])
    with TrajectoryDataset.open(directory) as ds:
        n, ends = ds.num_steps, ds.episode_ends.tolist()
        for K in range(1, n):
            accepted = _accepted_draws(ends, n, K)
            if not accepted:
                with pytest.raises(ValueError) as exc:
                    ContextWindowSampler(ds, K, batch_size=4, mode="dt-atari")
                assert f"--context-len {K} is too long for {directory}" in str(exc.value)
                assert str(exc.value).endswith(f"the longest usable context is {longest} steps")
                continue
            assert K <= longest
            batch = ContextWindowSampler(ds, K, batch_size=8, mode="dt-atari", seed=K).sample()  # returns
            possible = {min(min(e for e in ends if e > i), i + K) - K for i in accepted}
            assert set(batch.starts.tolist()) <= possible, (K, batch.starts, possible)
        assert _accepted_draws(ends, n, longest) and not _accepted_draws(ends, n, longest + 1)
        ContextWindowSampler(ds, longest + 1, batch_size=4, mode="episode")  # the episode rule never starts before 0


def test_a_draw_that_is_refused_is_drawn_again_among_those_that_are_not(tmp_path):
    # episodes of 3 and 8 steps, K = 7: of the draws 0..3 only 3 is not refused (its window is steps 3..9)
    directory = write_synthetic(tmp_path / "d", [[3, 8]])
    with TrajectoryDataset.open(directory) as ds:
        batch = ContextWindowSampler(ds, 7, batch_size=64, seed=0).sample()
        assert batch.starts.tolist() == [3] * 64 and batch.mask.all()
        assert np.array_equal(batch.obs[0, :, 0, 0, 0], ds.read("obs", 3, 10)[:, 0, 0, 0])


def test_refused_draws_keep_the_random_stream_of_the_committed_runs(tmp_path):
    """Refused draws are redrawn as every committed run was trained: the same seed gives the windows the
    sampler of 3d53178 gave on this dataset (whose draws below step 3 are refused at K = 10), so a study
    run retrained from its recipe matches."""
    directory = write_synthetic(tmp_path / "d", [[3, 12, 5, 2, 9]])
    with TrajectoryDataset.open(directory) as ds:
        sampler = ContextWindowSampler(ds, 10, batch_size=16, seed=3)
        assert sampler.sample().starts.tolist() == [10, 3, 4, 3, 10, 10, 5, 5, 5, 5, 5, 5, 3, 5, 10, 5]
        assert sampler.sample().starts.tolist() == [10, 5, 5, 5, 5, 5, 10, 5, 10, 12, 10, 5, 5, 10, 5, 5]


def test_a_dataset_that_accepts_one_draw_in_hundreds_still_samples_at_once(tmp_path):
    # episodes of 199 and 201 steps, K = 200: of the draws 0..199 only 199 is accepted (p = 1/200)
    directory = write_synthetic(tmp_path / "d", [[199, 201]])
    with TrajectoryDataset.open(directory) as ds:
        batch = ContextWindowSampler(ds, 200, batch_size=4, seed=0).sample()
        assert batch.starts.tolist() == [199] * 4 and batch.mask.all()
