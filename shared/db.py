"""Engines and sessions for PostgreSQL (distributed) and SQLite (embedded)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from shared.models import Base

T = TypeVar("T")
U = TypeVar("U")


def make_engine(url: str, idle_in_transaction_s: float | None = None, **kwargs: Any) -> Engine:
    """An engine tuned per backend (``idle_in_transaction_s``: PostgreSQL ends a session idle inside a
    transaction for longer; None: never).

    SQLite: WAL (readers never block the writer), a busy timeout, and ``BEGIN
    IMMEDIATE`` for write transactions (see :func:`transaction`) so that they
    hold the write lock from their first statement — SQLite's stand-in for
    PostgreSQL's ``SELECT ... FOR UPDATE`` when executor threads race.
    """
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            dbapi_conn.isolation_level = None  # let SQLAlchemy's begin event drive transactions
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn: Any) -> None:
            immediate = conn.get_execution_options().get("wanda_write", False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    kwargs.setdefault("pool_pre_ping", True)
    kwargs.setdefault("pool_size", 10)
    kwargs.setdefault("max_overflow", 20)
    if idle_in_transaction_s:
        # a client frozen inside a transaction (a stopped process, a paused VM) holds its row locks until
        # it wakes; past this the server ends its session and releases them, so the sweeper and the other
        # workers go on (no transaction of ours waits on its client this long)
        options = f"-c idle_in_transaction_session_timeout={int(idle_in_transaction_s * 1000)}"
        kwargs.setdefault("connect_args", {}).setdefault("options", options)
    return create_engine(url, **kwargs)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def create_schema(engine: Engine) -> None:
    """Create all tables directly (embedded SQLite); PostgreSQL deployments use ``alembic upgrade head``."""
    Base.metadata.create_all(engine)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work: commit on success, roll back on any exception. On SQLite it takes the write lock
    up front, so read-modify-write sequences in it cannot interleave with another writer."""
    with factory() as session, session.begin():
        session.connection(execution_options={"wanda_write": True})
        yield session


def insert_or_get(
    factory: sessionmaker[Session], insert: Callable[[Session], T], find: Callable[[], U | None]
) -> tuple[T | U, bool]:
    """``(insert(session), True)`` in one :func:`transaction`, or, when a unique constraint refuses the
    insert (a parallel request with the same key won the race), ``(find(), False)``: the row that won.
    Re-raises the integrity error when ``find`` finds nothing (the insert broke some other constraint)."""
    try:
        with transaction(factory) as s:
            return insert(s), True
    except IntegrityError:
        found = find()
        if found is None:
            raise
        return found, False
