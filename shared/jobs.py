"""Job lifecycle seen from the API: create, cancel, retry, and the views the API returns.

Everything here is database work plus outbox dispatch; nothing runs a stage.
Lock order everywhere (here and in ``workers/runtime``): job -> stage -> shard.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import bindparam, func, select, update
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session, sessionmaker

from shared import states
from shared.db import insert_or_get, transaction
from shared.dispatch import Dispatcher, flush_outbox
from shared.models import Artifact, Event, Job, Outbox, Shard, ShardExecution, Stage, utcnow
from shared.pipeline import stages_of


class JobNotFound(LookupError):
    pass


class JobConflict(RuntimeError):
    """The request is valid but not in the job's current state (e.g. retry of a running job)."""


def emit(session: Session, job_id: str, kind: str, **data: Any) -> None:
    """Record a state change for the events stream (committed with the change itself)."""
    session.add(Event(job_id=job_id, kind=kind, data=data))


def set_status(obj: Job | Stage | Shard, new: str) -> None:
    kind = "job" if isinstance(obj, Job) else "stage" if isinstance(obj, Stage) else "shard"
    states.check(kind, obj.status, new)
    obj.status = new


def lock_job(session: Session, job_id: str, tenant_id: str | None = None) -> Job:
    q = select(Job).where(Job.id == job_id).with_for_update(key_share=True)
    job = session.scalars(q).one_or_none()
    if job is None or (tenant_id is not None and job.tenant_id != tenant_id):
        raise JobNotFound(job_id)
    return job


@dataclass(frozen=True)
class Created:
    job_id: str
    created: bool


def create_job(
    factory: sessionmaker[Session],
    dispatcher: Dispatcher,
    *,
    tenant_id: str,
    demo_id: str | None,
    spec: dict[str, Any],
    pipeline: str = "wanda",
    idempotency_key: str | None = None,
) -> Created:
    """Insert a queued job with its stage rows and ask a worker to plan its first stage.

    Re-sending the same ``idempotency_key`` returns the first job; the same key with a different
    request raises :class:`JobConflict`.
    """
    defs = stages_of(pipeline, spec.get("stop_after"))
    if idempotency_key is not None:
        existing = _by_idempotency_key(factory, tenant_id, idempotency_key)
        if existing is not None:
            return _same_request(existing, demo_id, spec, pipeline)

    def insert(s: Session) -> tuple[str, int]:
        job = Job(
            tenant_id=tenant_id,
            demo_id=demo_id,
            spec=spec,
            pipeline=pipeline,
            idempotency_key=idempotency_key,
        )
        s.add(job)
        s.flush()
        for i, d in enumerate(defs):
            s.add(Stage(job_id=job.id, name=d.name, position=i, queue=d.queue))
        box = Outbox(kind="advance", ref_id=job.id, queue=defs[0].queue)
        s.add(box)
        emit(s, job.id, "job", status="queued")
        s.flush()
        return job.id, box.id

    def raced() -> Job | None:  # the same key raced in from a parallel request
        return None if idempotency_key is None else _by_idempotency_key(factory, tenant_id, idempotency_key)

    inserted, created = insert_or_get(factory, insert, raced)
    if not created:
        assert isinstance(inserted, Job)
        return _same_request(inserted, demo_id, spec, pipeline)
    assert isinstance(inserted, tuple)
    job_id, box_id = inserted
    flush_outbox(factory, dispatcher, [box_id])
    return Created(job_id, True)


def _by_idempotency_key(factory: sessionmaker[Session], tenant_id: str, key: str) -> Job | None:
    with factory() as s:
        return s.scalars(
            select(Job).where(Job.tenant_id == tenant_id, Job.idempotency_key == key)
        ).one_or_none()


def _same_request(job: Job, demo_id: str | None, spec: dict[str, Any], pipeline: str) -> Created:
    if job.demo_id != demo_id or job.spec != spec or job.pipeline != pipeline:
        raise JobConflict("this Idempotency-Key was already used for a different request; use a new key")
    return Created(job.id, False)


