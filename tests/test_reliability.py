"""Reliability of the distributed service with real PostgreSQL, Redis, SeaweedFS and Celery worker processes.

Jobs use the labelled ``synthetic`` pipeline (shards sleep, then write ``out.json``; ``gather`` reads them
all) so faults can be injected at known moments; one test runs the real ``ingest`` stage.
"""

from __future__ import annotations

import hashlib
import os
import signal
import tarfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from api.demos import register_demo
from shared.celery_dispatch import CeleryDispatcher
from shared.context import AppContext
from shared.jobs import cancel_job, create_job, retry_job
from shared.models import Artifact, Event, Job, Shard, ShardExecution, Tenant
from tests.distributed import Cluster, wait_for
from tests.s3server import SeaweedServer
from tests.tcp_proxy import TcpProxy
from workers.runtime import Runtime

pytestmark = pytest.mark.timeout(300)


def _env(pg_url: str, redis_url: str, s3_endpoint: str, seaweed: SeaweedServer, tmp: Path) -> dict[str, str]:
    return {
        "WANDA_DATABASE_URL": pg_url,
        "WANDA_BROKER_URL": redis_url,
        "WANDA_STORAGE_URL": f"s3://{seaweed.bucket}",
        "WANDA_S3_ENDPOINT": s3_endpoint,
        "AWS_ACCESS_KEY_ID": seaweed.access_key,
        "AWS_SECRET_ACCESS_KEY": seaweed.secret_key,
        "WANDA_SCRATCH_DIR": str(tmp / "scratch"),
        "WANDA_HOME": str(tmp / "home"),
        "WANDA_SECRET_KEY": "reliability",
        "WANDA_SHARD_RETRY_BACKOFF_S": "0.5",
        "WANDA_SHARD_MAX_RETRIES": "6",
        "WANDA_VISIBILITY_TIMEOUT_S": "8",
        "WANDA_HEARTBEAT_S": "1",
        "WANDA_HEARTBEAT_TIMEOUT_S": "5",
        "WANDA_SWEEP_INTERVAL_S": "1",
    }


@pytest.fixture
def cluster(pg_url: str, redis_url: str, seaweed: SeaweedServer, tmp_path: Path) -> Iterator[Cluster]:
    redis.Redis.from_url(redis_url).flushdb()
    c = Cluster(_env(pg_url, redis_url, seaweed.endpoint, seaweed, tmp_path), tmp_path)
    yield c
    c.stop()


@pytest.fixture
def proxied_cluster(
    pg_url: str, redis_url: str, seaweed: SeaweedServer, tmp_path: Path
) -> Iterator[tuple[Cluster, TcpProxy]]:
    """Workers reach S3 through a proxy the test can cut."""
    redis.Redis.from_url(redis_url).flushdb()
    port = int(seaweed.endpoint.rsplit(":", 1)[1])
    with TcpProxy("127.0.0.1", port) as proxy:
        c = Cluster(_env(pg_url, redis_url, proxy.endpoint, seaweed, tmp_path), tmp_path)
        yield c, proxy
        c.stop()


def _tenant(ctx: AppContext) -> str:
    with ctx.factory() as s, s.begin():
        t = Tenant(name=f"rel-{uuid.uuid4().hex[:8]}")
        s.add(t)
        s.flush()
        return t.id


def _synthetic_job(ctx: AppContext, **spec: object) -> str:
    return create_job(
        ctx.factory,
        ctx.dispatcher,
        tenant_id=_tenant(ctx),
        demo_id=None,
        spec=dict(spec),
        pipeline="synthetic",
    ).job_id


def _job(ctx: AppContext, job_id: str) -> Job:
    with ctx.factory() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _shards(ctx: AppContext, job_id: str, stage: str = "synthetic_work") -> list[Shard]:
    with ctx.factory() as s:
        return list(
            s.scalars(
                select(Shard)
                .where(Shard.job_id == job_id, Shard.stage_name == stage)
                .order_by(Shard.position)
            )
        )


