"""A client frozen inside a transaction (a SIGSTOPped worker, a paused VM) must not stall the others on
its row locks forever (shared/db.py): PostgreSQL ends its session after
``WANDA_DB_IDLE_IN_TRANSACTION_TIMEOUT_S``; without it the lock waits for the client to wake. The shard
heartbeat itself runs in autocommit (workers/runtime.py), so it never holds a lock between statements."""

from __future__ import annotations

import time
import uuid

import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, OperationalError

from shared.db import make_engine


def _table(url: str) -> str:
    name = f"frozen_{uuid.uuid4().hex[:8]}"
    with make_engine(url).begin() as conn:
        conn.execute(text(f"CREATE TABLE {name} (id int PRIMARY KEY, v int)"))
        conn.execute(text(f"INSERT INTO {name} VALUES (1, 0)"))
    return name


def _update_within(url: str, table: str, seconds: float) -> bool:
    """Whether another session can update the row within ``seconds`` (its lock_timeout)."""
    with make_engine(url).connect() as conn:
        conn.execute(text(f"SET lock_timeout = '{int(seconds * 1000)}ms'"))
        try:
            conn.execute(text(f"UPDATE {table} SET v = v + 1 WHERE id = 1"))
            conn.commit()
            return True
        except (OperationalError, DBAPIError):
            return False


@pytest.mark.timeout(60)
def test_a_session_idle_in_its_transaction_is_ended_and_its_lock_released(pg_url: str) -> None:
    table = _table(pg_url)
    frozen = make_engine(pg_url, idle_in_transaction_s=1.0).connect()
    frozen.execute(text(f"UPDATE {table} SET v = 10 WHERE id = 1"))  # holds the row lock, never commits
    assert not _update_within(pg_url, table, 0.3)  # locked while the session is alive
    time.sleep(1.5)  # the client "freezes" past the timeout
    assert _update_within(pg_url, table, 5.0)
    with pytest.raises((OperationalError, DBAPIError)):  # its session is gone; it committed nothing
        frozen.execute(text("SELECT 1"))
    frozen.invalidate()
    with make_engine(pg_url).connect() as conn:
        assert conn.execute(text(f"SELECT v FROM {table}")).scalar() == 1


@pytest.mark.timeout(60)
def test_without_the_timeout_the_lock_waits_for_the_frozen_client(pg_url: str) -> None:
    table = _table(pg_url)
    frozen = make_engine(pg_url).connect()
    frozen.execute(text(f"UPDATE {table} SET v = 10 WHERE id = 1"))
    time.sleep(1.5)
    assert not _update_within(pg_url, table, 1.0)
    frozen.rollback()
    frozen.close()
    assert _update_within(pg_url, table, 5.0)
