"""Context windows for Decision Transformers: (returns-to-go, observations, actions, timesteps, mask).

Two window rules:

* ``dt-atari`` follows the original Decision Transformer (kzl/decision-transformer, atari/): draw
  ``i`` uniformly in ``[0, N - K)``, end the window at the first episode end after ``i`` or at
  ``i + K``, whichever is first, and start it ``K`` steps before that end. No padding, so a window
  may hold the tail of the previous episode; one timestep (the window's first) per window.
  Unlike the original, whose negative start silently produced a broken slice, a draw whose
  window would start before step 0 is refused and drawn again (in bounded time: see
  ``_dt_atari_bounds``). The accepted draws are
  ``i >= t``, ``t`` the last episode end before step ``K``; a dataset whose every draw is refused
  (``t >= N - K``: e.g. episodes of 3 and 8 steps with ``K = 10``) is refused when the sampler is made.
* ``episode`` never crosses an episode boundary: start at a uniformly drawn step, stop at ``K``
  steps or the episode's end, left-pad to ``K`` with ``mask`` False; per-step timesteps.

Returns-to-go are undiscounted float sums of the scaled rewards to the episode's end (the
original cast them to integers, which would erase 0.01-scaled rewards).

The windows depend only on the seed and the episode table, never on where the steps are read
from, so the in-memory and the streaming (HDF5 chunk cache) sources give identical batches.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from datasets.errors import DatasetError
from datasets.reader import TrajectoryDataset
from datasets.schema import OBS_SHAPE

SAMPLER_MODES = ("dt-atari", "episode")


@dataclasses.dataclass
class WindowBatch:
    returns_to_go: np.ndarray  # (B, K, 1) float32
    obs: np.ndarray  # (B, K, 3, 72, 128) uint8; channels-last strides when sampled from memory
    actions: np.ndarray  # (B, K, 4) int64
    timesteps: np.ndarray  # (B, 1) int64 in dt-atari mode, (B, K) in episode mode
    mask: np.ndarray  # (B, K) bool, False on left padding
    starts: np.ndarray  # (B,) int64, global index of each window's first real step


DT_ATARI_ROUNDS = 64  # rounds of redraws before the rest of a batch is drawn among accepted draws only


def first_accepted_draw(episode_ends: np.ndarray, context_len: int | np.ndarray) -> int | np.ndarray:
    """The smallest dt-atari draw ``i`` whose window does not start before step 0.

    A window ends at ``min(first episode end after i, i + K)`` and starts ``K`` before that: before
    step 0 exactly when an episode ends after ``i`` but before step ``K``. So the refused draws are
    those below the last episode end before ``K`` (0 when there is none). ``episode_ends`` sorted."""
    before = np.searchsorted(episode_ends, context_len, side="left")  # how many episodes end before step K
    return np.where(before > 0, episode_ends[np.maximum(before - 1, 0)], 0)


def longest_dt_atari_context(dataset: TrajectoryDataset) -> int:
    """The longest K for which some dt-atari draw in ``[0, N - K)`` is accepted (0: none)."""
    ks = np.arange(1, dataset.num_steps)
    usable = ks[first_accepted_draw(dataset.episode_ends, ks) < dataset.num_steps - ks]
    return int(usable.max()) if len(usable) else 0


class ContextWindowSampler:
    def __init__(
        self,
        dataset: TrajectoryDataset,
        context_len: int,
        batch_size: int,
        *,
        mode: str = "dt-atari",
        seed: int = 0,
        in_memory: bool = False,
    ):
        if mode not in SAMPLER_MODES:
            raise ValueError(f"unknown sampler mode {mode!r}; choose one of {', '.join(SAMPLER_MODES)}")
        if context_len < 1 or batch_size < 1:
            raise ValueError(f"context_len and batch_size must be >= 1, got {context_len}, {batch_size}")
        if dataset.num_steps <= context_len:
            raise DatasetError(
                f"{dataset.directory}: {dataset.num_steps} steps is too few for windows of {context_len} steps"
            )
        self._first_draw = int(first_accepted_draw(dataset.episode_ends, context_len))
        if mode == "dt-atari" and self._first_draw >= dataset.num_steps - context_len:
            raise ValueError(
                f"--context-len {context_len} is too long for {dataset.directory} in dt-atari mode: every window would "
                f"start before step 0 (an episode ends at step {self._first_draw}, before step {context_len}, after every "
                f"draw in [0, {dataset.num_steps - context_len})); the longest usable context is "
                f"{longest_dt_atari_context(dataset)} steps"
            )
        self.dataset = dataset
        self.K = int(context_len)
        self.batch_size = int(batch_size)
        self.mode = mode
        self.rng = np.random.default_rng(seed)
        if in_memory:
            dataset.load_into_memory(("obs", "action"))
        # episode index of every step, for the episode-mode boundary
        self._step_episode_end = np.repeat(dataset.episode_ends, dataset.episode_lengths)

    def _dt_atari_bounds(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` windows, redrawing whole rounds of ``n`` while refused draws leave the batch short
        (the random stream every committed run was trained with). After ``DT_ATARI_ROUNDS`` rounds the
        rest is drawn among the accepted draws only: the same distribution, in bounded time."""
        ends_table = self.dataset.episode_ends
        stop = self.dataset.num_steps - self.K

        def window_starts(idx: np.ndarray) -> np.ndarray:
            first_end = ends_table[np.searchsorted(ends_table, idx, side="right")]
            return np.minimum(first_end, idx + self.K) - self.K

        starts = np.empty(0, np.int64)
        for _ in range(DT_ATARI_ROUNDS):
            s = window_starts(self.rng.integers(0, stop, size=n))
            starts = np.concatenate([starts, s[s >= 0]])
            if len(starts) >= n:
                break
        else:
            starts = np.concatenate([starts, window_starts(self.rng.integers(self._first_draw, stop, size=n - len(starts)))])
        starts = starts[:n]
        return starts, starts + self.K

    def _episode_bounds(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        starts = self.rng.integers(0, self.dataset.num_steps, size=n)
        ends = np.minimum(starts + self.K, self._step_episode_end[starts])
        return starts, ends

    def sample(self) -> WindowBatch:
        B, K = self.batch_size, self.K
        if self.mode == "dt-atari":
            starts, ends = self._dt_atari_bounds(B)
        else:
            starts, ends = self._episode_bounds(B)
        ds = self.dataset
        rtg = np.zeros((B, K, 1), np.float32)
        if ds.obs_channels_last:  # same (B, K, C, H, W) shape, stored (B, K, H, W, C): plain copies, no transposes
            obs = np.zeros((B, K, OBS_SHAPE[1], OBS_SHAPE[2], OBS_SHAPE[0]), np.uint8).transpose(0, 1, 4, 2, 3)
        else:
            obs = np.zeros((B, K, *OBS_SHAPE), np.uint8)
        actions = np.zeros((B, K, 4), np.int64)
        mask = np.zeros((B, K), bool)
        per_step_t = np.zeros((B, K), np.int64)
        for b, (a, e) in enumerate(zip(starts.tolist(), ends.tolist())):
            pad = K - (e - a)  # left padding (episode mode only)
            obs[b, pad:] = ds.read("obs", a, e)
            actions[b, pad:] = ds.read("action", a, e)
            rtg[b, pad:, 0] = ds.returns_to_go[a:e]
            per_step_t[b, pad:] = ds.timesteps[a:e]
            mask[b, pad:] = True
        timesteps = per_step_t[:, :1].copy() if self.mode == "dt-atari" else per_step_t
        return WindowBatch(rtg, obs, actions, timesteps, mask, starts.astype(np.int64))

    def __iter__(self):
        while True:
            yield self.sample()
