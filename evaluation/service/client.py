"""A small HTTP client of the evaluation service (standard library only), used by ``yoeo submit/jobs/job``."""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

URL_ENV = "YOEO_SERVICE_URL"
TERMINAL_STATES = ("done", "failed", "cancelled")


class ServiceError(RuntimeError):
    """The service answered with an error, or could not be reached.

    Attributes:
        status: the HTTP status (``None`` when there was no answer).
    """

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


def default_url() -> str:
    """``$YOEO_SERVICE_URL``, else ``http://127.0.0.1:8765``."""
    return os.environ.get(URL_ENV) or "http://127.0.0.1:8765"


class ServiceClient:
    """Calls the service's endpoints and returns their JSON.

    Args:
        url: the service's base URL (default :func:`default_url`).
        token: Bearer token (default ``$YOEO_SERVICE_TOKEN``).
        timeout: seconds per request.
    """

    def __init__(self, url: str | None = None, token: str | None = None, timeout: float = 60.0) -> None:
        self.url = (url or default_url()).rstrip("/")
        self.token = token if token is not None else os.environ.get("YOEO_SERVICE_TOKEN")
        self.timeout = timeout

    def _request(self, method: str, path: str, body: Any = None, query: dict[str, Any] | None = None) -> Any:
        url = self.url + path
        if query:
            url += "?" + urllib.parse.urlencode({k: v for k, v in query.items() if v is not None})
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(url, data=data, method=method)
        request.add_header("Accept", "application/json")
        if data is not None:
            request.add_header("Content-Type", "application/json")
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                return json.loads(response.read() or b"null")
        except urllib.error.HTTPError as exc:
            raw = exc.read()
            try:
                detail = json.loads(raw).get("detail", raw.decode(errors="replace"))
            except (ValueError, AttributeError):
                detail = raw.decode(errors="replace")
            raise ServiceError(f"{method} {path}: HTTP {exc.code}: {detail}", exc.code) from None
        except urllib.error.URLError as exc:
            raise ServiceError(f"no evaluation service at {self.url} ({exc.reason}); start one with 'yoeo serve'"
                               ) from None

    def health(self) -> dict[str, Any]:
        """``GET /health``."""
        return self._request("GET", "/health")

    def submit(self, policy: str, task: str, episodes: int, backend: str = "auto", seed: int = 0,
               policy_kind: str = "auto", publish: bool = False, max_episode_steps: int | None = None
               ) -> dict[str, Any]:
        """``POST /jobs``: the queued job."""
        body = {"policy": policy, "task": task, "episodes": episodes, "backend": backend, "seed": seed,
                "policy_kind": policy_kind, "publish": publish}
        if max_episode_steps is not None:
            body["max_episode_steps"] = max_episode_steps
        return self._request("POST", "/jobs", body)

    def jobs(self, state: str | None = None, limit: int | None = None) -> list[dict[str, Any]]:
        """``GET /jobs``: jobs in submission order, without results."""
        return self._request("GET", "/jobs", query={"state": state, "limit": limit})["jobs"]

    def job(self, job_id: str) -> dict[str, Any]:
        """``GET /jobs/{id}``: the job with progress, result and history."""
        return self._request("GET", f"/jobs/{urllib.parse.quote(job_id, safe='')}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        """``POST /jobs/{id}/cancel``."""
        return self._request("POST", f"/jobs/{urllib.parse.quote(job_id, safe='')}/cancel")

    def wait(self, job_id: str, timeout: float | None = None, interval: float = 0.5) -> dict[str, Any]:
        """Poll the job until it is done, failed or cancelled; ``TimeoutError`` after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            job = self.job(job_id)
            if job["state"] in TERMINAL_STATES:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout} s")
            time.sleep(interval)
