"""shared.storage against both backends: a local folder and a real SeaweedFS S3 server.

The SeaweedFS server is started once per session (tests/s3server.py; ~2 s), or taken from
``WANDA_TEST_S3_ENDPOINT`` when set. Each test works under its own random key prefix.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

import httpx
import pytest
from botocore.exceptions import (
    ClientError,
    ConnectTimeoutError,
    EndpointConnectionError,
    IncompleteReadError,
    ReadTimeoutError,
    ResponseStreamingError,
)

from shared.storage import (
    LocalStorage,
    ObjectInfo,
    ObjectNotFound,
    S3Storage,
    Storage,
    StorageError,
    StorageUnavailable,
    _translate,
    open_storage,
    sign_blob,
    validate_key,
    verify_blob_signature,
)
from tests.s3server import SeaweedServer
from tests.tcp_proxy import TcpProxy

SIGNING_KEY = b"test-signing-key"
MiB = 1024 * 1024


# --------------------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------------------


# `seaweed` (session-scoped SeaweedFS) comes from conftest.py.


class _BlobHandler(BaseHTTPRequestHandler):
    """Serves GET /v1/blobs/{key}?expires=&sig= from a LocalStorage, like the API will."""

    storage: LocalStorage

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        parts = urlsplit(self.path)
        if not parts.path.startswith("/v1/blobs/"):
            self.send_error(404)
            return
        key = unquote(parts.path[len("/v1/blobs/") :])
        q = parse_qs(parts.query)
        try:
            expires = int(q["expires"][0])
            sig = q["sig"][0]
        except (KeyError, ValueError):
            self.send_error(400)
            return
        if not verify_blob_signature(SIGNING_KEY, key, expires, sig):
            self.send_error(403)
            return
        try:
            data = self.storage.get_bytes(key)
        except ObjectNotFound:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass


@pytest.fixture
def blob_server() -> Iterator[ThreadingHTTPServer]:
    handler = type("Handler", (_BlobHandler,), {})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


def _s3_store(seaweed: SeaweedServer, endpoint: str | None = None, **kwargs: object) -> S3Storage:
    store = open_storage(
        f"s3://{seaweed.bucket}",
        s3_endpoint=endpoint or seaweed.endpoint,
        access_key=seaweed.access_key,
        secret_key=seaweed.secret_key,
        **kwargs,  # type: ignore[arg-type]
    )
    assert isinstance(store, S3Storage)
    return store


@pytest.fixture(params=["local", "s3"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> Storage:
    if request.param == "local":
        server: ThreadingHTTPServer = request.getfixturevalue("blob_server")
        store = open_storage(
            (tmp_path / "store").as_uri(),
            signing_key=SIGNING_KEY,
            public_base_url=f"http://127.0.0.1:{server.server_address[1]}/",
        )
        assert isinstance(store, LocalStorage)
        server.RequestHandlerClass.storage = store  # type: ignore[attr-defined]
        return store
    return _s3_store(request.getfixturevalue("seaweed"))


@pytest.fixture
def ns() -> str:
    """A fresh key prefix, so tests sharing the S3 bucket never see each other's objects."""
    return f"t-{uuid.uuid4().hex[:12]}/"


class GeneratedStream(io.RawIOBase):
    """A non-seekable stream of ``total`` deterministic pseudo-random bytes, generated chunk by chunk.

    Reads are deliberately short (at most ``chunk`` bytes), like a pipe or socket. Records the largest
    read request and the SHA-256 of everything handed out.
    """

    def __init__(self, total: int, chunk: int = MiB, seed: int = 7) -> None:
        super().__init__()
        self.total = total
        self.max_request = 0
        self.sha = hashlib.sha256()
        self._chunks = self._generate(total, chunk, seed)
        self._pending = b""

    @staticmethod
    def _generate(total: int, chunk: int, seed: int) -> Iterator[bytes]:
        rng = random.Random(seed)
        left = total
        while left > 0:
            n = min(chunk, left)
            left -= n
            yield rng.randbytes(n)

    def readable(self) -> bool:
        return True

    def readinto(self, b: memoryview) -> int:  # type: ignore[override]
        self.max_request = max(self.max_request, len(b))
        if not self._pending:
            self._pending = next(self._chunks, b"")
        n = min(len(b), len(self._pending))
        b[:n] = self._pending[:n]
        self.sha.update(self._pending[:n])
        self._pending = self._pending[n:]
        return n


def _sha_of_stream(f: io.BufferedIOBase | io.RawIOBase | object, chunk: int = MiB) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    while True:
        data = f.read(chunk)  # type: ignore[attr-defined]
        if not data:
            return h.hexdigest(), n
        h.update(data)
        n += len(data)


