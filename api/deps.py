"""Request dependencies: the app context, a DB session, and the tenant behind the bearer key."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from shared.auth import hash_key, tenant_for_key
from shared.context import AppContext

KEY_CACHE_TTL_S = 30.0


def get_ctx(request: Request) -> AppContext:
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


def current_tenant(request: Request, ctx: Annotated[AppContext, Depends(get_ctx)]) -> str:
    """The tenant id of the ``Authorization: Bearer <key>`` header, else 401."""
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise HTTPException(401, "missing API key: send 'Authorization: Bearer <key>'", headers=UNAUTHORIZED)
    key = key.strip()
    h = hash_key(key)
    tenant_id = _cache.get(h)
    if tenant_id is None:
        with ctx.factory() as s:
            tenant = tenant_for_key(s, key)
            if tenant is None:
                raise HTTPException(401, "invalid or revoked API key", headers=UNAUTHORIZED)
            tenant_id = tenant.id
        _cache.put(h, tenant_id)
    return tenant_id


Ctx = Annotated[AppContext, Depends(get_ctx)]
DB = Annotated[Session, Depends(get_session)]
TenantId = Annotated[str, Depends(current_tenant)]
