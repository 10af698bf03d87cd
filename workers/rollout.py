"""Running a rollout job: the coordinator of the rollout workers, in this process or on Ray.

:func:`roll_out` creates the dataset and is the only writer of its manifest: it commits each shard a
worker closes. ``workers=0`` runs one :class:`~workers.rollout_worker.RolloutWorker` in this
process; otherwise each worker is a Ray actor, embedded by default (a local ``ray.init`` sized
to the machine, object store capped, dashboard off) or on the cluster at ``address``.

* At most one call is in flight per actor; the loop waits with ``ray.wait``.
* A worker that dies (a Ray error) loses only its open shard. A shard it had closed but not yet
  reported is read back and committed, so nothing whole is lost. It is replaced by a new
  incarnation (a new seed stream and new shard slots) with the rest of its quota. Application
  errors go back to the caller, once the shards closed until then are committed.
* Cancellation is cooperative: set ``stop`` and every worker closes its open shard with the whole
  episodes it has; they are committed, the episodes in progress are dropped.
* A ``continues`` config adds to an interrupted rollout's dataset instead of creating one: what
  it committed stays, the new workers start at an incarnation none of its shards belongs to.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from datasets import DatasetWriter, ShardInfo
from datasets.writer import read_closed_shard, remove_temporaries, shard_file_name
from workers.env import env_manifest
from workers.rollout_config import RolloutConfig, quotas
from workers.rollout_worker import (
    PolicySpec,
    RolloutWorker,
    incarnation_of_slot,
    policy_spec,
    slots_of,
    stream_of,
    worker_args,
)

__all__ = ["RolloutConfig", "RolloutProgress", "ensure_ray", "roll_out"]

log = logging.getLogger(__name__)

OBJECT_STORE_BYTES = 256 * 1024**2  # an episode is ~2 MB; the default (30% of RAM) is far too much
MAX_RESTARTS_PER_WORKER = 3


@dataclasses.dataclass
class RolloutProgress:
    target_steps: int
    steps: int = 0  # committed
    steps_written: int = 0  # written by live workers, committed or not
    episodes: int = 0
    shards: int = 0
    returns: list[float] = dataclasses.field(default_factory=list)  # of the committed episodes
    restarts: int = 0
    lost_steps: int = 0  # whole-episode steps in the open shards of workers that died
    adopted_shards: int = 0  # shards a worker had closed but not reported (it died, or the job failed), committed by the coordinator
    cancelled: bool = False
    started: float = dataclasses.field(default_factory=time.time)
    worker_pids: dict[int, int] = dataclasses.field(default_factory=dict)  # the live workers' processes (a done one leaves)
    worker_nodes: dict[int, str] = dataclasses.field(default_factory=dict)  # Ray node id of each worker's actor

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
            "lost_steps": self.lost_steps,
            "adopted_shards": self.adopted_shards,
            "cancelled": self.cancelled,
            "steps_per_second": self.steps_per_second,
        }


def create_dataset(config: RolloutConfig, spec: PolicySpec) -> DatasetWriter:
    return DatasetWriter.create(
        config.out,
        env=env_manifest(),
        policy={"id": spec.name, "sha256": spec.sha256, "mixing": dataclasses.asdict(spec.mixing),
                # only a non-exact inference is recorded: exact datasets keep the manifest hashes they had
                **({"inference": spec.inference.manifest_entry()} if spec.inference.manifest_entry() else {})},
        seeds={
            "job_seed": config.seed,
            "episode_seed": "SeedSequence([job_seed, stream, k]); stream = incarnation * 1000 + worker",
            "workers": max(config.workers, 1),
            "envs_per_worker": config.envs_per_worker,
        },
        codec=config.codec,
        extra={"recipe": config.recipe} if config.recipe else None,
    )


def roll_out(
    config: RolloutConfig,
    on_progress: Callable[[RolloutProgress], None] | None = None,
    stop: threading.Event | None = None,
    registry=None,
) -> RolloutProgress:
    """Run a rollout job to completion (or cancellation). Returns the committed totals (with a
    ``continues`` config, those of the whole dataset: what it had, and what this run added)."""
    spec = policy_spec(config, registry)
    if not config.continues:
        DatasetWriter.check_new(config.out)  # refused before Ray starts
    # Ray is joined before anything is written: a cluster that is not there leaves no empty dataset behind
    sigterm = signal.getsignal(signal.SIGTERM)
    started = config.workers > 0 and ensure_ray(config.address)
    if callable(sigterm) and signal.getsignal(signal.SIGTERM) is not sigterm and threading.current_thread() is threading.main_thread():
        # ray.init made SIGTERM sys.exit: a handler of the caller's own (the CLI's clean stop) stands; without one,
        # Ray's stays, whose SystemExit still runs the clean-up below (the default action would skip it)
        signal.signal(signal.SIGTERM, sigterm)
    try:
        return _roll_out(config, spec, on_progress, stop or threading.Event())
    finally:
        if started:
            import ray

            ray.shutdown()


def _roll_out(config: RolloutConfig, spec: PolicySpec, on_progress, stop: threading.Event) -> RolloutProgress:
    progress = RolloutProgress(target_steps=config.steps)
    first_incarnation = 0
    if config.continues:
        dataset, first_incarnation = continue_dataset(config, progress)
    else:
        dataset = create_dataset(config, spec)

    def commit(shards: list[ShardInfo]) -> None:
        for info in shards:
            dataset.commit(info)
            progress.steps += info.steps
            progress.episodes += info.episodes
            progress.shards += 1
            progress.returns += info.returns

    remaining = config.steps - progress.steps
    if remaining <= 0:
        return progress
    if config.workers == 0:
        _run_in_process(config, spec, progress, commit, on_progress, stop, remaining, first_incarnation)
    else:
        _run_on_ray(config, spec, dataset, progress, commit, on_progress, stop, remaining, first_incarnation)
    return progress


def continue_dataset(config: RolloutConfig, progress: RolloutProgress) -> tuple[DatasetWriter, int]:
    """An interrupted rollout's dataset, to add to: its closed shards committed, half-written ones
    dropped (``DatasetWriter.recover``), its totals in ``progress``; and the first incarnation no
    shard of it belongs to, so the new workers' seed streams and shard files are new."""
    dataset, _ = DatasetWriter.recover(config.out)
    shards = dataset.manifest.shards
    progress.steps = progress.steps_written = sum(s.steps for s in shards)
    progress.episodes, progress.shards = sum(s.episodes for s in shards), len(shards)
    slots = [int(m.group(1)) for s in shards if (m := re.fullmatch(r"shard-(\d+)\.h5", s.file))]
    return dataset, 1 + max((incarnation_of_slot(slot) for slot in slots), default=-1)