def _wait_finished(ctx: AppContext, job_id: str, timeout_s: float, cluster: Cluster) -> Job:
    try:
        wait_for(
            lambda: _job(ctx, job_id).status in ("succeeded", "failed", "cancelled"),
            timeout_s,
            f"job {job_id} to finish",
        )
    except TimeoutError:
        logs = "\n".join(f"--- {w.name}\n{w.log_tail()}" for w in cluster.workers)
        shards = [(s.position, s.status, s.error) for s in _shards(ctx, job_id)]
        raise AssertionError(f"job did not finish; shards: {shards}\n{logs}") from None
    return _job(ctx, job_id)


def _shard_events(s: Session, job_id: str, **data: str) -> int:
    """How many of the job's shard events carry all of ``data`` (e.g. ``status="succeeded"``)."""
    return int(
        s.scalar(
            select(func.count())
            .select_from(Event)
            .where(
                Event.job_id == job_id,
                Event.kind == "shard",
                *(Event.data[k].as_string() == v for k, v in data.items()),
            )
        )
        or 0
    )


def _assert_exactly_once(ctx: AppContext, job_id: str, n: int) -> None:
    """Each work shard left one artifact row and one object; gather saw every output once."""
    with ctx.factory() as s:
        rows = s.execute(
            select(Artifact.shard_position, func.count())
            .where(Artifact.job_id == job_id, Artifact.stage_name == "synthetic_work")
            .group_by(Artifact.shard_position)
        ).all()
        succeeded_events = _shard_events(s, job_id, stage="synthetic_work", status="succeeded")
        gather = s.scalars(
            select(Shard.result).where(Shard.job_id == job_id, Shard.stage_name == "synthetic_gather")
        ).one()
    assert sorted(rows) == [(i, 1) for i in range(n)]
    objects = [o.key for o in ctx.storage.list(f"jobs/{job_id}/synthetic_work/")]
    assert len(objects) == n and len(set(objects)) == n
    assert succeeded_events == n
    assert gather == {"n": n}


def test_sigkilled_pool_process_is_redelivered(cluster: Cluster) -> None:
    ctx = cluster.context()
    cluster.start_worker(concurrency=1)
    cluster.wait_ready()
    n = 5
    job_id = _synthetic_job(ctx, shards=n, work_ms=1500)
    wait_for(lambda: any(s.status == "running" for s in _shards(ctx, job_id)), 60, "a running shard")
    victim = next(s for s in _shards(ctx, job_id) if s.status == "running")
    assert victim.worker_host is not None
    os.kill(int(victim.worker_host.rsplit(":", 1)[1]), signal.SIGKILL)  # the pool child mid-shard
    job = _wait_finished(ctx, job_id, 120, cluster)
    assert job.status == "succeeded", job.error
    by_pos = {s.position: s for s in _shards(ctx, job_id)}
    assert by_pos[victim.position].executions == 2
    assert all(s.executions == 1 for p, s in by_pos.items() if p != victim.position)
    _assert_exactly_once(ctx, job_id, n)


def test_sigkilled_worker_is_redelivered_to_another(cluster: Cluster) -> None:
    """The whole worker (parent and pool) dies: its shard stops beating, and the sweeper of the surviving
    worker re-sends it after the heartbeat timeout (5 s here)."""
    ctx = cluster.context()
    workers = [cluster.start_worker(concurrency=1), cluster.start_worker(concurrency=1)]
    cluster.wait_ready()
    n = 3
    job_id = _synthetic_job(ctx, shards=n, work_ms=3000)
    wait_for(lambda: any(s.status == "running" for s in _shards(ctx, job_id)), 60, "a running shard")
    victim = next(s for s in _shards(ctx, job_id) if s.status == "running")
    assert victim.worker_host is not None
    child = int(victim.worker_host.rsplit(":", 1)[1])
    parent = int(Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[1])
    next(w for w in workers if w.process.pid == parent).kill()
    job = _wait_finished(ctx, job_id, 150, cluster)
    assert job.status == "succeeded", job.error
    assert {s.position: s.executions for s in _shards(ctx, job_id)}[victim.position] == 2
    _assert_exactly_once(ctx, job_id, n)


