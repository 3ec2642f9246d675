"""/v1/demos: upload (streamed, validated, idempotent by content), list, get."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from api.deps import DB, Ctx, TenantId
from api.upload import receive_archive
from shared.demos import demo_view, register_demo
from shared.models import Demo

router = APIRouter(prefix="/v1/demos", tags=["demos"])

UPLOAD_DOC = """Upload a demo bundle archive (.tar, .tar.gz, .tar.bz2, .tar.xz or .zip) as multipart field
`file` or as a raw `application/octet-stream` body. The bytes are streamed to disk (never held in memory),
hashed (sha256), unpacked safely and validated; a valid bundle is stored and returned (201), identical bytes
return the existing demo (200). An invalid bundle gets 422 with `errors: [{where, problem, hint}]` and
nothing is kept; above `WANDA_MAX_UPLOAD_BYTES` the upload is cut off with 413."""


@router.post(
    "",
    status_code=201,
    description=UPLOAD_DOC,
    responses={
        200: {"description": "identical bytes were uploaded before"},
        413: {"description": "too large"},
        415: {"description": "unsupported content type"},
        422: {"description": "not a valid bundle"},
    },
    openapi_extra={
        "requestBody": {
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["file"],
                        "properties": {"file": {"type": "string", "format": "binary"}},
                    }
                },
            }
        }
    },
)
async def upload_demo(request: Request, response: Response, ctx: Ctx, tenant_id: TenantId) -> dict[str, Any]:
    scratch = ctx.settings.resolved_scratch_dir() / "uploads"
    received = await receive_archive(request, ctx.settings.max_upload_bytes, scratch)
    try:
        registered = await run_in_threadpool(
            register_demo,
            ctx.factory,
            ctx.storage,
            tenant_id=tenant_id,
            archive=received.path,
            sha256=received.sha256,
            size_bytes=received.size_bytes,
            scratch=scratch,
        )
    finally:
        received.path.unlink(missing_ok=True)
    if not registered.created:
        response.status_code = 200
    return demo_view(registered.demo)


@router.get("")
def list_demos(db: DB, tenant_id: TenantId, limit: int = Query(50, ge=1, le=500)) -> dict[str, Any]:
    rows = db.scalars(
        select(Demo)
        .where(Demo.tenant_id == tenant_id)
        .order_by(Demo.created_at.desc(), Demo.id.desc())
        .limit(limit)
    )
    return {"items": [demo_view(d) for d in rows]}


@router.get("/{demo_id}")
def get_demo(demo_id: str, db: DB, tenant_id: TenantId) -> dict[str, Any]:
    demo = db.get(Demo, demo_id)
    if demo is None or demo.tenant_id != tenant_id:
        raise HTTPException(404, f"no demo {demo_id!r}")
    return demo_view(demo)
