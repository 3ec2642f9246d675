"""The shard engine shared by Celery workers and the embedded executor.

``advance_job`` plans the next stage of a job (fan-out); ``execute_shard`` claims one shard, runs its
stage function, records the result and — when it was the last shard of its stage — advances the job
(fan-in). Both are idempotent: a duplicate message finds the work done and does nothing.

Leases and fencing. A claim takes a shard that is ``queued``, or ``running`` with a heartbeat older than
``heartbeat_timeout_s`` (its worker is presumed dead); a ``running`` shard whose lease is alive is refused,
so two executions never run one shard at once. The claim bumps ``executions``, which is the execution's
fencing token: heartbeats, the re-queue after a transient error and the result commit all match on it,
and an execution whose token is no longer current stops at its next heartbeat and writes nothing. Its
outputs went to a staging prefix (``workers.stages.base``) that only the accepting transaction promotes,
with the shard's row locked under its token; a stage settles only once none of its shards is open, so
after that commit, and nothing under a settled stage changes afterwards. Every claim is a
``ShardExecution`` row (worker, token, outcome): the shard's visible history.
"""

from __future__ import annotations

import logging
import os
import resource
import socket
import threading
import time
import traceback
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import Float, Integer, Table, bindparam, delete, exists, func, insert, or_, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from shared import states
from shared.db import transaction
from shared.dispatch import Dispatcher, flush_outbox
from shared.jobs import _recount, emit, finish_cancelled, lock_job, set_status
from shared.models import Artifact, Demo, Event, Job, Outbox, Shard, ShardExecution, Stage, new_id, utcnow
from shared.settings import Settings
from shared.storage import Storage, StorageUnavailable
from workers.cache import MIB, WorkerCache
from workers.stages import get_stage
from workers.stages.base import (
    DemoRef,
    PlanContext,
    ShardCancelled,
    ShardContext,
    ShardLeaseLost,
    TransientError,
    staging_prefix,
)

log = logging.getLogger("wanda.runtime")
TRANSIENT = (TransientError, StorageUnavailable, ConnectionError, TimeoutError, OperationalError)