def cancel_job(factory: sessionmaker[Session], job_id: str, tenant_id: str | None = None) -> None:
    """Request cooperative cancellation. Shards not yet started are cancelled now; running ones stop at
    their next check, and the last one to stop moves the job to ``cancelled``."""
    with transaction(factory) as s:
        job = lock_job(s, job_id, tenant_id)
        if job.status in states.TERMINAL:
            if job.status == "cancelled":
                return
            raise JobConflict(f"job is already {job.status}; only queued or running jobs can be cancelled")
        job.cancel_requested = True
        s.execute(
            update(Shard)
            .where(Shard.job_id == job_id, Shard.status == "queued")
            .values(status="cancelled", finished_at=utcnow())
        )
        # locking the running shards' rows: a finisher that has flipped one but not committed is waited
        # for, and then not counted. It read cancel_requested before we committed, so only we can see
        # that it was the last (workers.runtime's finish takes no job lock)
        running = len(
            s.scalars(
                select(Shard.id).where(Shard.job_id == job_id, Shard.status == "running").with_for_update()
            ).all()
        )
        emit(s, job_id, "cancel_requested")
        if not running:
            finish_cancelled(s, job)


def finish_cancelled(s: Session, job: Job) -> None:
    """Move a job whose cancellation is complete (no shard running) and its open stages to ``cancelled``."""
    for stage in job.stages:
        if stage.status in ("pending", "running"):
            _recount(s, stage)
            set_status(stage, "cancelled")
            stage.finished_at = utcnow()
            emit(s, job.id, "stage", stage=stage.name, status="cancelled")
    set_status(job, "cancelled")
    job.finished_at = utcnow()
    emit(s, job.id, "job", status="cancelled")


def _recount(s: Session, stage: Stage) -> dict[str, int]:
    counts = dict(
        s.execute(
            select(Shard.status, func.count()).where(Shard.stage_id == stage.id).group_by(Shard.status)
        ).all()
    )
    stage.shards_done = counts.get("succeeded", 0)
    stage.shards_failed = counts.get("failed", 0)
    return {str(k): int(v) for k, v in counts.items()}


def retry_job(
    factory: sessionmaker[Session], dispatcher: Dispatcher, job_id: str, tenant_id: str | None = None
) -> int:
    """Re-run only the failed shards of a failed job (or re-plan a stage whose planning failed).
    Returns the number of shards re-queued."""
    with transaction(factory) as s:
        job = lock_job(s, job_id, tenant_id)
        if job.status != "failed":
            raise JobConflict(f"job is {job.status}; only failed jobs can be retried")
        if not any(stage.status == "failed" for stage in job.stages):
            # every stage ran and a verdict failed the job (e.g. planning accepted too few trajectories):
            # the same spec and seeds would generate the same data again
            raise JobConflict(
                f"nothing to retry: every stage ran, and {job.error}. A retry would generate the same data "
                "(same spec, same seeds); change the spec (e.g. planning.attempts_per_trajectory, "
                "scenes.placements_per_scene or seed) and submit a new job"
            )
        boxes: list[Outbox] = []
        for stage in job.stages:
            if stage.status != "failed":
                continue
            failed = list(
                s.scalars(select(Shard).where(Shard.stage_id == stage.id, Shard.status == "failed"))
            )
            if failed:
                for shard in failed:
                    set_status(shard, "queued")
                    shard.error, shard.attempts, shard.queued_at, shard.finished_at = None, 0, utcnow(), None
                    boxes.append(Outbox(kind="shard", ref_id=shard.id, queue=shard.queue))
                set_status(stage, "running")
                stage.shards_failed = 0
            else:
                set_status(stage, "pending")
                boxes.append(Outbox(kind="advance", ref_id=job.id, queue=stage.queue))
            stage.error, stage.finished_at = None, None
            emit(s, job.id, "stage", stage=stage.name, status=stage.status)
        set_status(job, "running")
        job.error, job.finished_at = None, None
        emit(s, job.id, "job", status="running", retried=True)
        s.add_all(boxes)
        s.flush()
        ids = [b.id for b in boxes]
        n = sum(1 for b in boxes if b.kind == "shard")
    flush_outbox(factory, dispatcher, ids)
    return n


# ---------------------------------------------------------------------------------------------- views


def _iso(t: datetime | None) -> str | None:
    return t.isoformat() if t else None


def stage_progress(stage: Any) -> float:
    if stage.status == "succeeded":
        return 1.0
    if stage.shards_total == 0:
        return 0.0
    return stage.shards_done / stage.shards_total


