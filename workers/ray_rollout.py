"""The one module that makes rollout workers remote: Ray actors and their coordinator loop.

Embedded by default (a local ``ray.init`` sized to the machine, object store capped, dashboard
off); ``address`` joins an existing cluster, where the same code spreads the actors over its
nodes. Ray errors (a dead actor) take that worker out of service and start a replacement with
the rest of its quota; application errors go back to the caller. At most one call is in flight
per actor, and the loop waits with ``ray.wait``.
"""

from __future__ import annotations

import logging
import os

import ray

from datasets.writer import remove_temporaries
from workers.rollout import SLOTS_PER_STREAM, STREAMS_PER_INCARNATION, RolloutWorker, quotas, worker_args

log = logging.getLogger(__name__)

OBJECT_STORE_BYTES = 256 * 1024**2  # an episode is ~2 MB; the default (30% of RAM) is far too much
MAX_RESTARTS_PER_WORKER = 3


def ensure_ray(address: str | None = None) -> bool:
    """Connect to Ray; returns True if this call started it (and so should shut it down)."""
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, logging_level=logging.WARNING)
    else:
        ray.init(
            num_cpus=os.cpu_count(),
            object_store_memory=OBJECT_STORE_BYTES,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
        )
    return True


def run_on_ray(config, spec, progress, commit, on_progress, stop) -> None:
    started = ensure_ray(config.address)
    cpus = ray.cluster_resources().get("CPU", 1)
    RemoteWorker = ray.remote(num_cpus=min(1.0, cpus / config.workers), max_restarts=0)(RolloutWorker)
    spec_ref = ray.put(spec)  # the policy weights travel once per node, not once per actor
    quota = quotas(config.steps, config.workers)
    committed = [0] * config.workers  # steps committed per worker
    written = [0] * config.workers  # whole-episode steps written per worker, committed or not
    base = [0] * config.workers  # committed steps when the current incarnation started
    incarnations = [0] * config.workers
    actors, in_flight, pid_refs = {}, {}, {}

    def start(w: int) -> None:
        remaining = quota[w] - committed[w]
        base[w] = committed[w]
        actors[w] = RemoteWorker.remote(*worker_args(config, spec_ref, w, incarnations[w], remaining))
        pid_refs[w] = actors[w].pid.remote()
        in_flight[actors[w].run_chunk.remote(config.chunk_steps)] = w

    try:
        for w in range(config.workers):
            start(w)
        cancelling = False
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
            if stop.is_set() and not cancelling:
                cancelling = progress.cancelled = True
                # one finish() per live actor; it runs after the chunk it is busy with
                for w in list(in_flight.values()):
                    in_flight[actors[w].finish.remote()] = w
            for ref in ready:
                w = in_flight.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    lost = written[w] - committed[w]
                    log.warning("rollout worker %d died (%s); %d uncommitted steps lost", w, type(exc).__name__, lost)
                    progress.steps_written -= lost
                    written[w] = committed[w]
                    stream = incarnations[w] * STREAMS_PER_INCARNATION + w
                    for tmp in remove_temporaries(config.out, range(stream * SLOTS_PER_STREAM, (stream + 1) * SLOTS_PER_STREAM)):
                        log.warning("removed %s, the open shard of dead worker %d", tmp.name, w)
                    # drop the other call queued on the dead actor
                    for other, ow in list(in_flight.items()):
                        if ow == w:
                            in_flight.pop(other)
                    if cancelling:
                        continue
                    incarnations[w] += 1
                    progress.restarts += 1
                    if incarnations[w] > MAX_RESTARTS_PER_WORKER:
                        raise RuntimeError(f"rollout worker {w} died {incarnations[w]} times; giving up") from exc
                    start(w)
                    continue
                if isinstance(result, list):  # finish() after cancellation
                    shards, done = result, True
                else:
                    shards, done = result.shards, result.done
                    progress.steps_written += base[w] + result.steps_written - written[w]
                    written[w] = base[w] + result.steps_written
                    progress.returns += result.returns
                commit(shards)
                committed[w] += sum(s.steps for s in shards)
                if pid_refs.get(w) is not None:
                    try:
                        progress.worker_pids[w] = ray.get(pid_refs.pop(w), timeout=5)
                    except ray.exceptions.RayError:
                        pass
                if on_progress is not None:
                    on_progress(progress)
                if not done and not cancelling:
                    in_flight[actors[w].run_chunk.remote(config.chunk_steps)] = w
                elif done and not any(ow == w for ow in in_flight.values()):
                    ray.kill(actors.pop(w))
    finally:
        for actor in actors.values():
            ray.kill(actor)
        # the killed actors' open shards were never committed: leave no temporary file behind
        for w in range(config.workers):
            stream = incarnations[w] * STREAMS_PER_INCARNATION + w
            remove_temporaries(config.out, range(stream * SLOTS_PER_STREAM, (stream + 1) * SLOTS_PER_STREAM))
        if started:
            ray.shutdown()
