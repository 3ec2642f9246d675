"""/v1/demos: upload (streamed, validated, idempotent by content), list, get."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from api import inspect_pool
from api.demos import demo_view, find_demo, register_demo
from api.deps import DB, Ctx, TenantId
from api.schemas import DemoOut, DemoPage
from api.upload import receive_archive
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
    response_model=DemoOut,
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
    # Problems name the archive as the user called it, not our temp file.
    folder = Path(tempfile.mkdtemp(prefix="received-", dir=scratch))
    archive = folder / display_name(received.filename)
    try:
        os.replace(received.path, archive)
        with ctx.factory() as s:
            existing = find_demo(s, tenant_id, received.sha256)
        if existing is not None:
            response.status_code = 200
            return demo_view(existing)
        inspected = await inspect_pool.inspect(archive, scratch, ctx.settings.upload_processes)
        registered = await run_in_threadpool(
            register_demo,
            ctx.factory,
            ctx.storage,
            tenant_id=tenant_id,
            archive=archive,
            sha256=received.sha256,
            size_bytes=received.size_bytes,
            scratch=scratch,
            inspected=inspected,
        )
    finally:
        received.path.unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)
    if not registered.created:
        response.status_code = 200
    return demo_view(registered.demo)


def display_name(filename: str | None) -> str:
    """A safe single path component for the uploaded file's name (``upload`` when there is none)."""
    name = (filename or "").replace("\\", "/").rsplit("/", 1)[-1].strip()
    name = "".join(c for c in name if c.isprintable() and c not in '<>:"|?*')[:200]
    return name if name and name not in (".", "..") else "upload"


@router.get("", response_model=DemoPage)
def list_demos(db: DB, tenant_id: TenantId, limit: int = Query(50, ge=1, le=500)) -> dict[str, Any]:
    rows = db.scalars(
        select(Demo)
        .where(Demo.tenant_id == tenant_id)
        .order_by(Demo.created_at.desc(), Demo.id.desc())
        .limit(limit)
    )
    return {"items": [demo_view(d) for d in rows]}


@router.get("/{demo_id}", response_model=DemoOut)
def get_demo(demo_id: str, db: DB, tenant_id: TenantId) -> dict[str, Any]:
    demo = db.get(Demo, demo_id)
    if demo is None or demo.tenant_id != tenant_id:
        raise HTTPException(404, f"no demo {demo_id!r}")
    return demo_view(demo)