# the stage whose shards' data seconds are the job's generated data: rendered video, else planned trajectories
DATA_STAGES = ("render", "plan")


def stage_cost(stages: list[Any]) -> dict[str, Any]:
    """Cost so far from the stage roll-ups (rows or ``Stage`` objects with ``wall_s``/``cpu_s``/``gpu_s``/
    ``data_s``), with the data generated so far (:data:`DATA_STAGES`) and the hours per data-hour."""
    wall = sum(st.wall_s or 0.0 for st in stages)
    cpu = sum(st.cpu_s or 0.0 for st in stages)
    gpu = sum(st.gpu_s or 0.0 for st in stages)
    data_by_stage = {st.name: st.data_s or 0.0 for st in stages}
    data = next((data_by_stage[n] for n in DATA_STAGES if n in data_by_stage), 0.0)
    return {
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "core_hours": round(cpu / 3600, 6),
        "gpu_hours": round(gpu / 3600, 6),
        "data_s": round(data, 3),
        "core_hours_per_data_hour": round(cpu / data, 3) if data > 0 else None,
        "gpu_hours_per_data_hour": round(gpu / data, 3) if data > 0 else None,
        "by_stage": {
            st.name: {
                "shards": st.shards_done + st.shards_failed,
                "wall_s": round(st.wall_s or 0.0, 3),
                "cpu_s": round(st.cpu_s or 0.0, 3),
                "gpu_s": round(st.gpu_s or 0.0, 3),
                "data_s": round(st.data_s or 0.0, 3),
            }
            for st in stages
        },
    }


def job_view(s: Session, job: Job, *, with_cost: bool = True) -> dict[str, Any]:
    return _view(job, list(job.stages), with_cost=with_cost)


def _view(job: Any, stages: list[Any], *, with_cost: bool) -> dict[str, Any]:
    """The API's job body from a job and its stages (ORM objects or rows with the same fields)."""
    stage_views = [
        {
            "name": st.name,
            "queue": st.queue,
            "status": st.status,
            "shards_total": st.shards_total,
            "shards_done": st.shards_done,
            "shards_failed": st.shards_failed,
            "error": st.error,
            "started_at": _iso(st.started_at),
            "finished_at": _iso(st.finished_at),
        }
        for st in stages
    ]
    if job.status == "succeeded":
        progress = 1.0
    else:
        progress = sum(stage_progress(st) for st in stages) / len(stages) if stages else 0.0
    return {
        "id": job.id,
        "demo_id": job.demo_id,
        # a failed job with a failed stage re-runs it; one failed by a verdict over its output does not
        "retryable": job.status == "failed" and any(st.status == "failed" for st in stages),
        "pipeline": job.pipeline,
        "status": job.status,
        "cancel_requested": job.cancel_requested,
        "progress": round(progress, 4),
        "stages": stage_views,
        "error": job.error,
        "cost": stage_cost(stages) if with_cost else None,
        "spec": getattr(job, "spec", None),
        "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at),
    }


_STATUS = (
    select(
        Job.id,
        Job.tenant_id,
        Job.demo_id,
        Job.pipeline,
        Job.status,
        Job.cancel_requested,
        Job.error,
        Job.created_at,
        Job.started_at,
        Job.finished_at,
        Stage.name.label("st_name"),
        Stage.queue.label("st_queue"),
        Stage.status.label("st_status"),
        Stage.shards_total.label("st_total"),
        Stage.shards_done.label("st_done"),
        Stage.shards_failed.label("st_failed"),
        Stage.error.label("st_error"),
        Stage.started_at.label("st_started"),
        Stage.finished_at.label("st_finished"),
        Stage.wall_s.label("st_wall"),
        Stage.cpu_s.label("st_cpu"),
        Stage.gpu_s.label("st_gpu"),
        Stage.data_s.label("st_data"),
    )
    .outerjoin(Stage, Stage.job_id == Job.id)
    .where(Job.id == bindparam("job_id"))
    .order_by(Stage.position)
)
_SPEC = select(Job.spec).where(Job.id == bindparam("job_id"))


