"""/v1/jobs: create (idempotent), list (cursor pagination), get, cancel, retry, artifacts, shards, events
(SSE)."""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
from collections.abc import AsyncIterator
from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter, Header, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import and_, or_, select
from sqlalchemy.orm import selectinload
from sse_starlette import EventSourceResponse

from api.deps import DB, Ctx, TenantId
from api.schemas import ArtifactPage, JobOut, JobPage, JobRetried, ShardPage
from services.spec import TaskSpec, check_robots
from shared.jobs import (
    JobNotFound,
    cancel_job,
    create_job,
    get_job,
    job_status,
    job_view,
    list_artifacts,
    list_shards,
    retry_job,
)
from shared.models import Demo, Event, Job
from shared.states import TERMINAL

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
JobStatusQ = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    demo_id: str = Field(description="Id returned by POST /v1/demos.", min_length=1, max_length=64)
    spec: TaskSpec = Field(default_factory=TaskSpec, description="The task spec; every field has a default.")


def _known_robots() -> set[str]:
    from services.robots.registry import known_robots

    return set(known_robots())


@router.post(
    "",
    status_code=202,
    response_model=JobOut,
    responses={404: {"description": "no such demo"}, 409: {"description": "Idempotency-Key reused"}},
)
def submit_job(
    body: JobCreate,
    response: Response,
    ctx: Ctx,
    db: DB,
    tenant_id: TenantId,
    idempotency_key: str | None = Header(None, max_length=255),
) -> dict[str, Any]:
    demo = db.get(Demo, body.demo_id)
    if demo is None or demo.tenant_id != tenant_id:
        raise HTTPException(404, f"no demo {body.demo_id!r}; upload it with POST /v1/demos first")
    known = _known_robots()
    if check_robots(body.spec, known):  # field-level, like the schema's own 422s
        listing = ", ".join(sorted(known))
        raise RequestValidationError(
            [
                {
                    "loc": ("body", "spec", "robots", i),
                    "msg": f"unknown robot {rid!r}; known: {listing}",
                    "input": rid,
                }
                for i, rid in enumerate(body.spec.robots)
                if rid not in known
            ]
        )
    created = create_job(
        ctx.factory,
        ctx.dispatcher,
        tenant_id=tenant_id,
        demo_id=demo.id,
        spec=body.spec.model_dump(mode="json"),
        idempotency_key=idempotency_key,
    )
    response.headers["Location"] = f"/v1/jobs/{created.job_id}"
    if not created.created:
        response.status_code = 200
    db.rollback()  # end the read snapshot taken above, so the new job is visible
    return job_view(db, get_job(db, created.job_id, tenant_id))


def _encode_cursor(job: Job) -> str:
    return base64.urlsafe_b64encode(f"{job.created_at.isoformat()}|{job.id}".encode()).decode()


def _decode_cursor(cursor: str) -> tuple[datetime, str]:
    try:
        created, _, job_id = base64.urlsafe_b64decode(cursor.encode()).decode().partition("|")
        return datetime.fromisoformat(created), job_id
    except (ValueError, binascii.Error, UnicodeDecodeError):
        raise HTTPException(400, "invalid cursor; pass back next_cursor from the previous page") from None


@router.get("", response_model=JobPage)
def list_jobs(
    db: DB,
    tenant_id: TenantId,
    status: JobStatusQ | None = None,
    limit: int = Query(50, ge=1, le=500),
    cursor: str | None = None,
) -> dict[str, Any]:
    """Newest first. Pass ``next_cursor`` back as ``cursor`` for the next page (null on the last page)."""
    q = select(Job).where(Job.tenant_id == tenant_id)
    if status:
        q = q.where(Job.status == status)
    if cursor:
        created, job_id = _decode_cursor(cursor)
        q = q.where(or_(Job.created_at < created, and_(Job.created_at == created, Job.id < job_id)))
    q = q.options(selectinload(Job.stages)).order_by(Job.created_at.desc(), Job.id.desc()).limit(limit + 1)
    rows = list(db.scalars(q))
    page = rows[:limit]
    return {
        "items": [job_view(db, j, with_cost=False) for j in page],
        "next_cursor": _encode_cursor(page[-1]) if len(rows) > limit else None,
    }


@router.get("/{job_id}", response_class=JSONResponse, responses={200: {"model": JobOut}})
async def get_job_status(
    job_id: str,
    ctx: Ctx,
    tenant_id: TenantId,
    include_spec: bool = Query(False, description="Also return the job's task spec."),
) -> JSONResponse:
    """Status, per-stage progress, error and cost so far.

    The hot polling path: two indexed primary-key reads, run on the event loop itself (about a
    millisecond) rather than through the thread pool, whose hops and GIL contention cost more than the
    queries when hundreds of clients poll."""
    with ctx.engine.connect() as conn:
        view = job_status(conn, job_id, tenant_id, include_spec=include_spec)
    return JSONResponse(view)


