"""The web dashboard (``/dashboard``): its files as served, and a real Chromium driving it.

The browser test runs Debian's ``/usr/bin/chromium`` through ``/usr/bin/chromedriver`` (Selenium) against a
live ``wanda serve`` in distributed mode (PostgreSQL + Redis + SeaweedFS) with a real Celery worker running
``synthetic`` jobs whose shards sleep about a second, so progress is seen to move. Screenshots for people
land in ``out/screenshots/``.
"""

from __future__ import annotations

import base64
import contextlib
import io
import re
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from sqlalchemy import select

from api.dashboard import STATIC_DIR
from shared.auth import create_key
from shared.context import AppContext
from shared.jobs import create_job
from shared.models import Artifact, Tenant
from tests.conftest import ApiHarness
from tests.distributed import Cluster
from tests.live import Server

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = ROOT / "out" / "screenshots"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROME_ARGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--window-size=1280,1000",
)
XSS_NAME = '<img src=x onerror="window.__xss=1">.txt'


# ------------------------------------------------------------------------------------ served files


def test_dashboard_files_are_served_with_their_types(api: ApiHarness) -> None:
    c = api.client
    page = c.get("/dashboard")
    assert page.status_code == 200
    assert page.headers["content-type"] == "text/html; charset=utf-8"
    csp = page.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    assert page.headers["referrer-policy"] == "no-referrer"
    assert page.content == (STATIC_DIR / "index.html").read_bytes()
    refs = set(re.findall(r'(?:src|href)="(/dashboard/static/[^"]+)"', page.text))
    assert refs == {
        "/dashboard/static/app.js",
        "/dashboard/static/style.css",
        "/dashboard/static/favicon.svg",
    }
    types = {
        "/dashboard/static/app.js": "text/javascript; charset=utf-8",
        "/dashboard/static/style.css": "text/css; charset=utf-8",
        "/dashboard/static/favicon.svg": "image/svg+xml",
    }
    for path, ctype in types.items():
        r = c.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-type"] == ctype, path
        assert r.content == (STATIC_DIR / path.rsplit("/", 1)[1]).read_bytes()
    # no inline script anywhere: the CSP forbids it, so the page must not need it
    assert re.search(r"<script(?![^>]*\bsrc=)", page.text) is None
    assert c.get("/dashboard/", follow_redirects=False).headers["location"] == "/dashboard"
    for bad in ("nope.js", "..%2F__init__.py", "%2E%2E%2F%2E%2E%2Fpyproject.toml", ".hidden"):
        assert c.get(f"/dashboard/static/{bad}").status_code == 404, bad
    # the page is not part of the API's schema (schemathesis and clients see only /v1 and system routes)
    assert not [p for p in c.get("/openapi.json").json()["paths"] if p.startswith("/dashboard")]


def test_dashboard_script_never_writes_markup() -> None:
    """API strings reach the page only as text: no markup sinks at all in the script."""
    js = (STATIC_DIR / "app.js").read_text()
    code = re.sub(r"//[^\n]*", "", js)  # comments may name the sinks they avoid
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
        assert sink not in code, f"app.js uses {sink}"
    assert "textContent" in code
    # the key lives in sessionStorage only
    assert "sessionStorage" in code
    for store in ("localStorage", "document.cookie", "indexedDB"):
        assert store not in code, f"app.js uses {store}"


# --------------------------------------------------------------------------------------- browser


def _require_browser() -> None:
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.fail(
            f"{' and '.join(missing)} missing: run `make services` (installs Debian's chromium and "
            "chromium-driver) before the dashboard browser test",
            pytrace=False,
        )
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.fail("selenium is not installed: run `make setup` (it is in the dev extra)", pytrace=False)


def test_a_missing_browser_fails_and_names_the_fix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(sys.modules[__name__], "CHROMIUM", tmp_path / "no-chromium")
    with pytest.raises(pytest.fail.Exception, match=r"no-chromium missing: run `make services`"):
        _require_browser()


