"""Simulated demo recording speed: record drop_trash at the default sensor setup (30 fps, head 640x400,
wrists 400x240, 2 render workers) and report wall time per second of demo. Target: a ~60 s demo in
<= 5 min on 2 cores. Last line: one JSON object."""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

from services.demo.sim.record import RecordConfig, record_demo
from services.demo.validate import validate_bundle


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="drop_trash")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="keep the bundle here (default: a temp dir)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "bundle"
        t0 = time.perf_counter()
        summary = record_demo(RecordConfig(task=args.task, fps=args.fps, workers=args.workers), out)
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        problems = validate_bundle(out)
        validate_s = time.perf_counter() - t1
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(
        json.dumps(
            {
                "task": args.task,
                "frames": summary["frames"],
                "demo_s": summary["duration_s"],
                "record_wall_s": round(wall, 1),
                "wall_s_per_demo_minute": round(wall / summary["duration_s"] * 60, 1),
                "ms_per_frame": round(wall / summary["frames"] * 1e3, 1),
                "script_s": summary["script_s"],
                "bundle_mb": round(size / 2**20, 1),
                "valid": not problems,
                "validate_s": round(validate_s, 1),
                "collision_frames": len(summary["robot_scene_collision_frames"]),
            }
        )
    )


if __name__ == "__main__":
    main()
