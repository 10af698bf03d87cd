"""A rollout worker: plays whole episodes with a policy and streams them into its own shards.

:class:`RolloutWorker` is a plain class (stepping E envs with one batched policy call per step,
writing finished episodes into its own shard files). ``workers.rollout`` is the coordinator that
runs workers in this process or as Ray actors and commits what they close; this module never
imports it.

* Each worker has a fixed quota of steps (``ceil(N / W)``) and a seed stream, so a job seed and
  a deterministic policy fix the dataset whatever the scheduling. A worker stops once its whole
  episodes reach the quota; the episodes still in progress then are discarded, never written.
* A worker incarnation owns one stream (:func:`stream_of`) and that stream's shard slots
  (:func:`slots_of`): file names and episode ids never collide, across workers or restarts.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
from pathlib import Path

import numpy as np

from datasets import ShardInfo, ShardWriter
from workers.appo_policy import PolicyInference, load_policy_net, make_batched_policy, resolve_inference
from workers.cores import claim_a_core
from workers.episodes import BatchedEpisodes, episode_seed
from workers.policy_knobs import ActionMixing
from workers.rollout_config import SLOTS_PER_STREAM, STREAMS_PER_INCARNATION, RolloutConfig


def release_freed_heap() -> None:
    """Give freed heap pages back to the OS. glibc keeps them resident: loading the policy and the
    episodes' frames left ~60 MB freed but mapped in each actor (365 -> 290 MB PSS, measured)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def stream_of(worker_index: int, incarnation: int) -> int:
    """The seed stream of one incarnation of one worker (a replacement gets a new one)."""
    return incarnation * STREAMS_PER_INCARNATION + worker_index


def slots_of(stream: int) -> range:
    """The shard slots a stream may write (its shard files are ``shard_file_name(slot)``)."""
    return range(stream * SLOTS_PER_STREAM, (stream + 1) * SLOTS_PER_STREAM)


def incarnation_of_slot(slot: int) -> int:
    """The incarnation whose stream owns shard ``slot`` (the inverse of stream_of and slots_of)."""
    return slot // SLOTS_PER_STREAM // STREAMS_PER_INCARNATION


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Everything a worker (possibly on another machine) needs to build its policy."""

    name: str  # "random" or an exported policy's name
    weights: bytes | None = None  # the exported policy.pt, None for random
    sha256: str | None = None
    mixing: ActionMixing = ActionMixing()
    inference: PolicyInference = PolicyInference()  # resolved where the job starts: every worker computes alike


@dataclasses.dataclass
class ChunkReport:
    shards: list[ShardInfo]  # shards closed during this call, to commit (they carry their episodes' returns)
    steps_written: int  # whole-episode steps this worker has written in all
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
        pin_core: bool = False,
    ):
        import torch

        if pin_core:  # a Ray actor, a process of its own (in the caller's process, a rollout leaves its affinity alone)
            claim_a_core()  # before the engines start: they inherit it
        torch.set_num_threads(1)  # one core per worker; the envs are stepped in this thread too
        self.directory = Path(directory)
        self.stream = stream_of(worker_index, incarnation)
        self.quota = quota
        self.codec, self.codec_level, self.shard_steps = codec, codec_level, shard_steps
        policy_seed = int(np.random.SeedSequence([job_seed, self.stream, 1]).generate_state(1)[0])
        net = None if policy.name == "random" else load_policy_net(policy.weights)[0]
        batched = make_batched_policy(net, num_envs, policy.mixing, seed=policy_seed, policy_id=policy.name,
                                      inference=policy.inference)
        self.episodes = BatchedEpisodes(num_envs, batched, lambda k: episode_seed(job_seed, self.stream, k))
        self._seq = 0
        self._writer: ShardWriter | None = None
        self._closed: list[ShardInfo] = []  # closed and not reported yet: whole episodes, to commit even if a step raises
        self.steps_written = 0
        self.done = False
        release_freed_heap()

    def pid(self) -> int:
        return os.getpid()

    def node_id(self) -> str:
        """The Ray node this worker runs on (only meaningful as a Ray actor)."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def _open(self) -> ShardWriter:
        if self._writer is None:
            self._writer = ShardWriter(self.directory, slots_of(self.stream)[self._seq], self.codec, self.codec_level)
            self._seq += 1
        return self._writer

    def _close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is None:
            return
        if writer.episodes == 0:
            writer.abort()
            return
        self._closed.append(writer.close())

    def _take_closed(self) -> list[ShardInfo]:
        shards, self._closed = self._closed, []
        return shards

    def run_chunk(self, max_steps: int) -> ChunkReport:
        for _ in range(max_steps):
            if self.done:
                break
            for ep in self.episodes.step():
                writer = self._open()
                writer.add_episode(ep.buffer)
                self.steps_written += ep.length
                if self.steps_written >= self.quota:
                    self.done = True  # the episodes still in progress are discarded
                    break
                if writer.steps >= self.shard_steps:
                    self._close()
        if self.done:
            self._close()
            self.episodes.close()
        release_freed_heap()
        return ChunkReport(self._take_closed(), self.steps_written, self.done)

    def abort(self) -> list[ShardInfo]:
        """An error: drop the open shard; returns the shards closed since the last report, to commit
        (whole episodes; committed shards stand)."""
        if self._writer is not None:
            self._writer.abort()
            self._writer = None
        self.episodes.close()
        return self._take_closed()

    def finish(self) -> list[ShardInfo]:
        """Cancellation: close the open shard with its whole episodes; drop the ones in progress."""
        self.done = True
        self._close()
        self.episodes.close()
        return self._take_closed()


def policy_spec(config: RolloutConfig, registry=None) -> PolicySpec:
    if config.policy == "random":
        return PolicySpec("random", mixing=config.mixing)
    from workers.policy_registry import PolicyRegistry

    reg = registry if registry is not None else PolicyRegistry()
    weights = reg.policy_bytes(config.policy)  # raises KeyError naming the known policies
    return PolicySpec(config.policy, weights, reg.card(config.policy)["sha256"], config.mixing, resolve_inference(config.inference))


def worker_args(config: RolloutConfig, spec, worker_index: int, incarnation: int, quota: int) -> tuple:
    return (str(config.out), worker_index, incarnation, spec, config.envs_per_worker, config.seed, quota,
            config.codec, None, config.shard_steps)


