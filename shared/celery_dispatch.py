"""Sending shard and advance messages to Celery by task name (no import of the worker code)."""

from __future__ import annotations

from functools import cached_property

from celery import Celery

from shared.broker import transport_for

TASK_NAMES = {"shard": "wanda.run_shard", "advance": "wanda.advance"}


class CeleryDispatcher:
    def __init__(self, broker_url: str, app: Celery | None = None):
        self.broker_url = broker_url
        self._app = app

    @cached_property
    def app(self) -> Celery:
        if self._app is not None:
            return self._app
        app = Celery("wanda", broker=self.broker_url, set_as_current=False)
        app.conf.broker_transport = transport_for(self.broker_url)
        return app

    def send(self, kind: str, ref_id: str, queue: str) -> None:
        self.app.send_task(TASK_NAMES[kind], args=[ref_id], queue=queue)

    def send_many(self, items: list[tuple[str, str, str]]) -> None:
        """Send many messages over one broker connection (a stage's fan-out)."""
        with self.app.producer_or_acquire() as producer:
            for kind, ref_id, queue in items:
                self.app.send_task(TASK_NAMES[kind], args=[ref_id], queue=queue, producer=producer)

    def check(self) -> None:
        """Raise if the broker does not answer."""
        with self.app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=3)
