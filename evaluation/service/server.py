"""``serve``: the store, an executor, the worker and the HTTP app in one process, on uvicorn."""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, AsyncIterator, Mapping

if TYPE_CHECKING:
    from evaluation.service.executors import Executor

TOKEN_ENV = "YOEO_SERVICE_TOKEN"
DB_ENV = "YOEO_SERVICE_DB"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
EXECUTORS = ("inprocess", "ray")


def default_db_path() -> Path:
    """``$YOEO_SERVICE_DB``, else ``$XDG_CACHE_HOME/yoeo-policies/service/jobs.sqlite3`` (``~/.cache`` by default)."""
    override = os.environ.get(DB_ENV)
    if override:
        return Path(override).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME")
    base = Path(cache).expanduser() if cache and Path(cache).expanduser().is_absolute() else Path.home() / ".cache"
    return base / "yoeo-policies" / "service" / "jobs.sqlite3"


def is_loopback(host: str) -> bool:
    """``localhost`` or an address in 127.0.0.0/8 or ``::1``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def bind_token(host: str, token: str | None) -> str | None:
    """The token the service will require (``token``, else ``$YOEO_SERVICE_TOKEN``).

    Raises:
        ValueError: ``host`` is not a loopback address and there is no token.
    """
    token = token or os.environ.get(TOKEN_ENV) or None
    if token is not None and not token.strip():
        raise ValueError("the service token is blank")
    if not is_loopback(host) and token is None:
        raise ValueError(f"binding to {host} makes the service reachable from other machines; give a token with "
                         f"--token or {TOKEN_ENV} (clients then send 'Authorization: Bearer <token>')")
    return token


def build_executor(kind: str, address: str | None = None, options: Mapping[str, Any] | None = None,
                   registry_dir: str | os.PathLike[str] | None = None, allow_hub: bool | None = None,
                   num_actors: int | None = None) -> Executor:
    """``"inprocess"`` or ``"ray"`` (``address`` and ``num_actors`` apply to Ray only)."""
    from evaluation.service.executors import InProcessExecutor, RayExecutor

    if kind not in EXECUTORS:
        raise ValueError(f"unknown executor {kind!r}; choose one of {', '.join(EXECUTORS)}")
    registry = None if registry_dir is None else str(registry_dir)
    if kind == "ray":
        return RayExecutor(address=address, num_actors=num_actors, options=options, registry_dir=registry,
                           allow_hub=allow_hub)
    if address is not None or num_actors is not None:
        raise ValueError("--address and --ray-actors apply to --executor ray only")
    return InProcessExecutor(options=options, registry_dir=registry, allow_hub=allow_hub)


def serve(
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    db: str | os.PathLike[str] | None = None,
    executor: str = "inprocess",
    address: str | None = None,
    token: str | None = None,
    max_batch: int = 8,
    batch_window: float = 0.25,
    registry_dir: str | os.PathLike[str] | None = None,
    allow_hub: bool | None = None,
    options: Mapping[str, Any] | None = None,
    num_actors: int | None = None,
    log_level: str = "info",
) -> None:
    """Run the evaluation service until interrupted (SIGINT/SIGTERM: running jobs go back to the queue).

    Args:
        host / port: where to listen; a non-loopback ``host`` needs a token.
        db: job database (default :func:`default_db_path`).
        executor: ``"inprocess"`` or ``"ray"``; ``address`` / ``num_actors`` for Ray.
        token: Bearer token clients must send (default ``$YOEO_SERVICE_TOKEN``).
        max_batch / batch_window: packing of same-key jobs (see :class:`~evaluation.service.worker.Worker`).
        registry_dir / allow_hub: where policies are looked up and results published.
        options: ``evaluate_many`` options for every batch (``num_envs``, ``vectorization``, ``graph``).
    """
    import uvicorn
    from starlette.concurrency import run_in_threadpool

    from evaluation.service.app import create_app
    from evaluation.service.policies import resolve_job
    from evaluation.service.store import JobStore
    from evaluation.service.worker import Worker, registry_publisher

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    token = bind_token(host, token)
    store = JobStore(db if db is not None else default_db_path())
    store.acquire_service_lock()
    runner = build_executor(executor, address, options, registry_dir, allow_hub, num_actors)
    worker = Worker(store, runner, max_batch=max_batch, batch_window=batch_window,
                    publisher=registry_publisher(registry_dir))

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        yield
        # uvicorn re-raises SIGINT/SIGTERM once the app has shut down, so the worker stops here, not after run()
        await run_in_threadpool(worker.stop)

    app = create_app(store, worker, token=token, executor_info=runner.describe(), lifespan=lifespan,
                     resolver=lambda spec: resolve_job(spec, registry_dir=registry_dir, allow_hub=allow_hub))
    worker.start()
    try:
        uvicorn.run(app, host=host, port=port, log_level=log_level)
    finally:
        worker.stop()
        runner.close()
        store.close()
