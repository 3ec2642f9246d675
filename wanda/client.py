"""A small typed client of the WANDA HTTP API (what ``wanda submit/status/watch/download`` talk through).

Every non-2xx answer becomes :class:`ApiError` carrying the HTTP status and the API's own message (the
``errors: [{where, problem, hint}]`` body of ``api/errors.py``); a server that cannot be reached becomes
:class:`ApiUnreachable` naming the URL. Presigned download links are fetched without the API key: an S3
link carries its own signature, and S3 rejects a request that also sends an ``Authorization`` header.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import tarfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any
from urllib.parse import quote

import httpx

DEFAULT_API_URL = "http://127.0.0.1:8000"
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})
DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=10.0)
# Receiving an upload ends with unpacking and validating the bundle before the API answers.
UPLOAD_TIMEOUT = httpx.Timeout(600.0, connect=10.0)
ProgressFn = Callable[[int], None]  # called with the bytes moved since the last call


class ApiError(Exception):
    """A non-2xx answer of the API: ``status`` and the API's message (one line per error it listed);
    ``errors`` is the API's ``[{where, problem, hint}]`` list when it sent one."""

    def __init__(self, status: int, message: str, errors: list[dict[str, Any]] | None = None):
        super().__init__(message)
        self.status, self.message, self.errors = status, message, errors or []


class ApiUnreachable(Exception):
    """No HTTP answer at all: connection refused, DNS failure, timeout."""

    def __init__(self, url: str, reason: str):
        super().__init__(f"cannot reach the WANDA API at {url}: {reason}")
        self.url, self.reason = url, reason


@dataclass(frozen=True)
class Upload:
    demo: dict[str, Any]
    created: bool  # False: identical bytes were uploaded before and that demo is returned


class ConfigError(ValueError):
    """The connection settings cannot be used (unreadable config file, no API key, a URL without scheme)."""


def config_path() -> Path:
    """``$WANDA_CONFIG``, else ``~/.config/wanda/config.json``."""
    env = os.environ.get("WANDA_CONFIG")
    return Path(env).expanduser() if env else Path.home() / ".config" / "wanda" / "config.json"


def load_config(path: Path | None = None) -> dict[str, str]:
    """The config file's ``{"api": URL, "key": KEY}`` (either may be absent); {} when the default file does
    not exist. A file named by ``$WANDA_CONFIG`` must exist."""
    path = path or config_path()
    if not path.is_file():
        if os.environ.get("WANDA_CONFIG"):
            raise ConfigError(f"WANDA_CONFIG names {path}, which is not a file")
        return {}
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"config file {path} is not readable JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"config file {path} must hold a JSON object like {{\"api\": ..., \"key\": ...}}")
    out: dict[str, str] = {}
    for name in ("api", "key"):
        value = raw.get(name)
        if value is not None and not isinstance(value, str):
            raise ConfigError(f"config file {path}: {name!r} must be a string")
        if value:
            out[name] = value
    return out


def resolve_connection(api: str | None = None, key: str | None = None) -> tuple[str, str | None]:
    """(API URL, key): the arguments, else ``WANDA_API_URL`` / ``WANDA_API_KEY``, else the config file,
    else the default URL and no key. The file is read only when something is still missing."""
    api = api or os.environ.get("WANDA_API_URL") or None
    key = key or os.environ.get("WANDA_API_KEY") or None
    if api is None or key is None:
        cfg = load_config()
        api, key = api or cfg.get("api"), key or cfg.get("key")
    api = (api or DEFAULT_API_URL).strip().rstrip("/")
    if not api.startswith(("http://", "https://")):
        raise ConfigError(f"API URL {api!r} must start with http:// or https://")
    return api, key.strip() if key else None


def _format_error(err: dict[str, Any]) -> str:
    where = str(err.get("where") or "")
    line = str(err.get("problem") or "invalid")
    # HTTP errors name the request path as ``where`` (nothing the user does not know), and a problem that
    # already names its ``where`` ("no job 'x'" at "job") reads better alone.
    if where and not where.startswith("/") and not re.search(rf"\b{re.escape(where)}\b", line):
        line = f"{where}: {line}"
    if err.get("hint"):
        line += f" ({err['hint']})"
    return line


def error_from_response(r: httpx.Response) -> ApiError:
    """:class:`ApiError` of a failed response, with the API's message when the body has one."""
    try:
        body = r.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("errors"), list) and body["errors"]:
        errors = [e for e in body["errors"] if isinstance(e, dict)]
        return ApiError(r.status_code, "\n".join(_format_error(e) for e in errors), errors)
    if isinstance(body, dict) and body.get("detail"):
        return ApiError(r.status_code, str(body["detail"]))
    text = r.text.strip()[:300] if r.headers.get("content-type", "").startswith("text/") else ""
    return ApiError(r.status_code, f"HTTP {r.status_code} {r.reason_phrase}" + (f": {text}" if text else ""))


