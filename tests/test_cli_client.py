"""``wanda submit/status/watch/download/cancel/retry`` against a live embedded ``wanda serve``: the CLI runs
in-process (``wanda.cli.main``), the API is a real server process, and what the CLI prints is checked
against what the API itself answers."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.bundle_factory import make_bundle
from tests.live import Server, _free_port
from wanda.cli import main
from wanda.client import WandaClient, pack_bundle

pytestmark = pytest.mark.timeout(120)
JOB_ID = re.compile(r"[0-9a-f]{32}")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("serve")
    srv = Server({"WANDA_HOME": str(tmp / "home")}, tmp / "serve.log")
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def key(server: Server) -> str:
    return server.create_key("cli")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("bundle") / "demo").path


@pytest.fixture(scope="module")
def finished_job(server: Server, key: str, bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A succeeded ingest-only job, made through the client library (not the commands under test)."""
    archive = pack_bundle(bundle, tmp_path_factory.mktemp("pack") / "demo.tar.gz")
    with WandaClient(server.url, key) as c:
        job = c.submit_job(c.upload_demo(archive).demo["id"], {"stop_after": "ingest"})
        *_, last = c.watch(job["id"], interval_s=0.2)
    assert last["status"] == "succeeded", last
    return str(job["id"])


@pytest.fixture(autouse=True)
def connection(server: Server, key: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every test talks to the module's server with its key (env), and no user config file is read."""
    cfg = tmp_path / "config.json"
    cfg.write_text("{}")
    monkeypatch.setenv("WANDA_CONFIG", str(cfg))
    monkeypatch.setenv("WANDA_API_URL", server.url)
    monkeypatch.setenv("WANDA_API_KEY", key)
    yield


def wanda(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def api_get(server: Server, key: str, path: str) -> dict:
    r = httpx.get(f"{server.url}{path}", headers={"Authorization": f"Bearer {key}"}, timeout=30)
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_submit_watch_status_download(
    capsys: pytest.CaptureFixture[str], server: Server, key: str, bundle: Path, tmp_path: Path
) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"stop_after": "ingest", "seed": 3}))
    rc, out, err = wanda(capsys, "submit", "--demo", str(bundle), "--spec", str(spec))
    assert rc == 0, err
    job_id = out.strip()
    assert JOB_ID.fullmatch(job_id), out  # stdout is the id alone, for `JOB=$(wanda submit ...)`
    sent = api_get(server, key, f"/v1/jobs/{job_id}?include_spec=true")["spec"]
    assert sent["stop_after"] == "ingest" and sent["seed"] == 3
    # The progress bar ends with every byte of the archive counted: "<n>/<n> kB".
    assert re.search(r"upload demo\.tar\.gz .* (\d+\.\d)/\1 kB", err), err

    rc, out, err = wanda(capsys, "watch", job_id, "--interval", "0.2")
    assert rc == 0, err
    assert out.strip() == "succeeded"
    assert re.search(r"ingest .* 1/1 succeeded", err), err

    truth = api_get(server, key, f"/v1/jobs/{job_id}")
    rc, out, _ = wanda(capsys, "status", job_id, "--json")
    assert rc == 0
    shown = json.loads(out)
    assert shown["id"] == job_id and shown["status"] == "succeeded" and shown["stages"] == truth["stages"]
    rc, out, _ = wanda(capsys, "status", job_id)
    assert rc == 0
    assert re.search(r"^status\s+succeeded$", out, re.M) and re.search(r"^progress\s+100%$", out, re.M)
    assert re.search(r"^ingest\s+succeeded\s+1\s+0\s+1$", out, re.M), out
    assert f"cpu {truth['cost']['cpu_s']:.1f} s" in out

    rc, out, _ = wanda(capsys, "status")
    assert rc == 0
    assert re.search(rf"^{job_id}\s+succeeded\s+100%\s+\d+[smhd]$", out, re.M), out
    rc, out, _ = wanda(capsys, "status", "--json", "--status", "succeeded")
    assert job_id in [j["id"] for j in json.loads(out)["items"]]

    dest = tmp_path / "dl"
    artifacts = api_get(server, key, f"/v1/jobs/{job_id}/artifacts")["items"]
    expected = {a["key"].removeprefix(f"jobs/{job_id}/"): a["size_bytes"] for a in artifacts}
    assert "ingest/00000/index.json" in expected
    rc, out, err = wanda(capsys, "download", job_id, "--out", str(dest))
    assert rc == 0, err
    got = {p.relative_to(dest).as_posix(): p.stat().st_size for p in dest.rglob("*") if p.is_file()}
    assert got == expected  # folder structure kept, sizes exact, no .part left over
    assert json.loads((dest / "ingest/00000/index.json").read_text())["n_frames"] == 12
    assert f"{len(expected)} downloaded" in out

    (dest / "ingest/00000/index.json").write_text("{}")  # a torn file is fetched again, the rest skipped
    rc, out, _ = wanda(capsys, "download", job_id, "--out", str(dest))
    assert rc == 0 and "1 downloaded" in out and f"{len(expected) - 1} skipped" in out
    assert json.loads((dest / "ingest/00000/index.json").read_text())["n_frames"] == 12
    rc, out, _ = wanda(capsys, "download", job_id, "--out", str(dest), "--stage", "ingest")
    assert rc == 0 and "0 downloaded" in out and f"{len(expected)} skipped" in out
    rc, _, err = wanda(capsys, "download", job_id, "--out", str(dest), "--stage", "render")
    assert rc == 1 and "no artifacts of stage 'render'" in err and "stages with artifacts: ingest" in err