# --------------------------------------------------------------------------------------------------------
# both backends
# --------------------------------------------------------------------------------------------------------


def test_bytes_round_trip_exists_size(storage: Storage, ns: str) -> None:
    key = f"{ns}jobs/j1/plan/0/result.json"
    assert not storage.exists(key)
    storage.put_bytes(key, b'{"ok": true}', content_type="application/json")
    assert storage.exists(key)
    assert storage.size(key) == 12
    assert storage.get_bytes(key) == b'{"ok": true}'
    storage.put_bytes(key, b"replaced")  # overwrite is allowed and total
    assert storage.get_bytes(key) == b"replaced"
    assert storage.size(key) == 8
    storage.put_bytes(f"{ns}empty", b"")
    assert storage.get_bytes(f"{ns}empty") == b""
    assert storage.size(f"{ns}empty") == 0


def test_file_round_trip_is_atomic(storage: Storage, ns: str, tmp_path: Path) -> None:
    src = tmp_path / "src.bin"
    payload = random.Random(1).randbytes(3 * MiB + 17)
    src.write_bytes(payload)
    key = f"{ns}renders/head/0001.bin"
    storage.put_file(key, src)
    assert storage.size(key) == len(payload)

    dest = tmp_path / "out" / "nested" / "copy.bin"
    storage.get_file(key, dest)
    assert dest.read_bytes() == payload
    assert sorted(p.name for p in dest.parent.iterdir()) == ["copy.bin"]  # no temp file left behind

    dest.write_bytes(b"old")
    storage.get_file(key, dest)  # replaces an existing file
    assert dest.read_bytes() == payload

    missing_dest = tmp_path / "out" / "missing.bin"
    with pytest.raises(ObjectNotFound):
        storage.get_file(f"{ns}nope.bin", missing_dest)
    assert not missing_dest.exists()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["nested"]

    with storage.open_read(key) as f:
        assert f.read(10) == payload[:10]
        assert f.read() == payload[10:]


def test_put_stream_40mb_is_streamed(storage: Storage, ns: str) -> None:
    total = 40 * MiB + 123
    stream = GeneratedStream(total)
    key = f"{ns}big/stream.bin"
    storage.put_stream(key, stream, content_type="application/octet-stream")  # type: ignore[arg-type]
    assert storage.size(key) == total
    # The largest single read asked for one part (S3: 16 MiB) or one copy chunk (local: 1 MiB), never all.
    assert 0 < stream.max_request <= 16 * MiB
    with storage.open_read(key) as f:
        digest, n = _sha_of_stream(f)
    assert n == total
    assert digest == stream.sha.hexdigest()


def test_list_prefix_delete_and_delete_prefix(storage: Storage, ns: str) -> None:
    objects = {
        f"{ns}a/1": b"x",
        f"{ns}a/2": b"yy",
        f"{ns}a/sub/3": b"zzz",
        f"{ns}ab/4": b"wwww",
        f"{ns}b/5": b"vvvvv",
    }
    for key, data in reversed(objects.items()):
        storage.put_bytes(key, data)

    assert storage.list(ns) == [ObjectInfo(k, len(v)) for k, v in sorted(objects.items())]
    assert [o.key for o in storage.list(f"{ns}a/")] == [f"{ns}a/1", f"{ns}a/2", f"{ns}a/sub/3"]
    # A prefix is a plain string prefix, not a folder: "a" also matches "ab/".
    assert [o.key for o in storage.list(f"{ns}a")] == [f"{ns}a/1", f"{ns}a/2", f"{ns}a/sub/3", f"{ns}ab/4"]
    assert storage.list(f"{ns}a/s") == [ObjectInfo(f"{ns}a/sub/3", 3)]
    assert storage.list(f"{ns}zzz/") == []

    storage.delete(f"{ns}a/1")
    storage.delete(f"{ns}a/1")  # missing is fine
    storage.delete(f"{ns}never/was")
    assert not storage.exists(f"{ns}a/1")

    assert storage.delete_prefix(f"{ns}a/") == 2
    assert [o.key for o in storage.list(ns)] == [f"{ns}ab/4", f"{ns}b/5"]
    assert storage.delete_prefix(f"{ns}a/") == 0
    assert storage.delete_prefix(ns) == 2
    assert storage.list(ns) == []
    with pytest.raises(ValueError, match="non-empty prefix"):
        storage.delete_prefix("")
    if isinstance(storage, LocalStorage):
        assert not (storage.root / ns.rstrip("/")).exists()  # emptied folders are pruned