class _Recorder:
    def __init__(self) -> None:
        self.sent: list[tuple[str, str, str]] = []

    def send(self, kind: str, ref_id: str, queue: str) -> None:
        self.sent.append((kind, ref_id, queue))


def test_duplicate_deliveries_give_one_result(cluster: Cluster) -> None:
    ctx = cluster.context()
    n = 6
    recorder = _Recorder()
    job_id = create_job(
        ctx.factory,
        recorder,
        tenant_id=_tenant(ctx),
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": n, "work_ms": 300},
    ).job_id
    Runtime(ctx.factory, ctx.storage, recorder, cluster.settings()).advance_job(job_id)  # plan, capture sends
    shard_msgs = [m for m in recorder.sent if m[0] == "shard"]
    assert len(shard_msgs) == n
    celery = CeleryDispatcher(cluster.env["WANDA_BROKER_URL"])
    for kind, ref, queue in shard_msgs * 2:  # every shard message delivered twice
        celery.send(kind, ref, queue)
    cluster.start_worker(concurrency=1)
    cluster.start_worker(concurrency=1)  # duplicates may run at the same time on two workers
    cluster.wait_ready()
    job = _wait_finished(ctx, job_id, 120, cluster)
    assert job.status == "succeeded", job.error
    _assert_exactly_once(ctx, job_id, n)
    with ctx.factory() as s:
        assert s.scalar(select(func.count()).select_from(Shard).where(Shard.job_id == job_id)) == n + 1


def test_storage_outage_is_retried(proxied_cluster: tuple[Cluster, TcpProxy]) -> None:
    cluster, proxy = proxied_cluster
    ctx = cluster.context()
    cluster.start_worker(concurrency=2)
    cluster.wait_ready()
    n = 8
    job_id = _synthetic_job(ctx, shards=n, work_ms=400)
    wait_for(lambda: any(s.status == "succeeded" for s in _shards(ctx, job_id)), 60, "a first shard")
    proxy.refuse()
    time.sleep(3.0)
    proxy.restore()
    job = _wait_finished(ctx, job_id, 120, cluster)
    assert job.status == "succeeded", job.error
    shards = _shards(ctx, job_id)
    assert max(s.attempts for s in shards) >= 2, "no shard saw the outage"
    _assert_exactly_once(ctx, job_id, n)


def test_cancel_during_running_stage(cluster: Cluster) -> None:
    ctx = cluster.context()
    cluster.start_worker(concurrency=2)
    cluster.wait_ready()
    job_id = _synthetic_job(ctx, shards=30, work_ms=800)
    wait_for(lambda: sum(s.status == "succeeded" for s in _shards(ctx, job_id)) >= 2, 60, "two shards done")
    cancel_job(ctx.factory, job_id)
    with ctx.factory() as s:
        cancelled_at = s.scalar(
            select(func.max(Event.created_at)).where(Event.job_id == job_id, Event.kind == "cancel_requested")
        )
    job = _wait_finished(ctx, job_id, 60, cluster)
    assert job.status == "cancelled"
    time.sleep(2.0)  # any shard that would still start, would start now
    shards = _shards(ctx, job_id)
    assert all(s.status in ("succeeded", "cancelled") for s in shards)
    assert sum(s.status == "cancelled" for s in shards) >= 20
    assert all(s.started_at is None or s.started_at <= cancelled_at for s in shards), (
        "a shard started after cancel"
    )
    assert _shards(ctx, job_id, "synthetic_gather") == []
    with ctx.factory() as s:
        assert [st.status for st in s.get(Job, job_id).stages] == ["cancelled", "cancelled"]  # type: ignore[union-attr]


