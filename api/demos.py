"""Registering an uploaded demo archive: unpack safely, validate, store, record; or reject, keep nothing."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from services.demo.archive import UnsafeArchiveError, detect_kind, safe_extract
from services.demo.problems import BundleError, Problem
from services.demo.reader import bundle_info
from services.demo.validate import validate_bundle
from shared.db import insert_or_get
from shared.models import Demo
from shared.storage import Storage

SUFFIX = {"tar": "tar", "gz": "tar.gz", "bz2": "tar.bz2", "xz": "tar.xz", "zip": "zip"}


class DemoInvalid(Exception):
    """The upload is not a valid bundle; ``problems`` say where, what and how to fix it."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        super().__init__("; ".join(str(p) for p in problems))

    def __reduce__(self) -> tuple[type[DemoInvalid], tuple[list[Problem]]]:  # crosses process pools
        return (DemoInvalid, (self.problems,))


@dataclass(frozen=True)
class Registered:
    demo: Demo
    created: bool


def demo_view(d: Demo) -> dict[str, Any]:
    return {
        "id": d.id,
        "sha256": d.sha256,
        "size_bytes": d.size_bytes,
        "status": d.status,
        "archive_format": d.archive_format,
        "summary": d.summary,
        "created_at": d.created_at.isoformat(),
    }


def find_demo(s: Session, tenant_id: str, sha256: str) -> Demo | None:
    return s.scalars(select(Demo).where(Demo.tenant_id == tenant_id, Demo.sha256 == sha256)).one_or_none()


def inspect_archive(archive: Path, scratch: Path) -> tuple[str, dict[str, Any]]:
    """Unpack ``archive`` safely into a temp folder under ``scratch``, validate the bundle, and return its
    archive format and summary; raises :class:`DemoInvalid`. CPU-heavy and self-contained, so the API runs
    it in a worker process. Nothing is left behind either way."""
    with open(archive, "rb") as f:
        kind = detect_kind(f.read(512))
    if kind is None:
        raise DemoInvalid(
            [
                Problem(
                    archive.name,
                    "not a supported archive (tar, tar.gz, tar.bz2, tar.xz or zip)",
                    "upload the bundle folder archived with tar or zip",
                )
            ]
        )
    scratch.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="inspect-", dir=scratch))
    try:
        try:
            root = safe_extract(archive, work / "bundle")
        except UnsafeArchiveError as exc:
            raise DemoInvalid(exc.problems) from exc
        problems = validate_bundle(root)
        if problems:
            raise DemoInvalid(problems)
        try:
            summary = bundle_info(root)
        except BundleError as exc:
            raise DemoInvalid(exc.problems) from exc
        summary.pop("path", None)
        return SUFFIX[kind], summary
    finally:
        shutil.rmtree(work, ignore_errors=True)


Inspector = Callable[[Path, Path], tuple[str, dict[str, Any]]]


def register_demo(
    factory: sessionmaker[Session],
    storage: Storage,
    *,
    tenant_id: str,
    archive: Path,
    sha256: str,
    size_bytes: int,
    scratch: Path,
    inspected: tuple[str, dict[str, Any]] | None = None,
) -> Registered:
    """Validate ``archive`` (already on local disk, hashed) and store it content-addressed.

    Identical bytes from the same tenant return the existing demo. Raises :class:`DemoInvalid` for unsafe
    archives or invalid bundles; then nothing is stored. ``inspected`` passes the result of
    :func:`inspect_archive` when the caller already ran it (elsewhere).
    """
    with factory() as s:
        existing = find_demo(s, tenant_id, sha256)
    if existing is not None:
        return Registered(existing, False)
    fmt, summary = inspected if inspected is not None else inspect_archive(archive, scratch)
    key = f"demos/{tenant_id}/{sha256}/bundle.{fmt}"
    storage.put_file(key, archive, content_type="application/octet-stream")

    def insert(s: Session) -> Demo:
        demo = Demo(
            tenant_id=tenant_id,
            sha256=sha256,
            size_bytes=size_bytes,
            archive_format=fmt,
            storage_key=key,
            status="valid",
            summary=summary,
        )
        s.add(demo)
        return demo

    def raced() -> Demo | None:  # the same bytes raced in from a parallel upload
        with factory() as s:
            return find_demo(s, tenant_id, sha256)

    demo, created = insert_or_get(factory, insert, raced)
    return Registered(demo, created)
