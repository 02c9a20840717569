"""Worker and in-process executor without HTTP: per-job failures inside a packed batch, publication retries, the
missing-Ray error, and the bind/token rules of ``serve``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from evaluation.service.executors import InProcessExecutor, RayExecutor
from evaluation.service.jobs import JobSpec, JobState
from evaluation.service.server import bind_token, build_executor, is_loopback
from evaluation.service.store import JobStore
from evaluation.service.worker import Worker
from service_support import make_checkpoint, wait_until

OPTIONS = {"vectorization": "sync", "num_envs": 1}


def run_all(store: JobStore, ids: list[str], **worker_args) -> list:
    worker = Worker(store, InProcessExecutor(OPTIONS), batch_window=0.0, poll_interval=0.05, **worker_args)
    for job_id in ids:  # queued before the worker starts, so they are packed together
        assert store.get(job_id).state is JobState.QUEUED
    worker.start()
    try:
        return [wait_until(lambda i=i: (r := store.get(i)).state.terminal and r, 60, 0.05, i) for i in ids]
    finally:
        worker.stop()


def test_a_job_whose_policy_does_not_load_fails_alone_in_its_batch(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    good = [make_checkpoint(tmp_path / f"p{i}", "Hopper-v5", i) for i in range(2)]
    wrong_task = make_checkpoint(tmp_path / "cheetah", "HalfCheetah-v5", 0)
    paths = [str(good[0]), str(tmp_path / "gone"), str(wrong_task), str(good[1])]
    ids = [store.submit(JobSpec(p, "hopper", episodes=2, backend="gymnasium", max_episode_steps=20)).id
           for p in paths]
    records = run_all(store, ids, publisher=lambda r: "unused")
    assert [r.state for r in records] == [JobState.DONE, JobState.FAILED, JobState.FAILED, JobState.DONE]
    assert "PolicyNotFoundError" in records[1].error and str(tmp_path / "gone") in records[1].error
    assert "PolicyMismatchError" in records[2].error and "(17,)" in records[2].error
    assert {r.batch_size for r in records} == {4}
    assert {records[0].result["packed_policies"], records[3].result["packed_policies"]} == {2}


def test_a_failed_publication_is_recorded_and_retried_on_restart(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    ckpt = make_checkpoint(tmp_path / "p", "Hopper-v5", 0)
    job_id = store.submit(JobSpec(str(ckpt), "hopper", episodes=1, backend="gymnasium", publish=True)).id

    def broken(record):
        raise OSError("registry disk full")

    (record,) = run_all(store, [job_id], publisher=broken)
    assert record.state is JobState.DONE
    assert store.get(job_id).publish_status == "failed: OSError: registry disk full"

    store.set_publish_status(job_id, "pending")  # as if the process had died before publishing
    store.close()
    seen = []
    restarted = Worker(JobStore(tmp_path / "jobs.sqlite3"), InProcessExecutor(OPTIONS),
                       publisher=lambda r: seen.append(r.id) or "org/p@job-x")
    restarted.start()
    restarted.stop()
    assert seen == [job_id]
    assert restarted.store.get(job_id).publish_status == "published as org/p@job-x"


def test_missing_ray_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(RuntimeError, match=r"needs Ray, which is not installed: pip install 'yoeo-policies\[ray\]'"):
        RayExecutor()
    with pytest.raises(RuntimeError, match="not installed"):
        build_executor("ray")


def test_executor_choices_and_options() -> None:
    assert isinstance(build_executor("inprocess"), InProcessExecutor)
    with pytest.raises(ValueError, match="unknown executor 'dask'; choose one of inprocess, ray"):
        build_executor("dask")
    with pytest.raises(ValueError, match="apply to --executor ray only"):
        build_executor("inprocess", address="auto")
    with pytest.raises(ValueError, match="unknown evaluate option"):
        InProcessExecutor({"episodes": 3})


def test_binding_rules(monkeypatch) -> None:
    monkeypatch.delenv("YOEO_SERVICE_TOKEN", raising=False)
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.3.2.1", "localhost", "::1", "[::1]"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "192.168.1.4", "::", "example.org"))
    assert bind_token("127.0.0.1", None) is None
    with pytest.raises(ValueError, match="binding to 0.0.0.0 .* --token or YOEO_SERVICE_TOKEN"):
        bind_token("0.0.0.0", None)
    assert bind_token("0.0.0.0", "abc") == "abc"
    monkeypatch.setenv("YOEO_SERVICE_TOKEN", "from-env")
    assert bind_token("0.0.0.0", None) == "from-env"
    with pytest.raises(ValueError, match="blank"):
        bind_token("127.0.0.1", "   ")


def test_results_of_a_shipped_policy_are_published_to_the_user_registry(tmp_path: Path, monkeypatch) -> None:
    """``publish=true`` on a policy from the read-only shipped registry adds a revision to the user registry
    (with the shipped checkpoint) and leaves the shipped one untouched."""
    from yoeo_policies.registry import Registry, loader as registry_loader
    from evaluation.service.worker import registry_publisher

    shipped_dir, user_dir = tmp_path / "shipped", tmp_path / "user"
    Registry(shipped_dir).publish(make_checkpoint(tmp_path / "ckpt", "Hopper-v5", 0), "yoeo/ship")
    monkeypatch.setattr(registry_loader, "shipped_registry_dir", lambda: shipped_dir)
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(user_dir))
    store = JobStore(tmp_path / "jobs.sqlite3")
    job_id = store.submit(JobSpec("yoeo/ship@r1", "hopper", episodes=2, backend="gymnasium", publish=True)).id
    (record,) = run_all(store, [job_id], publisher=registry_publisher(user_dir))
    assert record.state is JobState.DONE, record.error
    wait_until(lambda: (store.get(job_id).publish_status or "").startswith("published"), 30, 0.05, "publication")
    (entry,) = Registry(user_dir).entries()
    assert entry.derived_from == "yoeo/ship@r1" and entry.episodes == 2
    published = [episode["return"] for episode in entry.read_eval_results()["episodes"]]
    assert published == [episode["return"] for episode in record.result["episodes"]] and len(published) == 2
    assert [e.revision for e in Registry(shipped_dir).entries()] == ["r1"]
