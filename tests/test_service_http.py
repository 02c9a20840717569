"""The evaluation service over HTTP: a real ``yoeo serve`` (uvicorn) subprocess on a loopback port."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

httpx = pytest.importorskip("httpx", reason="the service tests need the 'serve' extra (httpx)")
pytest.importorskip("fastapi", reason="the service tests need the 'serve' extra (fastapi)")
pytest.importorskip("uvicorn", reason="the service tests need the 'serve' extra (uvicorn)")

from evaluation import evaluate  # noqa: E402
from service_support import REPO, Server, make_checkpoint, wait_until  # noqa: E402
from yoeo_policies.registry import Registry, load_policy  # noqa: E402

TERMINAL = ("done", "failed", "cancelled")
QUICK = {"task": "hopper", "backend": "gymnasium", "episodes": 2, "max_episode_steps": 30}


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("service")
    registry = root / "registry"
    checkpoints = {name: make_checkpoint(root / name, env_id, seed) for name, env_id, seed in (
        ("hopper0", "Hopper-v5", 0), ("hopper1", "Hopper-v5", 1), ("hopper2", "Hopper-v5", 2),
        ("cheetah", "HalfCheetah-v5", 3))}
    Registry(registry).publish(checkpoints["hopper1"], "test/hopper", policy_kind="actor")
    server = Server(root / "jobs.sqlite3", registry, root / "server.log").wait_ready()
    yield {"url": server.url, "registry": registry, "root": root, **checkpoints}
    server.stop()


def submit(url: str, **fields) -> dict:
    response = httpx.post(f"{url}/jobs", json=fields, timeout=30)
    assert response.status_code == 201, response.text
    return response.json()


def job(url: str, job_id: str) -> dict:
    return httpx.get(f"{url}/jobs/{job_id}", timeout=10).json()


def finished(url: str, job_id: str, timeout: float = 60.0) -> dict:
    return wait_until(lambda: (j := job(url, job_id))["state"] in TERMINAL and j, timeout, 0.1, f"job {job_id}")


def test_submit_poll_and_read_the_result(env) -> None:
    created = submit(env["url"], policy=str(env["hopper0"]), seed=4, **QUICK)
    assert created["state"] == "queued" and created["spec"]["task"] == "Hopper-v5"
    assert created["progress"] == {"episodes_done": 0, "episodes_total": 2}
    done = finished(env["url"], created["id"])
    assert done["state"] == "done", done["error"]
    assert done["progress"]["episodes_done"] == 2 and done["attempt"] == 1
    result = done["result"]
    assert result["task"] == "Hopper-v5" and result["backend"] == "gymnasium"
    assert [e["seed"] for e in result["episodes"]] == [4, 5]
    direct = evaluate(load_policy(str(env["hopper0"])), "hopper", episodes=2, backend="gymnasium", seed=4,
                      max_episode_steps=30, progress=False, vectorization="sync", num_envs=1)
    assert [e["return"] for e in result["episodes"]] == [r.episode_return for r in direct.records]
    assert [e["event"] for e in done["events"]] == ["submitted", "started", "done"]
    listed = httpx.get(f"{env['url']}/jobs", params={"state": "done"}).json()
    assert created["id"] in [j["id"] for j in listed["jobs"]] and "result" not in listed["jobs"][0]


def test_concurrent_submissions_from_several_clients(env) -> None:
    ids: list[str] = []
    errors: list[str] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        with httpx.Client(base_url=env["url"], timeout=30) as http:
            for i in range(3):
                response = http.post("/jobs", json={"policy": str(env[f"hopper{i}"]), "seed": 10 + k, **QUICK})
                with lock:
                    (ids.append(response.json()["id"]) if response.status_code == 201
                     else errors.append(response.text))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(set(ids)) == 12
    records = [finished(env["url"], job_id) for job_id in ids]
    assert all(r["state"] == "done" for r in records), [r["error"] for r in records]
    for r in records:  # each client's job got its own policy's result, whatever it was packed with
        assert r["result"]["policy"].split(" [job")[0] == r["spec"]["policy"]
        assert [e["seed"] for e in r["result"]["episodes"]] == [r["spec"]["seed"], r["spec"]["seed"] + 1]
        assert r["result"]["packed_policies"] == r["batch_size"]
    assert sorted(r["spec"]["seed"] for r in records) == sorted([10, 11, 12, 13] * 3)


def test_same_task_jobs_pack_into_one_batch_and_cancel_works(env) -> None:
    url = env["url"]
    blocker = submit(url, policy=str(env["cheetah"]), task="halfcheetah", backend="gymnasium", episodes=40)
    wait_until(lambda: job(url, blocker["id"])["state"] == "running", 30, 0.05, "the blocker to start")
    packed = [submit(url, policy=str(env[f"hopper{i}"]), seed=21, **QUICK) for i in range(3)]
    doomed = submit(url, policy=str(env["hopper0"]), seed=99, **QUICK)
    cancelled = httpx.post(f"{url}/jobs/{doomed['id']}/cancel").json()
    assert cancelled["state"] == "cancelled"  # a queued job is cancelled at once
    assert all(job(url, p["id"])["state"] == "queued" for p in packed)

    asked = httpx.delete(f"{url}/jobs/{blocker['id']}").json()
    assert asked["state"] == "running" and asked["cancel_requested"]
    stopped = finished(url, blocker["id"], 30)
    assert stopped["state"] == "cancelled" and stopped["result"] is None
    assert stopped["progress"]["episodes_done"] < 40 and stopped["error"] == "cancelled while running"
    assert httpx.post(f"{url}/jobs/{blocker['id']}/cancel").status_code == 409

    records = [finished(url, p["id"]) for p in packed]
    assert [r["state"] for r in records] == ["done"] * 3
    assert {r["batch_size"] for r in records} == {3} and len({r["batch_id"] for r in records}) == 1
    assert {r["result"]["packed_policies"] for r in records} == {3}
    alone = evaluate(load_policy(str(env["hopper2"])), "hopper", episodes=2, backend="gymnasium", seed=21,
                     max_episode_steps=30, progress=False, vectorization="sync", num_envs=1)
    assert [e["return"] for e in records[2]["result"]["episodes"]] == [r.episode_return for r in alone.records]
    assert job(url, doomed["id"])["state"] == "cancelled" and job(url, doomed["id"])["attempt"] == 0


@pytest.mark.parametrize(("body", "status", "message"), [
    (b'{"policy": "x", ', 400, "malformed JSON"),
    (b"[1, 2]", 400, "must be a JSON object"),
    (b'{"task": "hopper", "episodes": 1}', 422, "missing field(s) policy"),
    (b'{"policy": "nobody/nothing", "task": "hopper", "episodes": 1}', 422, "unknown policy 'nobody/nothing'"),
    (b'{"policy": "HOPPER0", "task": "moon", "episodes": 1}', 422, "unknown task 'moon'; known tasks: Hopper-v5"),
    (b'{"policy": "HOPPER0", "task": "hopper", "episodes": 0}', 422, "episodes must be >= 1, got 0"),
    (b'{"policy": "HOPPER0", "task": "hopper", "episodes": "3"}', 422, "episodes must be an integer"),
    (b'{"policy": "HOPPER0", "task": "hopper", "episodes": 1, "backend": "mjx"}', 422, "unknown backend 'mjx'"),
    (b'{"policy": "HOPPER0", "task": "hopper", "episodes": 1, "colour": 1}', 422, "unknown field(s) colour"),
    (b'{"policy": "CHEETAH", "task": "hopper", "episodes": 1}', 422, "observation_space of shape (17,)"),
    (b'{"policy": "HOPPER0", "task": "hopper", "episodes": 1, "publish": true}', 422,
     "publish the checkpoint first"),
    (b'{"policy": "test/hopper", "task": "hopper", "episodes": 1, "publish": true, "max_episode_steps": 5}', 422,
     "publish=true needs full-length episodes"),
])
def test_bad_submissions_get_a_clear_4xx(env, body: bytes, status: int, message: str) -> None:
    body = body.replace(b"HOPPER0", str(env["hopper0"]).encode()).replace(b"CHEETAH", str(env["cheetah"]).encode())
    before = httpx.get(f"{env['url']}/jobs").json()["counts"]
    response = httpx.post(f"{env['url']}/jobs", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == status, response.text
    assert message in response.json()["detail"]
    assert httpx.get(f"{env['url']}/jobs").json()["counts"] == before  # nothing was queued


def test_other_bad_requests(env) -> None:
    url = env["url"]
    missing = httpx.get(f"{url}/jobs/0123abcd")
    assert missing.status_code == 404 and "no job '0123abcd'" in missing.json()["detail"]
    assert httpx.post(f"{url}/jobs/0123abcd/cancel").status_code == 404
    bad_state = httpx.get(f"{url}/jobs", params={"state": "finished"})
    assert bad_state.status_code == 422 and "states: queued, running, done" in bad_state.json()["detail"]
    health = httpx.get(f"{url}/health").json()
    assert health == {"status": "ok", "version": health["version"], "worker": "running", "executor": "inprocess"}


def test_publish_attaches_the_results_to_the_registry(env) -> None:
    created = submit(env["url"], policy="test/hopper", task="hopper", backend="gymnasium", episodes=2, seed=3,
                     publish=True)
    assert created["spec"]["policy"] == "test/hopper@r1"  # pinned to the revision that is evaluated
    assert created["publish_status"] == "pending"
    done = wait_until(lambda: (j := job(env["url"], created["id"]))["publish_status"] != "pending" and j, 60, 0.1)
    assert done["state"] == "done"
    revision = f"job-{created['id'][:16]}"
    assert done["publish_status"] == f"published as test/hopper@{revision}"
    entry = Registry(env["registry"]).resolve("test/hopper")
    assert entry.revision == revision
    attached = entry.read_eval_results()
    assert [e["return"] for e in attached["episodes"]] == [e["return"] for e in done["result"]["episodes"]]
    assert attached["seed"] == 3


def test_command_line_client(env, capsys) -> None:
    from yoeo_policies.cli import main

    url = env["url"]
    code = main(["submit", str(env["hopper0"]), "--task", "hopper", "--episodes", "2", "--backend", "gymnasium",
                 "--seed", "6", "--max-episode-steps", "20", "--wait", "--url", url])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "done" in out.out and "d4rl score" in out.out and "episodes 2" in out.out
    assert main(["jobs", "--url", url, "--state", "done", "--json"]) == 0
    jobs = json.loads(capsys.readouterr().out)
    latest = jobs[-1]
    assert latest["spec"]["seed"] == 6 and latest["state"] == "done"
    assert main(["job", latest["id"], "--url", url]) == 0
    assert json.loads(capsys.readouterr().out)["result"]["episodes"][0]["seed"] == 6
    assert main(["jobs", "--url", url]) == 0
    assert latest["id"] in capsys.readouterr().out
    assert main(["submit", str(env["hopper0"]), "--task", "moon", "--episodes", "1", "--url", url]) == 1
    assert "HTTP 422: unknown task 'moon'" in capsys.readouterr().err


def test_token_is_required_when_set_and_for_other_addresses(tmp_path: Path) -> None:
    server = Server(tmp_path / "jobs.sqlite3", tmp_path / "registry", tmp_path / "log", "--token", "s3cret")
    try:
        server.wait_ready()
        assert httpx.get(f"{server.url}/health").status_code == 200
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic s3cret"}):
            response = httpx.get(f"{server.url}/jobs", headers=headers)
            assert response.status_code == 401 and "Bearer" in response.json()["detail"]
        assert httpx.get(f"{server.url}/jobs", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    finally:
        server.stop()
    environment = {k: v for k, v in os.environ.items() if k != "YOEO_SERVICE_TOKEN"}
    refused = subprocess.run([sys.executable, "-m", "yoeo_policies.cli", "serve", "--host", "0.0.0.0", "--db",
                              str(tmp_path / "other.sqlite3")], cwd=REPO, env=environment, capture_output=True,
                             text=True, timeout=60)
    assert refused.returncode != 0
    assert "binding to 0.0.0.0" in refused.stderr and "--token" in refused.stderr
    assert not (tmp_path / "other.sqlite3").exists()  # refused before anything was opened
