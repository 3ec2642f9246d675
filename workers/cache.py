"""What shards of one worker process share: built worlds (collision structures, grids, the independent
checker's pybullet world), kept between shards in an LRU bounded by an estimated byte cap
(``WANDA_WORKER_CACHE_MB``).

Keys are content digests of the inputs (:func:`file_digest` of the downloaded artifacts, the robot, the
settings), so a cached value is exactly what a cold build of the same inputs would give; a job re-run on
other inputs never sees a stale one. A value is borrowed, not shared: :meth:`WorkerCache.borrow` takes it
out of the cache for the shard's duration (a second shard running at the same time in the same process,
an embedded executor thread, builds its own), and puts it back when the shard ends cleanly. A shard that
raises drops what it borrowed (its state is not trusted). Values with a ``close()`` are closed when they
are evicted or dropped.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
MIB = 1 << 20


def file_digest(paths: Iterable[Path]) -> str:
    """SHA-256 over the files' names and bytes, in name order (the content address of a set of inputs)."""
    h = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        h.update(path.name.encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def folder_digest(folder: Path) -> str:
    """:func:`file_digest` of every file under ``folder`` (names relative to it)."""
    folder = Path(folder)
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(folder)).encode() + b"\0")
        h.update(file_digest([path]).encode())
    return h.hexdigest()


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    evictions: int = 0


class WorkerCache:
    """An LRU of built values, each with its estimated size; ``cap_bytes`` 0 keeps nothing."""

    def __init__(self, cap_bytes: int):
        self.cap_bytes = max(0, int(cap_bytes))
        self._entries: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.stats = CacheStats()

    @property
    def size_bytes(self) -> int:
        with self._lock:
            return sum(size for _, size in self._entries.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @contextmanager
    def borrow(self, key: Hashable, build: Callable[[], tuple[T, int]]) -> Iterator[tuple[T, bool]]:
        """``(value, hit)`` for ``key``: the cached value taken out for the block, or ``build()``'s
        ``(value, estimated bytes)``; returned to the cache (most recent) when the block ends cleanly."""
        with self._lock:
            entry = self._entries.pop(key, None)
            if entry is None:
                self.stats.misses += 1
            else:
                self.stats.hits += 1
        hit = entry is not None
        value, size = entry if entry is not None else build()
        try:
            yield value, hit
        except BaseException:
            _close(value)
            raise
        self._put(key, value, size)

    def clear(self) -> None:
        with self._lock:
            entries, self._entries = list(self._entries.values()), OrderedDict()
        for value, _ in entries:
            _close(value)

    def _put(self, key: Hashable, value: Any, size: int) -> None:
        evicted: list[Any] = []
        with self._lock:
            if size > self.cap_bytes or key in self._entries:  # too big to keep, or a twin came back first
                evicted.append(value)
            else:
                self._entries[key] = (value, size)
                total = sum(s for _, s in self._entries.values())
                while total > self.cap_bytes:
                    _, (old, old_size) = self._entries.popitem(last=False)
                    evicted.append(old)
                    total -= old_size
                    self.stats.evictions += 1
        for old in evicted:
            _close(old)
        if evicted and self.cap_bytes:
            log.info("worker cache: %d evicted, %.0f MiB kept", len(evicted), self.size_bytes / MIB)


def _close(value: Any) -> None:
    close = getattr(value, "close", None)
    if callable(close):
        close()
