"""Stepping many environments in lock-step with one batched policy call per step.

:class:`BatchedEpisodes` owns E environments and the episode in progress in each. Episodes are
started in a fixed order (k = 0, 1, 2, ... across the envs, each seeded by ``seed_of(k)``), so a
job seed and a deterministic policy fix every episode. Used by the rollout workers (which write
the finished episodes) and by evaluation (which only keeps their returns).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np

from datasets import EpisodeBuffer
from datasets.schema import ACTION_NVEC, OBS_SHAPE
from workers.doom import DeadlyCorridor


class BatchedPolicy(Protocol):
    policy_id: str

    def act(self, obs: np.ndarray, env_indices: np.ndarray) -> np.ndarray: ...  # (B, 3, 72, 128) -> (B, 4)

    def reset(self, env_index: int) -> None: ...

    def observe(self, env_index: int, reward: float) -> None: ...  # return-conditioned policies track rewards


class RandomBatchedPolicy:
    """Uniform over each sub-action (the 'floor' of every report)."""

    policy_id = "random"

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        return self.rng.integers(0, ACTION_NVEC, size=(len(obs), len(ACTION_NVEC)))

    def reset(self, env_index: int) -> None:
        pass

    def observe(self, env_index: int, reward: float) -> None:
        pass

    def episode_epsilon(self, env_index: int) -> float:
        return 1.0  # every sub-action uniformly random


def episode_seed(job_seed: int, stream: int, episode: int) -> int:
    """A 32-bit engine seed for the episode-th episode of a stream (a worker), fixed by the job seed."""
    return int(np.random.SeedSequence([job_seed, stream, episode]).generate_state(1)[0])


@dataclasses.dataclass
class FinishedEpisode:
    index: int  # k: the order in which it was started
    seed: int
    length: int
    episode_return: float
    outcome: str  # death, vest or timeout
    buffer: EpisodeBuffer | None  # the steps, when recording


class BatchedEpisodes:
    def __init__(
        self,
        num_envs: int,
        policy: BatchedPolicy,
        seed_of: Callable[[int], int],
        *,
        record: bool | Callable[[int], bool] = True,
        max_episodes: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.envs = [DeadlyCorridor() for _ in range(num_envs)]
        self.policy = policy
        self.seed_of = seed_of
        self.record = record
        self.max_episodes = max_episodes
        self.started = 0
        self.obs = np.zeros((num_envs, *OBS_SHAPE), np.uint8)
        self.active = np.zeros(num_envs, bool)
        self._buffers: list[EpisodeBuffer | None] = [None] * num_envs
        self._index = np.zeros(num_envs, np.int64)
        self._returns = np.zeros(num_envs, np.float64)
        self._lengths = np.zeros(num_envs, np.int64)
        try:
            for i in range(num_envs):
                self._start(i)  # starts its engine
        except BaseException:
            self.close()  # the engines started before the one that failed: each a process of its own
            raise

    def _start(self, i: int) -> None:
        if self.max_episodes is not None and self.started >= self.max_episodes:
            self.active[i] = False
            return
        k = self.started
        self.started += 1
        seed = self.seed_of(k)
        self.obs[i], _ = self.envs[i].reset(seed=seed)
        self.policy.reset(i)
        self.active[i] = True
        self._index[i] = k
        self._returns[i] = 0.0
        self._lengths[i] = 0
        epsilon = self.policy.episode_epsilon(i) if hasattr(self.policy, "episode_epsilon") else float("nan")
        keep = self.record(k) if callable(self.record) else self.record
        self._buffers[i] = EpisodeBuffer(seed=seed, policy_id=self.policy.policy_id, epsilon=epsilon) if keep else None

    @property
    def done(self) -> bool:
        return not self.active.any()

    @property
    def steps_in_progress(self) -> int:
        return int(self._lengths[self.active].sum())

    def step(self) -> list[FinishedEpisode]:
        """One step of every active env (one policy call); returns the episodes that ended."""
        idx = np.flatnonzero(self.active)
        if len(idx) == 0:
            return []
        actions = self.policy.act(self.obs[idx], idx)
        finished = []
        for j, i in enumerate(idx.tolist()):
            next_obs, reward, terminated, truncated, info = self.envs[i].step(actions[j])
            if self._buffers[i] is not None:
                self._buffers[i].add(self.obs[i].copy(), actions[j], reward, next_obs, terminated, truncated)
            self.policy.observe(i, reward)
            self._returns[i] += reward
            self._lengths[i] += 1
            if terminated or truncated:
                finished.append(
                    FinishedEpisode(
                        index=int(self._index[i]),
                        seed=self.envs[i].episode_seed,
                        length=int(self._lengths[i]),
                        episode_return=float(self._returns[i]),
                        outcome=info["outcome"],
                        buffer=self._buffers[i],
                    )
                )
                self._start(i)
            else:
                self.obs[i] = next_obs
        return finished

    def run_to_end(self) -> list[FinishedEpisode]:
        """Step until every episode allowed by ``max_episodes`` is finished; in start order. Closes the envs."""
        if self.max_episodes is None:
            raise ValueError("run_to_end needs max_episodes")
        done: list[FinishedEpisode] = []
        try:
            while not self.done:
                done.extend(self.step())
        finally:
            self.close()
        return sorted(done, key=lambda e: e.index)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def record_episodes(count: int, policy: BatchedPolicy, seed: int, num_envs: int = 1) -> list[EpisodeBuffer]:
    """``count`` whole recorded episodes, in start order (for tests and benchmarks)."""
    runner = BatchedEpisodes(num_envs, policy, lambda k: episode_seed(seed, 0, k), max_episodes=count)
    return [e.buffer for e in runner.run_to_end()]