# The per-shard statements, built once, on the tables (Core), not the mapped classes: constructing a
# statement costs more than running it, and an ORM-enabled UPDATE also evaluates its WHERE clause against
# the session's objects, which was most of a zero-work shard's CPU.
_SHARDS = cast(Table, Shard.__table__)
_JOBS = cast(Table, Job.__table__)
_STAGES = cast(Table, Stage.__table__)
_EXECUTIONS = cast(Table, ShardExecution.__table__)
_ARTIFACTS = cast(Table, Artifact.__table__)
_EVENTS = cast(Table, Event.__table__)
_sh, _jb, _st, _ex = _SHARDS.c, _JOBS.c, _STAGES.c, _EXECUTIONS.c
_JOB_OVER = (
    exists()
    .where(_jb.id == _sh.job_id)
    .where(or_(_jb.cancel_requested.is_(True), _jb.status.in_(states.TERMINAL)))
)
# queued, or running under a lease that expired (its worker died and no sweeper re-queued it yet)
_CLAIMABLE = or_(
    _sh.status == "queued",
    (_sh.status == "running")
    & or_(_sh.heartbeat_at.is_(None), _sh.heartbeat_at < bindparam("lease_expired_before")),
)
CLAIM = (
    update(_SHARDS)
    .where(_sh.id == bindparam("shard_id"), _CLAIMABLE, ~_JOB_OVER)
    .values(
        status="running",
        attempts=_sh.attempts + 1,
        executions=_sh.executions + 1,
        started_at=bindparam("now"),
        heartbeat_at=bindparam("now"),
        worker_host=bindparam("host"),
    )
    .returning(_sh.job_id, _sh.stage_name, _sh.position, _sh.params, _sh.attempts, _sh.executions)
)
ADD_EXECUTION = insert(_EXECUTIONS)
# earlier executions still open when a later token claims: their worker died without a word
CLOSE_LOST = (
    update(_EXECUTIONS)
    .where(
        _ex.shard_id == bindparam("sid"),
        _ex.token < bindparam("tok"),
        _ex.finished_at.is_(None),
    )
    .values(outcome="lost", finished_at=bindparam("now"))
)
END_EXECUTION = (
    update(_EXECUTIONS)
    .where(_ex.shard_id == bindparam("sid"), _ex.token == bindparam("tok"))
    .values(outcome=bindparam("outcome"), error=bindparam("error"), finished_at=bindparam("now"))
)
_RUNNING_UNDER_TOKEN = (
    (_sh.id == bindparam("shard_id")) & (_sh.status == "running") & (_sh.executions == bindparam("token"))
)
HEARTBEAT = update(_SHARDS).where(_RUNNING_UNDER_TOKEN).values(heartbeat_at=bindparam("now"))
JOB_CANCEL_REQUESTED = select(_jb.cancel_requested).where(_jb.id == bindparam("job_id"))
REQUEUE = (
    update(_SHARDS)
    .where(_RUNNING_UNDER_TOKEN)
    .values(status="queued", error=bindparam("error"), queued_at=bindparam("now"))
)
CANCEL_IF_QUEUED = (
    update(_SHARDS)
    .where(_sh.id == bindparam("shard_id"), _sh.status == "queued")
    .values(status="cancelled", finished_at=bindparam("now"))
)
JOB_INFO = select(_jb.spec, _jb.demo_id).where(_jb.id == bindparam("job_id"))
END_SHARD = (
    update(_SHARDS)
    .where(_RUNNING_UNDER_TOKEN)
    .values(
        status=bindparam("status"),
        worker_host=bindparam("host"),
        result=bindparam("result"),
        error=bindparam("error"),
        wall_s=bindparam("wall_s"),
        cpu_s=bindparam("cpu_s"),
        device=bindparam("device"),
        finished_at=bindparam("now"),
    )
    .returning(_sh.stage_id)
)
COUNT_STAGE = (
    update(_STAGES)
    .where(_st.id == bindparam("stage_id"))
    .values(
        shards_done=_st.shards_done + bindparam("done", type_=Integer),
        shards_failed=_st.shards_failed + bindparam("failed", type_=Integer),
        wall_s=_st.wall_s + bindparam("add_wall_s", type_=Float),
        cpu_s=_st.cpu_s + bindparam("add_cpu_s", type_=Float),
        gpu_s=_st.gpu_s + bindparam("add_gpu_s", type_=Float),
        data_s=_st.data_s + bindparam("add_data_s", type_=Float),
    )
    .returning(
        _st.name,
        _st.status,
        _st.shards_total,
        _st.shards_done,
        _st.shards_failed,
        select(_jb.cancel_requested).where(_jb.id == _st.job_id).scalar_subquery().label("cancel_requested"),
    )
)
DROP_ARTIFACTS = delete(_ARTIFACTS).where(_ARTIFACTS.c.key.in_(bindparam("keys", expanding=True)))
ADD_ARTIFACT = insert(_ARTIFACTS)
ADD_EVENT = insert(_EVENTS)


@dataclass(frozen=True)
class _Counted:
    all_ended: bool  # the stage's counters say every shard ended (this one was the last)
    cancel_requested: bool


@dataclass(frozen=True)
class Outcome:
    status: str  # succeeded | failed | cancelled | skipped | retry
    retry_in: float | None = None
    error: str | None = None


def worker_identity() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _children_cpu_s() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return children.ru_utime + children.ru_stime


@dataclass
class _CpuStart:
    thread_s: float
    process_s: float
    starts: int  # shards started in this process before this one
    solo: bool  # no other shard was running in this process when this one started
    elapsed: float | None = None


