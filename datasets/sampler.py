"""Context windows for Decision Transformers: (returns-to-go, observations, actions, timesteps, mask).

Two window rules:

* ``dt-atari`` follows the original Decision Transformer (kzl/decision-transformer, atari/): draw
  ``i`` uniformly in ``[0, N - K)``, end the window at the first episode end after ``i`` or at
  ``i + K``, whichever is first, and start it ``K`` steps before that end. No padding, so a window
  may hold the tail of the previous episode; one timestep (the window's first) per window.
  Unlike the original, whose negative start silently produced a broken slice, a draw whose
  window would start before step 0 is drawn again.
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
        if mode == "dt-atari" and not (dataset.episode_ends >= context_len).any():
            raise DatasetError(f"{dataset.directory}: no episode ends at or after step {context_len}")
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
        ends_table = self.dataset.episode_ends
        starts = np.empty(0, np.int64)
        while len(starts) < n:
            idx = self.rng.integers(0, self.dataset.num_steps - self.K, size=n)
            first_end = ends_table[np.searchsorted(ends_table, idx, side="right")]
            done = np.minimum(first_end, idx + self.K)
            s = done - self.K
            starts = np.concatenate([starts, s[s >= 0]])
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
