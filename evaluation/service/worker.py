"""The scheduler: runner threads take queued jobs from the store, pack those with the same batch key into one batch,
run it on the executor and record each job's outcome; results of ``publish`` jobs go to the registry."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Callable

from evaluation.service.executors import Batch, BatchStopped, Executor, JobOutcome
from evaluation.service.jobs import JobRecord
from evaluation.service.store import JobStore

log = logging.getLogger(__name__)

Publisher = Callable[[JobRecord], str]
"""Attaches a done job's result to the registry and returns the new revision's id; raises on failure."""


def publication_revision(job_id: str) -> str:
    """The registry revision that holds a job's results: one per job, so a retried publication cannot add a second."""
    return f"job-{job_id[:16]}"


def registry_publisher(registry_dir: str | os.PathLike[str] | None = None) -> Publisher:
    """A :data:`Publisher` that writes the job's results, with the checkpoint it evaluated, as a new revision
    of the policy in the user registry (``registry_dir``).

    The checkpoint may come from the user registry, the shipped one or the Hub; the revision is the job's own
    (:func:`publication_revision`), so a revision that already exists was written by an earlier try of the
    same publication (revisions appear atomically) and counts as published."""

    def publish(record: JobRecord) -> str:
        from yoeo_policies.registry import (
            Registry, RevisionExistsError, default_registry_dir, locate_policy, parse_policy_id,
        )

        root = registry_dir if registry_dir is not None else default_registry_dir()
        revision = publication_revision(record.id)
        policy_id = parse_policy_id(record.spec.policy)
        try:
            source = locate_policy(policy_id, registry_dir=root)
            entry = Registry(root).publish(
                source.path, policy_id.with_revision(None), record.result, revision=revision,
                policy_kind=source.policy_kind, derived_from=str(source.policy_id or policy_id),
            )
        except RevisionExistsError:
            return str(policy_id.with_revision(revision))
        return str(entry.id)

    return publish


class Worker:
    """Runs the store's jobs on an executor, ``executor.slots`` batches at a time.

    Args:
        store: the job store; :meth:`start` takes its service lock and re-queues jobs a dead process left running.
        executor: where batches run.
        max_batch: most jobs packed into one ``evaluate_many`` call.
        batch_window: seconds a queued job waits for others of the same batch key before it is taken (jobs
            submitted together then share one batch).
        poll_interval: seconds between looks at an empty queue when no submission wakes the worker.
        progress_interval: seconds between progress writes and cancel checks of a running batch.
        publisher: attaches results of ``publish`` jobs (default: :func:`registry_publisher`).
        name: worker name stored with each attempt (default ``host:pid``).
    """

    def __init__(
        self,
        store: JobStore,
        executor: Executor,
        *,
        max_batch: int = 8,
        batch_window: float = 0.25,
        poll_interval: float = 1.0,
        progress_interval: float = 0.5,
        publisher: Publisher | None = None,
        name: str | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.store = store
        self.executor = executor
        self.max_batch = max_batch
        self.batch_window = batch_window
        self.poll_interval = poll_interval
        self.progress_interval = progress_interval
        self.publisher = publisher or registry_publisher()
        self.name = name or f"{socket.gethostname()}:{os.getpid()}"
        self._stopping = threading.Event()
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self.recovered: list[str] = []

    @property
    def running(self) -> bool:
        """Started and not stopped."""
        return bool(self._threads) and not self._stopping.is_set()

    def start(self) -> None:
        """Lock the store, recover what a crash left running, retry pending publications, start the runners."""
        if self._threads:
            raise RuntimeError("worker already started")
        self.store.acquire_service_lock()
        self.recovered = self.store.recover()
        if self.recovered:
            log.warning("re-queued %d job(s) left running by a stopped service: %s", len(self.recovered),
                        ", ".join(self.recovered))
        for record in self.store.pending_publications():
            self._publish(record.id)
        self._threads = [threading.Thread(target=self._runner, name=f"yoeo-worker-{i}", daemon=True)
                         for i in range(self.executor.slots)]
        for thread in self._threads:
            thread.start()

    def wake(self) -> None:
        """Look at the queue now (called after a submission)."""
        with self._cond:
            self._cond.notify_all()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop taking jobs; running batches stop at their next progress report and go back to the queue."""
        self._stopping.set()
        self.wake()
        deadline = time.monotonic() + timeout
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))

    # ------------------------------------------------------------------ runner threads
    def _runner(self) -> None:
        while not self._stopping.is_set():
            try:
                records = self._claim()
            except Exception:  # noqa: BLE001 - a store error must not end the runner; it retries
                log.exception("could not take jobs from the store")
                records = []
            if not records:
                with self._cond:
                    self._cond.wait(self.poll_interval)
                continue
            self._run(records)

    def _claim(self) -> list[JobRecord]:
        oldest = self.store.oldest_queued_at()
        if oldest is None:
            return []
        wait = self.batch_window - (time.time() - oldest)
        if wait > 0 and self._stopping.wait(wait):
            return []
        return self.store.claim_batch(self.name, self.max_batch)

    def _run(self, records: list[JobRecord]) -> None:
        batch = Batch.from_records(records)
        attempts = {r.id: r.attempt for r in records}
        ids = [r.id for r in records]
        live = set(ids)
        last_check = [time.monotonic()]

        def on_progress(done: list[int]) -> bool:
            if self._stopping.is_set():
                return False
            now = time.monotonic()
            if now - last_check[0] >= self.progress_interval:
                last_check[0] = now
                for job_id, count in zip(ids, done):
                    if job_id in live:
                        self.store.update_progress(job_id, attempts[job_id], count)
                for job_id in self.store.cancel_requested(live):
                    self.store.finish_cancelled(job_id, attempts[job_id])
                    live.discard(job_id)
            return bool(live)

        try:
            outcomes = self.executor.run(batch, on_progress)
        except BatchStopped:
            for job_id in live:
                if self._stopping.is_set():
                    self.store.requeue(job_id, attempts[job_id], "the service stopped; re-queued")
                else:
                    self.store.finish_cancelled(job_id, attempts[job_id])
            return
        except Exception as exc:  # noqa: BLE001 - the batch's jobs fail, the worker goes on
            log.exception("batch %s failed", batch.batch_id)
            for job_id in live:
                self.store.fail(job_id, attempts[job_id], f"{type(exc).__name__}: {exc}")
            return
        for outcome in outcomes:
            self._record(outcome, attempts[outcome.job_id])

    def _record(self, outcome: JobOutcome, attempt: int) -> None:
        if outcome.error is not None:
            self.store.fail(outcome.job_id, attempt, outcome.error)
            return
        assert outcome.result is not None
        if self.store.complete(outcome.job_id, attempt, outcome.result, ran_on=outcome.ran_on):
            if self.store.get(outcome.job_id).publish_status == "pending":
                self._publish(outcome.job_id)

    def _publish(self, job_id: str) -> None:
        record = self.store.get(job_id)
        try:
            published = self.publisher(record)
        except Exception as exc:  # noqa: BLE001 - recorded on the job; the result itself is kept
            log.warning("publishing job %s failed: %s", job_id, exc)
            self.store.set_publish_status(job_id, f"failed: {type(exc).__name__}: {exc}")
        else:
            self.store.set_publish_status(job_id, f"published as {published}")
