"""Bundle inspection (unpack + validate) in a worker process, so a big upload's CPU-heavy validation does
not hold the API process's GIL while hundreds of status polls are being answered."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from fastapi import HTTPException
from fastapi.concurrency import run_in_threadpool

from shared.demos import inspect_archive

_lock = threading.Lock()
_pool: tuple[int, ProcessPoolExecutor] | None = None


def _get_pool(processes: int) -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None or _pool[0] != os.getpid():
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["shared.demos"])
            _pool = (os.getpid(), ProcessPoolExecutor(max_workers=processes, mp_context=ctx))
        return _pool[1]


def _reset_pool() -> None:
    global _pool
    with _lock:
        if _pool is not None:
            _pool[1].shutdown(wait=False, cancel_futures=True)
        _pool = None


async def inspect(archive: Path, scratch: Path, processes: int) -> tuple[str, dict[str, Any]]:
    """:func:`shared.demos.inspect_archive` in the pool (``processes`` > 0) or in a thread (0)."""
    if processes <= 0:
        return await run_in_threadpool(inspect_archive, archive, scratch)
    loop = asyncio.get_running_loop()
    try:
        return await loop.run_in_executor(_get_pool(processes), inspect_archive, archive, scratch)
    except BrokenProcessPool:
        _reset_pool()
        raise HTTPException(503, "the validation worker died (out of memory?); retry the upload") from None