def test_move_replaces_the_destination_and_removes_the_source(storage: Storage, ns: str) -> None:
    """How a shard's staged outputs are promoted: the destination holds the new bytes (and content type
    on S3), the source is gone, and a missing source is an error rather than a silent no-op."""
    storage.put_bytes(f"{ns}final/out.json", b"old")
    storage.put_bytes(f"{ns}staging/7/out.json", b"new bytes", content_type="application/json")
    storage.move(f"{ns}staging/7/out.json", f"{ns}final/out.json")
    assert storage.get_bytes(f"{ns}final/out.json") == b"new bytes"
    assert not storage.exists(f"{ns}staging/7/out.json")
    assert storage.list(f"{ns}staging/") == []
    storage.move(f"{ns}final/out.json", f"{ns}elsewhere/deep/out.json")  # into a new "folder"
    assert storage.get_bytes(f"{ns}elsewhere/deep/out.json") == b"new bytes"
    if isinstance(storage, S3Storage):
        head = storage._client.head_object(Bucket=storage.bucket, Key=f"{ns}elsewhere/deep/out.json")
        assert head["ContentType"] == "application/json"
    else:  # the emptied source folder stays until a delete_prefix of it (promotion moves many files)
        assert (storage.root / ns / "staging" / "7").is_dir()
        assert storage.delete_prefix(f"{ns}staging/") == 0
        assert not (storage.root / ns / "staging").exists()
    with pytest.raises(ObjectNotFound):
        storage.move(f"{ns}staging/7/out.json", f"{ns}final/out.json")


def test_missing_object(storage: Storage, ns: str) -> None:
    key = f"{ns}missing/thing.bin"
    assert not storage.exists(key)
    for op in (storage.get_bytes, storage.open_read, storage.size):
        with pytest.raises(ObjectNotFound, match="missing/thing.bin"):
            op(key)
    storage.put_bytes(f"{ns}missing/other", b"1")
    with pytest.raises(ObjectNotFound):  # a prefix is not an object
        storage.get_bytes(f"{ns}missing")
    assert not storage.exists(f"{ns}missing")


BAD_KEYS = [
    "",
    "/abs/key",
    "a/../b",
    "..",
    "a/..",
    "a\\b",
    "a\x00b",
    "a" * 1025,
    "é" * 513,  # 1026 bytes in UTF-8
    "a//b",
    "a/",
    "./a",
]


@pytest.mark.parametrize("key", BAD_KEYS)
def test_validate_key_rejects(key: str) -> None:
    with pytest.raises(ValueError):
        validate_key(key)


@pytest.mark.parametrize("key", ["a", "jobs/j1/plan/0/out.parquet", "a" * 1024, "x/..y/z..", "sp ace/ü.txt"])
def test_validate_key_accepts(key: str) -> None:
    assert validate_key(key) == key


def test_backends_reject_bad_keys(storage: Storage) -> None:
    for key in ("../escape", "/etc/passwd", "a\\b"):
        with pytest.raises(ValueError):
            storage.put_bytes(key, b"x")
        with pytest.raises(ValueError):
            storage.get_bytes(key)
        with pytest.raises(ValueError):
            storage.presigned_url(key)


def test_presigned_url_downloads(storage: Storage, ns: str) -> None:
    key = f"{ns}presign/hello wörld+1.txt"
    storage.put_bytes(key, b"hello from storage")
    before = int(time.time())
    url = storage.presigned_url(key, expires_s=120)
    resp = httpx.get(url, timeout=10)
    assert resp.status_code == 200, resp.text
    assert resp.content == b"hello from storage"

    query = parse_qs(urlsplit(url).query)
    if isinstance(storage, S3Storage):
        assert query["X-Amz-Algorithm"] == ["AWS4-HMAC-SHA256"]
        assert query["X-Amz-Expires"] == ["120"]
        assert "X-Amz-Signature" in query
        tampered = url.replace("X-Amz-Expires=120", "X-Amz-Expires=121")
        assert httpx.get(tampered, timeout=10).status_code == 403
    else:
        expires = int(query["expires"][0])
        sig = query["sig"][0]
        assert before + 120 <= expires <= int(time.time()) + 120
        assert verify_blob_signature(SIGNING_KEY, key, expires, sig)
        bad_sig = ("0" if sig[0] != "0" else "1") + sig[1:]
        assert not verify_blob_signature(SIGNING_KEY, key, expires, bad_sig)
        assert not verify_blob_signature(SIGNING_KEY, key + "x", expires, sig)
        assert not verify_blob_signature(SIGNING_KEY, key, expires + 1, sig)
        assert not verify_blob_signature(b"other-key", key, expires, sig)
        assert not verify_blob_signature(b"", key, expires, sig)
        assert not verify_blob_signature(SIGNING_KEY, key, expires, sig, now=expires + 1)
        assert verify_blob_signature(SIGNING_KEY, key, expires, sig, now=expires)
        assert not verify_blob_signature(SIGNING_KEY, key, expires, "ü" * 64)
        assert httpx.get(url.replace(sig, bad_sig), timeout=10).status_code == 403
    with pytest.raises(ValueError, match="expires_s"):
        storage.presigned_url(key, expires_s=0)


