"""Request dependencies: the app context, a DB session, and the tenant behind the bearer key."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from shared.auth import hash_key, tenant_for_key
from shared.context import AppContext

KEY_CACHE_TTL_S = 30.0


async def get_ctx(request: Request) -> AppContext:  # async: no I/O, so no thread-pool hop
    ctx: AppContext = request.app.state.ctx
    return ctx


def get_session(ctx: Annotated[AppContext, Depends(get_ctx)]) -> Iterator[Session]:
    with ctx.factory() as session:
        yield session


class _KeyCache:
    """Key-hash -> tenant id for a short TTL: status polling should not hash-join api_keys every time.
    A revoked key keeps working for at most ``KEY_CACHE_TTL_S``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries: dict[str, tuple[float, str]] = {}

    def get(self, h: str) -> str | None:
        with self._lock:
            hit = self._entries.get(h)
        if hit and hit[0] > time.monotonic():
            return hit[1]
        return None

    def put(self, h: str, tenant_id: str) -> None:
        with self._lock:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[h] = (time.monotonic() + KEY_CACHE_TTL_S, tenant_id)


_cache = _KeyCache()
UNAUTHORIZED = {"WWW-Authenticate": "Bearer"}


def _lookup_tenant(ctx: AppContext, key: str) -> str | None:
    with ctx.factory() as s:
        tenant = tenant_for_key(s, key)
        return tenant.id if tenant is not None else None


async def current_tenant(request: Request, ctx: Annotated[AppContext, Depends(get_ctx)]) -> str:
    """The tenant id of the ``Authorization: Bearer <key>`` header, else 401.

    Async so that a cache hit (every status poll after the first) costs no thread-pool hop; only a miss
    goes to the database, in the thread pool."""
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise HTTPException(401, "missing API key: send 'Authorization: Bearer <key>'", headers=UNAUTHORIZED)
    key = key.strip()
    h = hash_key(key)
    tenant_id = _cache.get(h)
    if tenant_id is None:
        tenant_id = await run_in_threadpool(_lookup_tenant, ctx, key)
        if tenant_id is None:
            raise HTTPException(401, "invalid or revoked API key", headers=UNAUTHORIZED)
        _cache.put(h, tenant_id)
    return tenant_id


Ctx = Annotated[AppContext, Depends(get_ctx)]
DB = Annotated[Session, Depends(get_session)]
TenantId = Annotated[str, Depends(current_tenant)]
