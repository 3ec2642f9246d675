"""Object storage shared by the API and the workers: one interface, a local-folder and an S3 backend.

``open_storage("file:///abs/path")`` gives a :class:`LocalStorage` (the embedded mode's object store);
``open_storage("s3://bucket", s3_endpoint=...)`` gives an :class:`S3Storage` (SeaweedFS in compose, or any
S3). Both take the same keys (see :func:`validate_key`) and raise the same errors:

* :class:`StorageUnavailable` -- transient (connection refused/reset, timeouts, 5xx, throttling): retry.
* :class:`ObjectNotFound` -- the key does not exist.
* :class:`StorageError` -- anything else (bad credentials, missing bucket, ...); the message says what to fix.

Writes are atomic per object on both backends: a reader sees the old object or the new one, never half.
Presigned URLs let a user download an object without credentials: S3 ones are SigV4 query-signed URLs
(from the *public* endpoint when one is given), local ones point at the API's ``/v1/blobs/{key}`` route,
which checks them with :func:`verify_blob_signature`.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import hmac
import io
import os
import shutil
import tempfile
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, BinaryIO, NoReturn, TypeVar
from urllib.parse import quote, unquote, urlsplit

MAX_KEY_BYTES = 1024
_COPY_CHUNK = 1024 * 1024
_TMP_PREFIX = ".wanda-tmp-"
# S3 multipart: 16 MiB parts keep memory bounded at about (max_concurrency + 1) parts for streams.
_PART_SIZE = 16 * 1024 * 1024
_MAX_PRESIGN_S = 7 * 24 * 3600  # SigV4 limit


@dataclass(frozen=True)
class ObjectInfo:
    """One stored object: its key and size in bytes."""

    key: str
    size: int


class StorageError(Exception):
    """Object storage failed in a way retrying will not fix; the message says what to fix."""


class StorageUnavailable(StorageError):
    """Object storage is (probably briefly) unreachable or overloaded: callers should retry with backoff."""


class ObjectNotFound(StorageError):
    """The requested key does not exist."""


def validate_key(key: str) -> str:
    """Return ``key`` if it is a valid object key, else raise ``ValueError`` saying why.

    A key is a ``/``-separated relative path: non-empty, at most 1024 bytes UTF-8, no leading ``/``, no
    empty, ``.`` or ``..`` segment (so no trailing or doubled ``/``), no backslash, no NUL. These rules make
    every key mean the same object on a local folder as on S3.
    """
    if not isinstance(key, str):
        raise ValueError(f"object key must be a str, got {type(key).__name__}")
    if not key:
        raise ValueError("object key is empty; use a relative path such as 'jobs/<job>/<stage>/<file>'")
    if len(key.encode("utf-8", "surrogatepass")) > MAX_KEY_BYTES:
        raise ValueError(f"object key is longer than {MAX_KEY_BYTES} bytes (UTF-8): {key[:60]!r}...")
    if "\x00" in key:
        raise ValueError(f"object key contains a NUL character: {key!r}")
    if "\\" in key:
        raise ValueError(f"object key contains a backslash; separate segments with '/': {key!r}")
    if key.startswith("/"):
        raise ValueError(f"object key must be relative (no leading '/'): {key!r}")
    for segment in key.split("/"):
        if segment == "..":
            raise ValueError(f"object key contains a '..' segment: {key!r}")
        if segment in ("", "."):
            raise ValueError(f"object key has an empty or '.' segment (doubled or trailing '/'?): {key!r}")
    return key


def _validate_prefix(prefix: str) -> str:
    """A listing prefix: empty, or a key-like string that may end in '/' (or mid-segment)."""
    if prefix == "":
        return prefix
    body = prefix[:-1] if prefix.endswith("/") else prefix
    if not body:
        raise ValueError("prefix '/' is not valid; use '' for everything")
    validate_key(body)
    return prefix


def sign_blob(signing_key: bytes, key: str, expires: int) -> str:
    """Hex HMAC-SHA256 of ``f"{key}\\n{expires}"`` under ``signing_key``: the local presigned-URL sig."""
    return hmac.new(signing_key, f"{key}\n{int(expires)}".encode(), hashlib.sha256).hexdigest()


def verify_blob_signature(
    signing_key: bytes, key: str, expires: int, sig: str, now: float | None = None
) -> bool:
    """True if ``sig`` is ``sign_blob(signing_key, key, expires)`` and ``expires`` (unix s) is not past.

    Constant-time comparison; an empty ``signing_key`` never verifies.
    """
    if not signing_key:
        return False
    now = time.time() if now is None else now
    try:
        expires = int(expires)
    except (TypeError, ValueError):
        return False
    if expires < now:
        return False
    expected = sign_blob(signing_key, key, expires).encode("ascii")
    try:
        given = sig.encode("ascii")
    except (AttributeError, UnicodeEncodeError):
        return False
    return hmac.compare_digest(expected, given)


class Storage(ABC):
    """An object store addressed by keys (see :func:`validate_key`)."""

    url: str

    @abstractmethod
    def put_file(self, key: str, path: Path, content_type: str | None = None) -> None:
        """Store the file at ``path`` under ``key`` (replacing any old object atomically)."""

    @abstractmethod
    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> None:
        """Store ``data`` under ``key``."""

    @abstractmethod
    def put_stream(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> None:
        """Store everything read from ``fileobj`` under ``key``, streaming (never held whole in memory)."""

    @abstractmethod
    def get_file(self, key: str, path: Path) -> None:
        """Download ``key`` to ``path`` atomically (temp file beside ``path``, then ``os.replace``)."""

    @abstractmethod
    def get_bytes(self, key: str) -> bytes:
        """The whole object as bytes (for small objects)."""

    @abstractmethod
    def open_read(self, key: str) -> BinaryIO:
        """A streaming binary reader of the object; the caller closes it."""

    @abstractmethod
    def exists(self, key: str) -> bool:
        """Whether ``key`` exists."""

    @abstractmethod
    def size(self, key: str) -> int:
        """Size of the object in bytes; ``ObjectNotFound`` if missing."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[ObjectInfo]:
        """All objects whose key starts with ``prefix`` (a plain string prefix), sorted by key."""

    @abstractmethod
    def delete(self, key: str) -> None:
        """Delete ``key``; a missing key is fine."""

    @abstractmethod
    def delete_prefix(self, prefix: str) -> int:
        """Delete every object whose key starts with ``prefix`` (must be non-empty); return how many."""

    @abstractmethod
    def move(self, src: str, dst: str) -> None:
        """Put the object at ``src`` under ``dst`` (replacing it atomically) and remove ``src``.

        Readers of ``dst`` see the old object or the new one, never a part. ``ObjectNotFound`` if ``src``
        is missing. Used to promote a shard's staged outputs once its result is accepted."""

    @abstractmethod
    def presigned_url(self, key: str, expires_s: int = 3600) -> str:
        """A URL that downloads ``key`` without credentials for ``expires_s`` seconds."""

    @abstractmethod
    def check(self) -> None:
        """Health check: return if the store is usable, else raise ``StorageUnavailable`` saying why."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"


def _check_expiry(expires_s: int) -> int:
    expires_s = int(expires_s)
    if not 1 <= expires_s <= _MAX_PRESIGN_S:
        raise ValueError(f"expires_s must be between 1 and {_MAX_PRESIGN_S} (7 days), got {expires_s}")
    return expires_s


def _require_nonempty_prefix(prefix: str) -> str:
    if not prefix:
        raise ValueError("delete_prefix needs a non-empty prefix (refusing to delete the whole store)")
    return _validate_prefix(prefix)


# --------------------------------------------------------------------------------------------------------
# Local folder
# --------------------------------------------------------------------------------------------------------


class LocalStorage(Storage):
    """Objects as files under ``root`` (key ``a/b.bin`` is ``root/a/b.bin``); writes are temp + rename."""

    def __init__(self, root: Path, signing_key: bytes = b"", public_base_url: str = "") -> None:
        """Use (and create) the folder ``root``; ``signing_key``, ``public_base_url`` serve presigning."""
        self.root = Path(root).expanduser().resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.signing_key = signing_key
        self.public_base_url = public_base_url.rstrip("/")
        self.url = self.root.as_uri()

    def _path(self, key: str) -> Path:
        return self.root / validate_key(key)

    def _atomic_write(self, key: str, write: Callable[[BinaryIO], None]) -> None:
        dest = self._path(key)
        for attempt in range(3):
            try:
                dest.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=dest.parent)
                break
            except FileNotFoundError:  # a concurrent delete pruned the parent between mkdir and mkstemp
                if attempt == 2:
                    raise
            except NotADirectoryError as exc:
                raise StorageError(f"cannot store {key!r}: a parent segment is an existing object") from exc
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp_name, 0o644)
            os.replace(tmp_name, dest)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)
            raise

    def put_file(self, key: str, path: Path, content_type: str | None = None) -> None:
        """Copy the file at ``path`` to ``key``."""
        with open(path, "rb") as src:
            self._atomic_write(key, lambda dst: shutil.copyfileobj(src, dst, _COPY_CHUNK))

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> None:
        """Write ``data`` to ``key``."""

        def write(dst: BinaryIO) -> None:
            dst.write(data)

        self._atomic_write(key, write)

    def put_stream(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> None:
        """Copy ``fileobj`` to ``key`` in 1 MiB chunks."""
        self._atomic_write(key, lambda dst: shutil.copyfileobj(fileobj, dst, _COPY_CHUNK))

    def get_file(self, key: str, path: Path) -> None:
        """Copy ``key`` to ``path`` (temp beside ``path``, then rename)."""
        path = Path(path)
        with self.open_read(key) as src:
            _atomic_local_file(path, lambda dst: shutil.copyfileobj(src, dst, _COPY_CHUNK))

    def get_bytes(self, key: str) -> bytes:
        """Read the whole object."""
        with self.open_read(key) as f:
            return f.read()

    def open_read(self, key: str) -> BinaryIO:
        """Open the object's file for reading."""
        path = self._path(key)
        try:
            if path.is_dir():
                raise ObjectNotFound(f"no object {key!r} in {self.url} (it is a prefix, not an object)")
            return open(path, "rb")
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise ObjectNotFound(f"no object {key!r} in {self.url}") from exc

    def exists(self, key: str) -> bool:
        """Whether the object's file exists."""
        return self._path(key).is_file()

    def size(self, key: str) -> int:
        """Size of the object's file."""
        path = self._path(key)
        try:
            st = path.stat()
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise ObjectNotFound(f"no object {key!r} in {self.url}") from exc
        if not path.is_file():
            raise ObjectNotFound(f"no object {key!r} in {self.url} (it is a prefix, not an object)")
        return st.st_size

    def _iter_objects(self, prefix: str) -> Iterator[ObjectInfo]:
        # Walk only the deepest folder the prefix pins down; filter by the plain string prefix.
        head = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        start = self.root / head if head else self.root
        if not start.is_dir():
            return
        for dirpath, dirnames, filenames in os.walk(start):
            dirnames[:] = [d for d in dirnames if not d.startswith(_TMP_PREFIX)]
            rel_dir = os.path.relpath(dirpath, self.root)
            for name in filenames:
                if name.startswith(_TMP_PREFIX):
                    continue
                key = name if rel_dir == "." else f"{rel_dir}/{name}".replace(os.sep, "/")
                if not key.startswith(prefix):
                    continue
                try:
                    size = os.stat(os.path.join(dirpath, name)).st_size
                except FileNotFoundError:  # deleted while we walked
                    continue
                yield ObjectInfo(key, size)

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        """Walk the folder tree under ``root``; temp files of in-flight writes are skipped."""
        return sorted(self._iter_objects(_validate_prefix(prefix)), key=lambda o: o.key)

    def delete(self, key: str) -> None:
        """Remove the file (missing is fine) and prune now-empty parent folders."""
        path = self._path(key)
        try:
            path.unlink()
        except (FileNotFoundError, NotADirectoryError):
            return
        except IsADirectoryError:
            return
        self._prune(path.parent)

    def _prune(self, folder: Path) -> None:
        while folder != self.root and self.root in folder.parents:
            try:
                folder.rmdir()
            except OSError:  # not empty (or already gone): stop
                return
            folder = folder.parent

    def delete_prefix(self, prefix: str) -> int:
        """Delete every object under ``prefix``; return how many. A prefix ending in ``/`` that names a
        folder loses its empty subfolders too (left by ``move``)."""
        objects = list(self._iter_objects(_require_nonempty_prefix(prefix)))
        n = 0
        for obj in objects:
            path = self.root / obj.key
            try:
                path.unlink()
                n += 1
            except FileNotFoundError:
                continue
            self._prune(path.parent)
        folder = self.root / prefix.rstrip("/")
        if prefix.endswith("/") and folder.is_dir():
            for here, _, _ in os.walk(folder, topdown=False):
                with contextlib.suppress(OSError):  # not empty: a write landed meanwhile
                    os.rmdir(here)
            self._prune(folder.parent)
        return n

    def move(self, src: str, dst: str) -> None:
        """``os.replace`` within the root (atomic on one filesystem). The source's emptied folder is left
        in place (promotion moves many files out of one folder; pruning each time and re-creating the
        folders for the next shard cost more than the moves): ``delete_prefix`` of it removes it."""
        source, dest = self._path(src), self._path(dst)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(source, dest)
        except FileNotFoundError:
            raise ObjectNotFound(f"no object {src!r} in {self.root}") from None

    def presigned_url(self, key: str, expires_s: int = 3600) -> str:
        """``{public_base_url}/v1/blobs/{key}?expires=<unix>&sig=<hex>`` (relative when no base URL)."""
        validate_key(key)
        if not self.signing_key:
            raise StorageError(
                "LocalStorage has no signing_key, so it cannot presign URLs; pass signing_key to "
                "open_storage (the API's blob signing secret)"
            )
        expires = int(time.time()) + _check_expiry(expires_s)
        sig = sign_blob(self.signing_key, key, expires)
        return f"{self.public_base_url}/v1/blobs/{quote(key, safe='/')}?expires={expires}&sig={sig}"

    def check(self) -> None:
        """The root folder must exist and be writable."""
        if not self.root.is_dir():
            raise StorageUnavailable(f"storage folder {self.root} does not exist (was it unmounted?)")
        if not os.access(self.root, os.W_OK | os.X_OK):
            raise StorageUnavailable(f"storage folder {self.root} is not writable by this process")


