"""Wiring: settings -> engine, session factory, storage and dispatcher, built once per process."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from shared.db import create_schema, make_engine, make_session_factory
from shared.dispatch import Dispatcher
from shared.settings import Settings
from shared.storage import Storage, open_storage


@dataclass
class AppContext:
    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    storage: Storage
    dispatcher: Dispatcher


def build_storage(settings: Settings) -> Storage:
    return open_storage(
        settings.resolved_storage_url(),
        s3_endpoint=settings.s3_endpoint,
        s3_public_endpoint=settings.s3_public_endpoint,
        region=settings.s3_region,
        access_key=settings.aws_access_key_id,
        secret_key=settings.aws_secret_access_key,
        signing_key=settings.secret_key.encode(),
        public_base_url=settings.public_url.rstrip("/"),
    )


def build_context(settings: Settings, dispatcher: Dispatcher | None = None) -> AppContext:
    """Connect to what the settings name. SQLite databases get their schema created here; PostgreSQL
    ones are migrated by ``alembic upgrade head`` (the api container runs it before serving)."""
    url = settings.resolved_database_url()
    engine = make_engine(url, idle_in_transaction_s=settings.db_idle_in_transaction_timeout_s)
    if url.startswith("sqlite"):
        create_schema(engine)
    if dispatcher is None:
        if settings.broker_url is None:
            raise ValueError("no dispatcher: set WANDA_BROKER_URL or run embedded (wanda serve/run)")
        from shared.celery_dispatch import CeleryDispatcher

        dispatcher = CeleryDispatcher(settings.broker_url)
    return AppContext(settings, engine, make_session_factory(engine), build_storage(settings), dispatcher)
