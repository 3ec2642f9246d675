"""/healthz (DB, broker, storage), /metrics (Prometheus text), /v1/blobs (signed local-storage downloads)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import case, func, select, text

from api.deps import Ctx
from api.schemas import HealthOut
from shared.context import AppContext
from shared.models import Job, Shard
from shared.storage import LocalStorage, ObjectNotFound, verify_blob_signature

router = APIRouter(tags=["system"])
DURATION_BUCKETS = (0.1, 0.5, 1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0)


@router.get("/healthz", responses={200: {"model": HealthOut}, 503: {"model": HealthOut}})
def healthz(ctx: Ctx) -> JSONResponse:
    """200 when the database, the broker and object storage all answer; 503 naming the one that does not."""
    checks: dict[str, str] = {}
    try:
        with ctx.factory() as s:
            s.execute(text("SELECT 1"))
        checks["database"] = "ok"
    except Exception as exc:
        checks["database"] = f"error: {type(exc).__name__}: {exc}"[:300]
    check_broker = getattr(ctx.dispatcher, "check", None)
    try:
        if check_broker is not None:
            check_broker()
            checks["broker"] = "ok"
        else:
            checks["broker"] = "ok (in-process executor)"
    except Exception as exc:
        checks["broker"] = f"error: {type(exc).__name__}: {exc}"[:300]
    try:
        ctx.storage.check()
        checks["storage"] = "ok"
    except Exception as exc:
        checks["storage"] = f"error: {type(exc).__name__}: {exc}"[:300]
    ok = all(v.startswith("ok") for v in checks.values())
    body = {
        "status": "ok" if ok else "degraded",
        "mode": "embedded" if ctx.settings.embedded else "distributed",
        "checks": checks,
    }
    return JSONResponse(body, status_code=200 if ok else 503)


class _DbCollector(Collector):
    """Job and shard gauges and the shard-duration histogram, read from the database at scrape time."""

    def __init__(self, ctx: AppContext):
        self.ctx = ctx

    def collect(self) -> Iterator[Metric]:
        with self.ctx.factory() as s:
            jobs = s.execute(select(Job.status, func.count()).group_by(Job.status)).all()
            shards = s.execute(
                select(Shard.stage_name, Shard.status, func.count()).group_by(Shard.stage_name, Shard.status)
            ).all()
            cols = [func.sum(case((Shard.wall_s <= b, 1), else_=0)) for b in DURATION_BUCKETS]
            hist = s.execute(
                select(Shard.stage_name, func.count(), func.coalesce(func.sum(Shard.wall_s), 0.0), *cols)
                .where(Shard.wall_s.is_not(None))
                .group_by(Shard.stage_name)
            ).all()
        g = GaugeMetricFamily("wanda_jobs", "Jobs by status", labels=["status"])
        for status, n in jobs:
            g.add_metric([status], n)
        yield g
        g = GaugeMetricFamily("wanda_shards", "Shards by stage and status", labels=["stage", "status"])
        for stage, status, n in shards:
            g.add_metric([stage, status], n)
        yield g
        h = HistogramMetricFamily(
            "wanda_shard_duration_seconds", "Wall time of finished shards", labels=["stage"]
        )
        for row in hist:
            stage, count, total, *le = row
            buckets = [(str(b), float(c or 0)) for b, c in zip(DURATION_BUCKETS, le, strict=True)]
            buckets.append(("+Inf", float(count)))
            h.add_metric([stage], buckets, float(total))
        yield h


class _RequestCollector(Collector):
    def __init__(self, stats: dict[str, Any]):
        self.stats = stats

    def collect(self) -> Iterator[Metric]:
        c = CounterMetricFamily("wanda_http_requests", "HTTP requests served", labels=["status_class"])
        for k, v in sorted(self.stats["by_class"].items()):
            c.add_metric([k], v)
        yield c


def make_metrics_registry(ctx: AppContext, stats: dict[str, Any]) -> CollectorRegistry:
    reg = CollectorRegistry(auto_describe=False)
    reg.register(_DbCollector(ctx))
    reg.register(_RequestCollector(stats))
    return reg


@router.get("/metrics", response_class=Response)
def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/blobs/{key:path}", response_class=StreamingResponse)
def blob(
    key: str, ctx: Ctx, expires: int = Query(...), sig: str = Query(..., max_length=128)
) -> StreamingResponse:
    """Download a local-storage object through a signed, expiring link from ``/v1/jobs/{id}/artifacts``."""
    storage = ctx.storage
    if not isinstance(storage, LocalStorage):
        raise HTTPException(404, "blob links exist only in embedded (local storage) mode")
    if not verify_blob_signature(ctx.settings.secret_key.encode(), key, expires, sig, now=time.time()):
        raise HTTPException(403, "invalid or expired download link; list the artifacts again for a fresh one")
    try:
        size = storage.size(key)
        f = storage.open_read(key)
    except (ObjectNotFound, ValueError):
        raise HTTPException(404, "no such object") from None

    def chunks() -> Iterator[bytes]:
        with f:
            while chunk := f.read(1 << 20):
                yield chunk

    name = key.rsplit("/", 1)[-1]
    return StreamingResponse(
        chunks(),
        media_type="application/octet-stream",
        headers={"Content-Length": str(size), "Content-Disposition": f'attachment; filename="{name}"'},
    )
