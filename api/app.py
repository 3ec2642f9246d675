"""The FastAPI application: ``create_app()`` wires routes, errors, metrics and the app context.

Distributed mode (``WANDA_BROKER_URL`` set): jobs are dispatched to Celery. Embedded mode: the caller
(``wanda serve``) passes a context whose dispatcher is the in-process executor.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request, Response

from api import errors
from api.routes import demos, jobs, system
from shared.context import AppContext, build_context
from shared.settings import get_settings

log = logging.getLogger("wanda.api")

DESCRIPTION = """WANDA turns one teleoperated mobile-manipulation demo into many synthetic trajectories.

Upload a demo bundle (`POST /v1/demos`), submit a job with a task spec (`POST /v1/jobs`), watch it
(`GET /v1/jobs/{id}` or the `/events` stream) and download its artifacts. Every `/v1` route needs
`Authorization: Bearer <key>` (create keys with `wanda admin create-key --tenant NAME`)."""


def create_app(ctx: AppContext | None = None, *, on_shutdown: Callable[[], None] | None = None) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        if on_shutdown is not None:
            on_shutdown()

    app = FastAPI(title="WANDA", version="1", description=DESCRIPTION, lifespan=lifespan)
    app.state.ctx = ctx if ctx is not None else build_context(get_settings())
    stats: dict[str, Any] = {"by_class": Counter()}
    app.state.metrics = system.make_metrics_registry(app.state.ctx, stats)
    errors.install(app)
    for r in (demos.router, jobs.router, system.router):
        app.include_router(r)

    @app.middleware("http")
    async def _count(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        t0 = time.perf_counter()
        response = await call_next(request)
        stats["by_class"][f"{response.status_code // 100}xx"] += 1
        if response.status_code >= 500:
            log.error(
                "%s %s -> %d in %.1f ms",
                request.method,
                request.url.path,
                response.status_code,
                (time.perf_counter() - t0) * 1e3,
            )
        return response

    return app
