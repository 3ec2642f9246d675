"""The ``synthetic`` pipeline: labelled, fixed amounts of sleeping work that exercise the scheduler only.

Used by ``bench/scaling.py`` and the reliability tests. Spec keys: ``shards`` (int), ``work_ms`` (float),
``fail_positions`` (shards that fail permanently), ``fail_once_positions`` (fail permanently on their
first execution only: a retried job then succeeds), ``flaky_positions`` (raise a transient error on their
first attempt), ``min_outputs`` (the job fails at its end when gather saw fewer outputs: a verdict, like
plan's ``min_accepted``). Markers for the "first" cases live in the shared scratch folder.
"""

from __future__ import annotations

import hashlib
import json
import time
from typing import Any

from workers.stages.base import PlanContext, ShardContext, TransientError


class SyntheticWork:
    name = "synthetic_work"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        n = int(ctx.spec.get("shards", 4))
        work_s = float(ctx.spec.get("work_ms", 100.0)) / 1000.0
        return [{"work_s": work_s, "seed": i} for i in range(n)]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        if ctx.position in ctx.spec.get("fail_positions", []):
            raise ValueError(f"synthetic permanent failure of shard {ctx.position}")
        if ctx.position in ctx.spec.get("fail_once_positions", []) and _first_time(ctx, "fail-once"):
            raise ValueError(f"synthetic one-time failure of shard {ctx.position}")
        if ctx.position in ctx.spec.get("flaky_positions", []) and _first_time(ctx, "flaky"):
            raise TransientError(f"synthetic transient failure of shard {ctx.position}")
        deadline = time.perf_counter() + params["work_s"]
        while (left := deadline - time.perf_counter()) > 0:
            ctx.check_cancelled()
            time.sleep(min(left, 0.05))
        value = hashlib.sha256(f"{ctx.job_id}:{params['seed']}".encode()).hexdigest()
        payload = {"position": ctx.position, "seed": params["seed"], "value": value}
        key = ctx.put_bytes("out.json", json.dumps(payload).encode(), "application/json")
        return {"key": key, "value": value}


def _first_time(ctx: ShardContext, what: str) -> bool:
    marker = ctx.scratch / "synthetic" / f"{what}-{ctx.job_id}-{ctx.position}"
    marker.parent.mkdir(parents=True, exist_ok=True)
    try:
        marker.touch(exist_ok=False)
    except FileExistsError:
        return False
    return True


class SyntheticGather:
    name = "synthetic_gather"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        return [{"inputs": [r["key"] for r in ctx.results["synthetic_work"]]}]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        outputs = [json.loads(ctx.storage.get_bytes(k)) for k in params["inputs"]]
        positions = sorted(o["position"] for o in outputs)
        if positions != list(range(len(outputs))):
            raise ValueError(f"work outputs are not one per shard: {positions}")
        ctx.put_bytes("gathered.json", json.dumps(outputs).encode(), "application/json")
        return {"n": len(outputs)}

    def verdict(self, ctx: PlanContext) -> str | None:
        n = sum(int(r.get("n", 0)) for r in ctx.results.get("synthetic_gather", []))
        want = int(ctx.spec.get("min_outputs", 0))
        return f"gather saw {n} outputs, fewer than min_outputs {want}" if n < want else None
