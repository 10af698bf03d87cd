"""Single-process rollouts: play whole episodes with a policy and stream them into a dataset.

Stepping (the environment), acting (a policy callable) and writing (a shard writer) stay separate
so the Ray rollout actors can reuse each part. Episodes are whole: the job stops once at least
``steps`` steps of complete episodes are committed. Cancellation is cooperative: setting the
``stop`` event (the CLI does it on Ctrl-C) ends the job between two environment steps, commits the
whole episodes of the open shard and drops the episode in progress.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from datasets import DatasetWriter, EpisodeBuffer, ShardWriter
from datasets.schema import CODECS, DEFAULT_CODEC
from workers.env import ACTION_NVEC, DeadlyCorridorEnv, env_manifest

log = logging.getLogger(__name__)

POLICIES = ("random",)


class Policy(Protocol):
    policy_id: str

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...  # (3, 72, 128) uint8 -> (4,) int

    def reset(self) -> None: ...


class RandomPolicy:
    """Uniform over each sub-action (the 'floor' of every report)."""

    policy_id = "random"

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.integers(0, ACTION_NVEC)

    def reset(self) -> None:
        pass


def episode_seed(job_seed: int, worker: int, episode: int) -> int:
    """A 32-bit engine seed per episode, fixed by the job seed, worker index and episode index."""
    return int(np.random.SeedSequence([job_seed, worker, episode]).generate_state(1)[0])


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    out: Path
    """dataset directory to create (must not hold a dataset yet)"""
    steps: int
    """stop once at least this many steps of whole episodes are committed"""
    policy: str = "random"
    """policy name: 'random' (exported APPO policies come with the Ray rollout)"""
    seed: int = 0
    """job seed: fixes every episode's engine seed and the policy's sampling"""
    codec: str = DEFAULT_CODEC
    """observation compression: zstd, lz4, gzip or none"""
    shard_steps: int = 20_000
    """close a shard and start the next after this many steps"""

    def __post_init__(self) -> None:
        if self.steps <= 0:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.codec not in CODECS:
            raise ValueError(f"unknown codec {self.codec!r}; choose one of {', '.join(CODECS)}")
        if self.shard_steps <= 0:
            raise ValueError(f"shard_steps must be positive, got {self.shard_steps}")


@dataclasses.dataclass
class RolloutProgress:
    steps: int = 0
    episodes: int = 0
    returns: list[float] = dataclasses.field(default_factory=list)
    cancelled: bool = False

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")


def play_episode(
    env: DeadlyCorridorEnv, policy: Policy, seed: int, stop: threading.Event | None = None
) -> EpisodeBuffer | None:
    """One whole episode, or None if ``stop`` was set before it ended."""
    episode = EpisodeBuffer(seed=seed, policy_id=policy.policy_id)
    policy.reset()
    obs, _ = env.reset(seed=seed)
    while not episode.done:
        if stop is not None and stop.is_set():
            return None
        action = policy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        episode.add(obs, action, reward, next_obs, terminated, truncated)
        obs = next_obs
    return episode


def run(
    config: RolloutConfig,
    on_episode: Callable[[RolloutProgress], None] | None = None,
    stop: threading.Event | None = None,
) -> RolloutProgress:
    """Play and write episodes until ``config.steps`` are committed or ``stop`` is set."""
    policy = RandomPolicy(config.seed)
    dataset = DatasetWriter.create(
        config.out,
        env=env_manifest(),
        policy={"id": policy.policy_id, "sha256": None, "mixing": {}},
        seeds={"job_seed": config.seed, "episode_seed": "SeedSequence([job_seed, worker, episode])"},
        codec=config.codec,
    )
    env = DeadlyCorridorEnv()
    progress = RolloutProgress()
    slot = 0
    writer = dataset.shard_writer(slot)

    def commit(w: ShardWriter) -> None:
        if w.episodes == 0:
            w.abort()
        else:
            dataset.commit(w.close())

    try:
        while progress.steps < config.steps:
            episode = play_episode(env, policy, episode_seed(config.seed, 0, progress.episodes), stop)
            if episode is None:
                progress.cancelled = True
                break
            writer.add_episode(episode)
            progress.steps += len(episode)
            progress.episodes += 1
            progress.returns.append(episode.episode_return)
            if writer.steps >= config.shard_steps and progress.steps < config.steps:
                commit(writer)
                slot += 1
                writer = dataset.shard_writer(slot)
            if on_episode is not None:
                on_episode(progress)
        commit(writer)
    except BaseException:
        writer.abort()  # an error mid-shard: the committed shards stand, this one is dropped
        raise
    finally:
        env.close()
    return progress
