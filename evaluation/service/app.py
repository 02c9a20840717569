"""The HTTP layer: a FastAPI app over a :class:`~evaluation.service.store.JobStore` (and the worker to wake).

Endpoints: ``POST /jobs`` (201 with the job), ``GET /jobs[?state=&limit=]``, ``GET /jobs/{id}``,
``POST /jobs/{id}/cancel`` (also ``DELETE /jobs/{id}``), ``GET /health``. Errors are ``{"detail": message}`` with
400 (body is not a JSON object), 401 (token), 404 (no such job), 409 (job already finished) or 422 (a field, the
task or the policy is wrong). With a token every endpoint but ``/health`` needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import hmac
import json
from typing import Any, AsyncContextManager, Callable

from fastapi import Depends, FastAPI, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from evaluation.service.jobs import JobSpec, JobSpecError, JobState
from evaluation.service.policies import UnknownPolicyError, resolve_job
from evaluation.service.store import JobNotFoundError, JobStateError, JobStore

Resolver = Callable[[JobSpec], JobSpec]
"""Checks a submitted spec (policy exists and fits the task) and returns the spec to store."""

MAX_BODY_BYTES = 64 * 1024


def create_app(
    store: JobStore,
    worker: Any = None,
    *,
    token: str | None = None,
    resolver: Resolver | None = None,
    executor_info: dict[str, Any] | None = None,
    lifespan: Callable[[FastAPI], AsyncContextManager[None]] | None = None,
) -> FastAPI:
    """The service's app.

    Args:
        store: the job store.
        worker: an object with ``wake()`` (and ``running``), told about each submission; ``None`` for a store-only app.
        token: when set, the Bearer token every endpoint but ``/health`` requires.
        resolver: spec check at submission (default :func:`~evaluation.service.policies.resolve_job`).
        executor_info: shown by ``/health``.
        lifespan: FastAPI lifespan (what runs when the server starts and before it exits).
    """
    from yoeo_policies import __version__

    resolve = resolver or resolve_job
    expected = token.encode() if token else None

    def authorise(request: Request) -> None:
        if expected is None:
            return
        scheme, _, value = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), expected):
            raise HTTPException(401, "missing or wrong token: send the header 'Authorization: Bearer <token>'",
                                headers={"WWW-Authenticate": "Bearer"})

    app = FastAPI(title="yoeo evaluation service", version=__version__, lifespan=lifespan)
    guarded = [Depends(authorise)]

    @app.get("/health")
    def health() -> dict[str, Any]:
        return {"status": "ok", "version": __version__,
                "worker": "running" if worker is not None and getattr(worker, "running", False) else "stopped",
                "executor": (executor_info or {}).get("name")}

    @app.post("/jobs", status_code=201, dependencies=guarded)
    async def submit(request: Request) -> dict[str, Any]:
        body = await request.body()
        if len(body) > MAX_BODY_BYTES:
            raise HTTPException(413, f"request body is {len(body)} bytes; at most {MAX_BODY_BYTES}")
        try:
            data = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise HTTPException(400, f"malformed JSON in the request body: {exc}") from None
        if not isinstance(data, dict):
            raise HTTPException(400, f"the request body must be a JSON object with the job's fields, "
                                     f"got a JSON {type(data).__name__}")
        try:
            spec = JobSpec.from_dict(data)
            spec = await run_in_threadpool(resolve, spec)
        except (JobSpecError, UnknownPolicyError) as exc:
            raise HTTPException(422, str(exc)) from None
        record = await run_in_threadpool(store.submit, spec)
        if worker is not None:
            worker.wake()
        return record.to_dict()

    @app.get("/jobs", dependencies=guarded)
    def list_jobs(state: str | None = None, limit: int | None = None) -> dict[str, Any]:
        try:
            chosen = JobState.parse(state) if state is not None else None
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        if limit is not None and limit < 1:
            raise HTTPException(422, f"limit must be >= 1, got {limit}")
        return {"jobs": [r.to_dict(include_result=False) for r in store.list(chosen, limit)],
                "counts": store.counts()}

    @app.get("/jobs/{job_id}", dependencies=guarded)
    def get_job(job_id: str) -> dict[str, Any]:
        try:
            return store.get(job_id).to_dict()
        except JobNotFoundError as exc:
            raise HTTPException(404, str(exc)) from None

    def cancel(job_id: str) -> dict[str, Any]:
        try:
            record = store.request_cancel(job_id)
        except JobNotFoundError as exc:
            raise HTTPException(404, str(exc)) from None
        except JobStateError as exc:
            raise HTTPException(409, str(exc)) from None
        return record.to_dict()

    app.post("/jobs/{job_id}/cancel", dependencies=guarded)(cancel)
    app.delete("/jobs/{job_id}", dependencies=guarded)(cancel)

    return app