def _atomic_local_file(path: Path, write: Callable[[BinaryIO], None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise


# --------------------------------------------------------------------------------------------------------
# S3
# --------------------------------------------------------------------------------------------------------

_UNAVAILABLE_CODES = {
    "SlowDown",
    "Throttling",
    "ThrottlingException",
    "RequestThrottled",
    "RequestTimeout",
    "ServiceUnavailable",
    "InternalError",
    "503",
    "500",
}
_NOT_FOUND_CODES = {"NoSuchKey", "404", "NotFound"}
_AUTH_CODES = {"InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "403", "Forbidden"}

_T = TypeVar("_T")


def _exception_chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        yield cur
        last = getattr(cur, "last_exception", None)  # boto3 RetriesExceededError
        cur = last if isinstance(last, BaseException) else (cur.__cause__ or cur.__context__)


def _translate(exc: BaseException, what: str, where: str) -> StorageError | None:
    """The StorageError for a boto3/botocore failure, or None if it is not one we know."""
    from botocore import exceptions as bce

    for e in _exception_chain(exc):
        if isinstance(e, StorageError):
            return e
        if isinstance(e, bce.ClientError):
            err = e.response.get("Error", {})
            code = str(err.get("Code", ""))
            status = int(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
            msg = err.get("Message") or code
            if code in _NOT_FOUND_CODES:
                return ObjectNotFound(f"no object {what} in {where}")
            if code == "NoSuchBucket":
                return StorageError(f"bucket of {where} does not exist; create it (S3Storage.ensure_bucket)")
            if code in _UNAVAILABLE_CODES or status >= 500 or status == 429:
                return StorageUnavailable(f"{where} is unavailable ({code} {status}: {msg}) during {what}")
            if code in _AUTH_CODES or status == 403:
                return StorageError(
                    f"{where} refused {what} ({code}: {msg}); "
                    "check the S3 access key, secret key and bucket policy"
                )
            return StorageError(f"{where} failed {what} ({code} {status}: {msg})")
        if isinstance(e, bce.NoCredentialsError | bce.PartialCredentialsError):
            return StorageError(
                f"no S3 credentials for {where}; pass access_key/secret_key or set AWS_* env vars"
            )
        if isinstance(
            e,
            bce.ConnectionError
            | bce.HTTPClientError
            | bce.IncompleteReadError
            | ConnectionError
            | TimeoutError,
        ):
            return StorageUnavailable(f"cannot reach {where} during {what}: {e}")
    return None


def _seekable(fileobj: Any) -> bool:
    try:
        return bool(fileobj.seekable())
    except (AttributeError, OSError, ValueError):
        return False


class _FullReader:
    """``read(n)`` that returns exactly ``n`` bytes until EOF.

    s3transfer takes a short read from a non-seekable stream (a pipe, a socket, a generator) as a short
    part, and S3 rejects non-final parts under 5 MiB; so loop until the part is full.
    """

    def __init__(self, fileobj: Any) -> None:
        self._f = fileobj

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            return bytes(self._f.read())
        chunks: builtins.list[bytes] = []
        got = 0
        while got < n:
            chunk = self._f.read(n - got)
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def seekable(self) -> bool:
        return False


class _S3Reader(io.RawIOBase):
    """A raw reader over a botocore StreamingBody that reports network failures as StorageUnavailable."""

    def __init__(self, body: Any, what: str, where: str) -> None:
        super().__init__()
        self._body = body
        self._what = what
        self._where = where

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        mv = memoryview(b).cast("B")
        try:
            data = self._body.read(len(mv))
        except Exception as exc:
            err = _translate(exc, self._what, self._where)
            if err is None:
                raise
            raise err from exc
        n = len(data)
        mv[:n] = data
        return n

    def close(self) -> None:
        if not self.closed:
            with contextlib.suppress(Exception):
                self._body.close()
        super().close()


class S3Storage(Storage):
    """Objects in one S3 bucket (SeaweedFS, MinIO-compatible servers, AWS) through boto3.

    ``endpoint`` is where this process talks to S3 (``None`` for AWS); ``public_endpoint`` is where users
    download presigned URLs from (compose: workers use ``http://seaweedfs:8333``, users
    ``http://localhost:8333``). The bucket is created if missing (:meth:`ensure_bucket`) lazily, on the
    first operation that touches it, so constructing one never needs the network.
    """

    def __init__(
        self,
        bucket: str,
        endpoint: str | None = None,
        public_endpoint: str | None = None,
        region: str = "us-east-1",
        access_key: str | None = None,
        secret_key: str | None = None,
    ) -> None:
        """Make the boto3 clients (no network access yet)."""
        import boto3
        from boto3.s3.transfer import TransferConfig
        from botocore.config import Config

        if not bucket or "/" in bucket:
            raise ValueError(f"invalid S3 bucket name {bucket!r}")
        self.bucket = bucket
        self.endpoint = endpoint
        self.public_endpoint = public_endpoint
        self.region = region
        self.url = f"s3://{bucket}"
        self._where = f"s3://{bucket} at {endpoint or 'AWS'}"
        config = Config(
            signature_version="s3v4",
            s3={"addressing_style": "path"},
            retries={"max_attempts": 3, "mode": "standard"},
            connect_timeout=5,
            read_timeout=60,
            max_pool_connections=32,
            # Checksums only where the API requires them: third-party S3 servers vary in support
            # for the aws-chunked trailing checksums that botocore >= 1.36 sends by default.
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
        )
        session = boto3.session.Session()  # a session per store: sessions are not thread-safe, clients are

        def make_client(url: str | None) -> Any:
            return session.client(
                "s3",
                endpoint_url=url,
                region_name=region,
                aws_access_key_id=access_key,
                aws_secret_access_key=secret_key,
                config=config,
            )

        self._client = make_client(endpoint)
        self._presign_client = make_client(public_endpoint) if public_endpoint else self._client
        # s3transfer holds each part in memory while it uploads; cap the parts held (its default is 10,
        # i.e. 160 MiB at 16 MiB parts) so an upload needs about (cap + 1) x 16 MiB whatever its size.
        self._transfer = TransferConfig(
            multipart_threshold=_PART_SIZE, multipart_chunksize=_PART_SIZE, max_concurrency=4
        )
        self._transfer.max_in_memory_upload_chunks = 4
        self._transfer.max_in_memory_download_chunks = 4
        self._stream_transfer = TransferConfig(
            multipart_threshold=_PART_SIZE, multipart_chunksize=_PART_SIZE, max_concurrency=2
        )
        self._stream_transfer.max_in_memory_upload_chunks = 2
        self._bucket_ready = False
        self._bucket_lock = threading.Lock()

    # -- plumbing ----------------------------------------------------------------------------------------

    def _raise(self, exc: BaseException, what: str) -> NoReturn:
        err = _translate(exc, what, self._where)
        if err is None:
            raise exc
        raise err from exc

    def _call(self, what: str, fn: Callable[[], _T], *, ensure: bool = True) -> _T:
        if ensure:
            self._ensure_bucket_once()
        try:
            return fn()
        except StorageError:
            raise
        except Exception as exc:
            self._raise(exc, what)

    def _ensure_bucket_once(self) -> None:
        if self._bucket_ready:
            return
        with self._bucket_lock:
            if not self._bucket_ready:
                self.ensure_bucket()

    def ensure_bucket(self) -> None:
        """Create the bucket if it does not exist (a 403 on HEAD is taken as 'exists, not ours to list')."""
        from botocore.exceptions import ClientError

        try:
            self._client.head_bucket(Bucket=self.bucket)
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", ""))
            status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
            if code in ("404", "NoSuchBucket", "NotFound"):
                kwargs: dict[str, Any] = {"Bucket": self.bucket}
                if self.region != "us-east-1":
                    kwargs["CreateBucketConfiguration"] = {"LocationConstraint": self.region}
                try:
                    self._client.create_bucket(**kwargs)
                except ClientError as cexc:
                    ccode = str(cexc.response.get("Error", {}).get("Code", ""))
                    if ccode not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                        self._raise(cexc, f"create bucket {self.bucket!r}")
            elif not (code in ("403", "Forbidden", "AccessDenied") or status == 403):
                self._raise(exc, f"head bucket {self.bucket!r}")
        except Exception as exc:
            self._raise(exc, f"head bucket {self.bucket!r}")
        self._bucket_ready = True

    @staticmethod
    def _extra(content_type: str | None) -> dict[str, Any] | None:
        return {"ContentType": content_type} if content_type else None

    # -- writes ------------------------------------------------------------------------------------------

    def put_file(self, key: str, path: Path, content_type: str | None = None) -> None:
        """Upload the file (multipart above 16 MiB)."""
        validate_key(key)
        self._call(
            f"put {key!r}",
            lambda: self._client.upload_file(
                str(path), self.bucket, key, ExtraArgs=self._extra(content_type), Config=self._transfer
            ),
        )

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> None:
        """Upload ``data`` with one PUT."""
        validate_key(key)
        kwargs: dict[str, Any] = {"Bucket": self.bucket, "Key": key, "Body": bytes(data)}
        if content_type:
            kwargs["ContentType"] = content_type
        self._call(f"put {key!r}", lambda: self._client.put_object(**kwargs))

    def put_stream(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> None:
        """Upload from a (possibly non-seekable) stream in 16 MiB multipart parts, at most ~3 in memory."""
        validate_key(key)
        source: Any = fileobj if _seekable(fileobj) else _FullReader(fileobj)
        self._call(
            f"put {key!r}",
            lambda: self._client.upload_fileobj(
                source, self.bucket, key, ExtraArgs=self._extra(content_type), Config=self._stream_transfer
            ),
        )

    # -- reads -------------------------------------------------------------------------------------------

    def get_file(self, key: str, path: Path) -> None:
        """Download to a temp file beside ``path``, then rename over it."""
        validate_key(key)
        path = Path(path)

        def download(dst: BinaryIO) -> None:
            self._client.download_fileobj(self.bucket, key, dst, Config=self._transfer)

        self._call(f"get {key!r}", lambda: _atomic_local_file(path, download))

    def get_bytes(self, key: str) -> bytes:
        """GET the whole object."""
        with self.open_read(key) as f:
            return f.read()

    def open_read(self, key: str) -> BinaryIO:
        """GET the object and return its body as a buffered stream (errors become StorageError)."""
        validate_key(key)
        what = f"get {key!r}"
        resp = self._call(what, lambda: self._client.get_object(Bucket=self.bucket, Key=key))
        return io.BufferedReader(_S3Reader(resp["Body"], what, self._where), buffer_size=_COPY_CHUNK)

    def _head(self, key: str) -> dict[str, Any]:
        validate_key(key)
        return self._call(f"head {key!r}", lambda: self._client.head_object(Bucket=self.bucket, Key=key))

    def exists(self, key: str) -> bool:
        """HEAD the object."""
        try:
            self._head(key)
        except ObjectNotFound:
            return False
        return True

    def size(self, key: str) -> int:
        """HEAD the object's ContentLength."""
        return int(self._head(key)["ContentLength"])

    def list(self, prefix: str = "", *, _page_size: int = 1000) -> list[ObjectInfo]:
        """ListObjectsV2 through every page (``_page_size`` keys per request; tests make it small)."""
        _validate_prefix(prefix)

        def run() -> list[ObjectInfo]:
            paginator = self._client.get_paginator("list_objects_v2")
            out: list[ObjectInfo] = []
            pages = paginator.paginate(
                Bucket=self.bucket, Prefix=prefix, PaginationConfig={"PageSize": _page_size}
            )
            for page in pages:
                for obj in page.get("Contents", ()):
                    out.append(ObjectInfo(obj["Key"], int(obj["Size"])))
            return out

        return sorted(self._call(f"list {prefix!r}", run), key=lambda o: o.key)

    # -- deletes -----------------------------------------------------------------------------------------

    def delete(self, key: str) -> None:
        """DELETE the object (S3 treats a missing key as success)."""
        validate_key(key)
        try:
            self._call(f"delete {key!r}", lambda: self._client.delete_object(Bucket=self.bucket, Key=key))
        except ObjectNotFound:
            return

    def delete_prefix(self, prefix: str, *, _page_size: int = 1000) -> int:
        """List the prefix, then DeleteObjects in batches of 1000 keys; return how many were deleted."""
        _require_nonempty_prefix(prefix)
        keys = [o.key for o in self.list(prefix, _page_size=_page_size)]
        n = 0
        for i in range(0, len(keys), 1000):
            batch = keys[i : i + 1000]
            resp = self._call(
                f"delete {len(batch)} objects under {prefix!r}", partial(self._delete_batch, batch)
            )
            errors = resp.get("Errors") or []
            if errors:
                first = errors[0]
                raise StorageError(
                    f"{self._where} failed to delete {len(errors)} of {len(batch)} objects under {prefix!r} "
                    f"(first: {first.get('Key')!r}: {first.get('Code')} {first.get('Message')})"
                )
            n += len(batch)
        return n

    def _delete_batch(self, keys: builtins.list[str]) -> dict[str, Any]:
        resp: dict[str, Any] = self._client.delete_objects(
            Bucket=self.bucket, Delete={"Objects": [{"Key": k} for k in keys], "Quiet": True}
        )
        return resp

    def move(self, src: str, dst: str) -> None:
        """Server-side copy (multipart above the transfer threshold; metadata kept), then DELETE ``src``.
        S3 has no rename: a reader of ``dst`` sees the old object until the copy completes."""
        validate_key(src)
        validate_key(dst)
        self._call(
            f"copy {src!r} to {dst!r}",
            lambda: self._client.copy(
                {"Bucket": self.bucket, "Key": src}, self.bucket, dst, Config=self._transfer
            ),
        )
        self.delete(src)

    # -- misc --------------------------------------------------------------------------------------------

    def presigned_url(self, key: str, expires_s: int = 3600) -> str:
        """A SigV4 query-signed GET URL on the public endpoint (no network access)."""
        validate_key(key)
        expires_s = _check_expiry(expires_s)
        try:
            url: str = self._presign_client.generate_presigned_url(
                "get_object", Params={"Bucket": self.bucket, "Key": key}, ExpiresIn=expires_s
            )
        except Exception as exc:
            self._raise(exc, f"presign {key!r}")
        return url

    def check(self) -> None:
        """HEAD the bucket (creating it if missing); any failure becomes ``StorageUnavailable``.

        Stricter than the lazy :meth:`ensure_bucket`: a 403 fails here (wrong keys, or keys without
        s3:ListBucket on the bucket), since a HEAD response carries no error code to tell them apart.
        """
        from botocore.exceptions import ClientError

        try:
            try:
                self._client.head_bucket(Bucket=self.bucket)
                self._bucket_ready = True
            except ClientError as exc:
                status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
                if status != 404:
                    raise
                self._bucket_ready = False
                self._ensure_bucket_once()
        except StorageError as exc:
            raise StorageUnavailable(str(exc)) from exc
        except Exception as exc:
            err = _translate(exc, f"health check (HEAD bucket {self.bucket!r})", self._where)
            if err is None:
                raise
            raise StorageUnavailable(str(err)) from exc


# --------------------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------------------


def open_storage(
    url: str,
    *,
    s3_endpoint: str | None = None,
    s3_public_endpoint: str | None = None,
    region: str = "us-east-1",
    access_key: str | None = None,
    secret_key: str | None = None,
    signing_key: bytes = b"",
    public_base_url: str = "",
) -> Storage:
    """Open the store named by ``url``: ``file:///abs/path`` (folder, created) or ``s3://bucket``.

    Local stores presign with ``signing_key`` against ``public_base_url`` (the API's base URL). S3 stores
    talk to ``s3_endpoint`` (None: AWS) and presign against ``s3_public_endpoint`` (default: the same);
    ``access_key``/``secret_key`` None use boto3's usual credential chain. Neither touches the network
    here: an S3 bucket is created if missing on the store's first operation (or ``check()``).
    """
    parts = urlsplit(url)
    accepted = "accepted forms: 'file:///absolute/path' or 's3://bucket'"
    if parts.scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise ValueError(f"file URL {url!r} names a host; {accepted}")
        path = unquote(parts.path)
        if not path.startswith("/"):
            raise ValueError(f"file URL {url!r} must hold an absolute path; {accepted}")
        return LocalStorage(Path(path), signing_key=signing_key, public_base_url=public_base_url)
    if parts.scheme == "s3":
        if not parts.netloc or parts.path not in ("", "/") or parts.query or parts.fragment:
            raise ValueError(f"S3 URL {url!r} must be just 's3://bucket' (no key prefix); {accepted}")
        return S3Storage(
            parts.netloc,
            endpoint=s3_endpoint,
            public_endpoint=s3_public_endpoint,
            region=region,
            access_key=access_key,
            secret_key=secret_key,
        )
    raise ValueError(f"unsupported storage URL {url!r}; {accepted}")
