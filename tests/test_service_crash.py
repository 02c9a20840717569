"""Crash safety: ``kill -9`` of the server during a job, restart on the same database, nothing lost or duplicated;
SIGTERM puts the running job back in the queue."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

httpx = pytest.importorskip("httpx", reason="the service tests need the 'serve' extra (httpx)")
pytest.importorskip("uvicorn", reason="the service tests need the 'serve' extra (uvicorn)")

from evaluation.service.jobs import JobState  # noqa: E402
from evaluation.service.store import JobStore  # noqa: E402
from service_support import Server, make_checkpoint, wait_until  # noqa: E402

TERMINAL = ("done", "failed", "cancelled")


def submit(url: str, **fields) -> str:
    response = httpx.post(f"{url}/jobs", json=fields, timeout=30)
    assert response.status_code == 201, response.text
    return response.json()["id"]


def job(url: str, job_id: str) -> dict:
    return httpx.get(f"{url}/jobs/{job_id}", timeout=10).json()


def test_kill_9_during_a_job_then_restart_completes_it_exactly_once(tmp_path: Path) -> None:
    hopper = make_checkpoint(tmp_path / "hopper", "Hopper-v5", 0)
    cheetah = make_checkpoint(tmp_path / "cheetah", "HalfCheetah-v5", 1)
    db, registry = tmp_path / "jobs.sqlite3", tmp_path / "registry"
    server = Server(db, registry, tmp_path / "first.log").wait_ready()
    try:
        url = server.url
        finished_before = submit(url, policy=str(hopper), task="hopper", backend="gymnasium", episodes=2,
                                 max_episode_steps=20)
        wait_until(lambda: job(url, finished_before)["state"] == "done", 60, 0.05, "the first job")
        long_job = submit(url, policy=str(cheetah), task="halfcheetah", backend="gymnasium", episodes=10)
        queued = submit(url, policy=str(hopper), task="hopper", backend="gymnasium", episodes=2, seed=5,
                        max_episode_steps=20)
        wait_until(lambda: (j := job(url, long_job))["state"] == "running" and j["progress"]["episodes_done"] >= 1,
                   60, 0.02, "the long job to report progress")
        before = job(url, finished_before)
    finally:
        server.kill()

    left = JobStore(db)
    assert left.get(long_job).state is JobState.RUNNING  # the dead process left it running
    assert left.get(queued).state is JobState.QUEUED
    assert left.get(finished_before).result == before["result"]
    left.close()

    server = Server(db, registry, tmp_path / "second.log").wait_ready()
    try:
        url = server.url
        records = {i: wait_until(lambda i=i: (j := job(url, i))["state"] in TERMINAL and j, 90, 0.1, i)
                   for i in (long_job, queued)}
        after = job(url, finished_before)
        listing = httpx.get(f"{url}/jobs").json()
    finally:
        server.stop()

    resumed = records[long_job]
    assert resumed["state"] == "done" and resumed["attempt"] == 2
    assert [(e["event"], e["attempt"]) for e in resumed["events"]] == [
        ("submitted", 0), ("started", 1), ("recovered", 1), ("started", 2), ("done", 2)]
    assert [e["seed"] for e in resumed["result"]["episodes"]] == list(range(10))
    assert resumed["progress"] == {"episodes_done": 10, "episodes_total": 10}
    assert records[queued]["state"] == "done" and records[queued]["attempt"] == 1
    assert after["result"] == before["result"] and after["events"] == before["events"]  # untouched
    assert [j["id"] for j in listing["jobs"]] == [finished_before, long_job, queued]
    assert listing["counts"] == {"queued": 0, "running": 0, "done": 3, "failed": 0, "cancelled": 0}


def test_sigterm_puts_the_running_job_back_in_the_queue(tmp_path: Path) -> None:
    cheetah = make_checkpoint(tmp_path / "cheetah", "HalfCheetah-v5", 1)
    db = tmp_path / "jobs.sqlite3"
    server = Server(db, tmp_path / "registry", tmp_path / "log").wait_ready()
    try:
        long_job = submit(server.url, policy=str(cheetah), task="halfcheetah", backend="gymnasium", episodes=40)
        wait_until(lambda: job(server.url, long_job)["state"] == "running", 60, 0.02, "the job to start")
    finally:
        server.stop()
    # uvicorn ends with the signal it caught once it has shut down cleanly
    assert server.process.returncode in (0, -signal.SIGTERM)
    assert "Traceback" not in (tmp_path / "log").read_text()
    record = JobStore(db).get(long_job)
    assert record.state is JobState.QUEUED and record.attempt == 1
    assert record.events[-1]["event"] == "requeued" and "service stopped" in record.events[-1]["detail"]
