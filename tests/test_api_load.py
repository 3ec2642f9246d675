"""Concurrency through one real API process: 50 concurrent uploads while 200 pollers poll job status —
no errors, every upload stored. (Latency targets are measured by ``bench/api.py``, not asserted here.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(300)
def test_200_pollers_and_50_uploads_without_errors() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "api.py"), "--duration", "8", "--warmup", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["pollers"] == 200 and result["uploads"] == 50
    assert result["errors"] == 0, result["error_samples"]
    assert result["upload_codes"] == {"201": 50}
    assert result["polls"] >= 200 * 8 * 0.5, "pollers were starved"
