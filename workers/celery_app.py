"""The Celery app: two tasks (run a shard, advance a job) around ``workers.runtime``.

Reliability settings follow DESIGN.md: late acks + reject on worker loss (a SIGKILLed shard is
redelivered), prefetch 1, explicit ``cpu``/``gpu`` queues, a visibility timeout longer than any shard,
retries with exponential backoff for transient errors. Shards are idempotent, so redelivery is safe.
"""

from __future__ import annotations

import logging
import os
import threading

from celery import Celery, Task
from celery.signals import worker_process_init
from kombu import Queue
from sqlalchemy import text

from shared.broker import transport_for
from shared.celery_dispatch import CeleryDispatcher
from shared.context import AppContext, build_context
from shared.settings import get_settings
from workers.runtime import Runtime

log = logging.getLogger("wanda.worker")
_settings = get_settings()
_broker_url = _settings.broker_url or "redis://127.0.0.1:6379/0"

app = Celery("wanda", broker=_broker_url, set_as_current=True)
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    task_ignore_result=True,
    task_default_queue="cpu",
    task_queues=(Queue("cpu"), Queue("gpu")),
    broker_transport=transport_for(_broker_url),
    broker_transport_options={"visibility_timeout": _settings.visibility_timeout_s},
    broker_connection_retry_on_startup=True,
    worker_hijack_root_logger=False,
    worker_send_task_events=False,
    task_serializer="json",
    accept_content=["json"],
)

_runtime: tuple[int, Runtime, AppContext] | None = None
_lock = threading.Lock()
_inherited: list[AppContext] = []


def _after_fork_in_child() -> None:
    # Only the forking thread survives a fork: a lock another thread held at that moment stays locked
    # forever in the child, so the child gets a fresh one. Pool children must not touch the parent's DB
    # connections either (closing one would end the parent's session too): drop them without closing,
    # and build a fresh runtime on first use.
    global _runtime, _lock
    _lock = threading.Lock()
    if _runtime is not None:
        _runtime[2].engine.dispose(close=False)
        _inherited.append(_runtime[2])
        _runtime = None


os.register_at_fork(after_in_child=_after_fork_in_child)


def runtime() -> Runtime:
    """This process's runtime (built after fork: connections must not cross process boundaries)."""
    global _runtime
    with _lock:
        if _runtime is None or _runtime[0] != os.getpid():
            settings = get_settings()
            dispatcher = CeleryDispatcher(settings.broker_url or "", app=app)
            ctx = build_context(settings, dispatcher=dispatcher)
            _runtime = (os.getpid(), Runtime(ctx.factory, ctx.storage, dispatcher, settings), ctx)
        return _runtime[1]


@worker_process_init.connect
def _warm_up(**_: object) -> None:
    """Build this pool process's runtime (engine, storage client, first DB connection) before it takes
    work, so a stage's first shards do not each pay for it while the rest of the fan-out waits."""
    try:
        rt = runtime()
        with rt.factory() as s:
            s.execute(text("SELECT 1"))
    except Exception:  # the first task will retry and report properly
        log.exception("warm-up failed")


@app.task(name="wanda.run_shard", bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None)
def run_shard(self: Task, shard_id: str) -> str:
    outcome = runtime().execute_shard(shard_id)
    if outcome.retry_in is not None:
        raise self.retry(countdown=outcome.retry_in)
    return outcome.status


@app.task(
    name="wanda.advance",
    acks_late=True,
    reject_on_worker_lost=True,
    autoretry_for=(Exception,),
    retry_backoff=True,
    retry_backoff_max=300,
    max_retries=20,
)
def advance(job_id: str) -> None:
    """Plan the job's next stage. Errors here are ours or the database's, never the user's (a stage's
    planning error fails the job inside ``advance_job``): retry with backoff; the sweeper covers the rest."""
    runtime().advance_job(job_id)
