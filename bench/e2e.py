"""End-to-end benchmark: what ``make demo`` does, timed: wall time and core-hours per generated data-hour.

Usage: ``python bench/e2e.py [--out out/bench_e2e] [--task drop_trash] [--demo BUNDLE] [--spec spec.json]``.
Records the simulated source demo as ``make demo`` does (skipped with ``--demo``), then runs the whole job
embedded (``wanda run``: ingest -> reconstruct -> configure -> plan with CSE -> render -> package ->
report) with the task's example spec (or ``--spec``).

Figures (last line, one JSON object): ``wall_s`` (recording included when it ran), ``data_s`` (seconds of
generated multi-camera video, the report's Data column), ``core_h_per_data_h`` (every stage's charged
core-/GPU-hours over data-hours, from the job's report; recording the demo is the user's input, not
generation, so it is not charged), and ``by_stage`` (per stage: wall seconds from its first shard's start
to its last shard's end, summed shard CPU seconds, shards; plus ``record`` when it ran), with ``device``
(where rendering ran) and the report's ``plan_yield``.

``in_job_vs_bench`` (``--compare``, the default): each stage's cost per unit in the job beside the stage's
own benchmark run right after it on the same demo and machine, so drift between the two shows: ``plan``
(data-s per core-s: the plan stage's shard CPU, setup included, against ``bench/plan.py`` on
``--bench-placements`` placements in exported layout 1, one planner for all, CSE on when the job's spec has
it) and ``render`` (CPU ms per
time step, all cameras: the render stage's shard CPU over the steps it rendered, against
``bench/render.py``'s policy-mode ``core_s_per_step`` on the job's first trajectory), each with the ratio
in-job / bench.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _stage_walls(view: dict[str, Any]) -> dict[str, float]:
    out = {}
    for st in view["stages"]:
        if st["started_at"] and st["finished_at"]:
            t0, t1 = datetime.fromisoformat(st["started_at"]), datetime.fromisoformat(st["finished_at"])
            out[st["name"]] = round((t1 - t0).total_seconds(), 2)
    return out


def _bench(script: str, *argv: str) -> dict[str, Any]:
    """The last line (JSON) of ``bench/<script>`` run on this interpreter."""
    out = subprocess.run(
        [sys.executable, str(Path(__file__).with_name(script)), *argv],
        capture_output=True,
        text=True,
        check=True,
    )
    last: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return last


def _in_job_vs_bench(
    run_dir: Path, demo: Path, by_stage: dict[str, dict[str, Any]], placements: int, cse: bool
) -> dict[str, Any]:
    """Plan data-s per core-s and render CPU ms per step, in the job and in the benches (module doc)."""
    plan = json.loads((run_dir / "plan_summary.json").read_text())
    render = json.loads((run_dir / "render_summary.json").read_text())
    plan_job = plan["data_s"] / by_stage["plan"]["cpu_s"] if by_stage["plan"]["cpu_s"] else None
    render_job = 1e3 * by_stage["render"]["cpu_s"] / max(render["steps"], 1)
    with tempfile.TemporaryDirectory() as tmp:
        # bench/plan.py reads DIR/bundle and the source world's reconstruction (scene/, source_task/):
        # the job's own (reconstruct shard 0 holds both side by side)
        root = Path(tmp)
        (root / "bundle").symlink_to(demo.resolve())
        recon = root / "recon"
        recon.mkdir()
        for sub in ("scene", "source_task"):
            (recon / sub).symlink_to((run_dir / "artifacts" / "reconstruct" / "00000").resolve())
        plan_bench = _bench(
            "plan.py",
            *("--demo", str(root), "--recon", str(recon), "--layout", "1"),
            *("--placements", str(placements), "--no-visibility-off"),
            *(("--cse",) if cse else ()),
        )
    render_bench = _bench("render.py", "--run", str(run_dir), "--modes", "policy")
    bench_ms = 1e3 * render_bench["policy"]["core_s_per_step"]

    def ratio(a: float | None, b: float | None) -> float | None:
        return round(a / b, 3) if a is not None and b else None

    return {
        "plan_data_s_per_core_s": {
            "in_job": None if plan_job is None else round(plan_job, 2),
            "bench": plan_bench["data_s_per_core_s"],
            "ratio": ratio(plan_job, plan_bench["data_s_per_core_s"]),
        },
        "render_cpu_ms_per_step": {
            "in_job": round(render_job, 1),
            "bench": round(bench_ms, 1),
            "ratio": ratio(render_job, bench_ms),
        },
        "reference_ms": plan_bench.get("reference_ms"),
    }


def main() -> int:
    from rich.console import Console

    from services.demo.sim.record import RecordConfig, record_demo
    from services.spec import TaskSpec, example_spec
    from wanda.local_run import run_job

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench_e2e"))
    ap.add_argument("--task", default="drop_trash")
    ap.add_argument("--demo", type=Path, help="an existing bundle (default: record one as make demo does)")
    ap.add_argument("--spec", type=Path, help="task spec JSON (default: the task's example spec)")
    ap.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run bench/plan.py and bench/render.py after the job and report in-job cost beside them",
    )
    ap.add_argument("--bench-placements", type=int, default=20, help="placements of the plan bench")
    args = ap.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    by_stage: dict[str, dict[str, Any]] = {}
    t_start = time.perf_counter()
    demo = args.demo
    if demo is None:
        demo = args.out / "source_demo"
        shutil.rmtree(demo, ignore_errors=True)
        shutil.rmtree(demo.with_name(demo.name + ".groundtruth"), ignore_errors=True)
        t0 = time.perf_counter()
        record_demo(RecordConfig(task=args.task, seed=0, workers=2), demo)  # make demo's defaults
        by_stage["record"] = {"wall_s": round(time.perf_counter() - t0, 2)}
    spec = (
        TaskSpec.model_validate_json(args.spec.read_text()) if args.spec else example_spec(args.task)
    ).model_dump(mode="json")
    run_dir = args.out / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    view = run_job(demo, spec, run_dir, console=Console(stderr=True))
    wall_s = time.perf_counter() - t_start
    if view["status"] != "succeeded":
        print(json.dumps({"error": view.get("error"), "status": view["status"]}))
        return 1
    report = json.loads((run_dir / "report.json").read_text())
    walls = _stage_walls(view)
    for name, row in view["cost"]["by_stage"].items():
        by_stage[name] = {"wall_s": walls.get(name), "cpu_s": round(row["cpu_s"], 2), "shards": row["shards"]}
    cost = report["cost"]
    result = {
        "wall_s": round(wall_s, 1),
        "data_s": cost["data_s"],
        "core_h_per_data_h": cost["h_per_data_h"],
        "render_h_per_data_h": cost["render_h_per_data_h"],
        "plan_yield": report["yield"]["plan"]["yield"] if report["yield"]["plan"] else None,
        "device": ",".join(cost["render_devices"]) or "cpu",
        "cores": os.cpu_count(),
        "by_stage": by_stage,
        "report": str(run_dir / "report.html"),
    }
    if args.compare:
        cse = bool(spec["cse"]["enabled"])  # the bench plans as the job did, with or without CSE
        result["in_job_vs_bench"] = _in_job_vs_bench(run_dir, demo, by_stage, args.bench_placements, cse)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
