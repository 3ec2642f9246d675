"""The FastAPI application: ``create_app()`` wires routes, errors, metrics and the app context.

Distributed mode (``WANDA_BROKER_URL`` set): jobs are dispatched to Celery. Embedded mode: the caller
(``wanda serve``) passes a context whose dispatcher is the in-process executor.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api import dashboard, errors, inspect_pool
from api.routes import demos, jobs, system
from shared.context import AppContext, build_context
from shared.settings import get_settings

log = logging.getLogger("wanda.api")

DESCRIPTION = """WANDA turns one teleoperated mobile-manipulation demo into many synthetic trajectories.

Upload a demo bundle (`POST /v1/demos`), submit a job with a task spec (`POST /v1/jobs`), watch it
(`GET /v1/jobs/{id}` or the `/events` stream) and download its artifacts. Every `/v1` route needs
`Authorization: Bearer <key>` (create keys with `wanda admin create-key --tenant NAME`)."""


class _CountResponses:
    """Counts responses by status class, logs 5xx, and reports the server's own time per request in a
    ``Server-Timing: app;dur=<ms>`` header (so clients and benchmarks can tell server time from network
    and client time). Pure ASGI: ``@app.middleware("http")`` (BaseHTTPMiddleware) costs an extra task
    and stream per request, which status polling feels."""

    def __init__(self, app: ASGIApp, stats: dict[str, Any]):
        self.app, self.stats = app, stats

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        started = False

        def count(code: int) -> None:
            self.stats["by_class"][f"{code // 100}xx"] += 1
            if code >= 500:
                ms = (time.perf_counter() - t0) * 1e3
                log.error("%s %s -> %d in %.1f ms", scope["method"], scope["path"], code, ms)

        async def counting_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                count(int(message["status"]))
                ms = (time.perf_counter() - t0) * 1e3
                headers = list(message.get("headers", []))
                headers.append((b"server-timing", f"app;dur={ms:.2f}".encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, counting_send)
        except Exception:
            if not started:  # the outer ServerErrorMiddleware turns it into a 500
                count(500)
            raise


def create_app(ctx: AppContext | None = None, *, on_shutdown: Callable[[], None] | None = None) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        inspect_pool.shutdown()
        if on_shutdown is not None:
            on_shutdown()

    app = FastAPI(title="WANDA", version="1", description=DESCRIPTION, lifespan=lifespan)
    app.state.ctx = ctx if ctx is not None else build_context(get_settings())
    stats: dict[str, Any] = {"by_class": Counter()}
    app.state.metrics = system.make_metrics_registry(app.state.ctx, stats)
    errors.install(app)
    for r in (demos.router, jobs.router, system.router, dashboard.router):
        app.include_router(r)

    app.add_middleware(_CountResponses, stats=stats)
    return app