class _ShardCpuClock:
    """CPU seconds of one shard. A shard that had its process to itself (a Celery prefork pool process,
    or ``wanda run`` one shard at a time) is charged the process's CPU time: that counts the rasterizer's
    numba and torch threads, which the calling thread's own clock misses. Shards that overlapped in one
    process (the embedded executor's threads) are charged their own thread's time, which undercounts
    worker threads but never double-counts. Finished child processes are counted either way."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running = 0
        self._starts = 0

    def start(self) -> _CpuStart:
        with self._lock:
            token = _CpuStart(time.thread_time(), time.process_time(), self._starts, solo=self._running == 0)
            self._running += 1
            self._starts += 1
        token.process_s += _children_cpu_s()
        token.thread_s += _children_cpu_s()
        return token

    def stop(self, token: _CpuStart) -> float:
        """CPU seconds since ``start`` (idempotent: a second call returns the first answer)."""
        with self._lock:
            if token.elapsed is not None:
                return token.elapsed
            self._running -= 1
            alone = token.solo and self._starts == token.starts + 1
        children = _children_cpu_s()
        if alone:
            token.elapsed = time.process_time() + children - token.process_s
        else:
            token.elapsed = time.thread_time() + children - token.thread_s
        return token.elapsed


_CPU_CLOCK = _ShardCpuClock()


def _data_seconds(result: dict[str, Any] | None) -> float:
    """A shard result's ``data_s`` (seconds of data it generated); 0 when missing or not a number."""
    value = (result or {}).get("data_s")
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else 0.0