@router.post("/{job_id}/cancel", status_code=202, response_model=JobOut)
def cancel(job_id: str, ctx: Ctx, db: DB, tenant_id: TenantId) -> dict[str, Any]:
    cancel_job(ctx.factory, job_id, tenant_id)
    db.rollback()
    return job_view(db, get_job(db, job_id, tenant_id))


@router.post("/{job_id}/retry", status_code=202, response_model=JobRetried)
def retry(job_id: str, ctx: Ctx, db: DB, tenant_id: TenantId) -> dict[str, Any]:
    n = retry_job(ctx.factory, ctx.dispatcher, job_id, tenant_id)
    db.rollback()
    view = job_view(db, get_job(db, job_id, tenant_id))
    view["shards_requeued"] = n
    return view


@router.get("/{job_id}/artifacts", response_model=ArtifactPage)
def artifacts(job_id: str, ctx: Ctx, db: DB, tenant_id: TenantId) -> dict[str, Any]:
    get_job(db, job_id, tenant_id)
    expires = ctx.settings.presign_expires_s
    return {
        "expires_in_s": expires,
        "items": [
            {
                "name": a.name,
                "stage": a.stage_name,
                "shard": a.shard_position,
                "key": a.key,
                "size_bytes": a.size_bytes,
                "content_type": a.content_type,
                "url": ctx.storage.presigned_url(a.key, expires),
            }
            for a in list_artifacts(db, job_id)
        ],
    }


@router.get("/{job_id}/shards", response_model=ShardPage)
def shards(
    job_id: str,
    db: DB,
    tenant_id: TenantId,
    stage: str | None = Query(None, max_length=64, description="Only this stage's shards."),
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"] | None = None,
    limit: int = Query(100, ge=1, le=1000),
    offset: int = Query(0, ge=0),
) -> dict[str, Any]:
    """The job's shards in stage order, each with every execution: which worker ran it under which
    fencing token and how that ended (a re-sent shard shows its lost and its accepted execution)."""
    get_job(db, job_id, tenant_id)
    items, total = list_shards(db, job_id, stage=stage, status=status, limit=limit, offset=offset)
    return {
        "items": items,
        "total": total,
        "next_offset": offset + len(items) if offset + len(items) < total else None,
    }


def _events_after(ctx: Any, job_id: str, after: int, limit: int = 500) -> tuple[list[dict[str, Any]], str]:
    with ctx.factory() as s:
        rows = list(
            s.scalars(
                select(Event).where(Event.job_id == job_id, Event.id > after).order_by(Event.id).limit(limit)
            )
        )
        status = s.scalar(select(Job.status).where(Job.id == job_id)) or "unknown"
    return [
        {"id": e.id, "kind": e.kind, "data": e.data, "at": e.created_at.isoformat()} for e in rows
    ], status


@router.get("/{job_id}/events", responses={200: {"content": {"text/event-stream": {}}}})
async def events(
    job_id: str,
    request: Request,
    ctx: Ctx,
    tenant_id: TenantId,
    after: int = Query(0, ge=0, description="Only events with a larger id."),
    stream: bool = Query(True, description="false: return the events as one JSON list (polling)."),
    last_event_id: str | None = Header(None),
) -> Any:
    """Server-sent events of the job's state changes (``id`` = event id, ``event`` = kind: job, stage,
    shard, cancel_requested). Reconnects resume from ``Last-Event-ID``; the stream ends when the job has
    finished and every event was sent."""

    def owned() -> None:
        with ctx.factory() as s:
            get_job(s, job_id, tenant_id)

    await run_in_threadpool(owned)
    start = int(last_event_id) if last_event_id and last_event_id.isdigit() else after
    if not stream:
        items, status = await run_in_threadpool(_events_after, ctx, job_id, start)
        return {"items": items, "job_status": status}

    async def gen() -> AsyncIterator[dict[str, Any]]:
        last = start
        while True:
            items, status = await run_in_threadpool(_events_after, ctx, job_id, last)
            for e in items:
                last = e["id"]
                yield {"id": str(e["id"]), "event": e["kind"], "data": json.dumps(e)}
            if not items and status in TERMINAL:
                yield {"event": "end", "data": json.dumps({"job_status": status})}
                return
            if await request.is_disconnected():
                return
            if not items:
                await asyncio.sleep(0.5)

    return EventSourceResponse(gen(), ping=15)


__all__ = ["router", "JobNotFound"]
