"""The server's state in SQLite: jobs, schedules (and each of their firings), sessions' metadata.

One connection per thread, WAL journal, short transactions. Rows hold JSON documents for the
parameters, progress and results, so the API returns what the job functions produced. After a
restart, jobs that were queued or running are marked ``interrupted`` (their process is gone) and
open sessions ``expired`` (their context lived in memory): nothing is lost, nothing is shown as
running that is not.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Callable

ACTIVE = ("queued", "running")
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled", "interrupted")

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, state TEXT NOT NULL, params TEXT NOT NULL,
    progress TEXT, result TEXT, error TEXT, schedule_id TEXT,
    created REAL NOT NULL, started REAL, finished REAL
);
CREATE INDEX IF NOT EXISTS jobs_kind ON jobs (kind, created);
CREATE TABLE IF NOT EXISTS schedules (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, start REAL NOT NULL, created REAL NOT NULL, deleted REAL
);
CREATE TABLE IF NOT EXISTS schedule_fires (
    schedule_id TEXT NOT NULL, slot REAL NOT NULL, fired REAL NOT NULL, job_id TEXT, model TEXT, detail TEXT,
    PRIMARY KEY (schedule_id, slot)
);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, model TEXT NOT NULL, target_rtg REAL, state TEXT NOT NULL,
    created REAL NOT NULL, last_used REAL NOT NULL, steps INTEGER NOT NULL DEFAULT 0, ended REAL
);
"""


def new_id() -> str:
    return uuid.uuid4().hex[:16]


