"""Response bodies of the HTTP API, declared once: what every JSON route returns, as OpenAPI shows it.

Models forbid extra fields, so a view that grows a key the model does not declare fails the route loudly
in tests instead of drifting from the published schema. Times are ISO 8601 strings (UTC).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DemoOut(_Out):
    id: str
    sha256: str = Field(description="SHA-256 of the uploaded archive's bytes (the demo's identity).")
    size_bytes: int
    status: str
    archive_format: str = Field(description="tar, tar.gz, tar.bz2, tar.xz or zip.")
    summary: dict[str, Any] | None = Field(description="The bundle's robot, cameras, frames and duration.")
    created_at: str


class DemoPage(_Out):
    items: list[DemoOut]


class StageOut(_Out):
    name: str
    queue: str = Field(description="The worker queue its shards run on (cpu or gpu).")
    status: str
    shards_total: int
    shards_done: int
    shards_failed: int
    error: str | None
    started_at: str | None
    finished_at: str | None


class FailedShardOut(_Out):
    stage: str
    shard: int
    error: str | None
    attempts: int


class JobOut(_Out):
    id: str
    demo_id: str | None
    retryable: bool = Field(description="Failed with a failed stage: POST .../retry re-runs it.")
    pipeline: str
    status: str = Field(description="queued | running | succeeded | failed | cancelled.")
    cancel_requested: bool
    progress: float = Field(description="0..1 over the stages' shards.")
    stages: list[StageOut]
    error: str | None
    cost: dict[str, Any] | None = Field(
        description="Wall, CPU and GPU time so far, data generated, hours per data-hour, by stage."
    )
    spec: dict[str, Any] | None = Field(description="The task spec (GET ...?include_spec=true).")
    created_at: str | None
    started_at: str | None
    finished_at: str | None
    failures: list[FailedShardOut] | None = Field(
        default=None, description="A failed job's failed shards (GET /v1/jobs/{id} only)."
    )


class JobRetried(JobOut):
    shards_requeued: int = Field(description="Failed shards queued again.")


class JobPage(_Out):
    items: list[JobOut]
    next_cursor: str | None = Field(description="Pass as cursor for the next page; null on the last page.")


class ArtifactOut(_Out):
    name: str
    stage: str
    shard: int
    key: str
    size_bytes: int
    content_type: str | None
    url: str = Field(description="A presigned GET URL, valid for expires_in_s.")


class ArtifactPage(_Out):
    expires_in_s: int
    items: list[ArtifactOut]


class HealthOut(_Out):
    status: str = Field(description="ok, or degraded when a dependency does not answer (503).")
    mode: str = Field(description="embedded or distributed.")
    checks: dict[str, str] = Field(description="database, broker, storage: ok or the error.")


class ShardExecutionOut(_Out):
    token: int = Field(description="The execution's fencing token (the shard's execution number).")
    worker: str = Field(description="host:pid of the worker process that ran it.")
    started_at: str | None
    finished_at: str | None
    outcome: str | None = Field(
        description="succeeded | failed | cancelled | retry | lost | superseded; null while it runs."
    )
    error: str | None


class ShardOut(_Out):
    stage: str
    position: int
    queue: str
    status: str
    attempts: int = Field(description="Claims since the last retry of the job.")
    executions: int = Field(description="Claims in all (the current fencing token).")
    worker: str | None = Field(description="The worker whose result was accepted, or the current claimant.")
    device: str | None
    error: str | None
    wall_s: float | None
    cpu_s: float | None
    queued_at: str | None
    started_at: str | None
    heartbeat_at: str | None
    finished_at: str | None
    history: list[ShardExecutionOut]


class ShardPage(_Out):
    items: list[ShardOut]
    total: int = Field(description="Shards matching the filters.")
    next_offset: int | None = Field(description="Pass as offset for the next page; null on the last page.")