class Runtime:
    def __init__(
        self, factory: sessionmaker[Session], storage: Storage, dispatcher: Dispatcher, settings: Settings
    ):
        self.factory = factory
        self.storage = storage
        self.dispatcher = dispatcher
        self.settings = settings
        self.heartbeat_s = settings.heartbeat_s
        self._job_cache: dict[str, tuple[dict[str, Any], DemoRef | None]] = {}
        # built worlds kept between this process's shards (a prefork child has its own)
        self.cache = WorkerCache(settings.worker_cache_mb * MIB)

    # ------------------------------------------------------------------------------------ fan-out

    def advance_job(self, job_id: str) -> None:
        """Plan the job's next pending stage and dispatch its shards; finish the job when none is left."""
        with transaction(self.factory) as s:
            job = s.scalars(select(Job).where(Job.id == job_id).with_for_update(key_share=True)).one_or_none()
            if job is None or job.status in states.TERMINAL:
                return
            if job.cancel_requested:
                if not s.scalar(
                    select(func.count()).where(Shard.job_id == job_id, Shard.status == "running")
                ):
                    finish_cancelled(s, job)
                return
            t0 = time.perf_counter()
            settled: list[str] = []
            ids = self._plan_next(s, job, settled)
            planned = time.perf_counter()
        committed = time.perf_counter()
        for name in settled:  # what its executions staged goes, as the finisher would have dropped it
            self._drop_staging_of(staging_prefix(job_id, name))
        flush_outbox(self.factory, self.dispatcher, ids)
        if ids:
            log.info(
                "job %s: planned %d shard(s) in %.0f ms, committed in %.0f ms, dispatched in %.0f ms",
                job_id,
                len(ids),
                (planned - t0) * 1e3,
                (committed - planned) * 1e3,
                (time.perf_counter() - committed) * 1e3,
            )

    def _plan_next(self, s: Session, job: Job, settled: list[str]) -> list[int]:
        """Plan the first pending stage (its shard rows and their outbox rows, in bulk); returns the outbox
        ids to send after commit. Finishes the job when no stage is left. Stages it found ended but
        unsettled (it settles them) are added to ``settled``."""
        for stage in job.stages:
            if stage.status == "succeeded":
                continue
            if stage.status == "running":
                # a duplicate advance, or the sweeper's for a stage whose last finisher died between its
                # shard's commit and the stage's settling (``_finish``): settle it here then
                advance, closed = self._settle_ended(s, job, stage)
                if closed:
                    log.warning("job %s: stage %s had ended unsettled; settled it", job.id, stage.name)
                    settled.append(stage.name)
                if not advance:
                    return []
                continue
            if stage.status != "pending":
                return []  # failed/cancelled: nothing to plan
            if job.status == "queued":
                set_status(job, "running")
                job.started_at = utcnow()
                emit(s, job.id, "job", status="running")
            impl = get_stage(stage.name)
            try:
                shard_params = impl.plan(self._plan_context(s, job))
            except TRANSIENT:
                raise  # roll back; the advance message is retried (and the sweeper re-sends it)
            except Exception as exc:
                log.exception("planning %s of job %s failed", stage.name, job.id)
                self._fail_stage(s, job, stage, f"planning {stage.name} failed: {_describe(exc)}")
                return []
            stage.started_at = utcnow()
            stage.shards_total = len(shard_params)
            if not shard_params:
                set_status(stage, "succeeded")
                stage.finished_at = stage.started_at
                emit(s, job.id, "stage", stage=stage.name, status="succeeded", shards_total=0)
                continue
            set_status(stage, "running")
            emit(s, job.id, "stage", stage=stage.name, status="running", shards_total=len(shard_params))
            now = utcnow()
            shard_rows = [
                {
                    "id": new_id(),
                    "stage_id": stage.id,
                    "job_id": job.id,
                    "stage_name": stage.name,
                    "position": i,
                    "queue": stage.queue,
                    "params": params,
                    "status": "queued",
                    "queued_at": now,
                }
                for i, params in enumerate(shard_params)
            ]
            s.flush()  # the stage/job changes above go first
            s.execute(insert(Shard), shard_rows)
            box_ids = s.scalars(
                insert(Outbox).returning(Outbox.id, sort_by_parameter_order=True),
                [
                    {"kind": "shard", "ref_id": r["id"], "queue": stage.queue, "created_at": now}
                    for r in shard_rows
                ],
            ).all()
            return list(box_ids)
        failure = self._verdict(s, job)
        job.finished_at = utcnow()
        if failure is not None:
            log.warning("job %s ends failed: %s", job.id, failure)
            set_status(job, "failed")
            job.error = failure
            emit(s, job.id, "job", status="failed", error=failure)
            return []
        set_status(job, "succeeded")
        emit(s, job.id, "job", status="succeeded")
        return []

    def _verdict(self, s: Session, job: Job) -> str | None:
        """Every stage ran: the first verdict of a stage that judges the job's output (``verdict`` on its
        implementation, e.g. plan's ``min_accepted``) that says it failed, or None. Judged at the end, not
        when the stage settles, so the report still renders what was generated and why it fell short."""
        judges = [j for st in job.stages if (j := getattr(get_stage(st.name), "verdict", None)) is not None]
        if not judges:
            return None
        ctx = self._plan_context(s, job)
        for judge in judges:
            if (failure := judge(ctx)) is not None:
                return str(failure)
        return None

    def _plan_context(self, s: Session, job: Job) -> PlanContext:
        results: dict[str, list[dict[str, Any]]] = {}
        shards: dict[str, list[dict[str, Any]]] = {}
        for stage in job.stages:
            if stage.status == "succeeded":
                rows = s.execute(
                    select(
                        Shard.result,
                        Shard.position,
                        Shard.status,
                        Shard.attempts,
                        Shard.executions,
                        Shard.wall_s,
                        Shard.cpu_s,
                        Shard.device,
                        Shard.worker_host,
                        Shard.error,
                    )
                    .where(Shard.stage_id == stage.id)
                    .order_by(Shard.position)
                ).all()
                results[stage.name] = [r.result or {} for r in rows]
                shards[stage.name] = [
                    {
                        "position": r.position,
                        "status": r.status,
                        "attempts": r.attempts,
                        "executions": r.executions,
                        "wall_s": r.wall_s or 0.0,
                        "cpu_s": r.cpu_s or 0.0,
                        "device": r.device or "cpu",
                        "worker": r.worker_host,
                        "error": r.error,
                    }
                    for r in rows
                ]
        return PlanContext(job.id, job.spec, self._demo_ref(s, job.demo_id), self.storage, results, shards)

    @staticmethod
    def _demo_ref(s: Session, demo_id: str | None) -> DemoRef | None:
        if demo_id is None:
            return None
        demo = s.get(Demo, demo_id)
        return DemoRef(demo.id, demo.storage_key, demo.sha256) if demo else None

    def _fail_stage(self, s: Session, job: Job, stage: Stage, message: str) -> None:
        set_status(stage, "failed")
        stage.error = message
        stage.finished_at = utcnow()
        set_status(job, "failed")
        job.error = message
        job.finished_at = utcnow()
        emit(s, job.id, "stage", stage=stage.name, status="failed", error=message)
        emit(s, job.id, "job", status="failed", error=message)

    # ------------------------------------------------------------------------------------ shards

    def execute_shard(self, shard_id: str) -> Outcome:
        """Run one shard at most once to success; safe to call again for the same shard."""
        claim = self._claim(shard_id)
        if isinstance(claim, Outcome):
            return claim
        ctx, params, attempts = claim
        impl = get_stage(ctx.stage)
        stop_heartbeat = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(shard_id, ctx, stop_heartbeat), daemon=True)
        beat.start()
        wall0, cpu0 = time.perf_counter(), _CPU_CLOCK.start()
        result: dict[str, Any] | None = None
        error: str | None = None
        try:
            result = impl.run(ctx, params)
            status = "succeeded"
        except ShardLeaseLost as exc:
            log.warning("shard %s/%s#%d: %s; stopping", ctx.job_id, ctx.stage, ctx.position, exc)
            status, error = "cancelled", str(exc)
        except ShardCancelled:
            status, error = "cancelled", "cancelled"
        except TRANSIENT as exc:
            message = _describe(exc)
            _CPU_CLOCK.stop(cpu0)
            stop_heartbeat.set()
            return self._retry_or_fail(shard_id, ctx, attempts, message, wall0, cpu0)
        except Exception as exc:
            log.error(
                "shard %s/%s#%d failed:\n%s", ctx.job_id, ctx.stage, ctx.position, traceback.format_exc()
            )
            status, error = "failed", _describe(exc)
        finally:
            stop_heartbeat.set()
        try:
            return self._finish(shard_id, ctx, status, wall0, cpu0, result=result, error=error)
        except TRANSIENT as exc:  # the database or the store blipped while recording: retry the shard
            return self._retry_or_fail(shard_id, ctx, attempts, _describe(exc), wall0, cpu0)
        except Exception as exc:  # a bug in recording must not leave the shard "running" forever
            log.exception("recording shard %s/%s#%d failed", ctx.job_id, ctx.stage, ctx.position)
            message = f"internal error while recording the shard's result: {_describe(exc)}"
            return self._finish(shard_id, ctx, "failed", wall0, cpu0, error=message)

    def _retry_or_fail(
        self, shard_id: str, ctx: ShardContext, attempts: int, message: str, wall0: float, cpu0: _CpuStart
    ) -> Outcome:
        """A transient error: re-queue the shard for a retry with backoff, or fail it once retries are
        spent. Re-queueing matches on the token, so a fenced execution changes nothing."""
        if attempts <= self.settings.shard_max_retries:
            delay = self.settings.shard_retry_backoff_s * 2 ** (attempts - 1)
            log.warning(
                "shard %s/%s#%d transient error (attempt %d), retry in %.1fs: %s",
                ctx.job_id,
                ctx.stage,
                ctx.position,
                attempts,
                delay,
                message,
            )
            self._requeue(shard_id, ctx, message)
            self._drop_staging(ctx)
            return Outcome("retry", retry_in=delay, error=message)
        return self._finish(
            shard_id, ctx, "failed", wall0, cpu0, error=f"gave up after {attempts} attempts: {message}"
        )

    def _claim(self, shard_id: str) -> Outcome | tuple[ShardContext, dict[str, Any], int]:
        """Mark the shard running under a new token and record the execution (the hot path of every
        shard). A shard already finished, running under a live lease, or whose job is cancelled or over,
        is not run: a queued one of a cancelled job becomes cancelled."""
        now = utcnow()
        host = worker_identity()
        expired_before = now - timedelta(seconds=self.settings.heartbeat_timeout_s)
        with transaction(self.factory) as s:
            row = s.execute(
                CLAIM,
                {"shard_id": shard_id, "now": now, "host": host, "lease_expired_before": expired_before},
            ).one_or_none()
            if row is None:
                cancelled = s.execute(CANCEL_IF_QUEUED, {"shard_id": shard_id, "now": now}).rowcount  # type: ignore[attr-defined]
                return Outcome("cancelled" if cancelled else "skipped")
            token = int(row.executions)
            if token > 1:
                s.execute(CLOSE_LOST, {"sid": shard_id, "tok": token, "now": now})
            s.execute(
                ADD_EXECUTION,
                {
                    "shard_id": shard_id,
                    "job_id": row.job_id,
                    "token": token,
                    "worker": host,
                    "started_at": now,
                },
            )
            spec, demo = self._job_info(s, row.job_id)
        ctx = ShardContext(
            job_id=row.job_id,
            stage=row.stage_name,
            position=row.position,
            spec=spec,
            demo=demo,
            storage=self.storage,
            scratch=self.settings.resolved_scratch_dir(),
            token=token,
            cache=self.cache,
        )
        return ctx, dict(row.params), int(row.attempts)

    def _job_info(self, s: Session, job_id: str) -> tuple[dict[str, Any], DemoRef | None]:
        """A job's spec and demo never change after creation: cache them per process."""
        hit = self._job_cache.get(job_id)
        if hit is None:
            job = s.execute(JOB_INFO, {"job_id": job_id}).one()
            hit = (job.spec, self._demo_ref(s, job.demo_id))
            if len(self._job_cache) > 256:
                self._job_cache.clear()
            self._job_cache[job_id] = hit
        return hit

    def _heartbeat(self, shard_id: str, ctx: ShardContext, stop: threading.Event) -> None:
        """Renew the lease every ``heartbeat_s``; a beat that matches no row means another token holds the
        shard (or it was re-queued): the execution is fenced and stops at its next check or write."""
        # autocommit: each statement commits on the server as it runs. In a transaction, a worker frozen
        # (SIGSTOP, a paused VM) between the beat and its commit kept the shard's row locked, and the
        # sweeper's re-queue and the next worker's claim waited on that lock until it woke
        engine = self.factory.kw["bind"]
        while not stop.wait(self.heartbeat_s):
            try:
                with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
                    args = {"shard_id": shard_id, "token": ctx.token, "now": utcnow()}
                    beat = conn.execute(HEARTBEAT, args)
                    if not beat.rowcount:
                        ctx.lease_lost.set()
                        log.warning(
                            "shard %s/%s#%d: execution %s lost its lease; it will write nothing",
                            ctx.job_id,
                            ctx.stage,
                            ctx.position,
                            ctx.token,
                        )
                        return
                    if conn.scalar(JOB_CANCEL_REQUESTED, {"job_id": ctx.job_id}):
                        ctx.cancelled.set()
            except Exception:  # a missed beat is harmless; the next one tries again
                log.debug("heartbeat failed", exc_info=True)

    def _requeue(self, shard_id: str, ctx: ShardContext, message: str) -> None:
        now = utcnow()
        with transaction(self.factory) as s:
            requeued = s.execute(
                REQUEUE,
                {
                    "shard_id": shard_id,
                    "token": ctx.token,
                    "error": f"retrying after transient error: {message}",
                    "now": now,
                },
            ).rowcount  # type: ignore[attr-defined]
            s.execute(
                END_EXECUTION,
                {
                    "sid": shard_id,
                    "tok": ctx.token,
                    "outcome": "retry" if requeued else "superseded",
                    "error": message,
                    "now": now,
                },
            )

    def _drop_staging(self, ctx: ShardContext, *, whole_stage: bool = False) -> None:
        """Best effort: remove this execution's staged outputs, or (once the stage settled) what every
        execution of the stage staged, killed ones' included."""
        if ctx.token is None:
            return
        self._drop_staging_of(
            staging_prefix(ctx.job_id, ctx.stage)
            if whole_stage
            else staging_prefix(ctx.job_id, ctx.stage, ctx.position, ctx.token)
        )

    def _drop_staging_of(self, prefix: str) -> None:
        try:
            self.storage.delete_prefix(prefix)
        except Exception:
            log.warning("could not clean the staging %s", prefix)

    def _promote(self, ctx: ShardContext) -> None:
        """Move the accepted execution's staged outputs to their final keys (inside the accepting
        transaction: the shard's row is updated under this token, so no other token can commit)."""
        for staged in ctx.staged:
            if staged.staged_key != staged.artifact.key:
                self.storage.move(staged.staged_key, staged.artifact.key)

    def _finish(
        self,
        shard_id: str,
        ctx: ShardContext,
        status: str,
        wall0: float,
        cpu0: _CpuStart,
        result: dict[str, Any] | None = None,
        error: str | None = None,
    ) -> Outcome:
        """Record the shard's end and, if it was the last open shard of its stage, settle the stage.

        Two transactions. The first, on every shard, takes no job lock: flip the shard from running under
        this execution's token (a newer token, or a duplicate that finished first, wins; we then write
        nothing), promote the staged outputs, and bump the stage's counters last, so the stage row, the
        one row all of a stage's finishers write, is locked only for that statement, the shard's event
        and the commit. The second runs only for the shard that ended the stage, or when the job is
        cancelling: under the job lock (order job -> stage -> shard) it recounts and settles
        (:meth:`_settle_stage`). A worker that dies between the two leaves a running stage with no open
        shard, which the sweeper re-advances (``shared.dispatch``) and :meth:`advance_job` settles."""
        states.check("shard", "running", status)
        wall, cpu = time.perf_counter() - wall0, _CPU_CLOCK.stop(cpu0)
        now = utcnow()
        with transaction(self.factory) as s:
            row = s.execute(
                END_SHARD,
                {
                    "shard_id": shard_id,
                    "token": ctx.token,
                    "host": worker_identity(),
                    "status": status,
                    "result": result,
                    "error": error,
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "device": ctx.device,
                    "now": now,
                },
            ).one_or_none()
            s.execute(
                END_EXECUTION,
                {
                    "sid": shard_id,
                    "tok": ctx.token,
                    "outcome": status if row is not None else "superseded",
                    "error": error,
                    "now": now,
                },
            )
            if row is not None:
                if status == "succeeded":
                    self._promote(ctx)
                    self._record_artifacts(s, ctx, now)
                counted = self._count(s, ctx, row.stage_id, status, result, error, wall, cpu, now)
        if row is None:  # a newer execution holds the shard, or a duplicate finished first
            log.warning(
                "shard %s/%s#%d: execution %s was superseded; its outputs are discarded",
                ctx.job_id,
                ctx.stage,
                ctx.position,
                ctx.token,
            )
            self._drop_staging(ctx)
            return Outcome("skipped")
        box_id, closed = None, False
        if counted.all_ended or counted.cancel_requested or status == "cancelled":
            box_id, closed = self._settle_stage(ctx.job_id, row.stage_id)
        if box_id is not None:  # the next stage first: the clean-up below is off the job's critical path
            self.advance_job(ctx.job_id)
            with transaction(self.factory) as s:
                s.execute(update(Outbox).where(Outbox.id == box_id).values(sent_at=utcnow()))
        if closed:  # the stage is settled: what any of its executions staged (killed ones' too) goes;
            # on a local store that is a walk over every shard's emptied folders (0.3 s for 400 shards)
            self._drop_staging(ctx, whole_stage=True)
        elif status != "succeeded":
            self._drop_staging(ctx)
        return Outcome(status, error=error)

    @staticmethod
    def _record_artifacts(s: Session, ctx: ShardContext, now: datetime) -> None:
        """The accepted execution's artifact rows (replacing an earlier accepted run's)."""
        if not ctx.artifacts:
            return
        s.execute(DROP_ARTIFACTS, {"keys": [a.key for a in ctx.artifacts]})
        s.execute(
            ADD_ARTIFACT,
            [
                {
                    "id": new_id(),
                    "job_id": ctx.job_id,
                    "stage_name": ctx.stage,
                    "shard_position": ctx.position,
                    "name": a.name,
                    "key": a.key,
                    "size_bytes": a.size_bytes,
                    "content_type": a.content_type,
                    "created_at": now,
                }
                for a in ctx.artifacts
            ],
        )

    def _count(
        self,
        s: Session,
        ctx: ShardContext,
        stage_id: str,
        status: str,
        result: dict[str, Any] | None,
        error: str | None,
        wall: float,
        cpu: float,
        now: datetime,
    ) -> _Counted:
        """Record the shard event and bump the stage's counters and cost (the last statements before the
        commit: they lock the stage row). Whether the job is cancelling is read here, after this shard's
        row was locked: a cancel either committed before (we see it and settle) or counts this shard's
        row, which it locks, only once we committed (``shared.jobs.cancel_job``), so one side finishes it."""
        st = s.execute(
            COUNT_STAGE,
            {
                "stage_id": stage_id,
                "done": int(status == "succeeded"),
                "failed": int(status == "failed"),
                "add_wall_s": wall,
                "add_cpu_s": cpu,
                "add_gpu_s": wall if ctx.device.startswith("cuda") else 0.0,
                "add_data_s": _data_seconds(result) if status == "succeeded" else 0.0,
            },
        ).one()
        s.execute(
            ADD_EVENT,
            {
                "job_id": ctx.job_id,
                "kind": "shard",
                "created_at": now,
                "data": {
                    "stage": st.name,
                    "shard": ctx.position,
                    "status": status,
                    "error": error,
                    "execution": ctx.token,
                    "shards_done": st.shards_done,
                    "shards_failed": st.shards_failed,
                    "shards_total": st.shards_total,
                },
            },
        )
        return _Counted(
            all_ended=st.shards_done + st.shards_failed >= st.shards_total,
            cancel_requested=bool(st.cancel_requested),
        )

    def _settle_stage(self, job_id: str, stage_id: str) -> tuple[int | None, bool]:
        """Under the job lock: settle the stage if none of its shards is open, or finish a cancelled job
        whose last shard stopped. Idempotent (a second caller finds the stage settled). Returns (the
        advance outbox id when the next stage may start, the stage has no open shard left)."""
        with transaction(self.factory) as s:
            job = lock_job(s, job_id)
            stage = s.get(Stage, stage_id)
            assert stage is not None
            advance, closed = self._settle_ended(s, job, stage)
            if not advance:
                return None, closed
            box = Outbox(kind="advance", ref_id=job_id, queue="cpu")
            s.add(box)
            s.flush()
            return box.id, True

    def _settle_ended(self, s: Session, job: Job, stage: Stage) -> tuple[bool, bool]:
        """With the job locked: settle ``stage`` if none of its shards is open, or finish a cancelled job
        whose last shard stopped. Returns (the next stage may start, the stage has no open shard left)."""
        counts = _recount(s, stage)
        if counts.get("queued", 0) + counts.get("running", 0):
            return False, False
        if stage.status == "running" and self._settle(s, job, stage, counts):
            return True, True
        if job.cancel_requested and job.status not in states.TERMINAL:
            finish_cancelled(s, job)
        return False, True

    def _settle(self, s: Session, job: Job, stage: Stage, counts: dict[str, int]) -> bool:
        """All shards of ``stage`` are terminal: close the stage; True when the next stage may start."""
        if job.cancel_requested or counts.get("cancelled", 0):
            finish_cancelled(s, job)
            return False
        if counts.get("failed", 0):
            first = s.scalars(
                select(Shard)
                .where(Shard.stage_id == stage.id, Shard.status == "failed")
                .order_by(Shard.position)
                .limit(1)
            ).one()
            n = counts["failed"]
            self._fail_stage(
                s,
                job,
                stage,
                f"{n} of {stage.shards_total} {stage.name} shard(s) failed; "
                f"first: shard {first.position}: {first.error}",
            )
            return False
        set_status(stage, "succeeded")
        stage.finished_at = utcnow()
        emit(s, job.id, "stage", stage=stage.name, status="succeeded")
        return True


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return f"{type(exc).__name__}: {text}"[:4000]
