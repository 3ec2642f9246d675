"""The Redis transport every WANDA process gives Celery: kombu's, with one ``redis.Redis`` per channel.

kombu's Redis channel builds a new ``redis.Redis`` for each publish, each delivery's unacked bookkeeping
and each ack (``Channel._create_client``), and redis-py 8 fills a case-insensitive table of about 170
response callbacks in every constructor. That was 3 constructions per shard in a worker, about a third
of the worker's CPU per zero-work shard, and most of a fan-out's cost per message. A client holds no
connection of its own (every command borrows one from the channel's pool), so one client per channel
and pool issues the same commands. The asynchronous client (the consumer's BRPOP) is kombu's own.

Selected with ``broker_transport`` (:func:`transport_for`) on a ``redis://`` or ``rediss://`` broker URL;
any other broker keeps kombu's transport for its scheme.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import urlparse

from kombu.transport import redis as kombu_redis

TRANSPORT = "shared.broker:Transport"


def transport_for(broker_url: str | None) -> str | None:
    """Celery's ``broker_transport`` for this broker URL: ours for Redis, None (the URL's own) otherwise."""
    scheme = urlparse(broker_url or "").scheme
    return TRANSPORT if scheme in ("redis", "rediss") else None


class Channel(kombu_redis.Channel):
    _wanda_client: Any = None

    def _create_client(self, asynchronous: bool = False) -> Any:
        if asynchronous:
            return super()._create_client(asynchronous=True)
        client = self._wanda_client
        if client is None or client.connection_pool is not self.pool:  # a reconnect made a new pool
            client = self._wanda_client = super()._create_client()
        return client


class Transport(kombu_redis.Transport):
    Channel = Channel
