"""The SQLite job store: specs, state transitions, packing keys, idempotent completion, crash recovery, locking."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from evaluation.service.jobs import JobSpec, JobSpecError, JobState
from evaluation.service.store import JobNotFoundError, JobStateError, JobStore, StoreLockedError


def spec(policy: str = "org/a", **fields) -> JobSpec:
    return JobSpec(**{"policy": policy, "task": "hopper", "episodes": 2, "backend": "gymnasium", **fields})


@pytest.fixture()
def store(tmp_path: Path) -> JobStore:
    return JobStore(tmp_path / "jobs.sqlite3")


def result(episodes: int = 2) -> dict:
    return {"task": "Hopper-v5", "episodes": [{"return": float(i)} for i in range(episodes)]}


def test_spec_validation_names_the_problem() -> None:
    assert spec().validated().task == "Hopper-v5"
    cases = {
        "episodes must be >= 1, got 0": {"episodes": 0},
        "episodes must be an integer, got 2.0 (write 2)": {"episodes": 2.0},
        "seed must be >= 0": {"seed": -1},
        "unknown backend 'mjx'": {"backend": "mjx"},
        "unknown policy_kind 'critic'": {"policy_kind": "critic"},
        "max_episode_steps must be >= 1": {"max_episode_steps": 0},
        "publish must be true or false": {"publish": "yes"},
        "known tasks: Hopper-v5 (hopper)": {"task": "moon"},
    }
    for message, fields in cases.items():
        with pytest.raises(JobSpecError, match=message.replace("(", r"\(").replace(")", r"\)")):
            spec(**fields).validated()
    with pytest.raises(JobSpecError, match="unknown field.*episode_count"):
        JobSpec.from_dict({"policy": "o/p", "task": "hopper", "episodes": 1, "episode_count": 3})
    with pytest.raises(JobSpecError, match="missing field.*episodes"):
        JobSpec.from_dict({"policy": "o/p", "task": "hopper"})


def test_life_cycle_done_with_history(store: JobStore) -> None:
    job = store.submit(spec())
    assert job.state is JobState.QUEUED and job.attempt == 0 and job.spec.task == "Hopper-v5"
    (running,) = store.claim_batch("w", 8)
    assert running.state is JobState.RUNNING and running.attempt == 1 and running.batch_size == 1
    assert store.update_progress(job.id, 1, 1)
    assert store.get(job.id).episodes_done == 1
    assert store.complete(job.id, 1, result(), ran_on="here")
    done = store.get(job.id)
    assert done.state is JobState.DONE and done.result == result() and done.episodes_done == 2
    assert [e["event"] for e in done.events] == ["submitted", "started", "done"]
    assert done.events[-1]["detail"] == "here"
    assert store.claim_batch("w", 8) == []


def test_completion_is_idempotent_and_keyed_by_attempt(store: JobStore) -> None:
    job = store.submit(spec())
    store.claim_batch("w", 1)
    assert store.complete(job.id, 1, result(2))
    assert not store.complete(job.id, 1, result(5))  # a repeated completion changes nothing
    assert not store.fail(job.id, 1, "late failure")
    assert not store.update_progress(job.id, 1, 0)
    record = store.get(job.id)
    assert record.state is JobState.DONE and len(record.result["episodes"]) == 2
    assert [e["event"] for e in record.events].count("done") == 1


def test_stale_attempt_cannot_complete_after_recovery(store: JobStore) -> None:
    job = store.submit(spec())
    store.claim_batch("dead", 1)
    assert store.recover() == [job.id]
    assert store.get(job.id).state is JobState.QUEUED
    (again,) = store.claim_batch("new", 1)
    assert again.attempt == 2
    assert not store.complete(job.id, 1, result())  # the dead process's attempt
    assert store.complete(job.id, 2, result())
    events = [(e["event"], e["attempt"]) for e in store.get(job.id).events]
    assert events == [("submitted", 0), ("started", 1), ("recovered", 1), ("started", 2), ("done", 2)]


def test_recovery_cancels_flagged_jobs_and_gives_up_after_max_attempts(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3", max_attempts=2)
    flaky = store.submit(spec("org/flaky"))
    for _ in range(2):
        store.claim_batch("w", 1)
        store.recover()
    record = store.get(flaky.id)
    assert record.state is JobState.FAILED and "each of 2 attempts" in record.error
    flagged = store.submit(spec("org/flagged"))
    store.claim_batch("w", 1)
    store.request_cancel(flagged.id)
    assert store.recover() == []
    assert store.get(flagged.id).state is JobState.CANCELLED


def test_claim_packs_same_key_jobs_in_submission_order(store: JobStore) -> None:
    a = store.submit(spec("org/a"))
    other_seed = store.submit(spec("org/b", seed=7))
    c = store.submit(spec("org/c", task="Hopper-v5"))  # the alias and the id pack together
    other_steps = store.submit(spec("org/d", max_episode_steps=10))
    e = store.submit(spec("org/e"))
    batch = store.claim_batch("w", 8)
    assert [r.id for r in batch] == [a.id, c.id, e.id]
    assert {r.batch_size for r in batch} == {3} and len({r.batch_id for r in batch}) == 1
    assert [r.id for r in store.claim_batch("w", 8)] == [other_seed.id]
    assert [r.id for r in store.claim_batch("w", 8)] == [other_steps.id]


def test_claim_respects_max_jobs(store: JobStore) -> None:
    ids = [store.submit(spec(f"org/p{i}")).id for i in range(5)]
    assert [r.id for r in store.claim_batch("w", 2)] == ids[:2]
    assert [r.id for r in store.claim_batch("w", 2)] == ids[2:4]
    assert [r.batch_size for r in store.claim_batch("w", 2)] == [1]


def test_cancel_queued_at_once_running_by_flag_finished_refused(store: JobStore) -> None:
    queued = store.submit(spec("org/q"))
    assert store.request_cancel(queued.id).state is JobState.CANCELLED
    running = store.submit(spec("org/r"))
    store.claim_batch("w", 1)
    flagged = store.request_cancel(running.id)
    assert flagged.state is JobState.RUNNING and flagged.cancel_requested
    assert store.cancel_requested([running.id]) == {running.id}
    assert store.finish_cancelled(running.id, 1)
    assert store.get(running.id).state is JobState.CANCELLED
    with pytest.raises(JobStateError, match="already cancelled"):
        store.request_cancel(running.id)
    with pytest.raises(JobNotFoundError, match="no job 'nope'"):
        store.request_cancel("nope")
    with pytest.raises(JobNotFoundError):
        store.get("nope")


def test_list_filters_and_counts(store: JobStore) -> None:
    first = store.submit(spec("org/a"))
    second = store.submit(spec("org/b", seed=1))
    store.claim_batch("w", 8)
    assert [r.id for r in store.list()] == [first.id, second.id]
    assert [r.id for r in store.list(JobState.QUEUED)] == [second.id]
    assert [r.id for r in store.list(limit=1)] == [second.id]
    assert store.counts() == {"queued": 1, "running": 1, "done": 0, "failed": 0, "cancelled": 0}
    with pytest.raises(ValueError, match="unknown job state 'finished'; states: queued, running"):
        JobState.parse("finished")


def test_publish_flag_is_pending_until_recorded(store: JobStore) -> None:
    job = store.submit(spec(publish=True))
    store.claim_batch("w", 1)
    assert store.pending_publications() == []
    store.complete(job.id, 1, result())
    assert [r.id for r in store.pending_publications()] == [job.id]
    store.set_publish_status(job.id, "published as org/a@job-1")
    assert store.pending_publications() == []


def test_wal_mode_and_concurrent_writers(store: JobStore) -> None:
    assert sqlite3.connect(store.path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    errors: list[BaseException] = []

    def submit_many(k: int) -> None:
        try:
            for i in range(10):
                store.submit(spec(f"org/t{k}-{i}"))
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=submit_many, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert store.counts()["queued"] == 40
    claimed = [r.id for _ in range(5) for r in store.claim_batch("w", 8)]
    assert len(claimed) == len(set(claimed)) == 40


def test_results_must_be_finite_json(store: JobStore) -> None:
    job = store.submit(spec())
    store.claim_batch("w", 1)
    with pytest.raises(ValueError):
        store.complete(job.id, 1, {"return": float("nan")})
    assert store.get(job.id).state is JobState.RUNNING  # the failed write left nothing behind


def test_service_lock_is_exclusive_across_processes(tmp_path: Path) -> None:
    db = tmp_path / "jobs.sqlite3"
    holder = JobStore(db)
    holder.acquire_service_lock()
    code = ("import sys; from evaluation.service.store import JobStore, StoreLockedError\n"
            f"s = JobStore({str(db)!r})\n"
            "try:\n    s.acquire_service_lock()\nexcept StoreLockedError as e:\n    print(e); sys.exit(3)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent.parent)
    assert out.returncode == 3, out.stderr
    assert f"pid {__import__('os').getpid()}" in out.stdout
    holder.close()
    again = JobStore(db)
    again.acquire_service_lock()  # released by close (and by the OS when a holder dies)
    again.close()
    with pytest.raises(StoreLockedError):
        locked = JobStore(db)
        locked.acquire_service_lock()
        JobStore(db).acquire_service_lock()


def test_stored_spec_round_trips(store: JobStore) -> None:
    job = store.submit(spec(max_episode_steps=5, publish=True, seed=3))
    raw = sqlite3.connect(store.path).execute("SELECT spec FROM jobs WHERE id = ?", (job.id,)).fetchone()[0]
    assert json.loads(raw)["max_episode_steps"] == 5
    assert store.get(job.id).spec == spec(max_episode_steps=5, publish=True, seed=3).validated()
