"""Real Celery worker processes for integration tests and benchmarks.

``Cluster`` owns the env (PostgreSQL database, Redis broker db, S3 or local storage, shared scratch) and
starts ``wanda worker`` subprocesses against it; it also gives the test process an ``AppContext`` with a
Celery dispatcher so tests create jobs exactly like the API does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from shared.context import AppContext, build_context
from shared.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Worker:
    name: str
    process: subprocess.Popen[bytes]
    log: Path

    def log_tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""

    def kill(self) -> None:
        """SIGKILL the worker and its pool children (no chance to ack or clean up)."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signal.SIGTERM)
                self.process.wait(timeout=15)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                self.kill()


@dataclass
class Cluster:
    env: dict[str, str]
    workdir: Path
    workers: list[Worker] = field(default_factory=list)

    def settings(self) -> Settings:
        fields: dict[str, str | None] = {
            k[len("WANDA_") :].lower(): v for k, v in self.env.items() if k.startswith("WANDA_")
        }
        fields["aws_access_key_id"] = self.env.get("AWS_ACCESS_KEY_ID")
        fields["aws_secret_access_key"] = self.env.get("AWS_SECRET_ACCESS_KEY")
        return Settings(**{k: v for k, v in fields.items() if v is not None})  # type: ignore[arg-type]

    def context(self) -> AppContext:
        return build_context(self.settings())

    def start_worker(self, concurrency: int = 1, queues: str = "cpu", pool: str = "prefork") -> Worker:
        name = f"w{len(self.workers)}-{os.getpid()}"
        log = self.workdir / f"{name}.log"
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1"}
        with open(log, "wb") as f:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "wanda",
                    "worker",
                    "--queues",
                    queues,
                    "--concurrency",
                    str(concurrency),
                    "--pool",
                    pool,
                    "--name",
                    f"{name}@%h",
                ],
                cwd=ROOT,
                env=env,
                stdout=f,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        w = Worker(name, proc, log)
        self.workers.append(w)
        return w

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        for w in self.workers:
            # Celery's "ready." and the worker's sweeper (a spawned interpreter, still importing for a
            # while after Celery is ready: seconds of CPU per worker that would land on the first job)
            while not all(line in w.log_tail(100_000) for line in ("ready.", "sweeper ready")):
                if w.process.poll() is not None:
                    raise RuntimeError(f"worker {w.name} exited:\n{w.log_tail()}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"worker {w.name} not ready:\n{w.log_tail()}")
                time.sleep(0.2)

    def stop(self) -> None:
        for w in self.workers:
            w.stop()
        self.workers.clear()


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)
