"""Evaluation schedules: APScheduler 3 triggers, with the firing lock in the database.

A schedule (a model, or "the latest model of variant X"; a cron expression or an interval) lives
in the store; at start-up every schedule is given back to the in-process APScheduler. Each
firing first claims its slot (the trigger time it belongs to) with a unique row in
``schedule_fires``, so however many scheduler processes share the database, and however often
the server restarts, a slot fires once. Runs missed while the server was down are not made up.
"""

from __future__ import annotations

import datetime
import logging
import math
import time
from typing import Callable

from apscheduler.jobstores.base import JobLookupError
from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger
from apscheduler.triggers.interval import IntervalTrigger

from services.store import Store

log = logging.getLogger(__name__)
UTC = datetime.timezone.utc
MUST_FIRE_WITHIN = datetime.timedelta(days=5 * 366)
"""a cron expression that matches no time this soon (day 31 of February, say) is refused"""


def parse_cron(expr: str, *, must_fire: bool = True) -> CronTrigger:
    """A 5-field crontab expression (UTC); ValueError saying what is expected, or (``must_fire``) that
    it never fires: no time within 5 years matches it (APScheduler takes day AND weekday)."""
    try:
        trigger = CronTrigger.from_crontab(expr, timezone=UTC)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"cron {expr!r} does not parse ({exc}); expected 5 fields 'minute hour day month weekday', e.g. '0 3 * * *'") from None
    if must_fire:
        now = datetime.datetime.now(UTC)
        probe = CronTrigger.from_crontab(expr, timezone=UTC)
        probe.end_date = now + MUST_FIRE_WITHIN  # bounds the search (without it, to the year 9999)
        if probe.get_next_fire_time(None, now) is None:
            raise ValueError(f"cron {expr!r} never fires: no time within 5 years matches it (e.g. day 31 of February); "
                             "check the day, month and weekday fields")
    return trigger


def trigger_for(spec: dict, start: float, *, must_fire: bool = False):
    """The trigger of a schedule; a stored one is loaded as it is (``must_fire`` is for new ones)."""
    if spec.get("cron"):
        return parse_cron(spec["cron"], must_fire=must_fire)
    return IntervalTrigger(seconds=spec["interval_s"], start_date=datetime.datetime.fromtimestamp(start, UTC), timezone=UTC)


def slot_of(spec: dict, start: float, now: float) -> float:
    """The trigger time a firing at ``now`` belongs to."""
    if spec.get("cron"):
        return math.floor(now / 60.0) * 60.0  # crontab triggers fire on whole minutes
    k = math.floor((now - start) / spec["interval_s"] + 1e-6)
    return start + k * spec["interval_s"]


class Scheduler:
    def __init__(self, store: Store, fire: Callable[[dict, float], tuple[str | None, str | None, str | None]]):
        """``fire(schedule, slot) -> (job_id, model, detail)`` starts the evaluation."""
        self.store = store
        self._fire = fire
        self._aps = BackgroundScheduler(timezone=UTC, job_defaults={"coalesce": True, "max_instances": 1, "misfire_grace_time": 30})

    @property
    def running(self) -> bool:
        return self._aps.running

    def start(self) -> None:
        self._aps.start()
        for schedule in self.store.schedules():
            self._add(schedule)

    def shutdown(self) -> None:
        if self._aps.running:
            self._aps.shutdown(wait=False)

    def every(self, seconds: float, func: Callable[[], None], job_id: str) -> None:
        """Housekeeping (e.g. expiring idle sessions) on the same scheduler."""
        self._aps.add_job(func, IntervalTrigger(seconds=seconds, timezone=UTC), id=job_id, replace_existing=True)

    def add(self, spec: dict, owner: str | None = None, admit: Callable[[int], None] | None = None) -> dict:
        """Store and start a schedule; ``admit(schedules existing)`` may refuse it (``Store.add_schedule``)."""
        trigger_for(spec, time.time(), must_fire=True)  # refuse a bad trigger before storing it
        schedule_id = self.store.add_schedule(spec, time.time(), owner, admit)
        schedule = self.store.schedule(schedule_id)
        self._add(schedule)
        return schedule

    def remove(self, schedule_id: str) -> bool:
        removed = self.store.delete_schedule(schedule_id)
        try:
            self._aps.remove_job(schedule_id)
        except JobLookupError:  # another request removed it first
            pass
        return removed

    def next_run(self, schedule_id: str) -> float | None:
        job = self._aps.get_job(schedule_id)
        return job.next_run_time.timestamp() if job is not None and job.next_run_time else None

    def _add(self, schedule: dict) -> None:
        self._aps.add_job(self._run, trigger_for(schedule["spec"], schedule["start"]), args=[schedule["id"]],
                          id=schedule["id"], replace_existing=True)

    def _run(self, schedule_id: str) -> None:
        schedule = self.store.schedule(schedule_id)
        if schedule is None:  # deleted by another process
            return
        slot = slot_of(schedule["spec"], schedule["start"], time.time())
        if not self.store.claim_fire(schedule_id, slot):
            log.info("schedule %s slot %s already fired", schedule_id, slot)
            return
        try:
            job_id, model, detail = self._fire(schedule, slot)
        except Exception as exc:  # noqa: BLE001 - recorded with the firing, the scheduler goes on
            job_id, model, detail = None, None, f"{type(exc).__name__}: {exc}"
        self.store.record_fire(schedule_id, slot, job_id=job_id, model=model, detail=detail)
