"""A live API for tests: ``wanda serve`` as a real process on a free 127.0.0.1 port, in embedded mode or
against the distributed environment (PostgreSQL + Redis + SeaweedFS) of :func:`distributed_env`."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

from tests.s3server import SeaweedServer

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    def __init__(self, env: dict[str, str], log: Path):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **env, "WANDA_PUBLIC_URL": self.url}
        self.log = log
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "wanda", "serve", "--port", str(self.port)],
                cwd=ROOT,
                env=self.env,
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"wanda serve did not come up:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)

    def create_key(self, tenant: str) -> str:
        out = subprocess.run(
            [sys.executable, "-m", "wanda", "admin", "create-key", "--tenant", tenant],
            cwd=ROOT,
            env=self.env,
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.strip()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture
def distributed_env(
    pg_url: str, redis_url: str, seaweed: SeaweedServer, tmp_path: Path
) -> Iterator[dict[str, str]]:
    redis.Redis.from_url(redis_url).flushdb()
    yield {
        "WANDA_HOME": str(tmp_path / "home"),
        "WANDA_DATABASE_URL": pg_url,
        "WANDA_BROKER_URL": redis_url,
        "WANDA_STORAGE_URL": f"s3://{seaweed.bucket}",
        "WANDA_S3_ENDPOINT": seaweed.endpoint,
        "AWS_ACCESS_KEY_ID": seaweed.access_key,
        "AWS_SECRET_ACCESS_KEY": seaweed.secret_key,
        "WANDA_SECRET_KEY": "serve-test",
        "WANDA_SCRATCH_DIR": str(tmp_path / "scratch"),
    }
