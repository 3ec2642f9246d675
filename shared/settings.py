"""Service settings, read once from ``WANDA_*`` environment variables.

With nothing set the service runs *embedded*: SQLite and a local folder under
``WANDA_HOME`` (default ``./.wanda``) and an in-process executor instead of
Celery. Setting ``WANDA_BROKER_URL`` switches dispatch to Celery workers.
"""

from __future__ import annotations

import secrets
from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

GIB = 1024**3


class Settings(BaseSettings):
    """Everything the API and the workers need to find each other."""

    model_config = SettingsConfigDict(env_prefix="WANDA_", extra="ignore")

    home: Path = Field(
        Path(".wanda"), description="Folder for embedded-mode state (SQLite DB, local storage)."
    )
    database_url: str | None = Field(None, description="SQLAlchemy URL; default: SQLite under WANDA_HOME.")
    broker_url: str | None = Field(
        None, description="Celery broker (redis://...); unset = in-process executor."
    )
    storage_url: str | None = Field(
        None, description="s3://bucket or file:///abs/path; default: WANDA_HOME/storage."
    )
    s3_endpoint: str | None = Field(None, description="S3 endpoint the service talks to (http://host:8333).")
    s3_public_endpoint: str | None = Field(
        None, description="S3 endpoint written into presigned URLs for users."
    )
    s3_region: str = "us-east-1"
    aws_access_key_id: str | None = Field(
        None, validation_alias=AliasChoices("AWS_ACCESS_KEY_ID", "WANDA_S3_ACCESS_KEY")
    )
    aws_secret_access_key: str | None = Field(
        None, validation_alias=AliasChoices("AWS_SECRET_ACCESS_KEY", "WANDA_S3_SECRET_KEY")
    )
    max_upload_bytes: int = Field(10 * GIB, gt=0, description="Uploads above this size get 413.")
    secret_key: str = Field(
        default_factory=lambda: secrets.token_hex(32), description="Signs local-storage download links."
    )
    public_url: str = Field("http://127.0.0.1:8000", description="Base URL users reach the API at.")
    presign_expires_s: int = Field(3600, gt=0, le=7 * 24 * 3600)
    scratch_dir: Path | None = Field(
        None, description="Worker scratch/cache folder; default WANDA_HOME/scratch."
    )
    shard_max_retries: int = Field(5, ge=0, description="Retries of a shard after transient errors.")
    shard_retry_backoff_s: float = Field(1.0, ge=0, description="First retry delay; doubles each retry.")
    visibility_timeout_s: int = Field(
        3600, gt=0, description="Redis redelivery of unacked shards (> longest shard)."
    )
    sweep_interval_s: float = Field(15.0, gt=0, description="How often workers re-send lost messages.")
    heartbeat_s: float = Field(5.0, gt=0, description="Running shards beat this often (and see cancels).")
    heartbeat_timeout_s: float = Field(
        60.0, gt=0, description="A running shard silent this long is presumed dead and re-sent."
    )
    upload_processes: int = Field(
        1, ge=0, description="Processes that unpack and validate uploads (0: in the API's thread pool)."
    )
    embedded_workers: int = Field(1, ge=1, description="Threads of the in-process executor (embedded serve).")
    db_idle_in_transaction_timeout_s: float = Field(
        300.0,
        ge=0,
        description="PostgreSQL ends a session idle inside a transaction this long (a frozen client's "
        "locks are released); 0: never.",
    )
    worker_cache_mb: int = Field(
        2048,
        ge=0,
        description="Estimated memory a worker process keeps built worlds in between shards (0: none).",
    )

    @property
    def embedded(self) -> bool:
        return self.broker_url is None

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        self.home.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.home / 'wanda.db').resolve()}"

    def resolved_storage_url(self) -> str:
        if self.storage_url:
            return self.storage_url
        return (self.home / "storage").resolve().as_uri()

    def resolved_scratch_dir(self) -> Path:
        path = self.scratch_dir or (self.home / "scratch")
        path.mkdir(parents=True, exist_ok=True)
        return path


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (tests call ``get_settings.cache_clear()`` after changing env)."""
    return Settings()
