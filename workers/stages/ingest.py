"""ingest: fetch the uploaded bundle, validate it fully (media decoded), index it, draw its contact sheet."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

from services.demo.preview import contact_sheet
from services.demo.reader import bundle_info
from services.demo.validate import validate_bundle
from workers.stages.base import PlanContext, ShardContext
from workers.stages.demo_cache import local_bundle


class BundleInvalid(Exception):
    pass


class IngestStage:
    name = "ingest"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        if ctx.demo is None:
            raise ValueError("this job has no demo to ingest")
        return [{"demo_id": ctx.demo.id, "sha256": ctx.demo.sha256}]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        assert ctx.demo is not None and ctx.demo.sha256 == params["sha256"]
        root = local_bundle(ctx.storage, ctx.demo, ctx.scratch)
        ctx.check_cancelled()
        problems = validate_bundle(root, full=True)
        if problems:
            listed = "; ".join(str(p) for p in problems[:10])
            raise BundleInvalid(f"{len(problems)} problem(s) in the demo bundle: {listed}")
        info = bundle_info(root)
        info.pop("path", None)
        ctx.put_bytes("index.json", json.dumps(info, indent=2).encode(), "application/json")
        ctx.check_cancelled()
        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            png = contact_sheet(root, Path(tmp) / "preview.png")
            ctx.put_file("preview.png", png, "image/png")
        return {
            "robot": info["robot"],
            "task": info["task"],
            "fps": info["fps"],
            "n_frames": info["n_frames"],
            "duration_s": info["duration_s"],
            "cameras": sorted(info["cameras"]),
            "segments": len(info["segments"]),
        }
