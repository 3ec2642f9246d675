"""Bundle inspection (unpack + validate) in a worker process, so a big upload's CPU-heavy validation does
not hold the API process's GIL while hundreds of status polls are being answered."""

from __future__ import annotations

import asyncio
import atexit
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from fastapi import HTTPException
from fastapi.concurrency import run_in_threadpool

from api.demos import inspect_archive

_lock = threading.Lock()
_pool: tuple[int, ProcessPoolExecutor] | None = None


def _get_pool(processes: int) -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None or _pool[0] != os.getpid():
            # spawn, not fork: the API process has threads (executor, DB pool) that must not be copied
            # mid-lock; and not forkserver, whose server outlives an API killed by a signal.
            ctx = multiprocessing.get_context("spawn")
            _pool = (os.getpid(), ProcessPoolExecutor(max_workers=processes, mp_context=ctx))
        return _pool[1]


def _reset_pool() -> None:
    global _pool
    with _lock:
        if _pool is not None and _pool[0] == os.getpid():
            _pool[1].shutdown(wait=True, cancel_futures=True)
        _pool = None


def shutdown() -> None:
    """Stop the inspection processes (the app's shutdown and interpreter exit call this)."""
    _reset_pool()


atexit.register(shutdown)


async def inspect(archive: Path, scratch: Path, processes: int) -> tuple[str, dict[str, Any]]:
    """:func:`api.demos.inspect_archive` in the pool (``processes`` > 0) or in a thread (0)."""
    if processes <= 0:
        return await run_in_threadpool(inspect_archive, archive, scratch)
    loop = asyncio.get_running_loop()
    try:
        return await loop.run_in_executor(_get_pool(processes), inspect_archive, archive, scratch)
    except BrokenProcessPool:
        _reset_pool()
        raise HTTPException(503, "the validation worker died (out of memory?); retry the upload") from None
