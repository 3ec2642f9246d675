"""API keys: ``wk_<prefix>_<secret>``, stored as SHA-256 hashes, each belonging to one tenant."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from shared.db import transaction
from shared.models import ApiKey, Tenant

KEY_PREFIX = "wk_"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(factory: sessionmaker[Session], tenant_name: str) -> str:
    """Create (or reuse) the tenant and a new key for it; the plaintext key is returned once, never stored."""
    name = tenant_name.strip()
    if not name or len(name) > 128:
        raise ValueError("tenant name must be 1-128 characters")
    prefix = secrets.token_hex(4)
    key = f"{KEY_PREFIX}{prefix}_{secrets.token_urlsafe(32)}"
    with transaction(factory) as s:
        tenant = s.scalars(select(Tenant).where(Tenant.name == name)).one_or_none()
        if tenant is None:
            tenant = Tenant(name=name)
            s.add(tenant)
            s.flush()
        s.add(ApiKey(tenant_id=tenant.id, prefix=prefix, key_hash=hash_key(key)))
    return key


def tenant_for_key(session: Session, key: str) -> Tenant | None:
    """The tenant owning an unrevoked ``key``, else None."""
    if not key.startswith(KEY_PREFIX) or len(key) > 200:
        return None
    row = session.scalars(
        select(ApiKey).where(ApiKey.key_hash == hash_key(key), ApiKey.revoked_at.is_(None))
    ).one_or_none()
    return row.tenant if row else None
