"""The evaluation service: evaluation jobs kept in SQLite, run by a worker on an in-process or Ray executor, served
over HTTP (``yoeo serve``; FastAPI and uvicorn come with the ``serve`` extra, Ray with the ``ray`` extra).

Modules: :mod:`.jobs` (job spec, record, states), :mod:`.store` (SQLite job store), :mod:`.policies` (policy
resolution at submission), :mod:`.executors` (in-process and Ray), :mod:`.worker` (scheduler), :mod:`.app` (HTTP),
:mod:`.server` (``serve``), :mod:`.client` (HTTP client). The names below are imported on first use, so that the
``yoeo`` command line stays quick to start.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Batch": "executors", "BatchStopped": "executors", "Executor": "executors", "InProcessExecutor": "executors",
    "JobOutcome": "executors", "RayExecutor": "executors",
    "JobRecord": "jobs", "JobSpec": "jobs", "JobSpecError": "jobs", "JobState": "jobs",
    "JobNotFoundError": "store", "JobStateError": "store", "JobStore": "store", "StoreLockedError": "store",
    "Worker": "worker", "registry_publisher": "worker",
    "ServiceClient": "client", "ServiceError": "client",
    "serve": "server",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