def test_failed_shard_then_retry_reruns_only_it(cluster: Cluster) -> None:
    ctx = cluster.context()
    cluster.start_worker(concurrency=2)
    cluster.wait_ready()
    n = 6
    job_id = _synthetic_job(ctx, shards=n, work_ms=100, fail_once_positions=[3])
    job = _wait_finished(ctx, job_id, 60, cluster)
    assert job.status == "failed"
    assert job.error is not None and "shard 3" in job.error and "one-time failure" in job.error
    assert retry_job(ctx.factory, ctx.dispatcher, job_id) == 1
    job = _wait_finished(ctx, job_id, 60, cluster)
    assert job.status == "succeeded", job.error
    assert [s.executions for s in _shards(ctx, job_id)] == [1, 1, 1, 2, 1, 1]
    _assert_exactly_once(ctx, job_id, n)


def _register(ctx: AppContext, archive: Path, tmp_path: Path) -> tuple[str, str]:
    """A new tenant and the demo ``archive`` registered for it: ``(tenant_id, demo_id)``."""
    tenant = _tenant(ctx)
    demo = register_demo(
        ctx.factory,
        ctx.storage,
        tenant_id=tenant,
        archive=archive,
        sha256=hashlib.sha256(archive.read_bytes()).hexdigest(),
        size_bytes=archive.stat().st_size,
        scratch=tmp_path / "scratch",
    ).demo
    return tenant, demo.id


def test_real_ingest_through_celery(cluster: Cluster, tmp_path: Path) -> None:
    from tests.bundle_factory import make_bundle

    ctx = cluster.context()
    cluster.start_worker(concurrency=1)
    bundle = make_bundle(tmp_path / "bundle")
    archive = tmp_path / "bundle.tar"
    with tarfile.open(archive, "w") as tar:
        tar.add(bundle.path, arcname="bundle")
    tenant, demo_id = _register(ctx, archive, tmp_path)
    cluster.wait_ready()
    # the factory bundle is valid but not reconstructible (random depth): stop after ingest
    spec = {"stop_after": "ingest"}
    job_id = create_job(ctx.factory, ctx.dispatcher, tenant_id=tenant, demo_id=demo_id, spec=spec).job_id
    job = _wait_finished(ctx, job_id, 90, cluster)
    assert job.status == "succeeded", job.error
    import json

    index = json.loads(ctx.storage.get_bytes(f"jobs/{job_id}/ingest/00000/index.json"))
    assert index["n_frames"] == bundle.manifest.n_frames
    assert index["robot"] == "tiago_dual"
    png = ctx.storage.get_bytes(f"jobs/{job_id}/ingest/00000/preview.png")
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    with ctx.factory() as s:
        shard = s.scalars(select(Shard).where(Shard.job_id == job_id)).one()
    assert shard.wall_s is not None and shard.wall_s > 0 and shard.cpu_s is not None and shard.cpu_s > 0
    assert shard.worker_host and shard.device == "cpu"


# ------------------------------------------------------------------------------ leases and fencing


def _executions(ctx: AppContext, job_id: str) -> dict[int, list[ShardExecution]]:
    """Each work shard's executions (oldest first), by shard position."""
    with ctx.factory() as s:
        rows = s.execute(
            select(Shard.position, ShardExecution)
            .join(ShardExecution, ShardExecution.shard_id == Shard.id)
            .where(Shard.job_id == job_id, Shard.stage_name == "synthetic_work")
            .order_by(Shard.position, ShardExecution.token)
        ).all()
    out: dict[int, list[ShardExecution]] = {}
    for position, e in rows:
        out.setdefault(position, []).append(e)
    return out


def _object_hashes(ctx: AppContext, prefix: str) -> dict[str, str]:
    return {o.key: hashlib.sha256(ctx.storage.get_bytes(o.key)).hexdigest() for o in ctx.storage.list(prefix)}


def _assert_storage_matches_rows(ctx: AppContext, job_id: str) -> None:
    """Every object under the job has an artifact row of its exact size, and every row has its object."""
    with ctx.factory() as s:
        rows = {a.key: a.size_bytes for a in s.scalars(select(Artifact).where(Artifact.job_id == job_id))}
    objects = {o.key: o.size for o in ctx.storage.list(f"jobs/{job_id}/")}
    assert objects == rows


