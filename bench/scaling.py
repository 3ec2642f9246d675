"""Scheduler scaling: one job of N shards of fixed, labelled sleeping work through real Redis + PostgreSQL
with 1, 2, 4 and 8 (or ``--workers``) Celery worker processes. Measures the scheduler, not the engine.

Reports scaling efficiency T1 / (k * Tk) at the largest k (target >= 0.9 at 8 and at 32 workers) and
dispatch overhead per shard, (T1 - N * work) / N from the one-worker run (target <= 5 ms); the one-worker
run is always made, since both figures need it. Each fleet runs a zero-work job before the timed one
(long-lived workers are warm), and a job's wall time is its own ``finished_at - created_at``. Storage is
a local folder (shared by the workers) so S3 latency does not blur the scheduler's numbers.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import redis  # noqa: E402
from sqlalchemy import func, select  # noqa: E402

from shared.jobs import create_job  # noqa: E402
from shared.models import Job, Shard, Stage, Tenant  # noqa: E402
from tests.conftest import alembic_upgrade, create_pg_database, drop_pg_database  # noqa: E402
from tests.distributed import Cluster, wait_for  # noqa: E402


def run_once(cluster: Cluster, k: int, shards: int, work_ms: float, pool: str) -> dict[str, float]:
    redis.Redis.from_url(cluster.env["WANDA_BROKER_URL"]).flushdb()
    for _ in range(k):
        cluster.start_worker(concurrency=1, pool=pool)
    cluster.wait_ready(timeout_s=120)
    ctx = cluster.context()
    with ctx.factory() as s, s.begin():
        tenant = Tenant(name=f"bench-{uuid.uuid4().hex[:8]}")
        s.add(tenant)
        s.flush()
        tenant_id = tenant.id

    def run_job(spec: dict[str, float]) -> str:
        job_id = create_job(
            ctx.factory, ctx.dispatcher, tenant_id=tenant_id, demo_id=None, pipeline="synthetic", spec=spec
        ).job_id

        def done() -> bool:
            with ctx.factory() as s:
                return s.scalar(select(Job.status).where(Job.id == job_id)) in ("succeeded", "failed")

        wait_for(done, timeout_s=shards * work_ms / 1000 * 3 + 120, what=f"job with {k} workers", poll_s=0.1)
        return job_id

    # Workers are long-lived: a fresh pool process pays once for its first statements, connections and
    # imports (about 1 s of 2 cores for 8 of them). One zero-work job first, so the timed job sees a
    # warm fleet, as a job on a running deployment does.
    run_job({"shards": 4 * k, "work_ms": 0.0})
    job_id = run_job({"shards": shards, "work_ms": work_ms})
    with ctx.factory() as s:
        job = s.get(Job, job_id)
        assert job is not None and job.status == "succeeded", job.error if job else "missing job"
        assert job.finished_at is not None
        # the job's own timestamps (created by this client, finished by a worker): the poll's period does
        # not blur them, and the client's polling does not have to be fast
        wall = (job.finished_at - job.created_at).total_seconds()
        busy = s.scalar(select(func.sum(Shard.wall_s)).where(Shard.job_id == job_id)) or 0.0
        hosts = s.scalar(select(func.count(func.distinct(Shard.worker_host))).where(Shard.job_id == job_id))
        work_started = s.scalar(
            select(Stage.started_at).where(Stage.job_id == job_id, Stage.name == "synthetic_work")
        )
        rows = s.execute(
            select(Shard.worker_host, Shard.started_at, Shard.finished_at, Shard.wall_s)
            .where(Shard.job_id == job_id, Shard.stage_name == "synthetic_work")
            .order_by(Shard.worker_host, Shard.started_at)
        ).all()
    # Where the time goes: between two shards on one worker (broker fetch + claim) vs inside a shard's
    # bookkeeping (started_at -> finished_at beyond the timed stage function).
    gaps = [
        (b.started_at - a.finished_at).total_seconds()
        for a, b in zip(rows, rows[1:], strict=False)
        if a.worker_host == b.worker_host
    ]
    books = [(r.finished_at - r.started_at).total_seconds() - r.wall_s for r in rows]
    # Serial parts of the job: creation -> first shard running (plan + dispatch of the fan-out), and last
    # work shard done -> job done (fan-in: settle, plan and run the gather stage, finish the job).
    fanout = (min(r.started_at for r in rows) - job.created_at).total_seconds()
    fanin = (job.finished_at - max(r.finished_at for r in rows)).total_seconds()
    cluster.stop()
    ctx.engine.dispose()
    return {
        "workers": k,
        "wall_s": round(wall, 3),
        "shard_busy_s": round(float(busy), 3),
        "worker_processes_used": int(hosts or 0),
        "between_shards_ms": round(1000 * sum(gaps) / max(1, len(gaps)), 2),
        "finish_bookkeeping_ms": round(1000 * sum(books) / max(1, len(books)), 2),
        "fanout_s": round(fanout, 3),
        # of the fan-out: creation -> the work stage planned (the advance message's trip and the claim)
        "fanout_advance_s": round((work_started - job.created_at).total_seconds(), 3)
        if work_started
        else None,
        "fanin_s": round(fanin, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=400)
    ap.add_argument(
        "--work-ms", type=float, default=200.0, help="sleeping work per shard (labelled synthetic)"
    )
    ap.add_argument("--workers", default="1,2,4,8")
    ap.add_argument("--pool", default="prefork", choices=["prefork", "solo"], help="Celery pool per worker")
    ap.add_argument("--pg", default="postgresql+psycopg://postgres@127.0.0.1:5432")
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/13")
    args = ap.parse_args()
    ks = sorted({1, *(int(k) for k in args.workers.split(","))})
    db = f"wanda_bench_scaling_{uuid.uuid4().hex[:6]}"
    url = create_pg_database(db)
    alembic_upgrade(url)
    runs = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            env = {
                "WANDA_DATABASE_URL": url,
                "WANDA_BROKER_URL": args.redis,
                "WANDA_STORAGE_URL": (Path(tmp) / "storage").as_uri(),
                "WANDA_SCRATCH_DIR": str(Path(tmp) / "scratch"),
                "WANDA_HOME": str(Path(tmp) / "home"),
                "WANDA_SECRET_KEY": "bench",
            }
            cluster = Cluster(env, Path(tmp))
            for k in ks:
                r = run_once(cluster, k, args.shards, args.work_ms, args.pool)
                print(json.dumps(r), flush=True)
                runs.append(r)
    finally:
        drop_pg_database(db)
    t1 = next(r["wall_s"] for r in runs if r["workers"] == 1)
    kmax = max(ks)
    tk = next(r["wall_s"] for r in runs if r["workers"] == kmax)
    ideal_work = args.shards * args.work_ms / 1000
    result = {
        "workers": kmax,
        "shards": args.shards,
        "work_ms": args.work_ms,
        "pool": args.pool,
        "efficiency": round(t1 / (kmax * tk), 4),
        "overhead_ms_per_shard": round((t1 - ideal_work) / args.shards * 1000, 2),
        "wall_s": {str(r["workers"]): r["wall_s"] for r in runs},
        "efficiency_by_workers": {
            str(r["workers"]): round(t1 / (r["workers"] * r["wall_s"]), 4) for r in runs
        },
        "targets": {"efficiency_at_8": 0.9, "efficiency_at_32": 0.9, "overhead_ms_per_shard": 5},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