class _CountingReader:
    """A read-only file wrapper that reports the bytes httpx reads from it (upload progress)."""

    def __init__(self, f: IO[bytes], on_progress: ProgressFn):
        self._f, self._on_progress = f, on_progress

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if data:
            self._on_progress(len(data))
        return data

    def fileno(self) -> int:  # httpx sizes the body from it (Content-Length, no chunked encoding)
        return self._f.fileno()

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()


def pack_bundle(folder: Path, dest: Path) -> Path:
    """Write ``folder`` as a deterministic ``.tar.gz`` (sorted members, gzip mtime 0): packing the same
    bundle twice gives identical bytes, so the API recognises a re-upload and returns the existing demo."""
    with (
        open(dest, "wb") as raw,
        gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, compresslevel=6) as gz,
        tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar,
    ):
        tar.add(folder, arcname=folder.name)  # tarfile adds a folder's entries in sorted order
    return dest


class WandaClient:
    """Typed calls of the ``/v1`` API. Use as a context manager (it holds a connection pool)."""

    def __init__(self, base_url: str, key: str | None, *, timeout: httpx.Timeout = DEFAULT_TIMEOUT):
        self.base_url = base_url.rstrip("/")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)
        self._plain = httpx.Client(timeout=timeout, follow_redirects=True)  # presigned links: no key

    def close(self) -> None:
        self._http.close()
        self._plain.close()

    def __enter__(self) -> WandaClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- plumbing --------------------------------------------------------------------------------------

    def _send(self, client: httpx.Client, method: str, url: str, **kw: Any) -> httpx.Response:
        try:
            r = client.request(method, url, **kw)
        except httpx.ConnectError:
            raise ApiUnreachable(self.base_url, "connection refused or host unknown; is `wanda serve` "
                                 "running there? (set --api or WANDA_API_URL)") from None
        except httpx.TimeoutException as exc:
            raise ApiUnreachable(self.base_url, f"timed out ({type(exc).__name__})") from None
        except httpx.TransportError as exc:
            raise ApiUnreachable(self.base_url, str(exc) or type(exc).__name__) from None
        if r.is_error:
            raise error_from_response(r)
        return r

    def _json(self, method: str, path: str, **kw: Any) -> dict[str, Any]:
        r = self._send(self._http, method, path, **kw)
        try:
            body = r.json()
        except ValueError:
            where = f"{self.base_url}{path}"
            raise ApiError(r.status_code, f"{where} did not answer JSON; is it the WANDA API?") from None
        if not isinstance(body, dict):
            where = f"{self.base_url}{path}"
            raise ApiError(r.status_code, f"{where} answered {type(body).__name__}, not a JSON object")
        return body

    # -- demos -----------------------------------------------------------------------------------------

    def upload_demo(self, archive: Path, *, on_progress: ProgressFn | None = None) -> Upload:
        """POST an archive file (tar, tar.gz, zip, ...) to ``/v1/demos`` as multipart field ``file``."""
        with open(archive, "rb") as f:
            body: IO[bytes] | _CountingReader = _CountingReader(f, on_progress) if on_progress else f
            r = self._send(
                self._http,
                "POST",
                "/v1/demos",
                files={"file": (archive.name, body, "application/octet-stream")},
                timeout=UPLOAD_TIMEOUT,
            )
        return Upload(demo=r.json(), created=r.status_code == 201)

    # -- jobs ------------------------------------------------------------------------------------------

    def submit_job(
        self, demo_id: str, spec: dict[str, Any] | None = None, *, idempotency_key: str | None = None
    ) -> dict[str, Any]:
        """POST /v1/jobs; ``spec`` None = every field at its default. Returns the job's view."""
        body: dict[str, Any] = {"demo_id": demo_id}
        if spec is not None:
            body["spec"] = spec
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._json("POST", "/v1/jobs", json=body, headers=headers)

    def get_job(self, job_id: str, *, include_spec: bool = False) -> dict[str, Any]:
        params = {"include_spec": "true"} if include_spec else {}
        return self._json("GET", f"/v1/jobs/{_segment(job_id)}", params=params)

    def list_jobs(
        self, *, status: str | None = None, limit: int = 50, cursor: str | None = None
    ) -> dict[str, Any]:
        """One page, newest first: ``{"items": [...], "next_cursor": str | None}``."""
        params: dict[str, str | int] = {"limit": limit}
        if status:
            params["status"] = status
        if cursor:
            params["cursor"] = cursor
        return self._json("GET", "/v1/jobs", params=params)

    def watch(self, job_id: str, *, interval_s: float = 1.0) -> Iterator[dict[str, Any]]:
        """Poll GET /v1/jobs/{id}, yielding each view; the last one yielded is terminal."""
        while True:
            view = self.get_job(job_id)
            yield view
            if view["status"] in TERMINAL:
                return
            time.sleep(interval_s)

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._json("POST", f"/v1/jobs/{_segment(job_id)}/cancel")

    def retry(self, job_id: str) -> dict[str, Any]:
        """Re-run the failed shards of a failed job; the view has ``shards_requeued``."""
        return self._json("POST", f"/v1/jobs/{_segment(job_id)}/retry")

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        """Every artifact of the job: name, stage, shard, key, size_bytes, content_type, presigned url."""
        items = self._json("GET", f"/v1/jobs/{_segment(job_id)}/artifacts")["items"]
        return list(items)

    def download(
        self,
        url: str,
        dest: Path,
        *,
        on_progress: ProgressFn | None = None,
        expected_bytes: int | None = None,
    ) -> int:
        """Stream a presigned ``url`` (absolute, or relative to the API) into ``dest`` atomically: the bytes
        go to ``dest.part`` and are renamed when complete (and, with ``expected_bytes``, of that size).
        Returns the bytes written."""
        full = str(httpx.URL(self.base_url + "/").join(url))
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        n = 0
        try:
            with self._plain.stream("GET", full) as r:
                if r.is_error:
                    r.read()
                    raise error_from_response(r)
                with open(part, "wb") as f:
                    for chunk in r.iter_bytes(1 << 20):
                        f.write(chunk)
                        n += len(chunk)
                        if on_progress:
                            on_progress(len(chunk))
                if expected_bytes is not None and n != expected_bytes:
                    raise ApiError(
                        r.status_code, f"download of {dest.name} got {n} bytes, expected {expected_bytes}"
                    )
            os.replace(part, dest)
        except httpx.ConnectError:
            raise ApiUnreachable(full.split("?", 1)[0], "connection refused or host unknown") from None
        except httpx.TransportError as exc:
            raise ApiUnreachable(full.split("?", 1)[0], str(exc) or type(exc).__name__) from None
        finally:
            part.unlink(missing_ok=True)
        return n


def _segment(job_id: str) -> str:
    """A job id as one URL path segment (an id with a slash must not reach another route)."""
    return quote(job_id, safe="")
