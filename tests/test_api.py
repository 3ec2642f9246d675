"""The HTTP API end to end: upload -> job -> artifacts, auth and tenancy, every rejection class, limits.

The core flow runs on both harnesses: ``api`` (SQLite + local storage) and ``api_pg_s3`` (PostgreSQL +
SeaweedFS); jobs really run the ``ingest`` stage on the harness's in-process executor thread.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import tarfile
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select

from services.demo import schema
from shared.models import Demo, Job
from shared.storage import LocalStorage
from tests.bundle_factory import FactoryBundle, edit_manifest, edit_states, make_bundle
from tests.conftest import ApiHarness, embedded_settings

Json = dict[str, Any]
JOB_TIMEOUT_S = 120.0
TERMINAL = {"succeeded", "failed", "cancelled"}
# The factory bundles are valid but not reconstructible (random depth): these tests stop after ingest.
INGEST_ONLY: Json = {"stop_after": "ingest"}


# ---------------------------------------------------------------------------------------------- helpers


def tar_bytes(src: Path, mode: str = "w:gz", arcname: str = "bundle") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:  # type: ignore[call-overload]
        tf.add(src, arcname=arcname)
    return buf.getvalue()


def zip_bytes(src: Path, arcname: str = "bundle") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, f"{arcname}/{p.relative_to(src).as_posix()}")
    return buf.getvalue()


def tar_with(src: Path, extra: Callable[[tarfile.TarFile], None], mode: str = "w") -> bytes:
    """The bundle as a tar plus whatever ``extra`` adds (bad members)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:  # type: ignore[call-overload]
        tf.add(src, arcname="bundle")
        extra(tf)
    return buf.getvalue()