class Store:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._conn()  # opens this thread's connection
        self._local.conn.executescript(SCHEMA)
        for table in ("jobs", "schedules", "sessions"):  # a database from before these had owners
            columns = {row["name"] for row in self._local.conn.execute(f"PRAGMA table_info({table})")}
            if "owner" not in columns:
                self._local.conn.execute(f"ALTER TABLE {table} ADD COLUMN owner TEXT")

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return _Tx(conn)

    def ping(self) -> None:
        with self._conn() as c:
            c.execute("SELECT 1").fetchone()

    # --- jobs ---------------------------------------------------------------------------------
    def add_job(self, kind: str, params: dict, schedule_id: str | None = None, owner: str | None = None) -> str:
        """A queued job; ``owner``: the id of the token that submitted it (None: the server's own, or older)."""
        job_id = new_id()
        with self._conn() as c:
            c.execute("INSERT INTO jobs (id, kind, state, params, schedule_id, created, owner) VALUES (?, ?, 'queued', ?, ?, ?, ?)",
                      (job_id, kind, json.dumps(params), schedule_id, time.time(), owner))
        return job_id

    def update_job(self, job_id: str, **fields) -> None:
        cols, vals = [], []
        for k, v in fields.items():
            cols.append(f"{k} = ?")
            vals.append(json.dumps(v) if k in ("progress", "result", "params") else v)
        with self._conn() as c:
            c.execute(f"UPDATE jobs SET {', '.join(cols)} WHERE id = ?", (*vals, job_id))

    def finish_job(self, job_id: str, state: str, *, result: dict | None = None, error: str | None = None,
                   progress: dict | None = None) -> bool:
        """Final state, unless the job already has one (a cancel that raced a finish keeps the first);
        -> whether this call gave it."""
        with self._conn() as c:
            updated = c.execute("UPDATE jobs SET state = ?, result = COALESCE(?, result), error = ?, progress = COALESCE(?, progress), "
                                "finished = ? WHERE id = ? AND state IN ('queued', 'running')",
                                (state, None if result is None else json.dumps(result), error,
                                 None if progress is None else json.dumps(progress), time.time(), job_id))
            return updated.rowcount == 1

    def job(self, job_id: str, kind: str | None = None) -> dict | None:
        with self._conn() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ?" + (" AND kind = ?" if kind else ""),
                            (job_id, kind) if kind else (job_id,)).fetchone()
        return _job(row) if row else None

    def newest_started(self, kind: str, request_key: str, value: str) -> dict | None:
        """The job of ``kind`` that started last among those whose request has ``request_key`` = ``value``
        (one row read, not every job of the kind)."""
        with self._conn() as c:
            row = c.execute("SELECT * FROM jobs WHERE kind = ? AND started IS NOT NULL AND json_extract(params, ?) = ? "
                            "ORDER BY started DESC LIMIT 1", (kind, f"$.request.{request_key}", value)).fetchone()
        return _job(row) if row else None

    def jobs(self, kind: str | None = None, *, state: str | None = None, schedule_id: str | None = None,
             limit: int = 100) -> list[dict]:
        where, args = [], []
        for col, val in (("kind", kind), ("state", state), ("schedule_id", schedule_id)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        sql = "SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY created DESC LIMIT ?"
        with self._conn() as c:
            return [_job(r) for r in c.execute(sql, (*args, limit)).fetchall()]

    def job_counts(self) -> dict[tuple[str, str], int]:
        with self._conn() as c:
            return {(r["kind"], r["state"]): r["n"] for r in c.execute("SELECT kind, state, COUNT(*) AS n FROM jobs GROUP BY kind, state")}

    def count_active(self) -> int:
        with self._conn() as c:
            return c.execute("SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')").fetchone()[0]

    def mark_interrupted(self) -> list[dict]:
        """At start-up: jobs of a previous server process that never finished (returned)."""
        with self._conn() as c:
            rows = c.execute("SELECT * FROM jobs WHERE state IN ('queued', 'running')").fetchall()
            c.execute("UPDATE jobs SET state = 'interrupted', finished = ?, "
                            "error = 'the server stopped while this job was ' || state WHERE state IN ('queued', 'running')",
                            (time.time(),))
            c.execute("UPDATE sessions SET state = 'expired', ended = ? WHERE state = 'open'", (time.time(),))
        return [_job(r) for r in rows]

    # --- schedules ------------------------------------------------------------------------------
    def add_schedule(self, spec: dict, start: float, owner: str | None = None,
                     admit: Callable[[int], None] | None = None) -> str:
        """Store a schedule; ``admit(schedules existing)`` raises to refuse it. The count and the
        insert are one transaction, so concurrent requests (or servers sharing this database) cannot
        both take the last place under a limit."""
        schedule_id = new_id()
        with self._conn() as c:
            if admit is not None:
                admit(c.execute("SELECT COUNT(*) FROM schedules WHERE deleted IS NULL").fetchone()[0])
            c.execute("INSERT INTO schedules (id, spec, start, created, owner) VALUES (?, ?, ?, ?, ?)",
                      (schedule_id, json.dumps(spec), start, time.time(), owner))
        return schedule_id

    def schedules(self) -> list[dict]:
        with self._conn() as c:
            return [_schedule(r) for r in c.execute("SELECT * FROM schedules WHERE deleted IS NULL ORDER BY created").fetchall()]

    def schedule(self, schedule_id: str) -> dict | None:
        with self._conn() as c:
            row = c.execute("SELECT * FROM schedules WHERE id = ? AND deleted IS NULL", (schedule_id,)).fetchone()
        return _schedule(row) if row else None

    def delete_schedule(self, schedule_id: str) -> bool:
        with self._conn() as c:
            return c.execute("UPDATE schedules SET deleted = ? WHERE id = ? AND deleted IS NULL",
                             (time.time(), schedule_id)).rowcount == 1

    def claim_fire(self, schedule_id: str, slot: float) -> bool:
        """The lock that makes each firing happen once, across threads, processes and restarts."""
        with self._conn() as c:
            try:
                c.execute("INSERT INTO schedule_fires (schedule_id, slot, fired) VALUES (?, ?, ?)", (schedule_id, slot, time.time()))
                return True
            except sqlite3.IntegrityError:
                return False

    def record_fire(self, schedule_id: str, slot: float, *, job_id: str | None, model: str | None, detail: str | None) -> None:
        with self._conn() as c:
            c.execute("UPDATE schedule_fires SET job_id = ?, model = ?, detail = ? WHERE schedule_id = ? AND slot = ?",
                      (job_id, model, detail, schedule_id, slot))

    def fire_count(self, schedule_id: str) -> int:
        """How many times the schedule has fired (:meth:`fires` lists the latest only)."""
        with self._conn() as c:
            return c.execute("SELECT COUNT(*) FROM schedule_fires WHERE schedule_id = ?", (schedule_id,)).fetchone()[0]

    def fires(self, schedule_id: str, limit: int = 100) -> list[dict]:
        with self._conn() as c:
            rows = c.execute("SELECT * FROM schedule_fires WHERE schedule_id = ? ORDER BY slot DESC LIMIT ?", (schedule_id, limit)).fetchall()
        return [dict(r) for r in rows]

    # --- sessions -------------------------------------------------------------------------------
    def add_session(self, session_id: str, model: str, target_rtg: float | None, owner: str | None = None) -> None:
        now = time.time()
        with self._conn() as c:
            c.execute("INSERT INTO sessions (id, model, target_rtg, state, created, last_used, owner) "
                      "VALUES (?, ?, ?, 'open', ?, ?, ?)", (session_id, model, target_rtg, now, now, owner))

    def touch_session(self, session_id: str, steps: int) -> None:
        with self._conn() as c:
            c.execute("UPDATE sessions SET steps = ?, last_used = ? WHERE id = ?", (steps, time.time(), session_id))

    def end_session(self, session_id: str, state: str) -> None:
        with self._conn() as c:
            c.execute("UPDATE sessions SET state = ?, ended = ? WHERE id = ? AND state = 'open'", (state, time.time(), session_id))

    def session(self, session_id: str) -> dict | None:
        with self._conn() as c:
            row = c.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
        return dict(row) if row else None


class _Tx:
    """``with store._conn() as c``: one transaction on this thread's connection."""

    def __init__(self, conn: sqlite3.Connection):
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, *_):
        self.conn.execute("ROLLBACK" if exc_type else "COMMIT")


def _job(row: sqlite3.Row) -> dict:
    out = dict(row)
    for k in ("params", "progress", "result"):
        out[k] = json.loads(out[k]) if out[k] else None
    return out


def _schedule(row: sqlite3.Row) -> dict:
    out = dict(row)
    out["spec"] = json.loads(out["spec"])
    return out
