"""Job machinery without a broker: the state machine, the in-process executor, cancel/retry, and the
sweeper that heals lost messages (SQLite + local storage, the same runtime Celery workers use)."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update

from shared import states
from shared.context import AppContext
from shared.dispatch import flush_outbox, sweep
from shared.jobs import JobConflict, cancel_job, create_job, get_job, job_status, retry_job
from shared.models import Job, Outbox, Shard, Tenant, utcnow
from tests.conftest import embedded_settings
from workers.embedded import InProcessExecutor, embedded_context


class Recorder:
    """A dispatcher that only remembers: messages 'lost' until a test delivers them."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, str, str]] = []

    def send(self, kind: str, ref_id: str, queue: str) -> None:
        self.sent.append((kind, ref_id, queue))


@pytest.fixture
def env(tmp_path: Path) -> tuple[AppContext, InProcessExecutor, str]:
    ctx, executor = embedded_context(embedded_settings(tmp_path / "home", heartbeat_s=0.2))
    with ctx.factory() as s, s.begin():
        t = Tenant(name="t")
        s.add(t)
        s.flush()
        tenant_id = t.id
    return ctx, executor, tenant_id


def _run(ctx: AppContext, executor: InProcessExecutor, job_id: str) -> Job:
    def over() -> bool:
        with ctx.factory() as s:
            return get_job(s, job_id).status in states.TERMINAL

    executor.run_until(over, poll_s=0.05)
    with ctx.factory() as s:
        return get_job(s, job_id)


@pytest.mark.parametrize(
    "kind,old,new",
    [
        ("job", "succeeded", "running"),
        ("shard", "queued", "succeeded"),
        ("stage", "cancelled", "running"),
        ("job", "queued", "succeeded"),
    ],
)
def test_illegal_transitions_are_refused(kind: str, old: str, new: str) -> None:
    with pytest.raises(states.IllegalTransition, match=f"{old!r} to {new!r}"):
        states.check(kind, old, new)


def test_every_status_has_a_row() -> None:
    for table in states.TABLES.values():
        for targets in table.values():
            assert targets <= set(table), targets


def test_two_stage_job_runs_in_process(env: tuple[AppContext, InProcessExecutor, str]) -> None:
    ctx, executor, tenant = env
    job_id = create_job(
        ctx.factory,
        executor,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 7, "work_ms": 5},
    ).job_id
    job = _run(ctx, executor, job_id)
    assert job.status == "succeeded"
    with ctx.factory() as s:
        view = job_status(s.connection(), job_id)
    assert [(st["name"], st["shards_done"], st["shards_total"]) for st in view["stages"]] == [
        ("synthetic_work", 7, 7),
        ("synthetic_gather", 1, 1),
    ]
    assert view["progress"] == 1.0
    assert view["cost"]["by_stage"]["synthetic_work"]["wall_s"] >= 7 * 0.005


def test_transient_error_is_retried_with_backoff(env: tuple[AppContext, InProcessExecutor, str]) -> None:
    ctx, executor, tenant = env
    job_id = create_job(
        ctx.factory,
        executor,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 3, "work_ms": 1, "flaky_positions": [1]},
    ).job_id
    assert _run(ctx, executor, job_id).status == "succeeded"
    with ctx.factory() as s:
        attempts = dict(
            s.execute(
                select(Shard.position, Shard.attempts).where(
                    Shard.job_id == job_id, Shard.stage_name == "synthetic_work"
                )
            ).all()
        )
    assert attempts == {0: 1, 1: 2, 2: 1}


def test_failure_then_retry_reruns_only_the_failed_shard(
    env: tuple[AppContext, InProcessExecutor, str],
) -> None:
    ctx, executor, tenant = env
    job_id = create_job(
        ctx.factory,
        executor,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 4, "work_ms": 1, "fail_once_positions": [2]},
    ).job_id
    job = _run(ctx, executor, job_id)
    assert job.status == "failed" and job.error is not None and "shard 2" in job.error
    with pytest.raises(JobConflict):
        cancel_job(ctx.factory, job_id)
    assert retry_job(ctx.factory, executor, job_id) == 1
    assert _run(ctx, executor, job_id).status == "succeeded"
    with ctx.factory() as s:
        runs = [
            r
            for (r,) in s.execute(
                select(Shard.executions)
                .where(Shard.job_id == job_id, Shard.stage_name == "synthetic_work")
                .order_by(Shard.position)
            )
        ]
    assert runs == [1, 1, 2, 1]
    with pytest.raises(JobConflict):
        retry_job(ctx.factory, executor, job_id)


