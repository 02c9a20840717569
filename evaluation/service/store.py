"""The SQLite job store: every state change is one transaction, so a crash leaves each job either before or after it.

WAL mode, one connection per thread, ``BEGIN IMMEDIATE`` for every write. Writes made on behalf of a running attempt
(progress, completion, failure) name the job *and* the attempt and apply only while that attempt is the job's
current running one: a result is stored once, in the transaction that moves the job to ``done``, and a late or
repeated completion changes nothing.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator

from evaluation.service.jobs import JobRecord, JobSpec, JobState

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    spec TEXT NOT NULL,
    batch_key TEXT NOT NULL,
    state TEXT NOT NULL,
    attempt INTEGER NOT NULL DEFAULT 0,
    episodes_done INTEGER NOT NULL DEFAULT 0,
    episodes_total INTEGER NOT NULL,
    batch_id TEXT,
    batch_size INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    result TEXT,
    error TEXT,
    publish_status TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    worker TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs (id),
    at REAL NOT NULL,
    event TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    detail TEXT
);
CREATE INDEX IF NOT EXISTS events_job ON events (job_id, seq);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""

_COLUMNS = ("id, spec, state, attempt, episodes_done, episodes_total, batch_id, batch_size, cancel_requested, "
            "result, error, publish_status, created_at, started_at, finished_at, worker")


class JobNotFoundError(LookupError):
    """No job with this id."""


class JobStateError(ValueError):
    """The job is in a state that does not allow the operation (e.g. cancelling a finished job)."""


class StoreLockedError(RuntimeError):
    """Another live service process holds the job store."""


class JobStore:
    """Jobs and their history in one SQLite file.

    Args:
        path: database file (created with its parent directories).
        max_attempts: a job whose worker died this many times is failed instead of run again.
    """

    def __init__(self, path: str | os.PathLike[str], max_attempts: int = 3) -> None:
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.path = Path(path)
        self.max_attempts = max_attempts
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._lock_handle: Any = None
        self._conn().execute("PRAGMA journal_mode=WAL")
        with self._write() as conn:
            for statement in filter(str.strip, _SCHEMA.split(";")):
                conn.execute(statement)
            version = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if version is None:
                conn.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(version[0]) != SCHEMA_VERSION:
                raise RuntimeError(f"job store {self.path} has schema version {version[0]}; "
                                   f"this code reads version {SCHEMA_VERSION}")

    # ------------------------------------------------------------------ connections
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, isolation_level=None, timeout=30.0, check_same_thread=True)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
        return conn

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends) and release the service lock."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None
        if self._lock_handle is not None:
            self._lock_handle.close()
            self._lock_handle = None

    def acquire_service_lock(self) -> None:
        """Claim the store for this process (``flock`` on ``<db>.lock``, released by the OS when the process dies).

        Only the holder may call :meth:`recover`: a ``running`` job found while holding the lock was left by a
        process that is gone.

        Raises:
            StoreLockedError: another live process holds it.
        """
        if self._lock_handle is not None:
            return
        handle = open(f"{self.path}.lock", "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise StoreLockedError(f"job store {self.path} is in use by {holder}; stop that service first") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}\n")
        handle.flush()
        self._lock_handle = handle

    # ------------------------------------------------------------------ reads
    def get(self, job_id: str) -> JobRecord:
        """The job with its result and history; :class:`JobNotFoundError` if there is none."""
        conn = self._conn()
        row = conn.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFoundError(f"no job {job_id!r}")
        events = conn.execute("SELECT at, event, attempt, detail FROM events WHERE job_id = ? ORDER BY seq",
                              (job_id,)).fetchall()
        record = _record(row)
        record.events = [dict(e) for e in events]
        return record

    def list(self, state: JobState | None = None, limit: int | None = None) -> list[JobRecord]:
        """Jobs in submission order (the latest ``limit`` of them), optionally of one state; no history."""
        where, args = ("WHERE state = ?", [state.value]) if state is not None else ("", [])
        sql = f"SELECT {_COLUMNS}, seq FROM jobs {where} ORDER BY seq DESC"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        rows = self._conn().execute(sql, args).fetchall()
        return [_record(row) for row in reversed(rows)]

    def counts(self) -> dict[str, int]:
        """Number of jobs per state (every state listed)."""
        rows = self._conn().execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        found = {state: n for state, n in rows}
        return {s.value: int(found.get(s.value, 0)) for s in JobState}

    def cancel_requested(self, job_ids: Iterable[str]) -> set[str]:
        """Those of ``job_ids`` that a client asked to cancel or that are no longer running."""
        ids = list(job_ids)
        if not ids:
            return set()
        marks = ",".join("?" * len(ids))
        rows = self._conn().execute(
            f"SELECT id FROM jobs WHERE id IN ({marks}) AND (cancel_requested = 1 OR state != 'running')", ids
        ).fetchall()
        return {row[0] for row in rows}

    def oldest_queued_at(self) -> float | None:
        """Submission time of the oldest queued job (``None`` when the queue is empty)."""
        row = self._conn().execute("SELECT MIN(created_at) FROM jobs WHERE state = 'queued'").fetchone()
        return row[0]

    def pending_publications(self) -> list[JobRecord]:
        """Done jobs whose results still have to be attached to the registry."""
        rows = self._conn().execute(
            f"SELECT {_COLUMNS} FROM jobs WHERE state = 'done' AND publish_status = 'pending' ORDER BY seq"
        ).fetchall()
        return [_record(row) for row in rows]

    # ------------------------------------------------------------------ writes
    def submit(self, spec: JobSpec) -> JobRecord:
        """Queue a job (``spec`` is validated first) and return it."""
        spec = spec.validated()
        job_id = uuid.uuid4().hex
        now = time.time()
        with self._write() as conn:
            conn.execute(
                "INSERT INTO jobs (id, spec, batch_key, state, episodes_total, created_at, publish_status) "
                "VALUES (?, ?, ?, 'queued', ?, ?, ?)",
                (job_id, json.dumps(spec.to_dict(), sort_keys=True), json.dumps(spec.batch_key), spec.episodes,
                 now, "pending" if spec.publish else None),
            )
            _event(conn, job_id, "submitted", 0, None, now)
        return self.get(job_id)

    def claim_batch(self, worker: str, max_jobs: int) -> list[JobRecord]:
        """Move the oldest queued job and up to ``max_jobs - 1`` more queued jobs with the same batch key to
        ``running`` (attempt + 1, one new batch id); ``[]`` when nothing is queued."""
        if max_jobs < 1:
            raise ValueError(f"max_jobs must be >= 1, got {max_jobs}")
        now = time.time()
        with self._write() as conn:
            first = conn.execute("SELECT batch_key FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1").fetchone()
            if first is None:
                return []
            ids = [row[0] for row in conn.execute(
                "SELECT id FROM jobs WHERE state = 'queued' AND batch_key = ? ORDER BY seq LIMIT ?",
                (first[0], max_jobs),
            )]
            batch_id = uuid.uuid4().hex
            for job_id in ids:
                conn.execute(
                    "UPDATE jobs SET state = 'running', attempt = attempt + 1, episodes_done = 0, batch_id = ?, "
                    "batch_size = ?, started_at = ?, worker = ?, error = NULL WHERE id = ?",
                    (batch_id, len(ids), now, worker, job_id),
                )
                attempt = conn.execute("SELECT attempt FROM jobs WHERE id = ?", (job_id,)).fetchone()[0]
                _event(conn, job_id, "started", attempt, f"batch {batch_id} of {len(ids)} job(s) on {worker}", now)
        return [self.get(job_id) for job_id in ids]

    def update_progress(self, job_id: str, attempt: int, episodes_done: int) -> bool:
        """Record progress of a running attempt; False (nothing written) if that attempt is not running."""
        with self._write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET episodes_done = ? WHERE id = ? AND attempt = ? AND state = 'running'",
                (int(episodes_done), job_id, attempt),
            )
        return cur.rowcount == 1

    def complete(self, job_id: str, attempt: int, result: dict[str, Any], ran_on: str = "") -> bool:
        """Store the result and move the attempt's job to ``done`` in one transaction (``ran_on``, e.g. the
        Ray actor, goes into the job's history).

        Returns True if this call completed the job; False if that attempt is no longer the running one (already
        completed, re-queued after a crash, cancelled), in which case nothing is written.
        """
        text = json.dumps(result, sort_keys=True, allow_nan=False)
        now = time.time()
        with self._write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'done', result = ?, finished_at = ?, episodes_done = episodes_total, "
                "cancel_requested = 0 WHERE id = ? AND attempt = ? AND state = 'running'",
                (text, now, job_id, attempt),
            )
            if cur.rowcount == 1:
                _event(conn, job_id, "done", attempt, ran_on or None, now)
        return cur.rowcount == 1

    def fail(self, job_id: str, attempt: int, error: str) -> bool:
        """Move the running attempt to ``failed`` with ``error``; False if that attempt is not running."""
        return self._finish(job_id, attempt, JobState.FAILED, error)

    def finish_cancelled(self, job_id: str, attempt: int, reason: str = "cancelled while running") -> bool:
        """Move the running attempt to ``cancelled``; False if that attempt is not running."""
        return self._finish(job_id, attempt, JobState.CANCELLED, reason)

    def _finish(self, job_id: str, attempt: int, state: JobState, detail: str) -> bool:
        now = time.time()
        with self._write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = ?, error = ?, finished_at = ?, publish_status = NULL "
                "WHERE id = ? AND attempt = ? AND state = 'running'",
                (state.value, detail, now, job_id, attempt),
            )
            if cur.rowcount == 1:
                _event(conn, job_id, state.value, attempt, detail, now)
        return cur.rowcount == 1

    def requeue(self, job_id: str, attempt: int, reason: str) -> bool:
        """Put a running attempt back in the queue (its worker is stopping); False if that attempt is not running."""
        now = time.time()
        with self._write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'queued', episodes_done = 0 "
                "WHERE id = ? AND attempt = ? AND state = 'running'",
                (job_id, attempt),
            )
            if cur.rowcount == 1:
                _event(conn, job_id, "requeued", attempt, reason, now)
        return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> JobRecord:
        """Cancel a queued job at once, or flag a running one for its worker; returns the job.

        Raises:
            JobNotFoundError: no such job.
            JobStateError: the job already finished (``done``, ``failed`` or ``cancelled``).
        """
        now = time.time()
        with self._write() as conn:
            row = conn.execute("SELECT state, attempt FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise JobNotFoundError(f"no job {job_id!r}")
            state, attempt = JobState(row[0]), row[1]
            if state is JobState.QUEUED:
                conn.execute("UPDATE jobs SET state = 'cancelled', finished_at = ?, error = ?, publish_status = NULL "
                             "WHERE id = ?", (now, "cancelled before it started", job_id))
                _event(conn, job_id, "cancelled", attempt, "cancelled before it started", now)
            elif state is JobState.RUNNING:
                conn.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
                _event(conn, job_id, "cancel_requested", attempt, None, now)
            else:
                raise JobStateError(f"job {job_id} is already {state.value}; "
                                    "only queued or running jobs can be cancelled")
        return self.get(job_id)

    def set_publish_status(self, job_id: str, status: str) -> None:
        """Record the outcome of attaching a done job's results to the registry."""
        now = time.time()
        with self._write() as conn:
            row = conn.execute("SELECT attempt FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise JobNotFoundError(f"no job {job_id!r}")
            conn.execute("UPDATE jobs SET publish_status = ? WHERE id = ?", (status, job_id))
            _event(conn, job_id, "publish", row[0], status, now)

    def recover(self) -> list[str]:
        """After a crash: every ``running`` job goes back to ``queued`` (or to ``cancelled`` if a cancel was asked
        for, or to ``failed`` after ``max_attempts`` attempts). Call only while holding the service lock.

        Returns:
            The ids put back in the queue.
        """
        now = time.time()
        requeued = []
        with self._write() as conn:
            rows = conn.execute("SELECT id, attempt, cancel_requested FROM jobs WHERE state = 'running' ORDER BY seq"
                                ).fetchall()
            for job_id, attempt, cancel in rows:
                if cancel or attempt >= self.max_attempts:
                    state, detail = ((JobState.CANCELLED, "cancelled (its worker stopped before it finished)") if cancel
                                     else (JobState.FAILED, f"its worker died during each of {attempt} attempts; "
                                                            "not retried"))
                    conn.execute("UPDATE jobs SET state = ?, error = ?, finished_at = ?, publish_status = NULL "
                                 "WHERE id = ?", (state.value, detail, now, job_id))
                else:
                    detail = "its worker died; re-queued"
                    conn.execute("UPDATE jobs SET state = 'queued', episodes_done = 0 WHERE id = ?", (job_id,))
                    requeued.append(job_id)
                _event(conn, job_id, "recovered", attempt, detail, now)
        return requeued


def _event(conn: sqlite3.Connection, job_id: str, event: str, attempt: int, detail: str | None, at: float) -> None:
    conn.execute("INSERT INTO events (job_id, at, event, attempt, detail) VALUES (?, ?, ?, ?, ?)",
                 (job_id, at, event, attempt, detail))


def _record(row: sqlite3.Row) -> JobRecord:
    spec = JobSpec(**json.loads(row["spec"]))
    return JobRecord(
        id=row["id"],
        spec=spec,
        state=JobState(row["state"]),
        attempt=row["attempt"],
        episodes_done=row["episodes_done"],
        episodes_total=row["episodes_total"],
        batch_id=row["batch_id"],
        batch_size=row["batch_size"],
        cancel_requested=bool(row["cancel_requested"]),
        result=json.loads(row["result"]) if row["result"] is not None else None,
        error=row["error"],
        publish_status=row["publish_status"],
        created_at=row["created_at"],
        started_at=row["started_at"],
        finished_at=row["finished_at"],
        worker=row["worker"],
    )