def test_resubmit_reuses_demo_and_idempotency_key(
    capsys: pytest.CaptureFixture[str], bundle: Path, tmp_path: Path
) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"stop_after": "ingest", "seed": 5}))
    argv = ["submit", "--demo", str(bundle), "--spec", str(spec), "--idempotency-key", "cli-test-1"]
    first = wanda(capsys, *argv)
    again = wanda(capsys, *argv)
    assert first[0] == again[0] == 0, first[2] + again[2]
    assert JOB_ID.fullmatch(first[1].strip()) and first[1] == again[1]
    assert "already uploaded (same bytes)" in again[2]  # the folder packs to the same bytes every time
    other = wanda(capsys, *argv[:-1], "cli-test-2")
    assert other[0] == 0 and JOB_ID.fullmatch(other[1].strip()) and other[1] != first[1]


def test_cancel_running_job_then_watch_fails(
    capsys: pytest.CaptureFixture[str], server: Server, key: str, bundle: Path, tmp_path: Path
) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"stop_after": "reconstruct", "seed": 11}))
    rc, out, err = wanda(capsys, "submit", "--demo", str(bundle), "--spec", str(spec))
    assert rc == 0, err
    job_id = out.strip()
    rc, out, err = wanda(capsys, "cancel", job_id)
    assert rc == 0, err
    assert re.fullmatch(rf"job {job_id}: (cancelled|(queued|running) \(cancel requested.*\))\n", out), out
    rc, out, err = wanda(capsys, "watch", job_id, "--interval", "0.2")
    assert rc == 1 and out.strip() == "cancelled"
    assert api_get(server, key, f"/v1/jobs/{job_id}")["status"] == "cancelled"


def test_cancel_and_retry_of_a_finished_job(capsys: pytest.CaptureFixture[str], finished_job: str) -> None:
    rc, out, err = wanda(capsys, "cancel", finished_job)
    assert (rc, out) == (1, "")
    assert "HTTP 409: job is already succeeded; only queued or running jobs can be cancelled" in err
    rc, out, err = wanda(capsys, "retry", finished_job)
    assert (rc, out) == (1, "")
    assert "HTTP 409: job is succeeded; only failed jobs can be retried" in err