def test_cancel_before_start_ends_cancelled(env: tuple[AppContext, InProcessExecutor, str]) -> None:
    ctx, _, tenant = env
    recorder = Recorder()
    job_id = create_job(
        ctx.factory, recorder, tenant_id=tenant, demo_id=None, pipeline="synthetic", spec={"shards": 3}
    ).job_id
    cancel_job(ctx.factory, job_id)
    with ctx.factory() as s:
        job = get_job(s, job_id)
        assert job.status == "cancelled"
        assert [st.status for st in job.stages] == ["cancelled", "cancelled"]
    cancel_job(ctx.factory, job_id)  # idempotent


def test_idempotency_key(env: tuple[AppContext, InProcessExecutor, str]) -> None:
    ctx, _, tenant = env
    r = Recorder()
    a = create_job(
        ctx.factory,
        r,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 1},
        idempotency_key="k1",
    )
    b = create_job(
        ctx.factory,
        r,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 1},
        idempotency_key="k1",
    )
    assert (a.job_id, a.created, b.created) == (b.job_id, True, False)
    with pytest.raises(JobConflict):
        create_job(
            ctx.factory,
            r,
            tenant_id=tenant,
            demo_id=None,
            pipeline="synthetic",
            spec={"shards": 2},
            idempotency_key="k1",
        )


def test_sweeper_heals_lost_messages(env: tuple[AppContext, InProcessExecutor, str]) -> None:
    """Every way a message can be lost — never sent (crash after commit), sent but dropped by the broker,
    a worker dying mid-shard, an advance that failed for good — is re-sent by the sweeper."""
    ctx, executor, tenant = env
    lost = Recorder()
    job_id = create_job(
        ctx.factory,
        lost,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 3, "work_ms": 1},
    ).job_id
    # 1. the advance row was "sent" into the void; the job is queued with no stage running
    healed = Recorder()
    old = utcnow() - timedelta(hours=2)
    with ctx.factory() as s, s.begin():
        s.execute(update(Job).where(Job.id == job_id).values(created_at=old, updated_at=old))
    out = sweep(ctx.factory, healed, outbox_age_s=30, stale_queued_s=3600, stale_running_s=60)
    assert out["jobs_readvanced"] == 1 and healed.sent == [("advance", job_id, "cpu")]
    # 2. plan it with a dispatcher that loses the shard messages, and leave one outbox row unsent
    from workers.runtime import Runtime

    rt = Runtime(ctx.factory, ctx.storage, lost, ctx.settings)
    with ctx.factory() as s, s.begin():
        s.execute(update(Job).where(Job.id == job_id).values(created_at=utcnow()))
    rt.advance_job(job_id)
    with ctx.factory() as s, s.begin():
        first = s.scalars(select(Outbox).where(Outbox.kind == "shard").order_by(Outbox.id)).first()
        assert first is not None
        first.sent_at = None
        first.created_at = old
        shards = list(s.scalars(select(Shard).where(Shard.job_id == job_id).order_by(Shard.position)))
        shards[1].queued_at = old  # "sent" but the broker lost it (e.g. Redis restarted)
        shards[2].status, shards[2].heartbeat_at = "running", old  # its worker died mid-shard
    healed = Recorder()
    out = sweep(ctx.factory, healed, outbox_age_s=30, stale_queued_s=3600, stale_running_s=60)
    assert out == {"outbox_resent": 1, "shards_resent": 2, "jobs_readvanced": 0}
    assert sorted(ref for _, ref, _ in healed.sent) == sorted(s.id for s in shards)
    # 3. delivering what the sweeper re-sent finishes the job
    for kind, ref, queue in healed.sent:
        executor.send(kind, ref, queue)
    assert _run(ctx, executor, job_id).status == "succeeded"
    assert flush_outbox(ctx.factory, healed, [first.id]) == 0  # already sent: nothing twice
