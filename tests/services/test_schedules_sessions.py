"""The schedule firing lock and session expiry, on the real store (SQLite) without a server."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from services.schedules import Scheduler, parse_cron, slot_of
from services.store import Store


def test_a_slot_fires_once_across_schedulers_and_restarts(tmp_path):
    fired = []

    def fire(schedule, slot):
        fired.append((schedule["id"], slot))
        return None, "random", None

    db = tmp_path / "state.db"
    a, b = Scheduler(Store(db), fire), Scheduler(Store(db), fire)  # two processes sharing the database
    schedule = a.add({"model": "random", "interval_s": 3600, "episodes": 1})
    threads = [threading.Thread(target=s._run, args=(schedule["id"],)) for s in (a, b, a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(fired) == 1
    restarted = Scheduler(Store(db), fire)  # a restart inside the same slot
    restarted._run(schedule["id"])
    assert len(fired) == 1
    assert [f["slot"] for f in Store(db).fires(schedule["id"])] == [fired[0][1]]
    a.remove(schedule["id"])
    b._run(schedule["id"])  # deleted: never fires again
    assert len(fired) == 1


def test_concurrent_adds_never_pass_the_schedule_limit_across_schedulers(tmp_path):
    """Eight requests at once, through two schedulers sharing the database (two servers), with
    room for two more schedules: the count and the insert are one transaction, so two are stored
    and six refused naming the limit."""
    import types

    from services.errors import Invalid
    from services.limits import check_schedules

    db = tmp_path / "state.db"
    schedulers = [Scheduler(Store(db), lambda schedule, slot: (None, None, None)) for _ in range(2)]
    limit = types.SimpleNamespace(max_schedules=3)
    schedulers[0].add({"model": "random", "interval_s": 3600, "episodes": 1})
    start, refused = threading.Barrier(8), []

    def add(scheduler):
        start.wait()
        try:
            scheduler.add({"model": "random", "interval_s": 3600, "episodes": 1}, admit=lambda n: check_schedules(limit, n))
        except Invalid as exc:
            refused.append(str(exc))

    threads = [threading.Thread(target=add, args=(schedulers[i % 2],)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(Store(db).schedules()) == 3
    assert len(refused) == 6 and all("3 schedules exist, the limit is 3 (settings: max_schedules)" in r for r in refused), refused


def test_slots_and_cron_parsing():
    spec = {"interval_s": 10}
    assert slot_of(spec, 100.0, 100.0) == 100.0 and slot_of(spec, 100.0, 109.9) == 100.0 and slot_of(spec, 100.0, 110.2) == 110.0
    assert slot_of({"cron": "* * * * *"}, 0.0, 125.0) == 120.0
    parse_cron("*/5 3 * * 1-5")
    for bad in ("61 * * * *", "* * *", "every day"):
        with pytest.raises(ValueError, match="expected 5 fields"):
            parse_cron(bad)


class SteppedClock:
    """The sessions' clock, moved by the test: idle time is exact, not a margin of sleeps."""

    def __init__(self, now: float = 1_000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def test_idle_sessions_expire_and_say_so(tmp_path, policy_registry):
    from services.catalog import Catalog
    from services.errors import Busy, Gone
    from services.sessions import Sessions

    store = Store(tmp_path / "s.db")
    clock = SteppedClock()
    sessions = Sessions(Catalog(tmp_path / "home", policy_registry), store, ttl_s=2.0, max_sessions=2, clock=clock)
    frame = np.zeros((3, 72, 128), np.uint8)
    s1 = sessions.open("tiny-expert", target_rtg=None, greedy=True, seed=0)
    s2 = sessions.open("random", target_rtg=None, greedy=False, seed=0)
    assert sessions.step(s1.id, frame, 0.0)["step"] == 0
    with pytest.raises(Busy) as full:
        sessions.open("random", target_rtg=None, greedy=False, seed=0)
    assert full.value.status == 429
    clock.now += 1.5
    assert sessions.expire() == 0  # 1.5 s idle of 2
    sessions.step(s2.id, frame, 0.0)  # s2 is used, s1 is idle
    clock.now += 1.5
    assert sessions.expire() == 1 and len(sessions) == 1  # s1: 3 s idle; s2: 1.5 s
    with pytest.raises(Gone) as gone:
        sessions.step(s1.id, frame, 0.0)
    assert gone.value.status == 410 and "expired" in str(gone.value)
    assert store.session(s1.id)["state"] == "expired" and store.session(s2.id)["state"] == "open"
    with pytest.raises(KeyError, match="unknown model 'nope'"):
        sessions.open("nope", target_rtg=None, greedy=False, seed=0)