@contextlib.contextmanager
def _chromium(profile: Path, log: Path) -> Iterator[Any]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in CHROME_ARGS:
        opts.add_argument(arg)
    opts.add_argument(f"--user-data-dir={profile}")
    driver = webdriver.Chrome(options=opts, service=Service(str(CHROMEDRIVER), log_output=str(log)))
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def _tenant_id(ctx: AppContext, name: str) -> str:
    with ctx.factory() as s:
        return s.scalars(select(Tenant.id).where(Tenant.name == name)).one()


def _png(w: int = 96, h: int = 64) -> bytes:
    from PIL import Image

    img = Image.new("RGB", (w, h))
    for x in range(w):
        for y in range(h):
            img.putpixel((x, y), (x * 255 // w, y * 255 // h, 160))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _mp4(tmp: Path) -> bytes:
    import av
    import numpy as np

    path = tmp / "preview.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=8)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(16):
            frame = np.full((48, 64, 3), (i * 15, 80, 200 - i * 10), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path.read_bytes()


def _add_artifact(ctx: AppContext, job_id: str, name: str, data: bytes, content_type: str) -> str:
    """Store an artifact the way a stage does (object in S3 + its row), for the preview kinds the synthetic
    pipeline does not make."""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    key = f"jobs/{job_id}/synthetic_gather/00000/{safe}"
    ctx.storage.put_bytes(key, data, content_type=content_type)
    with ctx.factory() as s, s.begin():
        s.add(
            Artifact(
                job_id=job_id,
                stage_name="synthetic_gather",
                shard_position=0,
                name=name,
                key=key,
                size_bytes=len(data),
                content_type=content_type,
            )
        )
    return key


def _wait(driver: Any, what: str, cond: Callable[[], Any], timeout_s: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            value = cond()
        except Exception:  # an element replaced between find and read: try again
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            shot = SCREENSHOTS / f"dashboard_timeout_{re.sub(r'[^a-z0-9]+', '_', what.lower())[:40]}.png"
            driver.save_screenshot(str(shot))
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} (screenshot {shot})")
        time.sleep(0.1)


def _text(driver: Any, css: str) -> str:
    from selenium.webdriver.common.by import By

    return str(driver.find_element(By.CSS_SELECTOR, css).text)


def _visible(driver: Any, element_id: str) -> bool:
    from selenium.webdriver.common.by import By

    return bool(driver.find_element(By.ID, element_id).is_displayed())


def _stage_done(driver: Any, stage: str) -> int:
    from selenium.webdriver.common.by import By

    bar = driver.find_element(By.CSS_SELECTOR, f'[data-stage="{stage}"] [role="progressbar"]')
    return int(bar.get_attribute("aria-valuenow"))


def _login(driver: Any, base: str, key: str) -> None:
    from selenium.webdriver.common.by import By

    _wait(driver, "the login form", lambda: _visible(driver, "login-view"))
    field = driver.find_element(By.ID, "api-key")
    field.clear()
    field.send_keys(key)
    driver.find_element(By.ID, "login-submit").click()


def _full_screenshot(driver: Any, path: Path) -> None:
    """The whole page, not just the window (Chromium's DevTools capture beyond the viewport)."""
    time.sleep(0.5)  # let the bars' width transition finish
    size = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})["cssContentSize"]
    clip = {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}
    shot = driver.execute_cdp_cmd(
        "Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True, "clip": clip}
    )
    path.write_bytes(base64.b64decode(shot["data"]))


@pytest.mark.timeout(240)
def test_dashboard_follows_a_live_distributed_job(distributed_env: dict[str, str], tmp_path: Path) -> None:
    _require_browser()  # a missing browser fails (with the fix), it does not skip
    from selenium.webdriver.common.by import By

    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    env = {**distributed_env, "WANDA_HEARTBEAT_S": "0.5"}  # running shards see a cancel within 0.5 s
    cluster = Cluster(env, tmp_path)
    cluster.start_worker(concurrency=1)
    server = Server(env, tmp_path / "serve.log")
    ctx = cluster.context()
    stack = contextlib.ExitStack()
    try:
        driver = stack.enter_context(_chromium(tmp_path / "chrome-profile", tmp_path / "chromedriver.log"))
        name_a, name_b = f"dash-a-{uuid.uuid4().hex[:8]}", f"dash-b-{uuid.uuid4().hex[:8]}"
        key_a, key_b = create_key(ctx.factory, name_a), create_key(ctx.factory, name_b)
        tenant_a = _tenant_id(ctx, name_a)
        api_a, api_b = (
            stack.enter_context(httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {k}"}))
            for k in (key_a, key_b)
        )
        cluster.wait_ready()

        # --- a wrong key gets the API's own 401 message, and is not kept
        driver.get(f"{server.url}/dashboard")
        _login(driver, server.url, "wk_nope_not-a-key")
        _wait(
            driver, "the 401 message", lambda: "invalid or revoked API key" in _text(driver, "#login-error")
        )
        assert driver.execute_script("return sessionStorage.length") == 0

        # --- tenant A's job: six one-second shards, one fails on its first run (to show failure + retry)
        job_id = create_job(
            ctx.factory,
            ctx.dispatcher,
            tenant_id=tenant_a,
            demo_id=None,
            spec={"shards": 6, "work_ms": 1000, "fail_once_positions": [4]},
            pipeline="synthetic",
        ).job_id
        png = _png()
        png_key = _add_artifact(ctx, job_id, "trajectory_0000_sheet.png", png, "image/png")
        mp4_key = _add_artifact(ctx, job_id, "trajectory_0000_preview.mp4", _mp4(tmp_path), "video/mp4")
        report_key = _add_artifact(ctx, job_id, "report.html", b"<h1>report</h1>", "text/html")
        _add_artifact(ctx, job_id, XSS_NAME, b"x", "text/plain")

        _login(driver, server.url, key_a)
        _wait(driver, "the job list", lambda: _visible(driver, "list-view"))
        assert driver.execute_script("return sessionStorage.getItem('wanda.apiKey')") == key_a
        row = _wait(
            driver, "job row", lambda: driver.find_elements(By.CSS_SELECTOR, f'tr[data-job="{job_id}"]')
        )
        assert len(driver.find_elements(By.CSS_SELECTOR, "#job-rows tr")) == 1
        assert "ago" in row[0].text
        row[0].find_element(By.TAG_NAME, "a").click()

        # --- job page: the stage bar advances between two reads
        _wait(driver, "the job page", lambda: _visible(driver, "job-body"))
        assert job_id in _text(driver, "#job-title")
        _wait(driver, "a first finished shard", lambda: _stage_done(driver, "synthetic_work") >= 1)
        first = _stage_done(driver, "synthetic_work")
        _wait(driver, "the bar to advance", lambda: _stage_done(driver, "synthetic_work") > first, 10)
        assert _stage_done(driver, "synthetic_work") > first
        bar = driver.find_element(By.CSS_SELECTOR, '[data-stage="synthetic_work"] [role="progressbar"]')
        assert bar.get_attribute("aria-valuemax") == "6"
        assert _visible(driver, "job-cancel") and not _visible(driver, "job-retry")
        counts = _text(driver, '[data-stage="synthetic_work"] .stage-counts')
        assert re.search(r"\d/6 shards", counts), counts
        _wait(
            driver,
            "a stage ETA",
            lambda: "ETA" in _text(driver, '[data-stage="synthetic_work"] .stage-counts'),
        )
        _full_screenshot(driver, SCREENSHOTS / "dashboard_job_running.png")

        # --- the failed shard's cause is shown; Retry re-runs it and the job succeeds
        _wait(driver, "the job to fail", lambda: _text(driver, "#job-status") == "failed", 20)
        failure = _text(driver, "#failure-rows tr.failure")
        assert "synthetic_work" in failure and "synthetic one-time failure of shard 4" in failure, failure
        assert _visible(driver, "job-retry") and not _visible(driver, "job-cancel")
        _full_screenshot(driver, SCREENSHOTS / "dashboard_job_failed.png")
        driver.find_element(By.ID, "job-retry").click()
        _wait(driver, "the retried job to succeed", lambda: _text(driver, "#job-status") == "succeeded", 20)
        _wait(driver, "the failures to clear", lambda: not _visible(driver, "failures-card"))
        assert _stage_done(driver, "synthetic_work") == 6
        assert not _visible(driver, "job-retry") and not _visible(driver, "job-cancel")
        # --- the shards card: the failed shard's two executions, oldest first
        _wait(driver, "the shards card", lambda: _visible(driver, "shards-card"))
        _wait(
            driver,
            "shard 4's re-execution",
            lambda: "#2 succeeded" in _text(driver, "#shard-rows tr.reexecuted"),
        )
        rerun = _text(driver, "#shard-rows tr.reexecuted")
        assert rerun.startswith("synthetic_work 4") and "#1 failed" in rerun, rerun
        assert len(driver.find_elements(By.CSS_SELECTOR, "#shard-rows tr")) == 7  # 6 work + 1 gather
        _full_screenshot(driver, SCREENSHOTS / "dashboard_job_shards.png")
        core_hours = _text(driver, "#cost-core-hours")
        assert core_hours not in ("", "—")
        view = api_a.get(f"/v1/jobs/{job_id}").json()
        assert float(core_hours) == pytest.approx(view["cost"]["core_hours"], rel=0.01, abs=1e-6)
        assert _text(driver, "#cost-core-per-data") == "—"  # the synthetic job generates no data

        # --- artifacts: every one listed, links download the right bytes, previews load, report linked
        listed = api_a.get(f"/v1/jobs/{job_id}/artifacts").json()["items"]
        assert len(listed) == 6 + 1 + 4  # out.json per shard, gathered.json, the four added here
        _wait(
            driver,
            "all artifacts listed",
            lambda: len(driver.find_elements(By.CSS_SELECTOR, "#artifact-rows tr")) == len(listed),
        )
        links = {
            a.get_attribute("data-key"): a for a in driver.find_elements(By.CSS_SELECTOR, "a.artifact-link")
        }
        assert set(links) == {a["key"] for a in listed}
        gathered_key = next(a["key"] for a in listed if a["name"] == "gathered.json")
        for key in (gathered_key, png_key):
            r = httpx.get(links[key].get_attribute("href"), timeout=10)  # presigned: no auth header
            assert r.status_code == 200
            assert r.content == ctx.storage.get_bytes(key)
        assert httpx.get(links[png_key].get_attribute("href"), timeout=10).content == png
        xss_key = next(a["key"] for a in listed if a["name"] == XSS_NAME)
        assert links[xss_key].text == XSS_NAME  # shown as text, not parsed as markup
        assert driver.execute_script("return window.__xss === undefined")
        img = _wait(
            driver, "the image preview", lambda: driver.find_elements(By.CSS_SELECTOR, "#previews img")
        )
        assert urlsplit(img[0].get_attribute("src")).path.endswith(png_key)
        _wait(
            driver,
            "the image preview to load",
            lambda: (
                driver.execute_script("return document.querySelector('#previews img').naturalWidth") == 96
            ),
        )
        video = driver.find_elements(By.CSS_SELECTOR, "#previews video")
        assert len(video) == 1 and urlsplit(video[0].get_attribute("src")).path.endswith(mp4_key)
        _wait(
            driver,
            "the video preview to load",  # H.264 decoded from the presigned URL (CSP media-src allows it)
            lambda: (
                driver.execute_script("return document.querySelector('#previews video').videoWidth") == 64
            ),
        )
        report = driver.find_element(By.ID, "report-link")
        assert report.is_displayed() and urlsplit(report.get_attribute("href")).path.endswith(report_key)
        assert httpx.get(report.get_attribute("href"), timeout=10).content == b"<h1>report</h1>"
        _full_screenshot(driver, SCREENSHOTS / "dashboard_job.png")

        # --- the list shows the finished job; it refreshes by itself
        driver.find_element(By.CSS_SELECTOR, "a.back").click()
        _wait(
            driver,
            "the succeeded badge in the list",
            lambda: "succeeded" in _text(driver, f'tr[data-job="{job_id}"]'),
        )
        stamp = _text(driver, "#list-updated")
        _wait(driver, "the list to refresh", lambda: _text(driver, "#list-updated") != stamp, 6)

        # --- Cancel on a running job (two clicks: arm, confirm)
        job2 = create_job(
            ctx.factory,
            ctx.dispatcher,
            tenant_id=tenant_a,
            demo_id=None,
            spec={"shards": 30, "work_ms": 1000},
            pipeline="synthetic",
        ).job_id
        _wait(
            driver,
            "the second job in the list",
            lambda: driver.find_elements(By.CSS_SELECTOR, f'tr[data-job="{job2}"]'),
        )
        assert [
            r.get_attribute("data-job") for r in driver.find_elements(By.CSS_SELECTOR, "#job-rows tr")
        ] == [
            job2,
            job_id,
        ]
        _full_screenshot(driver, SCREENSHOTS / "dashboard_list.png")
        driver.get(f"{server.url}/dashboard#/jobs/{job2}")
        _wait(driver, "the second job to run", lambda: _text(driver, "#job-status") == "running")
        cancel = driver.find_element(By.ID, "job-cancel")
        cancel.click()
        assert cancel.text == "Click again to cancel"
        cancel.click()
        _wait(driver, "the job to be cancelled", lambda: _text(driver, "#job-status") == "cancelled", 15)
        assert api_a.get(f"/v1/jobs/{job2}").json()["status"] == "cancelled"
        assert not _visible(driver, "job-cancel")

        # --- logout forgets the key and the views; nothing is kept in cookies or localStorage
        driver.find_element(By.ID, "logout").click()
        _wait(driver, "the login form after logout", lambda: _visible(driver, "login-view"))
        assert driver.execute_script("return sessionStorage.length + localStorage.length") == 0
        assert driver.get_cookies() == []
        assert driver.find_elements(By.CSS_SELECTOR, "#job-rows tr, #artifact-rows tr, #stages .stage") == []

        # --- tenant B sees none of A's jobs, and A's job page gives the API's 404
        _login(driver, server.url, key_b)
        _wait(driver, "B's empty list", lambda: _visible(driver, "job-empty"))
        assert driver.find_elements(By.CSS_SELECTOR, "#job-rows tr") == []
        assert api_b.get("/v1/jobs").json()["items"] == []
        denied = api_b.get(f"/v1/jobs/{job_id}")
        assert denied.status_code == 404
        message = denied.json()["errors"][0]["problem"]
        driver.get(f"{server.url}/dashboard#/jobs/{job_id}")
        _wait(driver, "the 404 message", lambda: _text(driver, "#job-error") == message)
        assert not _visible(driver, "job-body")
        assert driver.find_elements(By.CSS_SELECTOR, "#artifact-rows tr, #stages .stage") == []

        # --- a key revoked mid-session: the next poll's 401 brings the login back with the API's message
        driver.find_element(By.CSS_SELECTOR, "a.back").click()
        _wait(driver, "B's list again", lambda: _visible(driver, "job-empty"))
        driver.execute_script("sessionStorage.setItem('wanda.apiKey', 'wk_gone_revoked')")
        _wait(driver, "the login after a 401", lambda: _visible(driver, "login-view"))
        assert "invalid or revoked API key" in _text(driver, "#login-error")
        assert driver.execute_script("return sessionStorage.length") == 0
    finally:
        stack.close()
        server.stop()
        cluster.stop()
        ctx.engine.dispose()
