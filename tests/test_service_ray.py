"""The Ray executor on a local Ray with two CPUs: two jobs on two actors, results equal to in-process evaluation,
cooperative cancel of a job running in an actor."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'yoeo-policies[ray]')")

from evaluation import evaluate  # noqa: E402
from evaluation.service.executors import RayExecutor  # noqa: E402
from evaluation.service.jobs import JobSpec, JobState  # noqa: E402
from evaluation.service.store import JobStore  # noqa: E402
from evaluation.service.worker import Worker  # noqa: E402
from service_support import REPO, make_checkpoint, wait_until  # noqa: E402
from yoeo_policies.registry import load_policy  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    # the actors' processes import this checkout, whether or not it is installed
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield
    ray.shutdown()


def test_two_jobs_run_on_two_actors_and_match_in_process_results(local_ray, tmp_path: Path) -> None:
    hopper = make_checkpoint(tmp_path / "hopper", "Hopper-v5", 0)
    cheetah = make_checkpoint(tmp_path / "cheetah", "HalfCheetah-v5", 1)
    store = JobStore(tmp_path / "jobs.sqlite3")
    executor = RayExecutor(options={"vectorization": "sync", "num_envs": 1}, poll_interval=0.1)
    assert executor.slots == 2 and not executor.uses_gpus  # one CPU actor per CPU of the cluster
    published = []
    worker = Worker(store, executor, batch_window=0.0, poll_interval=0.1, progress_interval=0.1,
                    publisher=lambda record: published.append(record.id) or "none")
    worker.start()
    try:
        jobs = [store.submit(JobSpec(str(hopper), "hopper", episodes=3, backend="gymnasium", seed=seed,
                                     max_episode_steps=40)) for seed in (0, 7)]
        worker.wake()
        done = [wait_until(lambda j=j: (r := store.get(j.id)).state.terminal and r, 120, 0.1, j.id) for j in jobs]
        assert [r.state for r in done] == [JobState.DONE] * 2, [r.error for r in done]
        policy = load_policy(str(hopper))
        for record, seed in zip(done, (0, 7)):
            direct = evaluate(policy, "hopper", episodes=3, backend="gymnasium", seed=seed, max_episode_steps=40,
                              progress=False, vectorization="sync", num_envs=1)
            assert [e["return"] for e in record.result["episodes"]] == [r.episode_return for r in direct.records]
        where = {r.events[-1]["detail"] for r in done}
        assert len(where) == 2 and all(w.startswith("ray actor ") for w in where)  # one job on each actor
        assert sorted(info["batches"] for info in executor.actor_info()) == [1, 1]

        long_job = store.submit(JobSpec(str(cheetah), "halfcheetah", episodes=40, backend="gymnasium"))
        worker.wake()
        wait_until(lambda: store.get(long_job.id).episodes_done >= 1, 120, 0.05, "progress from the actor")
        store.request_cancel(long_job.id)
        stopped = wait_until(lambda: (r := store.get(long_job.id)).state.terminal and r, 60, 0.1, "the cancel")
        assert stopped.state is JobState.CANCELLED and stopped.episodes_done < 40
        assert published == []
    finally:
        worker.stop()
        executor.close()
        store.close()


def test_ray_executor_refuses_zero_actors(local_ray) -> None:
    with pytest.raises(ValueError, match="num_actors must be >= 1"):
        RayExecutor(num_actors=0)
