"""What a stage implementation sees: the plan context (make shard params) and the shard context (run one).

A stage is two functions around a ``services/`` call. Shard outputs go to deterministic keys
``jobs/{job}/{stage}/{position:05d}/{name}``, so running a shard twice overwrites, never duplicates.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from shared.storage import Storage


class TransientError(Exception):
    """Worth retrying with backoff (a service blipped); anything else raised by a stage is permanent."""


class ShardCancelled(Exception):
    """Raised by :meth:`ShardContext.check_cancelled` when the job was cancelled."""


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


@dataclass(frozen=True)
class ArtifactOut:
    name: str
    key: str
    size_bytes: int
    content_type: str


def artifact_key(job_id: str, stage: str, position: int, name: str) -> str:
    return f"jobs/{job_id}/{stage}/{position:05d}/{name}"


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
    artifacts: list[ArtifactOut] = field(default_factory=list)

    def key(self, name: str) -> str:
        return artifact_key(self.job_id, self.stage, self.position, name)

    def check_cancelled(self) -> None:
        """Call between frames/items: raises :class:`ShardCancelled` once the job is cancelled."""
        if self.cancelled.is_set():
            raise ShardCancelled(f"job {self.job_id} was cancelled")

    def put_file(self, name: str, path: Path, content_type: str = "application/octet-stream") -> str:
        key = self.key(name)
        self.storage.put_file(key, path, content_type=content_type)
        self._record(name, key, path.stat().st_size, content_type)
        return key

    def put_bytes(self, name: str, data: bytes, content_type: str = "application/octet-stream") -> str:
        key = self.key(name)
        self.storage.put_bytes(key, data, content_type=content_type)
        self._record(name, key, len(data), content_type)
        return key

    def _record(self, name: str, key: str, size: int, content_type: str) -> None:
        self.artifacts = [a for a in self.artifacts if a.key != key]
        self.artifacts.append(ArtifactOut(name, key, size, content_type))


class StageImpl(Protocol):
    name: str

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        """Shard parameters (JSON-able, deterministic for the same job)."""
        ...

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        """Do one shard's work; write outputs through ``ctx.put_*``; return a small JSON-able result."""
        ...