def test_key_and_url_from_config_file_and_flags(
    capsys: pytest.CaptureFixture[str],
    server: Server,
    key: str,
    finished_job: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("WANDA_API_KEY")
    monkeypatch.setenv("WANDA_API_URL", f"http://127.0.0.1:{_free_port()}")  # nothing listens there
    cfg = tmp_path / "wanda.json"
    cfg.write_text(json.dumps({"api": server.url, "key": key}))
    monkeypatch.setenv("WANDA_CONFIG", str(cfg))
    rc, out, err = wanda(capsys, "status", finished_job, "--api", server.url)  # flag beats env
    assert rc == 0, err
    assert re.search(r"^status\s+succeeded$", out, re.M)
    monkeypatch.delenv("WANDA_API_URL")
    rc, out, err = wanda(capsys, "status", finished_job, "--json")  # both from the config file
    assert rc == 0 and json.loads(out)["status"] == "succeeded", err
    rc, _, err = wanda(capsys, "status", finished_job, "--key", "wk_not_a_key")  # flag beats the file
    assert rc == 1 and "HTTP 401: invalid or revoked API key" in err


def test_missing_key_is_a_usage_error(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("WANDA_API_KEY")
    rc, out, err = wanda(capsys, "status")
    assert (rc, out) == (2, "")
    assert "no API key: pass --key, set WANDA_API_KEY" in err


def test_broken_config_file_is_a_usage_error(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "broken.json"
    cfg.write_text('{"api": ')
    monkeypatch.setenv("WANDA_CONFIG", str(cfg))
    monkeypatch.delenv("WANDA_API_KEY")
    rc, _, err = wanda(capsys, "status")
    assert rc == 2 and f"config file {cfg} is not readable JSON" in err
    monkeypatch.setenv("WANDA_CONFIG", str(tmp_path / "absent.json"))
    rc, _, err = wanda(capsys, "status")
    assert rc == 2 and "absent.json, which is not a file" in err


def test_wrong_key(capsys: pytest.CaptureFixture[str], finished_job: str) -> None:
    rc, out, err = wanda(capsys, "status", finished_job, "--key", "wk_wrong")
    assert (rc, out) == (1, "")
    assert "HTTP 401: invalid or revoked API key" in err and "--key" in err


@pytest.mark.parametrize(
    "command", [["status"], ["watch"], ["cancel"], ["retry"], ["download", "--out", "x"]]
)
def test_unknown_job(capsys: pytest.CaptureFixture[str], command: list[str], tmp_path: Path) -> None:
    argv = [command[0], "no-such-job", *[str(tmp_path / a) if a == "x" else a for a in command[1:]]]
    rc, out, err = wanda(capsys, *argv)
    assert (rc, out) == (1, "")
    assert "HTTP 404: no job 'no-such-job'" in err
    assert not (tmp_path / "x").exists()


def test_bad_spec_file_names_the_field_before_uploading(
    capsys: pytest.CaptureFixture[str], server: Server, key: str, bundle: Path, tmp_path: Path
) -> None:
    demos_before = len(api_get(server, key, "/v1/demos")["items"])
    jobs_before = len(api_get(server, key, "/v1/jobs?limit=500")["items"])
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps({"cse": {"object_state_expansion": {"yaw_deg": 5}}, "seed": -1}))
    rc, out, err = wanda(capsys, "submit", "--demo", str(bundle), "--spec", str(typo))
    assert (rc, out) == (2, "")
    assert f"{typo}: invalid task spec" in err
    assert "cse.object_state_expansion.yaw_deg: Extra inputs are not permitted" in err
    assert "seed: Input should be greater than or equal to 0" in err
    not_json = tmp_path / "not.json"
    not_json.write_text("{seed: 1}")
    rc, out, err = wanda(capsys, "submit", "--demo", str(bundle), "--spec", str(not_json))
    assert (rc, out) == (2, "") and f"{not_json} is not valid JSON" in err
    rc, _, err = wanda(capsys, "submit", "--demo", str(tmp_path / "nowhere"))
    assert rc == 2 and "nowhere: no such bundle folder or archive" in err
    assert len(api_get(server, key, "/v1/demos")["items"]) == demos_before  # nothing was uploaded
    assert len(api_get(server, key, "/v1/jobs?limit=500")["items"]) == jobs_before


def test_spec_rejected_by_the_api_prints_its_field_path(
    capsys: pytest.CaptureFixture[str], bundle: Path, tmp_path: Path
) -> None:
    spec = tmp_path / "robot.json"
    spec.write_text(json.dumps({"robots": ["tiago_dual", "no_such_robot"]}))  # the registry is server-side
    rc, out, err = wanda(capsys, "submit", "--demo", str(bundle), "--spec", str(spec))
    assert (rc, out) == (1, "")
    assert "HTTP 422: spec.robots[1]: unknown robot 'no_such_robot'; known: " in err and "tiago_dual" in err


def test_invalid_demo_archive_prints_the_problems(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    junk = tmp_path / "junk.tar.gz"
    junk.write_bytes(b"this is not an archive")
    rc, out, err = wanda(capsys, "submit", "--demo", str(junk))
    assert (rc, out) == (1, "")
    assert "HTTP 422: junk.tar.gz: not a supported archive" in err


def test_unreachable_api(capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    rc, out, err = wanda(capsys, "status", "--api", url)
    assert (rc, out) == (1, "")
    assert f"cannot reach the WANDA API at {url}: connection refused" in err
    rc, _, err = wanda(capsys, "status", "--api", "127.0.0.1:8000")
    assert rc == 2 and "must start with http:// or https://" in err
