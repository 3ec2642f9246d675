"""The in-process executor: the same ``Runtime`` as Celery workers, fed from a local queue.

``wanda run`` drives it in the calling thread until the job ends; embedded ``wanda serve`` runs it in
background threads. Transient-error retries wait in a timer heap, like Celery's countdown.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable

from shared.context import AppContext, build_context
from shared.settings import Settings
from workers.runtime import Runtime

log = logging.getLogger("wanda.embedded")


class InProcessExecutor:
    """A :class:`shared.dispatch.Dispatcher` that executes messages itself."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, str, str]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._threads: list[threading.Thread] = []
        self.runtime: Runtime | None = None

    def send(self, kind: str, ref_id: str, queue: str) -> None:
        self._push(0.0, kind, ref_id)

    def _push(self, delay: float, kind: str, ref_id: str) -> None:
        with self._cv:
            heapq.heappush(self._heap, (time.monotonic() + delay, next(self._seq), kind, ref_id))
            self._cv.notify()

    def _pop(self, timeout: float | None) -> tuple[str, str] | None:
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while not self._stop:
                now = time.monotonic()
                if self._heap and self._heap[0][0] <= now:
                    _, _, kind, ref = heapq.heappop(self._heap)
                    return kind, ref
                wait = self._heap[0][0] - now if self._heap else None
                if end is not None:
                    if now >= end:
                        return None
                    wait = min(wait, end - now) if wait is not None else end - now
                self._cv.wait(wait)
            return None

    def step(self, timeout: float | None = 0.1) -> bool:
        """Execute one due message; False when none came within ``timeout``."""
        item = self._pop(timeout)
        if item is None:
            return False
        assert self.runtime is not None, "attach a Runtime first"
        kind, ref = item
        try:
            if kind == "advance":
                self.runtime.advance_job(ref)
            else:
                outcome = self.runtime.execute_shard(ref)
                if outcome.retry_in is not None:
                    self._push(outcome.retry_in, "shard", ref)
        except Exception:  # the runtime records shard failures itself; this is a bug or a DB outage
            log.exception("embedded executor: %s %s crashed; retrying in 5 s", kind, ref)
            self._push(5.0, kind, ref)
        return True

    def run_until(self, done: Callable[[], bool], poll_s: float = 0.2) -> None:
        while not done():
            self.step(poll_s)

    def start(self, threads: int = 1) -> None:
        for i in range(threads):
            t = threading.Thread(target=self._loop, name=f"wanda-exec-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def _loop(self) -> None:
        while not self._stop:
            self.step(None)

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout=10)


def embedded_context(settings: Settings) -> tuple[AppContext, InProcessExecutor]:
    """An app context whose dispatcher is an in-process executor bound to a runtime over that context."""
    executor = InProcessExecutor()
    ctx = build_context(settings, dispatcher=executor)
    executor.runtime = Runtime(ctx.factory, ctx.storage, executor, settings)
    return ctx, executor
