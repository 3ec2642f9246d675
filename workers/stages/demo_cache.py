"""A worker-local, content-addressed cache of uploaded demo bundles (download once, extract once)."""

from __future__ import annotations

import fcntl
import shutil
from pathlib import Path

from services.demo.archive import bundle_root, safe_extract
from shared.storage import Storage
from workers.stages.base import DemoRef


def local_bundle(storage: Storage, demo: DemoRef, scratch: Path) -> Path:
    """The extracted bundle folder of ``demo`` on this machine (``scratch/demos/<sha256>/``).

    Concurrent callers (threads or processes) serialise on a lock file, so a bundle is fetched once.
    """
    base = scratch / "demos"
    base.mkdir(parents=True, exist_ok=True)
    target = base / demo.sha256
    with open(base / f"{demo.sha256}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if target.is_dir():
            return bundle_root(target)
        archive = base / f"{demo.sha256}.archive"
        storage.get_file(demo.storage_key, archive)
        try:
            root = safe_extract(archive, target)
        finally:
            archive.unlink(missing_ok=True)
        return root


def evict(scratch: Path, sha256: str) -> None:
    shutil.rmtree(scratch / "demos" / sha256, ignore_errors=True)
