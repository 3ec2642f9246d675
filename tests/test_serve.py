"""``wanda serve`` as a real process: embedded (nothing configured) and distributed (PostgreSQL + Redis +
SeaweedFS + a Celery worker). Upload a bundle over HTTP, run ingest, download the artifacts."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import httpx
import pytest

from tests.bundle_factory import make_bundle
from tests.distributed import Cluster, wait_for
from tests.live import Server

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(240)


def _archive(tmp: Path) -> bytes:
    bundle = make_bundle(tmp / "bundle")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(bundle.path, arcname="bundle")
    return buf.getvalue()


def _run_ingest_over_http(server: Server, archive: bytes) -> dict[str, object]:
    key = server.create_key("lab")
    h = {"Authorization": f"Bearer {key}"}
    with httpx.Client(base_url=server.url, headers=h, timeout=30) as c:
        r = c.post("/v1/demos", files={"file": ("demo.tar.gz", archive)})
        assert r.status_code == 201, r.text
        r = c.post("/v1/jobs", json={"demo_id": r.json()["id"], "spec": {"seed": 1, "stop_after": "ingest"}})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        assert r.headers["location"] == f"/v1/jobs/{job_id}"
        wait_for(
            lambda: c.get(f"/v1/jobs/{job_id}").json()["status"] in ("succeeded", "failed"),
            120,
            "the job to finish",
            poll_s=0.3,
        )
        job = c.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "succeeded", job
        events = c.get(f"/v1/jobs/{job_id}/events", params={"stream": "false"}).json()["items"]
        assert [e["data"]["status"] for e in events if e["kind"] == "job"] == [
            "queued",
            "running",
            "succeeded",
        ]
        items = {a["name"]: a for a in c.get(f"/v1/jobs/{job_id}/artifacts").json()["items"]}
        index = httpx.get(items["index.json"]["url"], timeout=30)  # presigned: no auth header
        assert index.status_code == 200
        assert json.loads(index.content)["n_frames"] == 12
        metrics = c.get("/metrics").text
        assert 'wanda_jobs{status="succeeded"}' in metrics
    return job


def test_embedded_serve_runs_a_job(tmp_path: Path) -> None:
    server = Server({"WANDA_HOME": str(tmp_path / "home")}, tmp_path / "serve.log")
    try:
        assert httpx.get(f"{server.url}/healthz").json()["mode"] == "embedded"
        _run_ingest_over_http(server, _archive(tmp_path))
    finally:
        server.stop()


def test_distributed_serve_and_worker_run_a_job(distributed_env: dict[str, str], tmp_path: Path) -> None:
    cluster = Cluster(distributed_env, tmp_path)
    cluster.start_worker(concurrency=1)
    server = Server(distributed_env, tmp_path / "serve.log")
    try:
        health = httpx.get(f"{server.url}/healthz").json()
        assert health["mode"] == "distributed" and health["checks"] == {
            "database": "ok",
            "broker": "ok",
            "storage": "ok",
        }
        cluster.wait_ready()
        job = _run_ingest_over_http(server, _archive(tmp_path))
        assert job["cost"]["by_stage"]["ingest"]["shards"] == 1  # type: ignore[index]
    finally:
        server.stop()
        cluster.stop()
