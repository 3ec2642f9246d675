"""WANDA's Redis transport (``shared.broker``) on real Redis: messages flow as with kombu's own, through
one ``redis.Redis`` per channel instead of one per publish and per ack."""

from __future__ import annotations

import uuid
from typing import Any

import pytest
import redis
from celery import Celery
from kombu import Queue

from shared.broker import TRANSPORT, Channel, transport_for
from shared.celery_dispatch import CeleryDispatcher


def _publish_and_consume(app: Celery, n: int) -> list[int]:
    queue = Queue(f"wanda-test-broker-{uuid.uuid4().hex[:8]}")
    with app.connection_for_write() as conn:
        producer = conn.Producer()
        for i in range(n):
            producer.publish({"i": i}, routing_key=queue.name, declare=[queue], serializer="json")
        got = []
        with conn.SimpleQueue(queue.name) as sq:  # basic_get, acked: the unacked bookkeeping and the ack
            for _ in range(n):
                message = sq.get(timeout=5)
                got.append(message.payload["i"])
                message.ack()
        return got


def _constructions(app: Celery, n: int, monkeypatch: pytest.MonkeyPatch) -> tuple[list[int], int]:
    made: list[int] = []
    init = redis.Redis.__init__

    def counting(self: redis.Redis, *args: Any, **kwargs: Any) -> None:
        made.append(1)
        init(self, *args, **kwargs)

    monkeypatch.setattr(redis.Redis, "__init__", counting)
    got = _publish_and_consume(app, n)
    monkeypatch.setattr(redis.Redis, "__init__", init)
    return got, len(made)


def test_messages_flow_through_one_client_per_channel(
    redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    ours = Celery("wanda-test", broker=redis_url, set_as_current=False)
    ours.conf.broker_transport = TRANSPORT
    got, made = _constructions(ours, 20, monkeypatch)
    assert got == list(range(20))
    assert made <= 2
    # must fail: kombu's own channel builds a client for every publish, delivery and ack
    stock = Celery("wanda-test-stock", broker=redis_url, set_as_current=False)
    got, made = _constructions(stock, 20, monkeypatch)
    assert got == list(range(20))
    assert made >= 40


def test_the_dispatcher_and_the_worker_app_use_it(redis_url: str) -> None:
    from workers.celery_app import app

    for celery_app in (CeleryDispatcher(redis_url).app, app):
        with celery_app.connection_for_write(redis_url) as conn:
            assert isinstance(conn.default_channel, Channel)


def test_only_a_redis_broker_gets_it() -> None:
    assert transport_for("redis://127.0.0.1:6379/0") == TRANSPORT
    assert transport_for("rediss://cache.example:6380/0") == TRANSPORT
    assert transport_for("amqp://guest@rabbit//") is None  # kombu's own transport for the scheme
    assert transport_for(None) is None