@dataclass(frozen=True)
class _StageRow:
    name: str
    queue: str
    status: str
    shards_total: int
    shards_done: int
    shards_failed: int
    error: str | None
    started_at: datetime | None
    finished_at: datetime | None
    wall_s: float
    cpu_s: float
    gpu_s: float
    data_s: float


def job_status(
    conn: Connection | Session, job_id: str, tenant_id: str | None = None, *, include_spec: bool = False
) -> dict[str, Any]:
    """:func:`job_view`'s body from one joined query on a plain connection: the path of every status poll.
    The spec is left out unless asked for (it is the bulk of the body and never changes)."""
    rows = conn.execute(_STATUS, {"job_id": job_id}).all()
    if not rows or (tenant_id is not None and rows[0].tenant_id != tenant_id):
        raise JobNotFound(job_id)
    job = rows[0]
    stages = [
        _StageRow(
            r.st_name,
            r.st_queue,
            r.st_status,
            r.st_total,
            r.st_done,
            r.st_failed,
            r.st_error,
            r.st_started,
            r.st_finished,
            r.st_wall,
            r.st_cpu,
            r.st_gpu,
            r.st_data,
        )
        for r in rows
        if r.st_name is not None
    ]
    view = _view(job, stages, with_cost=True)
    view["spec"] = conn.execute(_SPEC, {"job_id": job_id}).scalar() if include_spec else None
    if job.status == "failed":
        view["failures"] = failed_shards(conn, job_id)
    return view


def get_job(s: Session, job_id: str, tenant_id: str | None = None) -> Job:
    job = s.get(Job, job_id)
    if job is None or (tenant_id is not None and job.tenant_id != tenant_id):
        raise JobNotFound(job_id)
    return job


def list_artifacts(s: Session, job_id: str) -> list[Artifact]:
    return list(s.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.key)))


def failed_shards(s: Connection | Session, job_id: str) -> list[dict[str, Any]]:
    rows = s.execute(
        select(Shard.stage_name, Shard.position, Shard.error, Shard.attempts)
        .where(Shard.job_id == job_id, Shard.status == "failed")
        .order_by(Shard.stage_name, Shard.position)
    )
    return [
        {"stage": r.stage_name, "shard": r.position, "error": r.error, "attempts": r.attempts} for r in rows
    ]


def list_shards(
    s: Session,
    job_id: str,
    *,
    stage: str | None = None,
    status: str | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[dict[str, Any]], int]:
    """One page of a job's shards in (stage position, shard position) order, each with its executions
    (worker, fencing token, outcome) oldest first; returns the page and the number of matching shards."""
    where = [Shard.job_id == job_id]
    if stage is not None:
        where.append(Shard.stage_name == stage)
    if status is not None:
        where.append(Shard.status == status)
    total = int(s.scalar(select(func.count()).select_from(Shard).where(*where)) or 0)
    rows = list(
        s.scalars(
            select(Shard)
            .join(Stage, Stage.id == Shard.stage_id)
            .where(*where)
            .order_by(Stage.position, Shard.position)
            .limit(limit)
            .offset(offset)
        )
    )
    history: dict[str, list[dict[str, Any]]] = {r.id: [] for r in rows}
    if rows:
        for e in s.scalars(
            select(ShardExecution)
            .where(ShardExecution.shard_id.in_(list(history)))
            .order_by(ShardExecution.shard_id, ShardExecution.token)
        ):
            history[e.shard_id].append(
                {
                    "token": e.token,
                    "worker": e.worker,
                    "started_at": _iso(e.started_at),
                    "finished_at": _iso(e.finished_at),
                    "outcome": e.outcome,
                    "error": e.error,
                }
            )
    items = [
        {
            "stage": r.stage_name,
            "position": r.position,
            "queue": r.queue,
            "status": r.status,
            "attempts": r.attempts,
            "executions": r.executions,
            # the worker whose result was accepted once the shard ended, else the current claimant
            "worker": r.worker_host,
            "device": r.device,
            "error": r.error,
            "wall_s": r.wall_s,
            "cpu_s": r.cpu_s,
            "queued_at": _iso(r.queued_at),
            "started_at": _iso(r.started_at),
            "heartbeat_at": _iso(r.heartbeat_at),
            "finished_at": _iso(r.finished_at),
            "history": history[r.id],
        }
        for r in rows
    ]
    return items, total