def test_killed_worker_shard_is_resent_once_and_runs_once_more(cluster: Cluster) -> None:
    """The whole worker dies mid-shard; a replacement starts; the lost shard then waits in the queue
    behind five others, far longer than the sweep interval (1 s) and the heartbeat timeout (5 s). It is
    re-sent once and executed exactly once more, never beside another execution, and after the job
    succeeded nothing under it changes (the broker's own redelivery after the 8 s visibility timeout
    included)."""
    ctx = cluster.context()
    first = cluster.start_worker(concurrency=1)
    cluster.wait_ready()
    n = 6
    job_id = _synthetic_job(ctx, shards=n, work_ms=2500)
    wait_for(lambda: any(s.status == "running" for s in _shards(ctx, job_id)), 60, "a running shard")
    time.sleep(0.5)
    victim = next(s for s in _shards(ctx, job_id) if s.status == "running")
    first.kill()
    time.sleep(2.0)
    cluster.start_worker(concurrency=1)
    job = _wait_finished(ctx, job_id, 180, cluster)
    assert job.status == "succeeded", job.error
    at_success = _object_hashes(ctx, f"jobs/{job_id}/")
    time.sleep(12.0)  # > visibility timeout, many sweeps and heartbeat timeouts
    assert _object_hashes(ctx, f"jobs/{job_id}/") == at_success
    _assert_exactly_once(ctx, job_id, n)
    _assert_storage_matches_rows(ctx, job_id)
    assert not ctx.storage.list(f"staging/{job_id}/")

    by_pos = {s.position: s for s in _shards(ctx, job_id)}
    assert by_pos[victim.position].executions == 2
    assert all(s.executions == 1 for p, s in by_pos.items() if p != victim.position)
    history = _executions(ctx, job_id)
    lost, rerun = history[victim.position]
    assert (lost.token, lost.outcome) == (1, "lost")
    assert (rerun.token, rerun.outcome) == (2, "succeeded")
    assert lost.worker != rerun.worker and by_pos[victim.position].worker_host == rerun.worker
    assert lost.finished_at is not None and lost.finished_at <= rerun.started_at  # never side by side
    with ctx.factory() as s:
        assert _shard_events(s, job_id, reason="lost") == 1  # the sweeper re-queued it once


def test_frozen_worker_resumed_after_its_lease_was_taken_writes_nothing(cluster: Cluster) -> None:
    """SIGSTOP a worker mid-shard: its lease expires, the other worker's sweeper re-queues the shard and
    it runs there; the job succeeds. SIGCONT: the stale execution finds its token superseded at its next
    heartbeat, stops well before its work would end, and nothing under the job (or in staging) changes."""
    ctx = cluster.context()
    frozen = cluster.start_worker(concurrency=1)
    cluster.wait_ready()
    job_id = _synthetic_job(ctx, shards=2, work_ms=6000)
    wait_for(lambda: any(s.status == "running" for s in _shards(ctx, job_id)), 60, "a running shard")
    time.sleep(1.0)
    victim = next(s for s in _shards(ctx, job_id) if s.status == "running")
    os.killpg(frozen.process.pid, signal.SIGSTOP)
    try:
        cluster.start_worker(concurrency=1)
        job = _wait_finished(ctx, job_id, 120, cluster)
        assert job.status == "succeeded", job.error
        at_success = _object_hashes(ctx, f"jobs/{job_id}/")
    finally:
        os.killpg(frozen.process.pid, signal.SIGCONT)
    resumed = time.monotonic()
    wait_for(
        lambda: _executions(ctx, job_id)[victim.position][0].outcome == "superseded",
        30,
        "the resumed execution to find itself superseded",
    )
    stopped_after = time.monotonic() - resumed
    time.sleep(3.0)
    assert _object_hashes(ctx, f"jobs/{job_id}/") == at_success
    _assert_storage_matches_rows(ctx, job_id)
    assert not ctx.storage.list(f"staging/{job_id}/")
    stale, current = _executions(ctx, job_id)[victim.position]
    assert (stale.token, current.token, current.outcome) == (1, 2, "succeeded")
    assert stopped_after < 4.0, stopped_after  # at its next heartbeat (1 s), not after its 5 s of work left
    assert {s.position: s.executions for s in _shards(ctx, job_id)}[victim.position] == 2
    _assert_exactly_once(ctx, job_id, 2)