def add_file(tf: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tf.addfile(info, io.BytesIO(data))


def add_link(tf: tarfile.TarFile, name: str, target: str, kind: bytes = tarfile.SYMTYPE) -> None:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = target
    tf.addfile(info)


def upload(h: ApiHarness, data: bytes, *, raw: bool = False, headers: dict[str, str] | None = None) -> Any:
    hdrs = dict(headers or h.headers)
    if raw:
        hdrs["Content-Type"] = "application/octet-stream"
        return h.client.post("/v1/demos", content=data, headers=hdrs)
    return h.client.post("/v1/demos", files={"file": ("bundle.tar.gz", data)}, headers=hdrs)


def wait_job(h: ApiHarness, job_id: str, timeout_s: float = JOB_TIMEOUT_S) -> Json:
    deadline = time.monotonic() + timeout_s
    while True:
        r = h.client.get(f"/v1/jobs/{job_id}", headers=h.headers)
        assert r.status_code == 200, r.text
        view: Json = r.json()
        if view["status"] in TERMINAL:
            return view
        assert time.monotonic() < deadline, f"job {job_id} still {view['status']} after {timeout_s} s: {view}"
        time.sleep(0.1)


def uploads_dir(h: ApiHarness) -> Path:
    return h.ctx.settings.resolved_scratch_dir() / "uploads"


def assert_nothing_kept(h: ApiHarness) -> None:
    """No demo object in storage, no demo row, no temp file or folder left in the uploads scratch dir."""
    assert h.ctx.storage.list("demos/") == []
    with h.ctx.factory() as s:
        assert s.scalar(select(func.count()).select_from(Demo)) == 0
    left = list(uploads_dir(h).iterdir()) if uploads_dir(h).exists() else []
    assert left == [], f"left in scratch: {left}"


def assert_problems(body: Json, hint: bool = True) -> list[Json]:
    """``errors: [{where, problem, hint}]``, each non-empty (``hint`` may be empty unless ``hint``)."""
    errors = body["errors"]
    assert isinstance(errors, list) and errors, body
    for e in errors:
        assert set(e) >= {"where", "problem", "hint"}, e
        for field in ("where", "problem", "hint") if hint else ("where", "problem"):
            assert isinstance(e[field], str) and e[field].strip(), f"empty {field!r} in {e}"
    return list(errors)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(tmp_path_factory.mktemp("api_pristine") / "bundle")


@pytest.fixture(scope="module")
def archive(pristine: FactoryBundle) -> bytes:
    return tar_bytes(pristine.path)


@pytest.fixture
def bundle(pristine: FactoryBundle, tmp_path: Path) -> Path:
    path = tmp_path / "bundle"
    shutil.copytree(pristine.path, path)
    return path


@pytest.fixture(params=["api", "api_pg_s3"])
def harness(request: pytest.FixtureRequest) -> ApiHarness:
    h: ApiHarness = request.getfixturevalue(request.param)
    return h


def download(h: ApiHarness, url: str) -> bytes:
    if isinstance(h.ctx.storage, LocalStorage):
        assert url.startswith("http://testserver/v1/blobs/"), url
        r = h.client.get(url)
    else:  # a SigV4 presigned URL straight to SeaweedFS
        assert "X-Amz-Signature=" in url, url
        r = httpx.get(url, timeout=30)
    assert r.status_code == 200, (url, r.status_code, r.text[:300])
    return bytes(r.content)


# ---------------------------------------------------------------------------------------------- core flow


class TestCoreFlow:
    """upload -> job -> ingest runs -> artifacts download, on SQLite+local and PostgreSQL+S3."""

    def test_upload_job_artifacts(self, harness: ApiHarness, archive: bytes, pristine: FactoryBundle) -> None:
        h = harness
        r = upload(h, archive)
        assert r.status_code == 201, r.text
        demo = r.json()
        assert demo["sha256"] == hashlib.sha256(archive).hexdigest()
        assert demo["size_bytes"] == len(archive)
        assert demo["status"] == "valid"
        assert demo["archive_format"] == "tar.gz"
        assert demo["summary"]["n_frames"] == pristine.manifest.n_frames
        assert demo["summary"]["robot"] == "tiago_dual"
        assert sorted(demo["summary"]["cameras"]) == ["head", "right_wrist"]
        stored = h.ctx.storage.list(f"demos/{_tenant(h)}/")
        assert [o.key for o in stored] == [f"demos/{_tenant(h)}/{demo['sha256']}/bundle.tar.gz"]
        assert list(uploads_dir(h).iterdir()) == []

        # identical bytes, raw body this time -> the same demo, 200
        again = upload(h, archive, raw=True)
        assert again.status_code == 200, again.text
        assert again.json()["id"] == demo["id"]
        assert len(h.ctx.storage.list(f"demos/{_tenant(h)}/")) == 1

        listed = h.client.get("/v1/demos", headers=h.headers)
        assert listed.status_code == 200
        assert [d["id"] for d in listed.json()["items"]] == [demo["id"]]
        got = h.client.get(f"/v1/demos/{demo['id']}", headers=h.headers)
        assert got.status_code == 200
        assert {**got.json(), "created_at": None} == {**demo, "created_at": None}  # see test_timestamps_*

        r = h.client.post(
            "/v1/jobs", json={"demo_id": demo["id"], "spec": {"seed": 7, **INGEST_ONLY}}, headers=h.headers
        )
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert job["status"] in ("queued", "running", "succeeded")
        assert job["spec"]["seed"] == 7
        assert [st["name"] for st in job["stages"]] == ["ingest"]

        done = wait_job(h, job["id"])
        assert done["status"] == "succeeded", done
        assert done["progress"] == 1.0
        assert done["stages"][0]["status"] == "succeeded"
        assert done["stages"][0]["shards_done"] == done["stages"][0]["shards_total"] == 1
        assert done["cost"]["by_stage"]["ingest"]["shards"] == 1
        assert done["finished_at"] is not None

        r = h.client.get(f"/v1/jobs/{job['id']}/artifacts", headers=h.headers)
        assert r.status_code == 200, r.text
        items = {a["name"]: a for a in r.json()["items"]}
        assert set(items) == {"index.json", "preview.png"}
        index = json.loads(download(h, items["index.json"]["url"]))
        assert index["n_frames"] == pristine.manifest.n_frames
        assert index["states_rows"] == pristine.manifest.n_frames
        assert index["fps"] == pristine.manifest.fps
        assert index["robot"] == pristine.manifest.robot_id
        assert sorted(index["cameras"]) == sorted(pristine.manifest.cameras)
        assert [(s["kind"], s["start"], s["end"]) for s in index["segments"]] == [
            (s.kind, s.start, s.end) for s in pristine.manifest.segments
        ]
        png = download(h, items["preview.png"]["url"])
        assert png.startswith(b"\x89PNG") and len(png) == items["preview.png"]["size_bytes"]

        # events: JSON polling and the SSE stream (which ends because the job has finished)
        r = h.client.get(f"/v1/jobs/{job['id']}/events", params={"stream": "false"}, headers=h.headers)
        assert r.status_code == 200
        polled = r.json()
        assert polled["job_status"] == "succeeded"
        kinds = [(e["kind"], e["data"].get("status")) for e in polled["items"]]
        assert kinds[0] == ("job", "queued") and kinds[-1] == ("job", "succeeded")
        after = polled["items"][2]["id"]
        r = h.client.get(
            f"/v1/jobs/{job['id']}/events", params={"after": after, "stream": "false"}, headers=h.headers
        )
        assert [e["id"] for e in r.json()["items"]] == [e["id"] for e in polled["items"] if e["id"] > after]
        sse = h.client.get(f"/v1/jobs/{job['id']}/events", headers=h.headers)
        assert sse.status_code == 200
        assert sse.headers["content-type"].startswith("text/event-stream")
        ids = [int(line[4:]) for line in sse.text.splitlines() if line.startswith("id: ")]
        assert ids == [e["id"] for e in polled["items"]]
        assert "event: end" in sse.text and '"job_status": "succeeded"' in sse.text
        resumed = h.client.get(
            f"/v1/jobs/{job['id']}/events", headers={**h.headers, "Last-Event-ID": str(ids[-2])}
        )
        assert [int(line[4:]) for line in resumed.text.splitlines() if line.startswith("id: ")] == ids[-1:]

        # metrics now count the finished job and shard
        m = h.client.get("/metrics")
        assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
        assert 'wanda_jobs{status="succeeded"}' in m.text
        assert 'wanda_shards{stage="ingest",status="succeeded"}' in m.text
        assert 'wanda_shard_duration_seconds_count{stage="ingest"}' in m.text
        assert 'wanda_shard_duration_seconds_bucket{le="+Inf",stage="ingest"}' in m.text

        # another tenant sees none of it: 404, never 403
        other = h.new_tenant_headers()
        for path in (
            f"/v1/demos/{demo['id']}",
            f"/v1/jobs/{job['id']}",
            f"/v1/jobs/{job['id']}/artifacts",
            f"/v1/jobs/{job['id']}/events?stream=false",
            f"/v1/jobs/{job['id']}/events",
        ):
            r = h.client.get(path, headers=other)
            assert r.status_code == 404, (path, r.status_code, r.text)
        for path in (f"/v1/jobs/{job['id']}/cancel", f"/v1/jobs/{job['id']}/retry"):
            assert h.client.post(path, headers=other).status_code == 404, path
        r = h.client.post("/v1/jobs", json={"demo_id": demo["id"], "spec": INGEST_ONLY}, headers=other)
        assert r.status_code == 404, r.text
        assert h.client.get("/v1/demos", headers=other).json()["items"] == []
        assert h.client.get("/v1/jobs", headers=other).json()["items"] == []
        # the other tenant uploading the same bytes gets its own demo
        theirs = upload(h, archive, headers=other)
        assert theirs.status_code == 201 and theirs.json()["id"] != demo["id"]

    def test_other_formats_are_accepted(self, harness: ApiHarness, pristine: FactoryBundle) -> None:
        for data, fmt in (
            (zip_bytes(pristine.path), "zip"),
            (tar_bytes(pristine.path, "w"), "tar"),
            (tar_bytes(pristine.path, "w:bz2"), "tar.bz2"),
            (tar_bytes(pristine.path, "w:xz", arcname="."), "tar.xz"),  # no top-level folder
        ):
            r = upload(harness, data, raw=True)
            assert r.status_code == 201, r.text
            assert r.json()["archive_format"] == fmt


def _tenant(h: ApiHarness) -> str:
    from shared.auth import hash_key
    from shared.models import ApiKey

    with h.ctx.factory() as s:
        key = s.scalars(select(ApiKey).where(ApiKey.key_hash == hash_key(h.key))).one()
        return str(key.tenant_id)


# ---------------------------------------------------------------------------------------------- auth

V1_ROUTES = [
    ("GET", "/v1/demos"),
    ("POST", "/v1/demos"),
    ("GET", "/v1/demos/x"),
    ("GET", "/v1/jobs"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs/x"),
    ("POST", "/v1/jobs/x/cancel"),
    ("POST", "/v1/jobs/x/retry"),
    ("GET", "/v1/jobs/x/artifacts"),
    ("GET", "/v1/jobs/x/shards"),
    ("GET", "/v1/jobs/x/events"),
]


def test_every_v1_route_is_listed(api: ApiHarness) -> None:
    """Guards V1_ROUTES against new routes that would escape the auth test."""
    doc = api.client.get("/openapi.json").json()
    routes = {
        (m.upper(), path.replace("{demo_id}", "x").replace("{job_id}", "x"))
        for path, ops in doc["paths"].items()
        if path.startswith("/v1") and not path.startswith("/v1/blobs")
        for m in ops
    }
    assert routes == set(V1_ROUTES)


@pytest.mark.parametrize(("method", "path"), V1_ROUTES)
@pytest.mark.parametrize(
    "auth",
    [None, "Bearer", "Bearer    ", "Basic dXNlcjpwYXNz", "Bearer wrong-key", "bearer wanda_not_a_real_key"],
)
def test_missing_or_invalid_key_is_401(api: ApiHarness, method: str, path: str, auth: str | None) -> None:
    headers = {"Authorization": auth} if auth is not None else {}
    r = api.client.request(method, path, headers=headers)
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "Bearer"
    assert_problems(r.json(), hint=False)


def test_revoked_key_is_401(api: ApiHarness) -> None:
    from shared.auth import create_key, hash_key
    from shared.models import ApiKey, utcnow

    assert api.client.get("/v1/jobs", headers=api.headers).status_code == 200
    key = create_key(api.ctx.factory, "revoked-tenant")
    with api.ctx.factory() as s:
        s.scalars(select(ApiKey).where(ApiKey.key_hash == hash_key(key))).one().revoked_at = utcnow()
        s.commit()
    r = api.client.get("/v1/jobs", headers={"Authorization": f"Bearer {key}"})
    assert r.status_code == 401 and "revoked" in r.json()["errors"][0]["problem"]
    altered = api.client.get("/v1/jobs", headers={"Authorization": api.headers["Authorization"] + "x"})
    assert altered.status_code == 401


# ---------------------------------------------------------------------------------------------- jobs


@pytest.fixture
def demo_id(api: ApiHarness, archive: bytes) -> str:
    r = upload(api, archive)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


@pytest.fixture
def harness_demo(harness: ApiHarness, archive: bytes) -> tuple[ApiHarness, str]:
    r = upload(harness, archive)
    assert r.status_code == 201, r.text
    return harness, str(r.json()["id"])


@pytest.mark.parametrize(
    ("spec", "where", "text"),
    [
        ({"trajectories_per_scene": 0}, "spec.trajectories_per_scene", "greater than or equal to 1"),
        ({"trajectories_per_scene": "many"}, "spec.trajectories_per_scene", "valid integer"),
        ({"seed": -1}, "spec.seed", "greater than or equal to 0"),
        ({"colour": "blue"}, "spec.colour", "Extra inputs"),
        (
            {"cse": {"object_state_expansion": {"yaw_deg": 5}}},
            "spec.cse.object_state_expansion.yaw_deg",
            "Extra inputs",
        ),
        ({"robots": []}, "spec.robots", "at least 1"),
        ({"robots": ["Bad Name"]}, "spec.robots[0]", "pattern"),
        ({"spec_version": 2}, "spec.spec_version", "1"),
    ],
)
def test_bad_spec_is_422_with_field_location(
    api: ApiHarness, demo_id: str, spec: Json, where: str, text: str
) -> None:
    r = api.client.post("/v1/jobs", json={"demo_id": demo_id, "spec": spec}, headers=api.headers)
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    assert any(e["where"] == where and text in e["problem"] for e in errors), errors
    with api.ctx.factory() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 0


def test_unknown_robot_in_spec_is_422(api: ApiHarness, demo_id: str) -> None:
    body = {"demo_id": demo_id, "spec": {"robots": ["r2d2"]}}
    r = api.client.post("/v1/jobs", json=body, headers=api.headers)
    assert r.status_code == 422, r.text
    (e,) = assert_problems(r.json())
    assert e["where"] == "spec.robots[0]"
    assert "unknown robot 'r2d2'" in e["problem"] and "tiago_dual" in e["problem"]


@pytest.mark.parametrize(
    "body",
    [{}, {"demo_id": ""}, {"demo_id": 5}, {"demo_id": "x", "extra": 1}, [], "not json"],
)
def test_bad_job_body_is_422(api: ApiHarness, body: Any) -> None:
    r = api.client.post("/v1/jobs", json=body, headers=api.headers)
    assert r.status_code == 422, r.text
    assert r.json()["errors"]


def test_job_for_unknown_demo_is_404(api: ApiHarness) -> None:
    r = api.client.post("/v1/jobs", json={"demo_id": "nope"}, headers=api.headers)
    assert r.status_code == 404
    assert "upload it with POST /v1/demos" in r.json()["errors"][0]["problem"]


def test_idempotency_key(api: ApiHarness, demo_id: str) -> None:
    body = {"demo_id": demo_id, "spec": {"seed": 3, **INGEST_ONLY}}
    hk = {**api.headers, "Idempotency-Key": "abc-123"}
    first = api.client.post("/v1/jobs", json=body, headers=hk)
    assert first.status_code == 202, first.text
    second = api.client.post("/v1/jobs", json=body, headers=hk)
    assert second.status_code == 200, second.text
    assert second.json()["id"] == first.json()["id"]
    assert second.headers["location"] == first.headers["location"]
    conflict = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": {"seed": 4, **INGEST_ONLY}}, headers=hk
    )
    assert conflict.status_code == 409, conflict.text
    assert "Idempotency-Key" in conflict.json()["errors"][0]["problem"]
    # the same key from another tenant is independent
    other = api.new_tenant_headers()
    r = api.client.post("/v1/jobs", json=body, headers={**other, "Idempotency-Key": "abc-123"})
    assert r.status_code == 404  # their tenant cannot see the demo, the key does not leak the job
    with api.ctx.factory() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 1
    assert wait_job(api, first.json()["id"])["status"] == "succeeded"


def test_stop_after_cuts_the_pipeline(api: ApiHarness, demo_id: str) -> None:
    api.executor.stop()  # keep the jobs queued: only their stage rows matter here
    stages = {}
    for stop in (None, "ingest", "reconstruct", "plan", "render", "package", "report"):
        spec = {} if stop is None else {"stop_after": stop}
        r = api.client.post("/v1/jobs", json={"demo_id": demo_id, "spec": spec}, headers=api.headers)
        assert r.status_code == 202, r.text
        stages[stop] = [st["name"] for st in r.json()["stages"]]
    assert stages[None] == stages["report"]
    assert stages["report"] == ["ingest", "reconstruct", "configure", "plan", "render", "package", "report"]
    assert stages["package"] == ["ingest", "reconstruct", "configure", "plan", "render", "package"]
    assert stages["render"] == ["ingest", "reconstruct", "configure", "plan", "render"]
    assert stages["plan"] == ["ingest", "reconstruct", "configure", "plan"]
    assert stages["reconstruct"] == ["ingest", "reconstruct"]
    assert stages["ingest"] == ["ingest"]
    r = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": {"stop_after": "polish"}}, headers=api.headers
    )
    assert r.status_code == 422 and "stop_after" in r.text