def _run_in_process(config, spec, progress, commit, on_progress, stop, remaining, first_incarnation) -> None:
    worker = RolloutWorker(*worker_args(config, spec, 0, first_incarnation, remaining))
    before = progress.steps_written  # a continued dataset's committed steps
    progress.worker_pids[0] = os.getpid()
    try:
        while not worker.done:
            if stop.is_set():
                commit(worker.finish())
                progress.cancelled = True
                break
            report = worker.run_chunk(config.chunk_steps)
            commit(report.shards)
            progress.steps_written = before + report.steps_written
            if on_progress is not None:
                on_progress(progress)
    except BaseException:
        commit(worker.abort())  # the shards it closed hold whole episodes
        raise


# --- Ray ---------------------------------------------------------------------------------------


LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
RAY_CONNECT_TIMEOUT_S = 5.0  # a head that does not accept a TCP connection in this long is not there


def check_ray_address(address: str) -> None:
    """ConnectionError naming ``address`` when nothing answers at its host and port: Ray itself
    retries an unreachable head for minutes before it gives up. 'auto' and 'local' are Ray's to find."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ConnectionError(f"Ray address {address!r}: nothing answers at {host}:{port} ({exc.strerror or exc}); "
                              "give the address of a running head (`ray start --head` prints it)") from None


def ensure_ray(address: str | None = None) -> bool:
    """Connect to Ray; returns True if this call started it (and so should shut it down).

    An embedded Ray (no ``address``) is a one-machine cluster, so every listener it opens is bound
    to loopback: the GCS, the raylet, the object manager, workers, the dashboard and runtime-env
    agents and the metrics agent. Ray 2.61 takes ``_node_ip_address="127.0.0.1"`` as "this node's
    reachable address" and swaps in the host's external IP; only with its "no cluster" switch
    (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read by the driver and inherited by every process
    Ray starts) does it keep the node, and so its listeners, on 127.0.0.1. That switch is set
    while ``ray.init`` starts the node, then restored (a later ``ray.init(address=...)`` must
    use the host's address). ``tests/services/test_ray_exposure.py`` checks the result."""
    import ray
    from ray._private import ray_constants

    if ray.is_initialized():
        return False
    if address:
        check_ray_address(address)
        ray.init(address=address, logging_level=logging.WARNING)
        return True
    saved_env, saved_flag = os.environ.get(LOOPBACK_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[LOOPBACK_ENV], ray_constants.ENABLE_RAY_CLUSTER = "0", False
    try:
        ray.init(
            num_cpus=os.cpu_count(),
            object_store_memory=OBJECT_STORE_BYTES,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
            _node_ip_address="127.0.0.1",
        )
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        if saved_env is None:
            os.environ.pop(LOOPBACK_ENV, None)
        else:
            os.environ[LOOPBACK_ENV] = saved_env
    return True


@dataclasses.dataclass(eq=False)  # identity: one record per worker index
class _WorkerState:
    """What the coordinator knows of one worker index, across its incarnations."""

    index: int
    quota: int
    committed: int = 0  # steps committed, all incarnations
    written: int = 0  # whole-episode steps written, committed or not
    base: int = 0  # committed steps when the current incarnation started
    incarnation: int = 0
    actor: Any = None
    pid_ref: Any = None
    node_ref: Any = None

    @property
    def slots(self) -> range:
        return slots_of(stream_of(self.index, self.incarnation))


def _run_on_ray(config, spec, dataset, progress, commit, on_progress, stop, remaining, first_incarnation) -> None:
    import ray

    cpus = ray.cluster_resources().get("CPU", 1)
    RemoteWorker = ray.remote(num_cpus=min(1.0, cpus / config.workers), max_restarts=0)(RolloutWorker)
    spec_ref = ray.put(spec)  # the policy weights travel once per node, not once per actor
    workers = [_WorkerState(w, q, incarnation=first_incarnation) for w, q in enumerate(quotas(remaining, config.workers))]
    in_flight: dict[Any, _WorkerState] = {}

    def start(st: _WorkerState) -> None:
        st.base = st.committed
        st.actor = RemoteWorker.remote(*worker_args(config, spec_ref, st.index, st.incarnation, st.quota - st.committed), pin_core=True)
        st.pid_ref, st.node_ref = st.actor.pid.remote(), st.actor.node_id.remote()
        in_flight[st.actor.run_chunk.remote(config.chunk_steps)] = st

    def adopt(st: _WorkerState) -> None:
        """Commit the shards ``st``'s incarnation closed but did not report (whole episodes)."""
        listed = {s.file for s in dataset.manifest.shards}
        for slot in st.slots:
            path = Path(config.out) / shard_file_name(slot)
            if path.is_file() and path.name not in listed:
                info = read_closed_shard(path)
                commit([info])
                st.committed += info.steps
                progress.adopted_shards += 1
                log.warning("committed %s, closed by worker %d before it could report it", path.name, st.index)

    def bury(st: _WorkerState, exc: Exception) -> None:
        """A dead incarnation: commit the shards it closed but did not report, drop its open one."""
        adopt(st)
        if st.committed > st.written:  # adopted steps it had not reported as written yet
            progress.steps_written += st.committed - st.written
        lost = max(st.written - st.committed, 0)
        log.warning("rollout worker %d died (%s); %d uncommitted steps lost", st.index, type(exc).__name__, lost)
        progress.steps_written -= lost
        progress.lost_steps += lost
        st.written = st.committed
        progress.worker_pids.pop(st.index, None)  # its replacement's, once it has one
        for tmp in remove_temporaries(config.out, st.slots):
            log.warning("removed %s, the open shard of dead worker %d", tmp.name, st.index)
        for ref, other in list(in_flight.items()):  # drop the other call queued on the dead actor
            if other is st:
                in_flight.pop(ref)
        st.actor = None

    try:
        for st in workers:
            start(st)
        cancelling = False
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
            if stop.is_set() and not cancelling:
                cancelling = progress.cancelled = True
                # one finish() per live actor; it runs after the chunk it is busy with
                for st in set(in_flight.values()):
                    in_flight[st.actor.finish.remote()] = st
            for ref in ready:
                if ref not in in_flight:  # dropped with its dead actor
                    continue
                st = in_flight.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    bury(st, exc)
                    if cancelling or st.committed >= st.quota:
                        continue
                    st.incarnation += 1
                    progress.restarts += 1
                    if st.incarnation - first_incarnation > MAX_RESTARTS_PER_WORKER:
                        raise RuntimeError(f"rollout worker {st.index} died {st.incarnation - first_incarnation} times; "
                                           f"giving up") from exc
                    start(st)
                    continue
                if isinstance(result, list):  # finish() after cancellation
                    shards, done = result, True
                else:
                    shards, done = result.shards, result.done
                    progress.steps_written += st.base + result.steps_written - st.written
                    st.written = st.base + result.steps_written
                commit(shards)
                st.committed += sum(s.steps for s in shards)
                if st.pid_ref is not None:
                    try:
                        pid, node = ray.get([st.pid_ref, st.node_ref], timeout=5)
                        progress.worker_pids[st.index], progress.worker_nodes[st.index] = pid, node
                        st.pid_ref = st.node_ref = None
                    except ray.exceptions.RayError:
                        pass
                if done and st not in in_flight.values():
                    ray.kill(st.actor)
                    st.actor = None
                    progress.worker_pids.pop(st.index, None)
                if on_progress is not None:
                    on_progress(progress)
                if not done and not cancelling and st.actor is not None:
                    in_flight[st.actor.run_chunk.remote(config.chunk_steps)] = st
    finally:
        for st in workers:
            if st.actor is not None:
                ray.kill(st.actor)
        for st in workers:
            try:
                adopt(st)  # an error: the shards it closed since its last report are whole
            except Exception:  # noqa: BLE001 - a damaged shard, or the commit that failed already: the rest still go
                log.exception("worker %d: its closed shards could not be committed", st.index)
            # the killed actors' open shards were never committed: leave no temporary file behind
            remove_temporaries(config.out, st.slots)
