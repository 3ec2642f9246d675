"""Dispatch after commit: the outbox table and the senders that drain it.

A transaction that creates work inserts ``Outbox`` rows; after it commits,
:func:`flush_outbox` sends them and stamps ``sent_at``. A crash in between
leaves unsent rows that :func:`sweep` re-sends. Duplicate sends are harmless
(shards are idempotent), lost sends are not — hence this order.
"""

from __future__ import annotations

import logging
from datetime import datetime, timedelta
from typing import Protocol

from sqlalchemy import exists, or_, select, update
from sqlalchemy.orm import Session, aliased, sessionmaker

from shared.db import transaction
from shared.models import Event, Job, Outbox, Shard, ShardExecution, Stage, utcnow

log = logging.getLogger(__name__)


class Dispatcher(Protocol):
    def send(self, kind: str, ref_id: str, queue: str) -> None:
        """Deliver one message: ``kind`` is "shard" (ref = shard id) or "advance" (ref = job id)."""
        ...


def flush_outbox(factory: sessionmaker[Session], dispatcher: Dispatcher, ids: list[int]) -> int:
    """Send the given outbox rows (those still unsent) and mark them sent. Returns how many were sent."""
    if not ids:
        return 0
    with factory() as s:
        rows = s.execute(
            select(Outbox.id, Outbox.kind, Outbox.ref_id, Outbox.queue).where(
                Outbox.id.in_(ids), Outbox.sent_at.is_(None)
            )
        ).all()
    sent: list[int] = []
    try:
        send_many = getattr(dispatcher, "send_many", None)
        if send_many is not None and len(rows) > 1:
            send_many([(row.kind, row.ref_id, row.queue) for row in rows])
            sent = [row.id for row in rows]
        else:
            for row in rows:
                dispatcher.send(row.kind, row.ref_id, row.queue)
                sent.append(row.id)
    finally:
        if sent:
            with transaction(factory) as s:
                s.execute(update(Outbox).where(Outbox.id.in_(sent)).values(sent_at=utcnow()))
    return len(sent)


def sweep(
    factory: sessionmaker[Session],
    dispatcher: Dispatcher,
    *,
    outbox_age_s: float,
    stale_queued_s: float,
    stale_running_s: float,
) -> dict[str, int]:
    """Heal lost messages: re-send outbox rows unsent for ``outbox_age_s``; shards ``queued`` for longer
    than ``stale_queued_s`` (the broker lost the message, e.g. Redis restarted without persistence); and
    shards ``running`` whose heartbeat is older than ``stale_running_s`` (their worker died), which go
    back to ``queued`` first.

    A re-sent shard's ``queued_at`` is reset, so a long but healthy backlog gets at most one duplicate
    message per ``stale_queued_s``, and a lost shard waiting behind others is not re-sent again; duplicates
    are refused at the claim. A worker that was only frozen finds its lease gone at its next heartbeat."""
    now = utcnow()
    with factory() as s:
        old = list(
            s.scalars(
                select(Outbox.id).where(
                    Outbox.sent_at.is_(None), Outbox.created_at < now - timedelta(seconds=outbox_age_s)
                )
            )
        )
    resent = flush_outbox(factory, dispatcher, old)
    queued_cutoff = now - timedelta(seconds=stale_queued_s)
    running_cutoff = now - timedelta(seconds=stale_running_s)
    with transaction(factory) as s:
        # queued too long (the broker lost the message): stamp and re-send, once per stale period
        waiting = s.execute(
            update(Shard)
            .where(Shard.status == "queued", Shard.queued_at < queued_cutoff)
            .values(queued_at=now)
            .returning(Shard.id, Shard.queue)
        ).all()
        # running with a dead lease (the worker died or froze): queued again with a fresh deadline, so
        # it is re-sent once and not again while it waits in the queue; its execution is closed as lost
        lost = s.execute(
            update(Shard)
            .where(
                Shard.status == "running",
                or_(Shard.heartbeat_at.is_(None), Shard.heartbeat_at < running_cutoff),
            )
            .values(status="queued", queued_at=now)
            .returning(Shard.id, Shard.queue, Shard.job_id, Shard.stage_name, Shard.position)
        ).all()
        if lost:
            s.execute(
                update(ShardExecution)
                .where(
                    ShardExecution.shard_id.in_([r.id for r in lost]), ShardExecution.finished_at.is_(None)
                )
                .values(outcome="lost", finished_at=now)
            )
            for r in lost:
                s.add(
                    Event(
                        job_id=r.job_id,
                        kind="shard",
                        data={
                            "stage": r.stage_name,
                            "shard": r.position,
                            "status": "queued",
                            "reason": "lost",
                        },
                    )
                )
        boxes = [Outbox(kind="shard", ref_id=r.id, queue=r.queue) for r in (*waiting, *lost)]
        s.add_all(boxes)
        s.flush()
        box_ids = [b.id for b in boxes]
    requeued = flush_outbox(factory, dispatcher, box_ids)
    readvanced = _readvance_stuck_jobs(
        factory, dispatcher, now - timedelta(seconds=outbox_age_s), queued_cutoff
    )
    if resent or requeued or readvanced:
        log.warning(
            "sweep: re-sent %d outbox rows, %d stale shards, %d job advances", resent, requeued, readvanced
        )
    return {"outbox_resent": resent, "shards_resent": requeued, "jobs_readvanced": readvanced}


def _readvance_stuck_jobs(
    factory: sessionmaker[Session], dispatcher: Dispatcher, running_cutoff: datetime, queued_cutoff: datetime
) -> int:
    """Jobs that are not over but have no stage running are between stages: normally for milliseconds.
    So is a running stage with no open shard (its last finisher settles it right after its commit). If
    either stays so (the advance failed for good, the finisher died in between), ask again — advancing is
    idempotent, and settles such a stage."""
    running = aliased(Stage)
    no_stage_running = ~exists().where(running.job_id == Job.id, running.status == "running")
    open_shard = exists().where(Shard.stage_id == running.id, Shard.status.in_(("queued", "running")))
    unsettled = exists().where(running.job_id == Job.id, running.status == "running", ~open_shard)
    with factory() as s:
        rows = s.execute(
            select(Job.id, Stage.queue)
            .join(Stage, (Stage.job_id == Job.id) & (Stage.position == 0))
            .where(
                or_(no_stage_running, unsettled),
                or_(
                    (Job.status == "running") & (Job.updated_at < running_cutoff),
                    (Job.status == "queued") & (Job.created_at < queued_cutoff),
                ),
            )
        ).all()
    for job_id, queue in rows:
        dispatcher.send("advance", job_id, queue)
    return len(rows)
