"""The app factory. The lifespan owns the worker pool and the job store."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from scanclean.service import jobfiles
from scanclean.service.errors import install_error_handlers
from scanclean.service.executors import Executor
from scanclean.service.executors.local import ProcessPool
from scanclean.service.jobs import JobStore
from scanclean.service.metrics import Metrics
from scanclean.service.middleware import (
    CloseBeforeUnreadBody,
    HeadAsGet,
    IgnoreTrailingSlash,
    RequestContextMiddleware,
)
from scanclean.service.models import Problem
from scanclean.service.routes import denoise, health, jobs, reference
from scanclean.service.routes.console import install_console
from scanclean.service.settings import Settings, settings_from_env
from scanclean.service.views import JOB_UPLOAD_SCHEMA
from scanclean.service.worker import MAX_POINTS_ENV, MEMORY_ENV

log = logging.getLogger("scanclean.service")

API_VERSION = "1.0.0"
DESCRIPTION = """\
Point-cloud denoising (fuzzy c-means + mean shift) as a job service.

Submit a PLY scan with `POST /v1/jobs` (or `POST /v1/denoise` for one call), poll
`GET /v1/jobs/{id}`, fetch `/result` and `/labels`. Every error is
`application/problem+json` (RFC 9457) with a stable relative `type` URI `/problems/<slug>`,
described by `GET /problems/<slug>`; a request that is not valid HTTP/1.1 gets 400
`malformed-request` before it reaches any operation.
"""

ExecutorFactory = Callable[[Settings, Metrics], Executor]


def default_executor(settings: Settings, metrics: Metrics) -> Executor:
    """The Dask back end when ``dask_scheduler`` is set, else the local process pool."""
    if settings.dask_scheduler:
        from scanclean.service.executors.dask import DaskExecutor  # the optional 'dask' extra

        return DaskExecutor(
            settings.dask_scheduler,
            queue_size=settings.queue_size,
            job_timeout_s=settings.job_timeout_s,
            memory_budget_bytes=settings.memory_budget_bytes,
            metrics=metrics,
        )
    return ProcessPool(
        settings.workers,
        settings.queue_size,
        settings.job_timeout_s,
        env={
            "SCANCLEAN_TEST_FAULT": settings.test_fault,
            MEMORY_ENV: str(settings.worker_memory_bytes),
            MAX_POINTS_ENV: str(settings.max_points),
        },
        on_restart=lambda reason: metrics.pool_restarts.labels(reason).inc(),
    )


def create_app(
    settings: Settings | None = None, *, executor_factory: ExecutorFactory = default_executor
) -> FastAPI:
    """Build the app.

    Parameters
    ----------
    settings : Settings, optional
        Defaults to the environment (``SCANCLEAN_*``).
    executor_factory : callable, optional
        Builds the executor at start-up; the local process pool by default.
    """
    settings = settings or settings_from_env()
    metrics = Metrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # The data folder first, before any worker starts: a second server on it stops here.
        with jobfiles.exclusive_data_dir(settings.data_dir):
            executor = executor_factory(settings, metrics)
            store = JobStore(settings, executor, metrics)
            await asyncio.to_thread(executor.start)
            await asyncio.to_thread(store.open)
            metrics.bind_pool(
                lambda: float(executor.stats().queued), lambda: float(executor.stats().running)
            )
            app.state.store = store
            if not settings.api_keys:
                log.warning("no API keys configured (SCANCLEAN_API_KEYS): the service runs open")
            log.info(
                "service started",
                extra={"workers": settings.workers, "data_dir": str(settings.data_dir)},
            )
            sweeper = asyncio.create_task(_sweep_forever(store))
            try:
                yield
            finally:
                # Refuse at once; the drain itself (which takes the store's lock and starts a
                # thread) is begun by close, in a thread, not in the event loop's.
                store.request_drain()
                sweeper.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sweeper
                await asyncio.to_thread(store.close)
                log.info("service stopped")

    app = FastAPI(
        title="scanclean",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    install_error_handlers(app)
    for module in (jobs, denoise, reference, health):
        app.include_router(module.router)
    if settings.console:
        install_console(app)
    app.add_middleware(CloseBeforeUnreadBody)  # sees the body as the routes read it
    app.add_middleware(IgnoreTrailingSlash)  # inner: the access log shows the path asked
    app.add_middleware(HeadAsGet)  # inside the next: the access log shows HEAD
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


async def _sweep_forever(store: JobStore) -> None:
    """Expire jobs every so often until cancelled; a failed sweep is logged and the next one
    runs as planned (a background task must not die of one bad folder)."""
    interval = max(1.0, min(60.0, store.settings.job_ttl_s / 4))
    while True:
        await asyncio.sleep(interval)
        try:
            removed = await asyncio.to_thread(store.sweep)
        except Exception:
            store.metrics.background_errors.labels("sweeper").inc()
            log.exception("sweep failed; retrying at the next interval")
            continue
        if removed:
            log.info("expired jobs removed", extra={"count": removed})


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the hand-declared pieces (upload body, problem document)."""
    if app.openapi_schema is None:
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=[
                {"name": "jobs", "description": "Asynchronous denoising jobs."},
                {"name": "denoise", "description": "One-shot denoising."},
                {"name": "reference", "description": "Parameter schema and problem types."},
                {"name": "operations", "description": "Health, readiness, metrics."},
            ],
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components["JobUpload"] = JOB_UPLOAD_SCHEMA
        problem_schema = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in problem_schema.pop("$defs", {}).items():
            components.setdefault(name, sub)
        components["Problem"] = problem_schema
        # A request example, and security a generated client can use with or without a key:
        # the key is required only when the server runs with SCANCLEAN_API_KEYS.
        components["JobUpload"]["properties"]["params"]["examples"] = [
            {"small_scale": {"k": 32}, "output": {"removed": "keep"}}
        ]
        # (Declared once for the document, not per operation, so generators such as
        # openapi-python-client build one plain client that takes the header when needed.)
        for operations in schema["paths"].values():
            for operation in operations.values():
                operation.pop("security", None)
        schema["security"] = [{"HTTPBearer": []}, {}]
        app.openapi_schema = schema
    return app.openapi_schema
