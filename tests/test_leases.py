"""Shard leases with fencing tokens, in process (SQLite + local storage, the runtime Celery workers use).

Two runtimes stand for two workers. A claim under a live lease is refused; one whose lease expired gets
the next token; the execution it replaced writes nothing (its outputs stay staged and are dropped), and
the sweeper re-queues a shard whose worker stopped beating exactly once.
"""

from __future__ import annotations

import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update

from shared.context import AppContext, build_context
from shared.dispatch import sweep
from shared.jobs import create_job, list_shards
from shared.models import Artifact, Shard, ShardExecution, Stage, Tenant, utcnow
from tests.conftest import embedded_settings
from tests.test_jobs import Recorder
from workers.embedded import embedded_context
from workers.runtime import Outcome, Runtime
from workers.stages.base import ShardContext, ShardLeaseLost


@pytest.fixture
def ctx(tmp_path: Path) -> AppContext:
    context, _ = embedded_context(embedded_settings(tmp_path / "home"))
    return context


def _runtime(ctx: AppContext, **settings: float) -> Runtime:
    base = ctx.settings.model_dump()
    base.update(settings)
    return Runtime(ctx.factory, ctx.storage, Recorder(), type(ctx.settings)(**base))


def _one_shard_job(ctx: AppContext, work_ms: float) -> tuple[str, str]:
    with ctx.factory() as s, s.begin():
        tenant = Tenant(name=f"t{time.monotonic_ns()}")
        s.add(tenant)
        s.flush()
        tenant_id = tenant.id
    job_id = create_job(
        ctx.factory,
        Recorder(),
        tenant_id=tenant_id,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 1, "work_ms": work_ms},
    ).job_id
    _runtime(ctx).advance_job(job_id)
    with ctx.factory() as s:
        shard_id = s.scalars(select(Shard.id).where(Shard.job_id == job_id)).one()
    return job_id, shard_id


def _shard(ctx: AppContext, shard_id: str) -> Shard:
    with ctx.factory() as s:
        shard = s.get(Shard, shard_id)
        assert shard is not None
        return shard


def _history(ctx: AppContext, shard_id: str) -> list[tuple[int, str | None]]:
    with ctx.factory() as s:
        return [
            (e.token, e.outcome)
            for e in s.scalars(
                select(ShardExecution)
                .where(ShardExecution.shard_id == shard_id)
                .order_by(ShardExecution.token)
            )
        ]


def _run_in_thread(rt: Runtime, shard_id: str) -> tuple[threading.Thread, list[Outcome]]:
    out: list[Outcome] = []
    t = threading.Thread(target=lambda: out.append(rt.execute_shard(shard_id)), daemon=True)
    t.start()
    return t, out