def test_idempotency_key_under_concurrency(harness_demo: tuple[ApiHarness, str]) -> None:
    api, demo_id = harness_demo
    body = {"demo_id": demo_id, "spec": INGEST_ONLY}
    hk = {**api.headers, "Idempotency-Key": "race"}
    results: list[tuple[int, str]] = []

    def go() -> None:
        r = api.client.post("/v1/jobs", json=body, headers=hk)
        results.append((r.status_code, r.json().get("id", r.text)))

    threads = [threading.Thread(target=go) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(c for c, _ in results) == [200] * 5 + [202], results
    assert len({i for _, i in results}) == 1


def test_list_jobs_pagination_and_status_filter(harness_demo: tuple[ApiHarness, str]) -> None:
    api, demo_id = harness_demo
    api.executor.stop()  # keep every job queued
    ids = []
    for i in range(7):
        r = api.client.post(
            "/v1/jobs", json={"demo_id": demo_id, "spec": {"seed": i, **INGEST_ONLY}}, headers=api.headers
        )
        assert r.status_code == 202
        ids.append(r.json()["id"])
    seen: list[str] = []
    cursor: str | None = None
    pages = 0
    while True:
        params: dict[str, Any] = {"limit": 3}
        if cursor:
            params["cursor"] = cursor
        r = api.client.get("/v1/jobs", params=params, headers=api.headers)
        assert r.status_code == 200, r.text
        page = r.json()
        assert len(page["items"]) <= 3
        assert all(j["cost"] is None for j in page["items"])
        seen += [j["id"] for j in page["items"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert pages == 3
    assert seen == list(reversed(ids))  # newest first, no duplicates, nothing skipped
    cancelled = api.client.post(f"/v1/jobs/{ids[0]}/cancel", headers=api.headers)
    assert cancelled.status_code == 202
    q = api.client.get("/v1/jobs", params={"status": "queued"}, headers=api.headers).json()
    assert [j["id"] for j in q["items"]] == list(reversed(ids[1:]))
    c = api.client.get("/v1/jobs", params={"status": "cancelled"}, headers=api.headers).json()
    assert [j["id"] for j in c["items"]] == [ids[0]]
    assert api.client.get("/v1/jobs", params={"status": "succeeded"}, headers=api.headers).json() == {
        "items": [],
        "next_cursor": None,
    }


@pytest.mark.parametrize(
    ("params", "code"),
    [
        ({"status": "bogus"}, 422),
        ({"limit": 0}, 422),
        ({"limit": 501}, 422),
        ({"limit": "x"}, 422),
        ({"cursor": "!!!"}, 400),
        ({"cursor": "bm90LWEtZGF0ZXx4"}, 400),  # base64 of "not-a-date|x"
        ({"cursor": "//79"}, 400),  # not UTF-8 once decoded
    ],
)
def test_list_jobs_bad_params(api: ApiHarness, params: Json, code: int) -> None:
    r = api.client.get("/v1/jobs", params=params, headers=api.headers)
    assert r.status_code == code, r.text
    assert_problems(r.json(), hint=False)


def test_cancel_queued_job(api: ApiHarness, demo_id: str) -> None:
    api.executor.stop()
    job = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    assert job["status"] == "queued"
    r = api.client.post(f"/v1/jobs/{job['id']}/cancel", headers=api.headers)
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "cancelled" and r.json()["cancel_requested"] is True
    again = api.client.post(f"/v1/jobs/{job['id']}/cancel", headers=api.headers)
    assert again.status_code == 202  # cancelling a cancelled job is a no-op
    retry = api.client.post(f"/v1/jobs/{job['id']}/retry", headers=api.headers)
    assert retry.status_code == 409 and "only failed jobs" in retry.json()["errors"][0]["problem"]
    ev = api.client.get(f"/v1/jobs/{job['id']}/events", params={"stream": "false"}, headers=api.headers)
    assert ("cancel_requested", None) in [(e["kind"], e["data"].get("status")) for e in ev.json()["items"]]
    assert ev.json()["job_status"] == "cancelled"


def test_cancel_and_retry_of_succeeded_job_conflict(api: ApiHarness, demo_id: str) -> None:
    job = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    assert wait_job(api, job["id"])["status"] == "succeeded"
    r = api.client.post(f"/v1/jobs/{job['id']}/cancel", headers=api.headers)
    assert r.status_code == 409 and "already succeeded" in r.json()["errors"][0]["problem"]
    r = api.client.post(f"/v1/jobs/{job['id']}/retry", headers=api.headers)
    assert r.status_code == 409


def test_failed_job_reports_failures_and_retries(api: ApiHarness, tmp_path: Path) -> None:
    """Upload validation samples frames; ingest validates every frame, so a bad unsampled frame fails it."""
    import cv2

    from services.demo.validate_media import sample_indices

    fb = make_bundle(tmp_path / "long", n_frames=48, seed=5)
    unsampled = next(i for i in range(48) if i not in sample_indices(48))
    cv2.imwrite(str(fb.path / schema.depth_frame_path("head", unsampled)), np.zeros((24, 32), np.uint8))
    r = upload(api, tar_bytes(fb.path))
    assert r.status_code == 201, r.text
    job = api.client.post(
        "/v1/jobs", json={"demo_id": r.json()["id"], "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    done = wait_job(api, job["id"])
    assert done["status"] == "failed", done
    assert done["stages"][0]["status"] == "failed"
    (failure,) = done["failures"]
    assert failure["stage"] == "ingest" and f"{unsampled:06d}.png" in failure["error"]
    assert api.client.get(f"/v1/jobs/{job['id']}/artifacts", headers=api.headers).json()["items"] == []
    r = api.client.post(f"/v1/jobs/{job['id']}/retry", headers=api.headers)
    assert r.status_code == 202, r.text
    assert r.json()["shards_requeued"] == 1
    assert r.json()["status"] in ("running", "failed")
    again = wait_job(api, job["id"])
    assert again["status"] == "failed"  # same bytes, same verdict
    events = api.client.get(f"/v1/jobs/{job['id']}/events", params={"stream": "false"}, headers=api.headers)
    assert any(e["data"].get("retried") for e in events.json()["items"])


@pytest.mark.parametrize(
    "path", ["/v1/jobs/nope", "/v1/jobs/nope/artifacts", "/v1/jobs/nope/events", "/v1/jobs/nope/shards"]
)
def test_unknown_job_is_404(api: ApiHarness, path: str) -> None:
    r = api.client.get(path, headers=api.headers)
    assert r.status_code == 404
    assert_problems(r.json(), hint=False)


def test_job_shards_show_each_execution(api: ApiHarness, demo_id: str) -> None:
    """GET /v1/jobs/{id}/shards: every shard with its executions (token, worker, outcome), filtered by
    stage and status, paged; another tenant's job is 404 and a bad filter 422."""
    job = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    assert wait_job(api, job["id"])["status"] == "succeeded"
    r = api.client.get(f"/v1/jobs/{job['id']}/shards", headers=api.headers)
    assert r.status_code == 200, r.text
    page = r.json()
    assert page["total"] == 1 and page["next_offset"] is None
    (shard,) = page["items"]
    assert (shard["stage"], shard["position"], shard["status"]) == ("ingest", 0, "succeeded")
    assert (shard["attempts"], shard["executions"]) == (1, 1)
    (run,) = shard["history"]
    assert (run["token"], run["outcome"]) == (1, "succeeded")
    assert run["worker"] == shard["worker"] and run["finished_at"] is not None
    empty = api.client.get(
        f"/v1/jobs/{job['id']}/shards", params={"stage": "render"}, headers=api.headers
    ).json()
    assert (empty["items"], empty["total"]) == ([], 0)
    failed = api.client.get(
        f"/v1/jobs/{job['id']}/shards", params={"status": "failed"}, headers=api.headers
    ).json()
    assert failed["total"] == 0
    bad = api.client.get(f"/v1/jobs/{job['id']}/shards", params={"status": "lost"}, headers=api.headers)
    assert bad.status_code == 422
    other = api.client.get(f"/v1/jobs/{job['id']}/shards", headers=api.new_tenant_headers())
    assert other.status_code == 404
    doc = api.client.get("/openapi.json").json()
    schema = doc["paths"]["/v1/jobs/{job_id}/shards"]["get"]["responses"]["200"]["content"]
    assert schema["application/json"]["schema"]["$ref"].endswith("/ShardPage")


def test_bad_last_event_id_is_ignored(api: ApiHarness, demo_id: str) -> None:
    job = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    wait_job(api, job["id"])
    r = api.client.get(f"/v1/jobs/{job['id']}/events", headers={**api.headers, "Last-Event-ID": "zzz"})
    assert r.status_code == 200 and "event: end" in r.text


def test_blob_links_are_signed(api: ApiHarness, demo_id: str) -> None:
    job = api.client.post(
        "/v1/jobs", json={"demo_id": demo_id, "spec": INGEST_ONLY}, headers=api.headers
    ).json()
    wait_job(api, job["id"])
    url = api.client.get(f"/v1/jobs/{job['id']}/artifacts", headers=api.headers).json()["items"][0]["url"]
    assert api.client.get(url).status_code == 200
    assert api.client.get(url.replace("sig=", "sig=0")).status_code == 403
    assert api.client.get(url.split("?")[0]).status_code == 422
    base, _, q = url.partition("?")
    assert api.client.get(base + "x?" + q).status_code == 403  # signature covers the key


# ---------------------------------------------------------------------------------------------- uploads


def _zip_of(members: list[tuple[str, bytes]], external_attr: int | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            if external_attr is not None:
                info.external_attr = external_attr
            zf.writestr(info, data)
    return buf.getvalue()


def _zip_bundle_plus(src: Path, name: str, data: bytes, external_attr: int | None = None) -> bytes:
    buf = io.BytesIO(zip_bytes(src))
    with zipfile.ZipFile(buf, "a", zipfile.ZIP_DEFLATED) as zf:
        info = zipfile.ZipInfo(name)
        info.compress_type = zipfile.ZIP_DEFLATED
        if external_attr is not None:
            info.external_attr = external_attr
        zf.writestr(info, data)
    return buf.getvalue()


def _corrupt_png(path: Path) -> None:
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)


def _truncate(data: bytes) -> bytes:
    return data[: len(data) // 2]


# (bundle edit, where, problem substring); where "" = any location
BUNDLE_CORRUPTIONS: dict[str, tuple[Callable[[Path], object], str, str]] = {
    "missing_manifest": (lambda b: (b / schema.MANIFEST).unlink(), "manifest.json", "missing"),
    "bad_manifest_json": (
        lambda b: (b / schema.MANIFEST).write_text('{"robot_id": "tiago_dual",'),
        "manifest.json",
        "not valid JSON",
    ),
    "manifest_not_object": (
        lambda b: (b / schema.MANIFEST).write_text("[1, 2]"),
        "manifest.json",
        "must be a JSON object",
    ),
    "schema_missing_field": (
        lambda b: edit_manifest(b, lambda m: m.pop("fps")),
        "manifest.json:fps",
        "Field required",
    ),
    "unsupported_format_version": (
        lambda b: edit_manifest(b, lambda m: m.update(format_version=2)),
        "manifest.json:format_version",
        "unsupported format_version 2",
    ),
    "unknown_robot": (
        lambda b: edit_manifest(b, lambda m: m.update(robot_id="r2d2")),
        "manifest.json:robot_id",
        "unknown robot 'r2d2'",
    ),
    "unknown_mount_frame": (
        lambda b: edit_manifest(b, lambda m: m["cameras"]["right_wrist"]["mount"].update(frame="nope_link")),
        "manifest.json:cameras.right_wrist.mount.frame",
        "no frame 'nope_link'",
    ),
    "head_camera_unknown": (
        lambda b: edit_manifest(b, lambda m: m.update(head_camera="front")),
        "manifest.json:head_camera",
        "'front' is not one of the cameras",
    ),
    "segment_out_of_bounds": (
        lambda b: edit_manifest(b, lambda m: m["segments"][1].update(end=20)),
        "manifest.json:segments[1]",
        "runs past the last frame",
    ),
    "segments_overlap": (
        lambda b: edit_manifest(b, lambda m: m["segments"][0].update(end=8)),
        "manifest.json:segments[1]",
        "overlaps segments[0]",
    ),
    "segment_unknown_object": (
        lambda b: edit_manifest(b, lambda m: m["segments"][1].update(object="cup")),
        "manifest.json:segments[1].object",
        "unknown object 'cup'",
    ),
    "missing_states": (lambda b: (b / schema.STATES).unlink(), "states.parquet", "missing"),
    "unreadable_states": (
        lambda b: (b / schema.STATES).write_bytes(b"PAR1" + bytes(range(256)) + b"PAR1"),
        "states.parquet",
        "unreadable parquet",
    ),
    "states_short": (
        lambda b: edit_states(b, lambda c: [c.__setitem__(k, v[:-1]) for k, v in list(c.items())]),
        "states.parquet",
        "has 11 rows",
    ),
    "states_nan": (
        lambda b: edit_states(b, lambda c: c["base_x"].__setitem__(7, np.nan)),
        "states.parquet:row 7 column base_x",
        "value is nan",
    ),
    "joint_outside_limits": (
        lambda b: edit_states(b, lambda c: c["arm_right_3_joint"].__setitem__(2, 5.0)),
        "states.parquet:row 2 column arm_right_3_joint",
        "outside the URDF limits",
    ),
    "timestamps_not_increasing": (
        lambda b: edit_states(b, lambda c: c["timestamp"].__setitem__(5, c["timestamp"][4])),
        "states.parquet:row 5 column timestamp",
        "does not come after row 4",
    ),
    "missing_rgb_frame": (
        lambda b: (b / "cameras/right_wrist/rgb/000004.png").unlink(),
        "cameras/right_wrist/rgb/000004.png",
        "missing RGB frame 4",
    ),
    "missing_video": (
        lambda b: (b / schema.rgb_video_path("head")).unlink(),
        "cameras/head/rgb.mp4",
        "missing",
    ),
    "corrupt_video": (
        lambda b: (b / schema.rgb_video_path("head")).write_bytes(
            np.random.default_rng(0).bytes((b / schema.rgb_video_path("head")).stat().st_size)
        ),
        "cameras/head/rgb.mp4",
        "",
    ),
    "corrupt_depth_png": (
        lambda b: _corrupt_png(b / schema.depth_frame_path("head", 0)),
        "cameras/head/depth/000000.png",
        "corrupt or unreadable image",
    ),
    "corrupt_mask_png": (
        lambda b: (b / schema.mask_frame_path("head", "bottle", 7)).write_bytes(b"nope"),
        "cameras/head/masks/bottle/000007.png",
        "corrupt",
    ),
    "masks_missing_for_contact": (
        lambda b: (b / schema.mask_frame_path("head", "bottle", 8)).unlink(),
        "cameras/head/masks/bottle/000008.png",
        "for 1 of 6 frames",
    ),
    "missing_depth_folder": (
        lambda b: shutil.rmtree(b / "cameras/right_wrist/depth"),
        "cameras/right_wrist/depth/",
        "missing folder",
    ),
}


@pytest.mark.parametrize("case", sorted(BUNDLE_CORRUPTIONS))
def test_invalid_bundle_is_422_and_nothing_is_kept(api: ApiHarness, bundle: Path, case: str) -> None:
    corrupt, where, text = BUNDLE_CORRUPTIONS[case]
    corrupt(bundle)
    r = upload(api, tar_bytes(bundle))
    assert r.status_code == 422, r.text
    errors = assert_problems(r.json())
    assert any(e["where"] == where and text in e["problem"] for e in errors), errors
    assert_nothing_kept(api)


def _tar_gz_bomb() -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        add_file(tf, "bundle/manifest.json", b"{}")
        add_file(tf, "bundle/padding.bin", bytes(32 << 20))
    return buf.getvalue()


# archive-level rejections: (archive builder from the bundle folder, where-suffix, problem substring)
ARCHIVE_CASES: dict[str, tuple[Callable[[Path], bytes], str, str]] = {
    "not_an_archive": (lambda b: b"hello, not an archive\n" * 40, "upload", "not a supported archive"),
    "random_bytes": (lambda b: np.random.default_rng(1).bytes(4096), "upload", "not a supported archive"),
    "zip_slip": (
        lambda b: _zip_bundle_plus(b, "../evil.txt", b"pwned"),
        ":../evil.txt",
        "path escapes the target folder",
    ),
    "tar_slip": (
        lambda b: tar_with(b, lambda tf: add_file(tf, "bundle/../../evil.txt", b"x")),
        ":bundle/../../evil.txt",
        "path escapes the target folder",
    ),
    "tar_absolute_path": (
        lambda b: tar_with(b, lambda tf: add_file(tf, "/etc/evil", b"x")),
        ":/etc/evil",
        "absolute path",
    ),
    "zip_absolute_path": (lambda b: _zip_bundle_plus(b, "/tmp/evil", b"x"), ":/tmp/evil", "absolute path"),
    "tar_symlink": (
        lambda b: tar_with(b, lambda tf: add_link(tf, "bundle/link.png", "/etc/passwd")),
        ":bundle/link.png",
        "symbolic link",
    ),
    "tar_hardlink": (
        lambda b: tar_with(b, lambda tf: add_link(tf, "bundle/hard.png", "bundle/x", tarfile.LNKTYPE)),
        ":bundle/hard.png",
        "hard link",
    ),
    "zip_symlink": (
        lambda b: _zip_bundle_plus(b, "bundle/link", b"/etc/passwd", external_attr=0o120777 << 16),
        ":bundle/link",
        "symbolic link",
    ),
    "zip_bomb_ratio": (
        lambda b: _zip_of([("bundle/manifest.json", b"{}"), ("bundle/zeros.bin", bytes(16 << 20))]),
        ":bundle/zeros.bin",
        "compression bomb",
    ),
    "tar_gz_bomb_ratio": (lambda b: _tar_gz_bomb(), ":bundle/padding.bin", "compression bomb"),
    "truncated_tar_gz": (lambda b: _truncate(tar_bytes(b)), "", "corrupt or truncated"),
    "truncated_zip": (lambda b: _truncate(zip_bytes(b)), "", "corrupt or truncated"),
    "empty_tar_gz": (lambda b: _empty_tar("w:gz"), "", "the archive is empty"),
    "empty_plain_tar": (lambda b: _empty_tar("w"), "upload", "not a supported archive"),
}


def _empty_tar(mode: str) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode):  # type: ignore[call-overload]
        pass
    return buf.getvalue()


@pytest.mark.parametrize("case", sorted(ARCHIVE_CASES))
def test_unsafe_archive_is_422_and_nothing_is_kept(api: ApiHarness, bundle: Path, case: str) -> None:
    build, where, text = ARCHIVE_CASES[case]
    data = build(bundle)
    r = upload(api, data, raw=True)
    assert r.status_code == 422, (r.status_code, r.text[:500])
    errors = assert_problems(r.json())
    assert any(e["where"].endswith(where) and text in e["problem"] for e in errors), errors
    assert_nothing_kept(api)


@pytest.fixture
def small_cap(tmp_path: Path) -> Iterator[ApiHarness]:
    h = ApiHarness(embedded_settings(tmp_path / "home", max_upload_bytes=10_000))
    yield h
    h.close()


def test_upload_over_the_cap_is_413(small_cap: ApiHarness, archive: bytes) -> None:
    assert len(archive) > 10_000
    h = small_cap
    for raw in (False, True):
        r = upload(h, archive, raw=raw)
        assert r.status_code == 413, r.text
        assert "10000" in r.json()["errors"][0]["problem"]
        assert_nothing_kept(h)

    # no Content-Length (chunked): the stream is cut off while it is written
    def chunks() -> Iterator[bytes]:
        for i in range(0, len(archive), 4096):
            yield archive[i : i + 4096]

    r = h.client.post(
        "/v1/demos", content=chunks(), headers={**h.headers, "Content-Type": "application/octet-stream"}
    )
    assert r.status_code == 413, r.text
    assert "WANDA_MAX_UPLOAD_BYTES" in r.json()["errors"][0]["problem"]
    assert_nothing_kept(h)
    # a lying Content-Length is not trusted either
    r = h.client.post(
        "/v1/demos",
        content=archive,
        headers={**h.headers, "Content-Type": "application/octet-stream", "Content-Length": "100"},
    )
    assert r.status_code in (400, 413), r.text
    assert_nothing_kept(h)


def test_upload_just_under_the_cap_is_accepted(tmp_path: Path, archive: bytes) -> None:
    h = ApiHarness(embedded_settings(tmp_path / "home", max_upload_bytes=len(archive)))
    try:
        assert upload(h, archive, raw=True).status_code == 201
    finally:
        h.close()


@pytest.mark.parametrize("ctype", ["text/plain", "application/json", "image/png", "text/plain; charset=x"])
def test_unsupported_content_type_is_415(api: ApiHarness, archive: bytes, ctype: str) -> None:
    r = api.client.post("/v1/demos", content=archive, headers={**api.headers, "Content-Type": ctype})
    assert r.status_code == 415, r.text
    assert "multipart/form-data" in r.json()["errors"][0]["problem"]
    assert_nothing_kept(api)


def test_multipart_without_file_field_is_400(api: ApiHarness, archive: bytes) -> None:
    r = api.client.post("/v1/demos", files={"bundle": ("b.tar.gz", archive)}, headers=api.headers)
    assert r.status_code == 400, r.text
    assert "no field named 'file'" in r.json()["errors"][0]["problem"]
    r = api.client.post("/v1/demos", data={"note": "hi"}, files={"other": ("x", b"x")}, headers=api.headers)
    assert r.status_code == 400
    assert_nothing_kept(api)


def test_multipart_with_two_file_fields_is_400(api: ApiHarness, archive: bytes) -> None:
    r = api.client.post(
        "/v1/demos", files=[("file", ("a.tgz", archive)), ("file", ("b.tgz", archive))], headers=api.headers
    )
    assert r.status_code == 400, r.text
    assert "exactly one" in r.json()["errors"][0]["problem"]
    assert_nothing_kept(api)


def test_multipart_with_other_fields_and_file_is_accepted(api: ApiHarness, archive: bytes) -> None:
    r = api.client.post(
        "/v1/demos", data={"note": "x" * 1000}, files={"file": ("b.tgz", archive)}, headers=api.headers
    )
    assert r.status_code == 201, r.text
    assert r.json()["sha256"] == hashlib.sha256(archive).hexdigest()


@pytest.mark.parametrize(
    ("headers", "body"),
    [
        ({"Content-Type": "application/octet-stream"}, b""),
        ({"Content-Type": "multipart/form-data"}, b"--x\r\n"),  # no boundary
        ({"Content-Type": "multipart/form-data; boundary=xyz"}, b"garbage without boundaries"),
        ({"Content-Type": "multipart/form-data; boundary=xyz"}, b"--xyz\r\nbroken"),
        (  # the file part never reaches its closing boundary
            {"Content-Type": "multipart/form-data; boundary=xyz"},
            b'--xyz\r\nContent-Disposition: form-data; name="file"; filename="b.tgz"\r\n\r\n\x1f\x8bpartial',
        ),
    ],
)
def test_empty_or_malformed_upload_is_400(api: ApiHarness, headers: dict[str, str], body: bytes) -> None:
    r = api.client.post("/v1/demos", content=body, headers={**api.headers, **headers})
    assert r.status_code == 400, (r.status_code, r.text)
    assert_nothing_kept(api)


def test_parallel_identical_uploads_make_one_demo(harness: ApiHarness, archive: bytes) -> None:
    h = harness
    results: list[tuple[int, str]] = []
    lock = threading.Lock()
    barrier = threading.Barrier(10)

    def go(raw: bool) -> None:
        barrier.wait()
        r = upload(h, archive, raw=raw)
        with lock:
            results.append((r.status_code, r.json().get("id", r.text)))

    threads = [threading.Thread(target=go, args=(i % 2 == 0,)) for i in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert len(results) == 10
    assert {c for c, _ in results} <= {200, 201}, results
    assert [c for c, _ in results].count(201) >= 1
    assert len({i for _, i in results}) == 1, results
    tenant = _tenant(h)  # PostgreSQL and SeaweedFS are shared by the session's tests
    assert len(h.ctx.storage.list(f"demos/{tenant}/")) == 1
    with h.ctx.factory() as s:
        assert s.scalar(select(func.count()).where(Demo.tenant_id == tenant)) == 1
    assert list(uploads_dir(h).iterdir()) == []


# ---------------------------------------------------------------------------------------------- system


def test_healthz(harness: ApiHarness) -> None:
    r = harness.client.get("/healthz")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok" and body["mode"] == "embedded"
    assert set(body["checks"]) == {"database", "broker", "storage"}
    assert all(v.startswith("ok") for v in body["checks"].values())


def test_healthz_names_the_failing_check(api: ApiHarness) -> None:
    class Down:
        def check(self) -> None:
            raise ConnectionError("broker down")

        def send(self, kind: str, ref_id: str, queue: str) -> None:
            raise ConnectionError("broker down")

    real = api.ctx.dispatcher
    object.__setattr__(api.ctx, "dispatcher", Down())
    try:
        r = api.client.get("/healthz")
    finally:
        object.__setattr__(api.ctx, "dispatcher", real)
    assert r.status_code == 503
    assert r.json()["checks"]["broker"].startswith("error: ConnectionError")
    assert r.json()["checks"]["database"] == "ok"


def test_metrics_exposes_the_families_with_no_jobs(api: ApiHarness) -> None:
    r = api.client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    for family in ("wanda_jobs", "wanda_shards", "wanda_shard_duration_seconds", "wanda_http_requests_total"):
        assert f"# TYPE {family} " in r.text, family


def test_openapi_documents_the_upload_body(api: ApiHarness) -> None:
    doc = api.client.get("/openapi.json").json()
    content = doc["paths"]["/v1/demos"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/octet-stream", "multipart/form-data"}
    assert "idempotency-key" in [p["name"].lower() for p in doc["paths"]["/v1/jobs"]["post"]["parameters"]]


def test_timestamps_are_timezone_aware_and_stable(harness: ApiHarness, archive: bytes) -> None:
    """POST and GET of the same demo/job report the same, UTC-qualified ``created_at``."""
    h = harness
    posted = upload(h, archive).json()
    got = h.client.get(f"/v1/demos/{posted['id']}", headers=h.headers).json()
    job = h.client.post(
        "/v1/jobs", json={"demo_id": posted["id"], "spec": INGEST_ONLY}, headers=h.headers
    ).json()
    done = wait_job(h, job["id"])
    stamps = [posted["created_at"], got["created_at"], done["created_at"], done["finished_at"]]
    stamps += [done["stages"][0]["started_at"]]
    assert posted["created_at"] == got["created_at"]
    assert all(t.endswith("+00:00") for t in stamps), stamps


# routes whose success body is not JSON: the event stream, the Prometheus text, blob bytes
NON_JSON = {("GET", "/v1/jobs/{job_id}/events"), ("GET", "/metrics"), ("GET", "/v1/blobs/{key}")}


def test_openapi_declares_the_body_of_every_json_response(api: ApiHarness) -> None:
    """Every JSON route's success response names its schema (api/schemas.py), so clients can generate
    types from /openapi.json; the dashboard's HTML pages are left out."""
    doc = api.client.get("/openapi.json").json()
    missing = []
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            key = (method.upper(), path.replace("{key:path}", "{key}"))
            if key in NON_JSON or not (path.startswith("/v1") or path == "/healthz"):
                continue
            ok = [r for code, r in op["responses"].items() if code.startswith("2")]
            schemas = [r.get("content", {}).get("application/json", {}).get("schema") for r in ok]
            if not any(s and ("$ref" in s or s.get("type") == "object") for s in schemas):
                missing.append(key)
    assert missing == []
    job = doc["components"]["schemas"]["JobOut"]
    assert {"id", "status", "progress", "stages", "cost"} <= set(job["properties"])


def test_a_view_with_an_undeclared_field_fails_its_response_model() -> None:
    """The response models forbid extra fields: a view that grows one cannot drift from the schema."""
    from pydantic import ValidationError

    from api.schemas import DemoOut

    view = {
        "id": "d",
        "sha256": "0" * 64,
        "size_bytes": 1,
        "status": "valid",
        "archive_format": "tar",
        "summary": None,
        "created_at": "2026-01-01T00:00:00",
    }
    DemoOut.model_validate(view)
    with pytest.raises(ValidationError):
        DemoOut.model_validate({**view, "storage_key": "demos/t/x"})
