"""Legal status transitions of jobs, stages and shards (one table each, checked on every change)."""

from __future__ import annotations

from typing import Literal

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})

JOB: dict[str, frozenset[str]] = {
    "queued": frozenset({"running", "failed", "cancelled"}),
    "running": frozenset({"succeeded", "failed", "cancelled"}),
    "failed": frozenset({"running"}),  # retry
    "succeeded": frozenset(),
    "cancelled": frozenset(),
}
STAGE: dict[str, frozenset[str]] = {
    "pending": frozenset({"running", "succeeded", "failed", "cancelled"}),
    "running": frozenset({"succeeded", "failed", "cancelled"}),
    "failed": frozenset({"running", "pending"}),  # retry (re-plan when planning itself failed)
    "succeeded": frozenset(),
    "cancelled": frozenset(),
}
SHARD: dict[str, frozenset[str]] = {
    "queued": frozenset({"running", "cancelled"}),
    # running -> running: a redelivery after a worker died mid-shard; -> queued: transient error, retry later
    "running": frozenset({"running", "queued", "succeeded", "failed", "cancelled"}),
    "failed": frozenset({"queued"}),  # retry
    "succeeded": frozenset(),
    "cancelled": frozenset(),
}
TABLES = {"job": JOB, "stage": STAGE, "shard": SHARD}


class IllegalTransition(RuntimeError):
    """A status change the state machine does not allow (a bug, or a race we lost)."""


def check(kind: str, old: str, new: str) -> None:
    """Raise :class:`IllegalTransition` unless ``old -> new`` is legal for ``kind`` (job|stage|shard)."""
    if new not in TABLES[kind].get(old, frozenset()):
        raise IllegalTransition(f"{kind} cannot go from {old!r} to {new!r}")
