"""Rollouts: workers play whole episodes with a policy and stream them into their own shards.

:class:`RolloutWorker` is a plain class (stepping E envs with one batched policy call per step,
writing finished episodes into its own shard files); ``workers.ray_rollout`` makes it a Ray
actor. The coordinator, :func:`run`, is the only writer of the manifest: it commits each shard
a worker closes.

* Each worker has a fixed quota of steps (``ceil(N / W)``) and a seed stream, so a job seed and
  a deterministic policy fix the dataset whatever the scheduling. A worker stops once its whole
  episodes reach the quota; the episodes still in progress then are discarded, never written.
* A worker that dies loses only its open shard; it is replaced by a new incarnation (a new
  seed stream and new shard slots) with the rest of its quota.
* Cancellation is cooperative: set ``stop`` and every worker closes its open shard with the whole
  episodes it has; they are committed, the episodes in progress are dropped.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from datasets import DatasetWriter, ShardInfo, ShardWriter
from datasets.schema import CODECS, DEFAULT_CODEC
from workers.appo_policy import ActionMixing, BatchedAppoPolicy, load_policy_net
from workers.env import env_manifest
from workers.episodes import BatchedEpisodes, RandomBatchedPolicy, episode_seed

log = logging.getLogger(__name__)

SLOTS_PER_STREAM = 1000  # shard slot = stream * SLOTS_PER_STREAM + seq
STREAMS_PER_INCARNATION = 1000  # stream = incarnation * STREAMS_PER_INCARNATION + worker index


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Everything a worker (possibly on another machine) needs to build its policy."""

    name: str  # "random" or an exported policy's name
    weights: bytes | None = None  # the exported policy.pt, None for random
    sha256: str | None = None
    mixing: ActionMixing = ActionMixing()


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    out: Path
    """dataset directory to create (must not hold a dataset yet)"""
    steps: int
    """stop once at least this many steps of whole episodes are committed"""
    policy: str = "random"
    """'random' or the name of an exported policy in the registry"""
    workers: int = 2
    """rollout workers (Ray actors); 0 runs one worker in this process without Ray"""
    envs_per_worker: int = 4
    """environments each worker steps together (one batched policy call per step)"""
    seed: int = 0
    """job seed: fixes every episode's engine seed and the policy's sampling"""
    codec: str = DEFAULT_CODEC
    """observation compression: zstd, lz4, gzip or none"""
    shard_steps: int = 20_000
    """a worker closes its shard and opens the next after this many steps"""
    mixing: ActionMixing = ActionMixing()
    """sub-optimal mixing knobs (greedy, temperature, epsilon-random sub-actions)"""
    address: str | None = None
    """Ray cluster address to join; None starts an embedded local Ray"""
    chunk_steps: int = 64
    """batched env steps per worker call (how often the coordinator hears from a worker)"""
    recipe: dict | None = None
    """recorded in the manifest (``extra.recipe``): what regenerates this dataset"""

    def __post_init__(self) -> None:
        for name in ("steps", "envs_per_worker", "shard_steps", "chunk_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.codec not in CODECS:
            raise ValueError(f"unknown codec {self.codec!r}; choose one of {', '.join(CODECS)}")


@dataclasses.dataclass
class ChunkReport:
    shards: list[ShardInfo]  # shards closed during this call, to commit
    steps_written: int  # whole-episode steps this worker has written in all
    returns: list[float]  # returns of the episodes written during this call
    done: bool


class RolloutWorker:
    """Steps ``num_envs`` environments and writes their finished episodes into its own shards."""

    def __init__(
        self,
        directory: str,
        worker_index: int,
        incarnation: int,
        policy: PolicySpec,
        num_envs: int,
        job_seed: int,
        quota: int,
        codec: str,
        codec_level: int | None,
        shard_steps: int,
    ):
        import torch

        torch.set_num_threads(1)  # one core per worker; the envs are stepped in this thread too
        self.directory = Path(directory)
        self.stream = incarnation * STREAMS_PER_INCARNATION + worker_index
        self.quota = quota
        self.codec, self.codec_level, self.shard_steps = codec, codec_level, shard_steps
        policy_seed = int(np.random.SeedSequence([job_seed, self.stream, 1]).generate_state(1)[0])
        if policy.name == "random":
            batched = RandomBatchedPolicy(policy_seed)
        else:
            net, _ = load_policy_net(policy.weights)
            batched = BatchedAppoPolicy(net, num_envs, policy.mixing, seed=policy_seed, policy_id=policy.name)
        self.episodes = BatchedEpisodes(num_envs, batched, lambda k: episode_seed(job_seed, self.stream, k))
        self._seq = 0
        self._writer: ShardWriter | None = None
        self.steps_written = 0
        self.done = False

    def pid(self) -> int:
        return os.getpid()

    def _open(self) -> ShardWriter:
        if self._writer is None:
            self._writer = ShardWriter(self.directory, self.stream * SLOTS_PER_STREAM + self._seq, self.codec, self.codec_level)
            self._seq += 1
        return self._writer

    def _close(self) -> list[ShardInfo]:
        writer, self._writer = self._writer, None
        if writer is None:
            return []
        if writer.episodes == 0:
            writer.abort()
            return []
        return [writer.close()]

    def run_chunk(self, max_steps: int) -> ChunkReport:
        shards: list[ShardInfo] = []
        returns: list[float] = []
        for _ in range(max_steps):
            if self.done:
                break
            for ep in self.episodes.step():
                writer = self._open()
                writer.add_episode(ep.buffer)
                self.steps_written += ep.length
                returns.append(ep.episode_return)
                if self.steps_written >= self.quota:
                    self.done = True  # the episodes still in progress are discarded
                    break
                if writer.steps >= self.shard_steps:
                    shards += self._close()
        if self.done:
            shards += self._close()
            self.episodes.close()
        return ChunkReport(shards, self.steps_written, returns, self.done)

    def abort(self) -> None:
        """An error: drop the open shard (committed shards stand)."""
        if self._writer is not None:
            self._writer.abort()
            self._writer = None
        self.episodes.close()

    def finish(self) -> list[ShardInfo]:
        """Cancellation: close the open shard with its whole episodes; drop the ones in progress."""
        self.done = True
        shards = self._close()
        self.episodes.close()
        return shards


@dataclasses.dataclass
class RolloutProgress:
    target_steps: int
    steps: int = 0  # committed
    steps_written: int = 0  # written by live workers, committed or not
    episodes: int = 0
    shards: int = 0
    returns: list[float] = dataclasses.field(default_factory=list)
    restarts: int = 0
    cancelled: bool = False
    started: float = dataclasses.field(default_factory=time.time)
    worker_pids: dict[int, int] = dataclasses.field(default_factory=dict)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")

    @property
    def steps_per_second(self) -> float:
        return self.steps_written / max(time.time() - self.started, 1e-9)

    def to_json(self) -> dict:
        return {
            "target_steps": self.target_steps,
            "steps": self.steps,
            "steps_written": self.steps_written,
            "episodes": self.episodes,
            "shards": self.shards,
            "mean_return": None if not self.returns else self.mean_return,
            "restarts": self.restarts,
            "cancelled": self.cancelled,
            "steps_per_second": self.steps_per_second,
        }


def quotas(steps: int, workers: int) -> list[int]:
    per = math.ceil(steps / workers)
    return [per] * workers


def policy_spec(config: RolloutConfig, registry=None) -> PolicySpec:
    if config.policy == "random":
        return PolicySpec("random", mixing=config.mixing)
    from workers.policies import PolicyRegistry

    reg = registry if registry is not None else PolicyRegistry()
    weights = reg.policy_bytes(config.policy)  # raises KeyError naming the known policies
    return PolicySpec(config.policy, weights, reg.card(config.policy)["sha256"], config.mixing)


def create_dataset(config: RolloutConfig, spec: PolicySpec) -> DatasetWriter:
    return DatasetWriter.create(
        config.out,
        env=env_manifest(),
        policy={"id": spec.name, "sha256": spec.sha256, "mixing": dataclasses.asdict(spec.mixing)},
        seeds={
            "job_seed": config.seed,
            "episode_seed": "SeedSequence([job_seed, stream, k]); stream = incarnation * 1000 + worker",
            "workers": max(config.workers, 1),
            "envs_per_worker": config.envs_per_worker,
        },
        codec=config.codec,
        extra={"recipe": config.recipe} if config.recipe else None,
    )


def run(
    config: RolloutConfig,
    on_progress: Callable[[RolloutProgress], None] | None = None,
    stop: threading.Event | None = None,
    registry=None,
) -> RolloutProgress:
    """Run a rollout job to completion (or cancellation). Returns the committed totals."""
    spec = policy_spec(config, registry)
    dataset = create_dataset(config, spec)
    stop = stop or threading.Event()
    progress = RolloutProgress(target_steps=config.steps)

    def commit(shards: list[ShardInfo]) -> None:
        for info in shards:
            dataset.commit(info)
            progress.steps += info.steps
            progress.episodes += info.episodes
            progress.shards += 1

    if config.workers == 0:
        _run_in_process(config, spec, dataset, progress, commit, on_progress, stop)
    else:
        from workers.ray_rollout import run_on_ray

        run_on_ray(config, spec, progress, commit, on_progress, stop)
    return progress


def worker_args(config: RolloutConfig, spec, worker_index: int, incarnation: int, quota: int) -> tuple:
    return (str(config.out), worker_index, incarnation, spec, config.envs_per_worker, config.seed, quota,
            config.codec, None, config.shard_steps)


def _run_in_process(config, spec, dataset, progress, commit, on_progress, stop) -> None:
    worker = RolloutWorker(*worker_args(config, spec, 0, 0, config.steps))
    progress.worker_pids[0] = os.getpid()
    try:
        while not worker.done:
            if stop.is_set():
                commit(worker.finish())
                progress.cancelled = True
                break
            report = worker.run_chunk(config.chunk_steps)
            commit(report.shards)
            progress.steps_written = report.steps_written
            progress.returns += report.returns
            if on_progress is not None:
                on_progress(progress)
    except BaseException:
        worker.abort()
        raise
