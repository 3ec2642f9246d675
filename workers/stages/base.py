"""What a stage implementation sees: the plan context (make shard params) and the shard context (run one).

A stage is two functions around a ``services/`` call. Shard outputs go to deterministic keys
``jobs/{job}/{stage}/{position:05d}/{name}``, so running a shard twice overwrites, never duplicates.

Under the runtime every execution of a shard holds a lease with a fencing token (the shard's execution
number). Its writes land in an execution-scoped staging prefix outside the job
(``staging/{job}/{stage}/{position:05d}/{token}/{name}``) and the runtime promotes them to their final
keys only in the transaction that accepts the result of the current token. A worker that lost its lease
(paused, partitioned, presumed dead) therefore never changes anything under ``jobs/``; it learns of the
loss at its next heartbeat or write and stops (:class:`ShardLeaseLost`).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from services.spec import TaskSpec
from shared.storage import Storage
from workers.cache import WorkerCache


class TransientError(Exception):
    """Worth retrying with backoff (a service blipped); anything else raised by a stage is permanent."""


class ShardCancelled(Exception):
    """Raised by :meth:`ShardContext.check_cancelled` when the job was cancelled."""


class ShardLeaseLost(ShardCancelled):
    """This execution's lease was given to another (its token is no longer the shard's current one):
    stop and write nothing. A subclass of :class:`ShardCancelled`, so stages that stop on a cancel stop
    on this too."""


@dataclass(frozen=True)
class DemoRef:
    id: str
    storage_key: str
    sha256: str


@dataclass(frozen=True)
class PlanContext:
    job_id: str
    spec: dict[str, Any]
    demo: DemoRef | None
    storage: Storage
    results: dict[str, list[dict[str, Any]]]  # finished stages' shard results, in shard order
    # finished stages' shard rows (position, status, attempts, wall_s, cpu_s, device, worker, error):
    # what the report's cost table is measured from
    shards: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def artifact_key(self, stage: str, position: int, name: str) -> str:
        return artifact_key(self.job_id, stage, position, name)

    @functools.cached_property
    def task_spec(self) -> TaskSpec:
        """``spec`` validated, once per context."""
        return TaskSpec.model_validate(self.spec)


@dataclass(frozen=True)
class ArtifactOut:
    name: str
    key: str
    size_bytes: int
    content_type: str


@dataclass(frozen=True)
class StagedArtifact:
    """An output written under ``staged_key``, promoted to ``artifact.key`` when the result is accepted."""

    artifact: ArtifactOut
    staged_key: str


def artifact_key(job_id: str, stage: str, position: int, name: str) -> str:
    return f"jobs/{job_id}/{stage}/{position:05d}/{name}"


def staging_prefix(job_id: str, stage: str, position: int | None = None, token: int | None = None) -> str:
    """Where executions stage their outputs: one execution's (``token``), or all of one shard's or of the
    whole stage's."""
    base = f"staging/{job_id}/{stage}/"
    if position is None:
        return base
    return f"{base}{position:05d}/" + ("" if token is None else f"{token}/")


@dataclass
class ShardContext:
    job_id: str
    stage: str
    position: int
    spec: dict[str, Any]
    demo: DemoRef | None
    storage: Storage
    scratch: Path
    cancelled: threading.Event = field(default_factory=threading.Event)
    device: str = "cpu"
    # the execution's fencing token; None outside the runtime (a stage run as a library writes its final
    # keys directly)
    token: int | None = None
    lease_lost: threading.Event = field(default_factory=threading.Event)
    staged: list[StagedArtifact] = field(default_factory=list)
    # built worlds shared by this process's shards (the runtime's); by default nothing is kept
    cache: WorkerCache = field(default_factory=lambda: WorkerCache(0))

    @functools.cached_property
    def task_spec(self) -> TaskSpec:
        """``spec`` validated, once per context."""
        return TaskSpec.model_validate(self.spec)

    @property
    def artifacts(self) -> list[ArtifactOut]:
        return [s.artifact for s in self.staged]

    def key(self, name: str) -> str:
        """The output's final key (what later stages and the artifact rows name)."""
        return artifact_key(self.job_id, self.stage, self.position, name)

    def check_cancelled(self) -> None:
        """Call between frames/items: raises :class:`ShardCancelled` once the job is cancelled, and
        :class:`ShardLeaseLost` once another execution holds the shard."""
        if self.lease_lost.is_set():
            raise ShardLeaseLost(
                f"shard {self.job_id}/{self.stage}#{self.position}: execution {self.token} lost its lease"
            )
        if self.cancelled.is_set():
            raise ShardCancelled(f"job {self.job_id} was cancelled")

    def _write_key(self, name: str) -> str:
        if self.token is None:
            return self.key(name)
        self.check_cancelled()  # a fenced execution writes nothing more, even to its staging prefix
        return staging_prefix(self.job_id, self.stage, self.position, self.token) + name

    def put_file(self, name: str, path: Path, content_type: str = "application/octet-stream") -> str:
        staged = self._write_key(name)
        self.storage.put_file(staged, path, content_type=content_type)
        return self._record(name, staged, path.stat().st_size, content_type)

    def put_bytes(self, name: str, data: bytes, content_type: str = "application/octet-stream") -> str:
        staged = self._write_key(name)
        self.storage.put_bytes(staged, data, content_type=content_type)
        return self._record(name, staged, len(data), content_type)

    def _record(self, name: str, staged_key: str, size: int, content_type: str) -> str:
        key = self.key(name)
        self.staged = [s for s in self.staged if s.artifact.key != key]
        self.staged.append(StagedArtifact(ArtifactOut(name, key, size, content_type), staged_key))
        return key


class StageImpl(Protocol):
    name: str

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        """Shard parameters (JSON-able, deterministic for the same job)."""
        ...

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        """Do one shard's work; write outputs through ``ctx.put_*``; return a small JSON-able result."""
        ...
