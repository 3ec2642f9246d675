"""The sweeper process that every ``wanda worker`` starts beside its Celery worker.

A separate (spawned) process rather than a thread in the Celery parent: the parent forks pool processes
at any time, and a fork copies only the forking thread, so any lock a sweeper thread held at that moment
would stay locked forever in the new pool process. The sweeper exits when its worker is gone.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time

log = logging.getLogger("wanda.sweeper")


def run_sweeper(interval_s: float, parent_pid: int) -> None:
    """Every ``interval_s``: re-send lost outbox rows, stale shards and stuck jobs (``shared.dispatch``)."""
    from shared.celery_dispatch import CeleryDispatcher
    from shared.context import build_context
    from shared.dispatch import sweep
    from shared.settings import get_settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = get_settings()
    ctx = build_context(settings, dispatcher=CeleryDispatcher(settings.broker_url or ""))
    log.info("sweeper ready, sweeping every %.0f s", interval_s)
    while os.getppid() == parent_pid:
        time.sleep(interval_s)
        try:
            sweep(
                ctx.factory,
                ctx.dispatcher,
                outbox_age_s=max(30.0, interval_s),
                stale_queued_s=float(settings.visibility_timeout_s) + 60.0,
                stale_running_s=settings.heartbeat_timeout_s,
            )
        except Exception:
            log.exception("sweeper pass failed")


def start_sweeper(interval_s: float) -> multiprocessing.process.BaseProcess:
    proc = multiprocessing.get_context("spawn").Process(
        target=run_sweeper, args=(interval_s, os.getpid()), name="wanda-sweeper", daemon=True
    )
    proc.start()
    return proc