def test_check_healthy(storage: Storage) -> None:
    storage.check()


# --------------------------------------------------------------------------------------------------------
# local only
# --------------------------------------------------------------------------------------------------------


def test_local_presign_needs_signing_key_and_blob_url_shape(tmp_path: Path) -> None:
    store = LocalStorage(tmp_path / "s", signing_key=b"")
    store.put_bytes("a/b", b"1")
    with pytest.raises(StorageError, match="signing_key"):
        store.presigned_url("a/b")
    store = LocalStorage(tmp_path / "s", signing_key=SIGNING_KEY, public_base_url="http://api:8000/")
    url = store.presigned_url("a/b c", expires_s=60)
    parts = urlsplit(url)
    assert (parts.scheme, parts.netloc, parts.path) == ("http", "api:8000", "/v1/blobs/a/b%20c")
    q = parse_qs(parts.query)
    assert q["sig"] == [sign_blob(SIGNING_KEY, "a/b c", int(q["expires"][0]))]


def test_local_list_skips_in_flight_temp_files_and_check_fails_when_root_gone(tmp_path: Path) -> None:
    store = LocalStorage(tmp_path / "s")
    store.put_bytes("d/x", b"1")
    (store.root / "d" / ".wanda-tmp-abc123").write_bytes(b"partial")
    assert store.list() == [ObjectInfo("d/x", 1)]
    assert store.url == (tmp_path / "s").resolve().as_uri()
    (store.root / "d" / ".wanda-tmp-abc123").unlink()
    store.delete("d/x")
    store.root.rmdir()
    with pytest.raises(StorageUnavailable, match="does not exist"):
        store.check()


# --------------------------------------------------------------------------------------------------------
# S3 only
# --------------------------------------------------------------------------------------------------------


def test_s3_list_over_1000_objects_and_pagination(seaweed: SeaweedServer, ns: str) -> None:
    store = _s3_store(seaweed)
    keys = [f"{ns}many/{i:05d}" for i in range(1100)]
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda k: store.put_bytes(k, k.encode()), keys))
    listed = store.list(f"{ns}many/")
    assert [o.key for o in listed] == keys
    assert all(o.size == len(o.key) for o in listed)
    small_pages = store.list(f"{ns}many/0005", _page_size=7)  # 00050..00059: two pages of 7 and 3
    assert [o.key for o in small_pages] == keys[50:60]
    assert store.delete_prefix(f"{ns}many/", _page_size=500) == 1100
    assert store.list(ns) == []


def test_s3_presigned_url_uses_public_endpoint(seaweed: SeaweedServer, ns: str) -> None:
    # Workers reach S3 through one address (here: a proxy), users download from another.
    with TcpProxy("127.0.0.1", int(seaweed.endpoint.rsplit(":", 1)[1])) as proxy:
        store = _s3_store(seaweed, endpoint=proxy.endpoint, s3_public_endpoint=seaweed.endpoint)
        store.put_bytes(f"{ns}p.txt", b"public")
        url = store.presigned_url(f"{ns}p.txt")
        assert url.startswith(f"{seaweed.endpoint}/{seaweed.bucket}/{ns}p.txt?")
        proxy.refuse()  # the internal address is down; the public one still serves the URL
        assert httpx.get(url, timeout=10).content == b"public"


def test_s3_unavailable_is_quick_and_recovers(seaweed: SeaweedServer, ns: str) -> None:
    with TcpProxy("127.0.0.1", int(seaweed.endpoint.rsplit(":", 1)[1])) as proxy:
        store = _s3_store(seaweed, endpoint=proxy.endpoint)
        key = f"{ns}flaky.bin"
        store.put_bytes(key, b"before")
        store.put_bytes(f"{ns}big.bin", random.Random(3).randbytes(8 * MiB))
        reader = store.open_read(f"{ns}big.bin")
        assert len(reader.read(100)) == 100

        proxy.refuse()
        ops = {
            "get_bytes": lambda: store.get_bytes(key),
            "put_bytes": lambda: store.put_bytes(key, b"during"),
            "exists": lambda: store.exists(key),
            "list": lambda: store.list(ns),
            "check": store.check,
            "read an open stream": lambda: reader.read(),
        }
        for name, op in ops.items():
            t0 = time.monotonic()
            with pytest.raises(StorageUnavailable, match="s3://") as info:
                op()
            elapsed = time.monotonic() - t0
            assert elapsed < 15, f"{name} took {elapsed:.1f} s to report the outage"
            assert isinstance(info.value, StorageError)
        reader.close()

        proxy.restore()
        assert store.get_bytes(key) == b"before"
        store.put_bytes(key, b"after")
        assert store.get_bytes(key) == b"after"
        store.check()