def _real_cluster(pg_url: str, redis_url: str, seaweed: SeaweedServer, tmp_path: Path) -> Cluster:
    """Workers for the real pipeline. Heartbeat timeout 20 s: the engine's numeric kernels may hold the
    GIL for seconds."""
    redis.Redis.from_url(redis_url).flushdb()
    env = _env(pg_url, redis_url, seaweed.endpoint, seaweed, tmp_path)
    env.update({"WANDA_HEARTBEAT_TIMEOUT_S": "20", "WANDA_VISIBILITY_TIMEOUT_S": "30"})
    return Cluster(env, tmp_path)


def _submit_real_job(
    ctx: AppContext, tmp_path: Path, bundle: Path, *, stop_after: str, plan_shard_size: int
) -> str:
    """The recorded demo registered and a small real job on it (3 trajectories in sim layout 1)."""
    from services.spec import PlanningSpec, ReconstructionSpec, RenderSpec, ScenesSpec, TaskSpec
    from wanda.local_run import archive_folder

    tenant, demo_id = _register(ctx, archive_folder(bundle, tmp_path / "bundle.tar"), tmp_path)
    spec = TaskSpec(
        stop_after=stop_after,
        robots=["tiago_dual"],
        scenes=ScenesSpec(source=False, sim_layouts=[1], placements_per_scene=6),
        trajectories_per_scene=3,
        plan_shard_size=plan_shard_size,
        planning=PlanningSpec(attempts_per_trajectory=6),
        reconstruction=ReconstructionSpec(frame_stride=6, held_out_views=3, splat_spacing_m=0.015),
        render=RenderSpec(fps=2, cameras=["head", "right_wrist"]),
        render_frames_per_shard=40,
    )
    return create_job(
        ctx.factory, ctx.dispatcher, tenant_id=tenant, demo_id=demo_id, spec=spec.model_dump(mode="json")
    ).job_id


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_real_plan_and_render_shards_survive_killed_workers(
    pg_url: str,
    redis_url: str,
    seaweed: SeaweedServer,
    tmp_path: Path,
    recorded_demo: tuple[Path, Path],
) -> None:
    """The real pipeline through Celery: a worker is SIGKILLed (whole process group) mid plan shard, its
    replacement mid render shard. Each killed shard runs exactly once more, on another worker; nothing
    under the job changes after it succeeded; storage and artifact rows agree byte for byte."""
    cluster = _real_cluster(pg_url, redis_url, seaweed, tmp_path)
    try:
        ctx = cluster.context()
        first = cluster.start_worker(concurrency=1, queues="cpu,gpu")
        cluster.wait_ready()
        job_id = _submit_real_job(ctx, tmp_path, recorded_demo[0], stop_after="render", plan_shard_size=1)
        victims = []
        killer = first
        for stage in ("plan", "render"):
            wait_for(
                lambda st=stage: any(s.status == "running" for s in _shards(ctx, job_id, st)),
                900,
                f"a running {stage} shard",
                poll_s=0.5,
            )
            time.sleep(1.5)
            running = [s for s in _shards(ctx, job_id, stage) if s.status == "running"]
            assert running, f"the {stage} shard ended before it could be killed"
            victims.append((stage, running[0].position))
            killer.kill()
            killer = cluster.start_worker(concurrency=1, queues="cpu,gpu")
        job = _wait_finished(ctx, job_id, 1200, cluster)
        assert job.status == "succeeded", job.error
        at_success = _object_hashes(ctx, f"jobs/{job_id}/")
        time.sleep(30.0)  # > visibility timeout and heartbeat timeout, many sweeps
        assert _object_hashes(ctx, f"jobs/{job_id}/") == at_success
        _assert_storage_matches_rows(ctx, job_id)
        assert not ctx.storage.list(f"staging/{job_id}/")
        with ctx.factory() as s:
            for stage, position in victims:
                shard = s.scalars(
                    select(Shard).where(
                        Shard.job_id == job_id, Shard.stage_name == stage, Shard.position == position
                    )
                ).one()
                runs = list(
                    s.scalars(
                        select(ShardExecution)
                        .where(ShardExecution.shard_id == shard.id)
                        .order_by(ShardExecution.token)
                    )
                )
                assert shard.executions == 2, (stage, position, [(r.token, r.outcome) for r in runs])
                assert [r.outcome for r in runs] == ["lost", "succeeded"]
                assert runs[0].finished_at is not None and runs[0].finished_at <= runs[1].started_at
                assert runs[0].worker != runs[1].worker == shard.worker_host
            others = s.scalars(
                select(Shard.executions).where(
                    Shard.job_id == job_id, Shard.stage_name.in_(["plan", "render"])
                )
            ).all()
            assert sum(e > 1 for e in others) == len(victims)  # no other shard ran twice
    finally:
        cluster.stop()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_multi_trajectory_plan_shard_killed_midway_duplicates_nothing(
    pg_url: str,
    redis_url: str,
    seaweed: SeaweedServer,
    tmp_path: Path,
    recorded_demo: tuple[Path, Path],
) -> None:
    """One plan shard carries all 3 trajectories; its worker is SIGKILLed after the shard staged its
    first trajectory. The shard runs once more from the start on another worker, the half-written
    execution's staging is dropped, and the job packages exactly 3 episodes from 3 distinct trajectories:
    nothing from the dead execution reaches the job."""
    cluster = _real_cluster(pg_url, redis_url, seaweed, tmp_path)
    try:
        ctx = cluster.context()
        first = cluster.start_worker(concurrency=1, queues="cpu,gpu")
        cluster.wait_ready()
        job_id = _submit_real_job(ctx, tmp_path, recorded_demo[0], stop_after="package", plan_shard_size=3)

        def staged_trajectories() -> list[str]:
            return [
                o.key
                for o in ctx.storage.list(f"staging/{job_id}/plan/")
                if o.key.rsplit("/", 1)[-1].startswith("trajectory_")
            ]

        wait_for(
            lambda: len(staged_trajectories()) >= 1, 900, "a staged trajectory of the plan shard", poll_s=0.2
        )
        [shard] = _shards(ctx, job_id, "plan")
        assert shard.status == "running" and len(staged_trajectories()) < 3, "killed too late: not midway"
        first.kill()
        cluster.start_worker(concurrency=1, queues="cpu,gpu")
        job = _wait_finished(ctx, job_id, 1500, cluster)
        assert job.status == "succeeded", job.error
        _assert_storage_matches_rows(ctx, job_id)
        assert not ctx.storage.list(f"staging/{job_id}/")
        with ctx.factory() as s:
            plan = s.scalars(select(Shard).where(Shard.job_id == job_id, Shard.stage_name == "plan")).one()
            runs = list(
                s.scalars(
                    select(ShardExecution)
                    .where(ShardExecution.shard_id == plan.id)
                    .order_by(ShardExecution.token)
                )
            )
            assert [r.outcome for r in runs] == ["lost", "succeeded"]
            assert plan.result is not None
            names = [t["name"] for t in plan.result["trajectories"]]
            packages = s.scalars(
                select(Shard).where(Shard.job_id == job_id, Shard.stage_name == "package")
            ).all()
            episodes = sum(int((p.result or {}).get("episodes", 0)) for p in packages)
        assert len(names) == len(set(names)) == 3
        assert episodes == 3  # the case that must fail: a re-run that kept the dead execution's trajectory
        stored = [o.key for o in ctx.storage.list(f"jobs/{job_id}/plan/") if o.key.endswith(".npz")]
        assert sorted(k.rsplit("/", 1)[-1] for k in stored) == sorted(names)
    finally:
        cluster.stop()
