"""Streaming receipt of an uploaded archive: raw body or one multipart ``file`` field, straight to a temp
file on disk while hashing and counting — never whole in memory, cut off with 413 past the cap."""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from fastapi import HTTPException, Request
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header


@dataclass
class Received:
    path: Path
    sha256: str
    size_bytes: int
    filename: str | None


class _Sink:
    def __init__(self, f: IO[bytes], cap: int):
        self.f, self.cap = f, cap
        self.h = hashlib.sha256()
        self.n = 0

    def write(self, data: bytes) -> None:
        self.n += len(data)
        if self.n > self.cap:
            raise HTTPException(
                413, f"upload larger than the limit of {self.cap} bytes (WANDA_MAX_UPLOAD_BYTES)"
            )
        self.h.update(data)
        self.f.write(data)


class _FilePart:
    """python-multipart callbacks that route the ``file`` field's bytes into a sink."""

    def __init__(self, sink: _Sink):
        self.sink = sink
        self.header_field = b""
        self.header_value = b""
        self.headers: dict[bytes, bytes] = {}
        self.in_file = False
        self.files = 0
        self.file_complete = False
        self.filename: str | None = None

    def callbacks(self) -> dict[str, object]:
        return {
            "on_part_begin": self._begin,
            "on_header_field": lambda d, s, e: self._acc("header_field", d[s:e]),
            "on_header_value": lambda d, s, e: self._acc("header_value", d[s:e]),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_done,
            "on_part_data": self._data,
            "on_part_end": self._end,
        }

    def _acc(self, attr: str, chunk: bytes) -> None:
        setattr(self, attr, getattr(self, attr) + chunk)

    def _begin(self) -> None:
        self.headers, self.in_file = {}, False

    def _header_end(self) -> None:
        self.headers[self.header_field.lower()] = self.header_value
        self.header_field = self.header_value = b""

    def _headers_done(self) -> None:
        _, opts = parse_options_header(self.headers.get(b"content-disposition", b""))
        if opts.get(b"name") == b"file":
            self.files += 1
            if self.files > 1:
                raise HTTPException(400, "send exactly one multipart field named 'file'")
            self.in_file = True
            fn = opts.get(b"filename")
            self.filename = fn.decode("utf-8", "replace") if fn else None

    def _data(self, data: bytes, start: int, end: int) -> None:
        if self.in_file:
            self.sink.write(data[start:end])

    def _end(self) -> None:
        if self.in_file:
            self.file_complete = True
        self.in_file = False


async def receive_archive(request: Request, cap: int, scratch: Path) -> Received:
    """Write the request's archive to a temp file in ``scratch``; the caller deletes ``Received.path``."""
    length = request.headers.get("content-length")
    if length and length.isdigit() and int(length) > cap + 64 * 1024:
        raise HTTPException(413, f"upload of {length} bytes is larger than the limit of {cap} bytes")
    ctype, opts = parse_options_header(request.headers.get("content-type", ""))
    scratch.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix="upload-", suffix=".archive", dir=scratch)
    path = Path(name)
    try:
        with os.fdopen(fd, "wb") as f:
            sink = _Sink(f, cap)
            filename: str | None = None
            if ctype == b"multipart/form-data":
                boundary = opts.get(b"boundary")
                if not boundary:
                    raise HTTPException(400, "multipart upload without a boundary")
                part = _FilePart(sink)
                parser = MultipartParser(boundary, part.callbacks())  # type: ignore[arg-type]
                try:
                    await _feed(request.stream(), parser.write)
                    parser.finalize()
                except MultipartParseError as exc:
                    raise HTTPException(400, f"malformed multipart body: {exc}") from None
                if part.files == 0:
                    raise HTTPException(400, "multipart upload has no field named 'file'")
                if not part.file_complete:
                    raise HTTPException(400, "multipart body ends inside the 'file' field (truncated)")
                filename = part.filename
            elif ctype in (
                b"application/octet-stream",
                b"application/x-tar",
                b"application/gzip",
                b"application/zip",
                b"application/x-gtar",
                b"",
            ):
                await _feed(request.stream(), sink.write)
            else:
                raise HTTPException(
                    415,
                    f"unsupported content type {ctype.decode(errors='replace')!r}: send the archive as "
                    "multipart/form-data field 'file' or as an application/octet-stream body",
                )
        if sink.n == 0:
            raise HTTPException(400, "the upload is empty")
        return Received(path, sink.h.hexdigest(), sink.n, filename)
    except BaseException:
        path.unlink(missing_ok=True)
        raise


async def _feed(chunks: AsyncIterator[bytes], write: object) -> None:
    async for chunk in chunks:
        if chunk:
            write(chunk)  # type: ignore[operator]
