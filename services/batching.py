"""Micro-batching: concurrent inference requests for one model go through one forward pass.

:class:`MicroBatcher` runs ``run_batch(items) -> results`` for whatever callers are waiting. The
calling threads elect a leader among themselves (no thread of its own, so a lone request pays no
hand-over): the leader waits at most ``max_wait_s`` (about 2 ms) for the other clients seen in the
last second to join, but never when it is the only one, then runs the batch and hands each caller
its own result. It does not wait for a client that is in a running batch, nor for one answered after
the leader's own request came: that client had its step of this round, and waiting for its next one
would cost every round the whole wait and keep the clients staggered by it. Requests that arrive
while a batch runs form the next one; up to ``concurrency`` batches run side by side (the server
allows one per core that the forward pass's threads leave: two 1-thread batches on 2 cores), and the
active clients are split evenly over them: a batch takes at most ``ceil(active clients /
concurrency)`` requests, so 8 clients stepping together make two batches of 4 on two cores, not one
of 8 on one core while the other idles (the serving passes run outside the GIL:
``training.dt_player``). A caller that goes away (its client disconnected) does not disturb the
batch: results go to whoever is still waiting, and one failing item fails only its caller when
``run_batch`` returns an exception in its place. Given the server's :class:`CoreSlots` (shared by
all its batchers), a running batch holds one core of its own and its leader's thread runs it there,
so each core keeps its weights cached whichever caller leads, and batches of different models never
stack on one core while another idles.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from typing import Any, Callable, Hashable, Sequence

ACTIVE_WINDOW_S = 1.0  # a client that stepped this recently is expected to step again soon


@dataclasses.dataclass(eq=False)
class _Pending:
    item: Any
    client: Hashable
    wake: threading.Condition  # on the batcher's lock: notified when what this caller waits for may have come
    result: Any = None
    taken: bool = False  # in a batch that is running
    done: bool = False


class MicroBatcher:
    def __init__(self, run_batch: Callable[[Sequence[Any]], Sequence[Any]], *, max_wait_s: float = 0.002, max_batch: int = 32,
                 concurrency: int | None = None, slots: "CoreSlots | None" = None, clock: Callable[[], float] = time.monotonic):
        self.run_batch, self.max_wait_s, self.max_batch, self.clock = run_batch, max_wait_s, max_batch, clock
        self.slots = slots  # the cores a running batch may hold (None: it runs wherever the scheduler puts it)
        # batches that may run at once (each in its leader's thread): by default one per slot, else one
        self.concurrency = concurrency or (len(slots.cpus) if slots is not None else 1)
        self._lock = threading.Lock()
        self._queue: list[_Pending] = []
        self._gathering: list[_Pending] = []  # leaders gathering a batch: woken by each new request and each answer
        self._running = 0
        self._seen: dict[Hashable, float] = {}  # client -> when it last submitted or got its answer
        self._busy: set[Hashable] = set()  # clients whose request is in a running batch
        self.batches = 0  # batches run, and the items in them (for tests and benchmarks)
        self.items = 0
        self.largest = 0

    @property
    def waiting(self) -> int:
        """Requests queued for the next batch (a gathering leader's own among them)."""
        return len(self._queue)

    def submit(self, item: Any, client: Hashable) -> Any:
        """Run ``item`` in a batch and return its result (raise it, if it is an exception)."""
        with self._lock:
            pending = _Pending(item, client, threading.Condition(self._lock))
            now = self.clock()
            self._seen[client] = now
            self._queue.append(pending)
            self._notify(self._gathering)  # a leader gathering a batch may be waiting for this one
            while not pending.done and (pending.taken or self._running >= self.concurrency or self._queue[0] is not pending):
                pending.wake.wait()
            if not pending.done:  # the head of the queue while a batch may start: lead the next batch
                self._running += 1
                self._gathering.append(pending)
                try:
                    share = self._gather(pending, since=now)
                finally:
                    self._gathering.remove(pending)
                batch = self._queue[:share]
                del self._queue[: len(batch)]
                for p in batch:
                    p.taken = True
                    self._busy.add(p.client)
                self._wake_next_leader()  # another batch may start beside this one
        if not pending.done:
            self._run(batch)
        if isinstance(pending.result, BaseException):
            raise pending.result
        return pending.result

    @staticmethod
    def _notify(waiting: Sequence[_Pending]) -> None:
        for p in waiting:
            p.wake.notify()

    def _wake_next_leader(self) -> None:
        """(lock held) Wake the head of the queue if a batch may start: it leads the next one.

        Each caller is woken only by what it waits for: its answer, its turn to lead, a request
        joining the batch it gathers. Waking every waiting thread at every request and answer cost
        CPU, and it missed this wake-up: a request queued while a batch gathered slept on after the
        batch had started, with a core free, until the next answer (8 clients stepping through the
        real pass, ``benchmarks/bench_batching.py``: 3.6% more steps/s, the median of 12 alternating
        pairs, 9 of them in favour, on a noisy machine)."""
        if self._queue and self._running < self.concurrency:
            self._queue[0].wake.notify()

    def _gather(self, leader: _Pending, since: float) -> int:
        """Wait (lock held) until this batch's share of the recently active clients have a request
        queued, or max_wait_s; -> the share: how many requests the batch takes. Expected are the
        clients queued and those idle since before ``since`` (the leader's own request)."""
        now = self.clock()
        for client, seen in list(self._seen.items()):
            if now - seen > ACTIVE_WINDOW_S:
                del self._seen[client]
        share = max(1, min(self.max_batch, -(-len(self._seen) // self.concurrency)))  # ceil(active / concurrency)
        deadline = now + self.max_wait_s
        while True:
            queued = {p.client for p in self._queue}
            expected = queued | {c for c, seen in self._seen.items() if seen <= since and c not in self._busy}
            if len(queued) >= min(len(expected), share) or (left := deadline - self.clock()) <= 0:
                return share
            leader.wake.wait(left)

    def _run(self, batch: list[_Pending]) -> None:
        slot = self.slots.hold() if self.slots is not None else None
        try:
            results = list(self.run_batch([p.item for p in batch]))
            assert len(results) == len(batch), f"run_batch returned {len(results)} results for {len(batch)} items"
        except BaseException as exc:  # a failed forward pass fails this batch's callers, never the batcher
            results = [exc] * len(batch)
        finally:
            if slot is not None:
                self.slots.free(slot)
        with self._lock:
            now = self.clock()
            for p, r in zip(batch, results):
                p.result, p.done = r, True
                self._seen[p.client] = now  # active until a second after its answer, however long it waited
                self._busy.discard(p.client)
                p.wake.notify()
            self.batches += 1
            self.items += len(batch)
            self.largest = max(self.largest, len(batch))
            self._running -= 1
            self._wake_next_leader()
            self._notify(self._gathering)  # the clients just answered are no longer expected


class CoreSlots:
    """The cores a server's running batches hold, one each (``services.limits.inference_slots``),
    shared by all its batchers. :meth:`hold` takes the lowest free slot (a lone client's batches stay
    on one core) and moves the calling thread onto its core; :meth:`free` gives the thread its own
    cores back. A step whose thread changes core each time ran 13-30% slower (measured, 1-thread
    passes): the weights stay in the core's cache this way, whichever caller leads. Only one-core
    slots move a thread: a pass of several threads runs on OpenMP workers that keep the cores of the
    thread that started them, so a leader moved between slots would stack its workers on another
    slot's cores. With every slot held, a batch runs wherever the scheduler puts it."""

    def __init__(self, cpus: Sequence[frozenset[int]]):
        self.cpus = list(cpus)
        self._free = list(range(len(self.cpus)))
        self._lock = threading.Lock()
        self._before: dict[int, set[int]] = {}  # slot -> its holder thread's cores before

    def hold(self) -> int | None:
        with self._lock:
            if not self._free or not hasattr(os, "sched_setaffinity"):
                return None
            slot = min(self._free)
            self._free.remove(slot)
        if len(self.cpus[slot]) == 1:
            self._before[slot] = os.sched_getaffinity(0)  # 0: the calling thread (Linux)
            os.sched_setaffinity(0, self.cpus[slot])
        return slot

    def free(self, slot: int) -> None:
        if slot in self._before:
            os.sched_setaffinity(0, self._before.pop(slot))
        with self._lock:
            self._free.append(slot)