def test_s3_wrong_credentials_are_a_clear_error(seaweed: SeaweedServer, ns: str) -> None:
    store = open_storage(
        f"s3://{seaweed.bucket}", s3_endpoint=seaweed.endpoint, access_key="wrong", secret_key="wrong"
    )
    with pytest.raises(StorageError, match="access key") as info:
        store.put_bytes(f"{ns}x", b"1")
    assert not isinstance(info.value, ObjectNotFound)
    with pytest.raises(StorageUnavailable, match="access key"):
        store.check()


def test_s3_bucket_is_created_on_first_use(seaweed: SeaweedServer) -> None:
    bucket = f"wanda-new-{uuid.uuid4().hex[:8]}"
    store = _s3_store(SeaweedServer(seaweed.endpoint, bucket, seaweed.access_key, seaweed.secret_key))
    assert store.url == f"s3://{bucket}"
    store.put_bytes("k", b"v")
    assert store.get_bytes("k") == b"v"
    client = seaweed.client()
    client.delete_object(Bucket=bucket, Key="k")
    client.delete_bucket(Bucket=bucket)


def _client_error(code: str, status: int) -> ClientError:
    return ClientError(
        {"Error": {"Code": code, "Message": "m"}, "ResponseMetadata": {"HTTPStatusCode": status}}, "Op"
    )


@pytest.mark.parametrize(
    ("exc", "expected"),
    [
        (_client_error("SlowDown", 503), StorageUnavailable),
        (_client_error("InternalError", 500), StorageUnavailable),
        (_client_error("Whatever", 502), StorageUnavailable),
        (_client_error("NoSuchKey", 404), ObjectNotFound),
        (_client_error("404", 404), ObjectNotFound),
        (_client_error("AccessDenied", 403), StorageError),
        (_client_error("NoSuchBucket", 404), StorageError),
        (EndpointConnectionError(endpoint_url="http://x"), StorageUnavailable),
        (ConnectTimeoutError(endpoint_url="http://x"), StorageUnavailable),
        (ReadTimeoutError(endpoint_url="http://x"), StorageUnavailable),
        (ResponseStreamingError(error="reset"), StorageUnavailable),
        (IncompleteReadError(actual_bytes=1, expected_bytes=2), StorageUnavailable),
    ],
)
def test_s3_error_mapping(exc: Exception, expected: type[StorageError]) -> None:
    err = _translate(exc, "get 'k'", "s3://b at http://x")
    assert type(err) is expected


def test_s3_error_mapping_follows_wrapped_upload_errors() -> None:
    from boto3.exceptions import S3UploadFailedError

    try:
        try:
            raise _client_error("SlowDown", 503)
        except ClientError as inner:
            raise S3UploadFailedError("Failed to upload") from inner
    except S3UploadFailedError as outer:
        assert type(_translate(outer, "put", "s3://b")) is StorageUnavailable


# --------------------------------------------------------------------------------------------------------
# open_storage
# --------------------------------------------------------------------------------------------------------


def test_open_storage_urls(tmp_path: Path) -> None:
    local = open_storage((tmp_path / "new" / "store").as_uri())
    assert isinstance(local, LocalStorage)
    assert local.root.is_dir()
    s3 = open_storage("s3://some-bucket", s3_endpoint="http://127.0.0.1:1")  # no network access yet
    assert isinstance(s3, S3Storage)
    assert s3.url == "s3://some-bucket"
    for bad in ("", "/abs/path", "http://host/x", "file://relative/path", "s3://", "s3://bucket/prefix"):
        with pytest.raises(ValueError, match="accepted forms"):
            open_storage(bad)


def test_s3server_helpers_report_what_they_run(seaweed: SeaweedServer) -> None:
    if os.environ.get("WANDA_TEST_S3_ENDPOINT"):
        pytest.skip("external server")
    assert seaweed.endpoint.startswith("http://127.0.0.1:")
    assert seaweed.pid is not None
    assert "S3 Endpoint:" in seaweed.log_tail(20000)
