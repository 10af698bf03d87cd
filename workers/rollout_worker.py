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
import fcntl
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from datasets import ShardInfo, ShardWriter
from workers.appo_policy import PolicyInference, load_policy_net, make_batched_policy, resolve_inference
from workers.episodes import BatchedEpisodes, episode_seed
from workers.policy_knobs import ActionMixing
from workers.rollout_config import RolloutConfig

SLOTS_PER_STREAM = 1000  # shard slot = stream * SLOTS_PER_STREAM + seq
STREAMS_PER_INCARNATION = 1000  # stream = incarnation * STREAMS_PER_INCARNATION + worker index
CORE_CLAIMS = Path(tempfile.gettempdir()) / "corridor-core-claims"  # one machine's claims, whatever job or Ray node
MAX_CLAIMS_PER_CORE = 64
_HELD_CLAIMS: list = []  # this process's claim files: open (and locked) until it ends


def release_freed_heap() -> None:
    """Give freed heap pages back to the OS. glibc keeps them resident: loading the policy and the
    episodes' frames left ~60 MB freed but mapped in each actor (365 -> 290 MB PSS, measured)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def claim_a_core(directory: Path = CORE_CLAIMS) -> int | None:
    """Pin this process, and the ViZDoom engines it starts afterwards (they inherit it), to one of the
    cores it may use: the first that the fewest other claimers on this machine hold. -> that core, or
    None where there is nothing to choose (one core, no ``sched_setaffinity``, claims unwritable).

    A claim is an ``flock`` on ``cpu<N>.<depth>`` in ``directory``, held until the process ends, however
    it ends (a killed actor's replacement finds its core free), so actors of one rollout, of two jobs, or
    of two Ray nodes on one machine spread over its cores without knowing of each other. An actor and its
    engines on a core of their own took 8-22% more steps/s than free to move (2 actors x 16 envs, fast:
    1,563-1,776 -> 1,914-1,920; x 8, exact: 1,235-1,282 -> 1,331-1,483; cores busy 94-96% -> 99%; four
    alternating runs on one Sapphire Rapids machine): an actor waits for each engine's step, which then
    runs on its core, not wherever the other actor's policy pass leaves room.

    Not in a container whose CPU quota is below the cores it may run on (Kubernetes without a
    cpuset): those cores are shared with processes that see none of these claims."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    quota = cpu_quota()
    if len(cpus) < 2 or (quota is not None and quota < len(cpus)):
        return None
    try:
        directory.mkdir(exist_ok=True)
    except OSError:
        return None
    for depth in range(MAX_CLAIMS_PER_CORE):
        for cpu in cpus:
            try:
                claim = open(directory / f"cpu{cpu}.{depth}", "a")
            except OSError:  # another user's claim file: taken
                continue
            try:
                fcntl.flock(claim, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                claim.close()
                continue
            _HELD_CLAIMS.append(claim)
            os.sched_setaffinity(0, {cpu})
            return cpu
    return None


def cpu_quota(cgroup: Path = Path("/sys/fs/cgroup")) -> float | None:
    """This process's CFS CPU quota in cores (cgroup v2 ``cpu.max``, or v1 ``cpu/cpu.cfs_quota_us``), None if none."""
    try:
        quota, period = (cgroup / "cpu.max").read_text().split()[:2]
    except (OSError, ValueError):
        try:
            quota = (cgroup / "cpu" / "cpu.cfs_quota_us").read_text().strip()
            period = (cgroup / "cpu" / "cpu.cfs_period_us").read_text().strip()
        except OSError:
            return None
    try:
        return None if quota == "max" or int(quota) < 0 else int(quota) / int(period)
    except ValueError:
        return None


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
        pin_core: bool = False,
    ):
        import torch

        # pin_core: a Ray actor, a process of its own (in the caller's process, a rollout leaves its affinity alone)
        self.core = claim_a_core() if pin_core else None  # before the engines start: they inherit it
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
        release_freed_heap()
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


def quotas(steps: int, workers: int) -> list[int]:
    per = math.ceil(steps / workers)
    return [per] * workers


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