def _wait(predicate: object, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_claim_under_a_live_lease_is_refused(ctx: AppContext) -> None:
    job_id, shard_id = _one_shard_job(ctx, work_ms=800)
    first, out = _run_in_thread(_runtime(ctx, heartbeat_s=0.1), shard_id)
    _wait(lambda: _shard(ctx, shard_id).status == "running")
    assert _runtime(ctx).execute_shard(shard_id) == Outcome("skipped")  # a duplicate delivery
    first.join(10)
    assert out == [Outcome("succeeded")]
    shard = _shard(ctx, shard_id)
    assert (shard.executions, shard.attempts) == (1, 1)
    assert _history(ctx, shard_id) == [(1, "succeeded")]


def test_superseded_execution_writes_nothing(ctx: AppContext, tmp_path: Path) -> None:
    """Execution 1 stops beating (its heartbeat is slower than the lease); execution 2 claims the
    expired lease. Execution 1 finishes first, yet its commit is refused and its staged output dropped:
    the final key appears only when execution 2's result is accepted."""
    job_id, shard_id = _one_shard_job(ctx, work_ms=1200)
    final = f"jobs/{job_id}/synthetic_work/00000/out.json"
    stale_rt = _runtime(ctx, heartbeat_s=30.0, heartbeat_timeout_s=0.3)
    stale, stale_out = _run_in_thread(stale_rt, shard_id)
    _wait(lambda: _shard(ctx, shard_id).status == "running")
    time.sleep(0.5)  # its lease (0.3 s) has expired: it never renewed it
    current, current_out = _run_in_thread(_runtime(ctx, heartbeat_s=0.1, heartbeat_timeout_s=0.3), shard_id)
    _wait(lambda: _shard(ctx, shard_id).executions == 2)
    stale.join(10)
    assert stale_out == [Outcome("skipped")]
    assert not ctx.storage.exists(final)  # the superseded execution promoted nothing
    assert not ctx.storage.list(f"staging/{job_id}/synthetic_work/00000/1/")  # and its staging is gone
    current.join(10)
    assert current_out == [Outcome("succeeded")]
    assert ctx.storage.exists(final)
    assert ctx.storage.list(f"staging/{job_id}/") == []
    shard = _shard(ctx, shard_id)
    assert shard.status == "succeeded" and shard.executions == 2
    assert _history(ctx, shard_id) == [(1, "superseded"), (2, "succeeded")]
    with ctx.factory() as s:
        rows = list(s.scalars(select(Artifact).where(Artifact.job_id == job_id)))
        assert [(a.key, a.size_bytes) for a in rows] == [(final, ctx.storage.size(final))]
        items, total = list_shards(s, job_id, stage="synthetic_work")
    assert total == 1 and items[0]["executions"] == 2
    assert [(h["token"], h["outcome"]) for h in items[0]["history"]] == [(1, "superseded"), (2, "succeeded")]
    assert items[0]["worker"] == items[0]["history"][1]["worker"]


def test_sweeper_requeues_a_silent_shard_once_and_its_worker_stops(ctx: AppContext) -> None:
    """A running shard whose heartbeat is stale goes back to queued and is re-sent once; the next sweep,
    with the shard still waiting in the queue, sends nothing. The execution it took the lease from sees
    that at its next heartbeat and stops long before its work would have ended."""
    job_id, shard_id = _one_shard_job(ctx, work_ms=2500)
    worker, out = _run_in_thread(_runtime(ctx, heartbeat_s=0.1), shard_id)
    _wait(lambda: _shard(ctx, shard_id).status == "running")
    old = utcnow() - timedelta(minutes=5)
    with ctx.factory() as s, s.begin():  # as if its beats had stopped reaching the database
        s.execute(update(Shard).where(Shard.id == shard_id).values(heartbeat_at=old))
    healed = Recorder()
    swept_at = time.monotonic()
    assert (
        sweep(ctx.factory, healed, outbox_age_s=30, stale_queued_s=60, stale_running_s=60)["shards_resent"]
        == 1
    )
    assert healed.sent == [("shard", shard_id, "cpu")]
    assert _shard(ctx, shard_id).status == "queued"
    again = Recorder()
    assert (
        sweep(ctx.factory, again, outbox_age_s=30, stale_queued_s=60, stale_running_s=60)["shards_resent"]
        == 0
    )
    worker.join(10)
    assert out == [Outcome("skipped")]
    assert time.monotonic() - swept_at < 1.5  # stopped at its next beat, not after 2.5 s of work
    assert _history(ctx, shard_id) == [(1, "superseded")]
    assert _runtime(ctx, heartbeat_s=0.1).execute_shard(shard_id) == Outcome("succeeded")  # the re-send
    assert _history(ctx, shard_id) == [(1, "superseded"), (2, "succeeded")]


def test_lost_lease_stops_writes_and_checks() -> None:
    ctx = ShardContext("j", "render", 3, {}, None, None, Path("/tmp"), token=4)  # type: ignore[arg-type]
    ctx.lease_lost.set()
    with pytest.raises(ShardLeaseLost, match="execution 4 lost its lease"):
        ctx.check_cancelled()
    with pytest.raises(ShardLeaseLost):
        ctx.put_bytes("out.json", b"{}")
    assert ctx.artifacts == []


def test_a_stage_whose_last_finisher_died_before_settling_is_settled_by_the_sweeper(
    ctx: AppContext, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A finish commits its shard without the job lock and settles the stage in a second transaction.
    A worker that dies between the two leaves a running stage with no open shard; the sweeper re-advances
    the job and the advance settles the stage and plans the next one (must fail: nothing re-advances it,
    and the job waits forever)."""
    job_id, shard_id = _one_shard_job(ctx, work_ms=0)
    rt = _runtime(ctx)
    monkeypatch.setattr(rt, "_settle_stage", lambda job_id, stage_id: (None, False))  # died right after
    assert rt.execute_shard(shard_id) == Outcome("succeeded")
    with ctx.factory() as s:
        stages = {st.name: st.status for st in s.scalars(select(Stage).where(Stage.job_id == job_id))}
    assert stages == {"synthetic_work": "running", "synthetic_gather": "pending"}
    healed = Recorder()
    swept = sweep(ctx.factory, healed, outbox_age_s=0, stale_queued_s=60, stale_running_s=60)
    assert swept["jobs_readvanced"] == 1 and healed.sent == [("advance", job_id, "cpu")]
    _runtime(ctx).advance_job(job_id)
    with ctx.factory() as s:
        stages = {st.name: st.status for st in s.scalars(select(Stage).where(Stage.job_id == job_id))}
        gather = s.scalars(
            select(Shard).where(Shard.job_id == job_id, Shard.stage_name == "synthetic_gather")
        )
        assert [g.status for g in gather] == ["queued"]
    assert stages == {"synthetic_work": "succeeded", "synthetic_gather": "running"}
    assert ctx.storage.list(f"staging/{job_id}/synthetic_work/") == []
    # a healthy job in the same state for milliseconds is re-advanced at most once more, harmlessly
    again = sweep(ctx.factory, Recorder(), outbox_age_s=0, stale_queued_s=60, stale_running_s=60)
    assert again["jobs_readvanced"] == 0


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db(request: pytest.FixtureRequest, tmp_path: Path) -> AppContext:
    """The embedded context on SQLite, or one on PostgreSQL (row locks, ``FOR NO KEY UPDATE``)."""
    if request.param == "sqlite":
        context, _ = embedded_context(embedded_settings(tmp_path / "home"))
        return context
    settings = embedded_settings(tmp_path / "home", database_url=request.getfixturevalue("pg_url"))
    return build_context(settings, dispatcher=Recorder())


def test_a_claim_records_its_execution_and_closes_the_one_it_replaced(any_db: AppContext) -> None:
    """A claim under a live lease is refused; after the lease expired the next claim gets token 2, closes
    execution 1 as lost and records its own, on both databases (must fail: a claim that did not close
    the dead execution leaves it open, one that did not record itself leaves no row for token 2)."""
    job_id, shard_id = _one_shard_job(any_db, work_ms=0)
    rt = _runtime(any_db)
    first = rt._claim(shard_id)
    assert not isinstance(first, Outcome) and first[0].token == 1
    assert first[0].spec == {"shards": 1, "work_ms": 0}
    assert rt._claim(shard_id) == Outcome("skipped")  # its lease is alive
    with any_db.factory() as s, s.begin():
        s.execute(
            update(Shard).where(Shard.id == shard_id).values(heartbeat_at=utcnow() - timedelta(hours=1))
        )
    second = rt._claim(shard_id)
    assert not isinstance(second, Outcome) and second[0].token == 2
    assert _history(any_db, shard_id) == [(1, "lost"), (2, None)]
    shard = _shard(any_db, shard_id)
    assert (shard.status, shard.executions, shard.attempts) == ("running", 2, 2)
