"""``report.json`` of a job: what was generated, at what measured cost, what failed and why.

Pure: it takes the finished stages' shard rows and results, the plan shards' ``plan_report.json`` and the
accepted trajectories, and returns a JSON-able dict (the report stage fetches these and writes the files).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from services.expansion.coverage import (
    CELL_M,
    OBJ_CELL_M,
    FloatArray,
    centred,
    contact_points_base,
    occupied_area,
    start_points,
)
from services.expansion.drift_coverage import MetricResult, summary
from services.planning.report import summarize_reports
from services.planning.trajectory import Trajectory
from services.rendering.summary import render_summary
from services.report.cost import ShardCost, cost_table

REPORT_VERSION = 1
Panels = dict[str, dict[int, list[FloatArray]]]


def stage_health(shards: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per stage: shards, shards that needed more than one attempt, shards executed more than once (a
    worker lost mid-shard, or a retry), and the errors they met on the way."""
    out: dict[str, dict[str, Any]] = {}
    for stage, rows in shards.items():
        retried = [r for r in rows if int(r.get("attempts") or 0) > 1]
        out[stage] = {
            "shards": len(rows),
            "succeeded": sum(r.get("status") == "succeeded" for r in rows),
            "retried": len(retried),
            "re_executed": sum(int(r.get("executions") or 0) > 1 for r in rows),
            "errors": [
                {"shard": r["position"], "attempts": r["attempts"], "error": r["error"]}
                for r in rows
                if r.get("error")
            ],
        }
    return out


def coverage_panels(trajectories: list[tuple[str, Trajectory]]) -> tuple[Panels, Panels]:
    """Per expansion-type label: the contact target in the base frame when each contact starts, and the
    navigation's final-leg start in the target object's frame (``services.expansion.coverage``)."""
    objects: Panels = {}
    starts: Panels = {}
    for label, traj in trajectories:
        for k, p in contact_points_base(traj).items():
            objects.setdefault(label, {}).setdefault(k, []).append(p)
        for k, p in start_points(traj, "object").items():
            starts.setdefault(label, {}).setdefault(k, []).append(p)
    return objects, starts


def _coverage_figures(objects: Panels, starts: Panels) -> dict[str, Any]:
    def std(points: dict[int, list[FloatArray]]) -> list[float]:
        c = centred(points)
        return [round(float(v), 4) for v in (c.std(axis=0) if len(c) > 1 else np.zeros(2))]

    def area(points: dict[int, list[FloatArray]], cell: float) -> float:
        return round(sum(occupied_area(np.asarray(v), cell) for v in points.values()), 4)

    labels = sorted(set(objects) | set(starts))
    return {
        label: {
            "trajectories_with_contacts": max((len(v) for v in objects.get(label, {}).values()), default=0),
            "object_base_std_m": std(objects.get(label, {})),
            "object_base_area_m2": area(objects.get(label, {}), OBJ_CELL_M),
            "start_area_m2": area(starts.get(label, {}), CELL_M),
        }
        for label in labels
    }


def robot_table(
    planning: dict[str, Any] | None, renders: list[dict[str, Any]], packages: list[dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """Per robot (a job generates one dataset per robot): trajectories requested and accepted over every
    world, yield, planning CPU-seconds, render wall-seconds and steps, packaged episodes and data-seconds,
    and planning + rendering seconds per data-second."""
    out: dict[str, dict[str, Any]] = {}

    def row(robot: str) -> dict[str, Any]:
        return out.setdefault(
            robot,
            {"requested": 0, "accepted": 0, "plan_cpu_s": 0.0, "render_s": 0.0, "render_steps": 0}
            | {"episodes": 0, "data_s": 0.0},
        )

    for key, g in (planning or {}).get("by_world_robot", {}).items():
        r = row(key.rsplit(" ", 1)[1])
        r["requested"] += g["requested"]
        r["accepted"] += g["accepted"]
        r["plan_cpu_s"] += g["cpu_s"]
    for rec in renders:
        r = row(rec["robot"])
        r["render_s"] += float(rec["wall_s"])
        r["render_steps"] += rec["steps"][1] - rec["steps"][0]
    for pkg in packages:
        r = row(pkg["robot"])
        r["episodes"] += int(pkg.get("episodes", 0))
        r["data_s"] += float(pkg.get("data_s", 0.0))
    for r in out.values():
        r["yield"] = round(r["accepted"] / r["requested"], 4) if r["requested"] else None
        r["plan_cpu_s"], r["render_s"], r["data_s"] = (
            round(r[k], 2) for k in ("plan_cpu_s", "render_s", "data_s")
        )
        spent = r["plan_cpu_s"] + r["render_s"]
        r["s_per_data_s"] = round(spent / r["data_s"], 3) if r["data_s"] > 0 else None
    return dict(sorted(out.items()))


def build_report(
    *,
    job_id: str,
    spec: dict[str, Any],
    shards: dict[str, list[dict[str, Any]]],
    results: dict[str, list[dict[str, Any]]],
    plan_reports: list[dict[str, Any]],
    trajectories: list[tuple[str, Trajectory]],
    drift: dict[str, dict[str, MetricResult]] | None = None,
) -> dict[str, Any]:
    renders = results.get("render", [])
    packages = results.get("package", [])
    render = render_summary(renders) if renders else None
    data_s = float(render["data_s"]) if render else 0.0
    costs = [
        ShardCost(stage, float(r["wall_s"] or 0.0), float(r["cpu_s"] or 0.0), str(r.get("device") or "cpu"))
        for stage, rows in shards.items()
        for r in rows
    ]
    planning = summarize_reports(plan_reports) if plan_reports else None
    accepted = [t for r in results.get("plan", []) for t in r.get("trajectories", [])]
    applied: Counter[str] = Counter(
        kind
        for rep in plan_reports
        for t in rep["trajectories"]
        for a in t["attempts"]
        if a["ok"]
        for kind in a.get("cse_applied", [])
    )
    objects, starts = coverage_panels(trajectories)
    configure = results.get("configure", [])
    return {
        "version": REPORT_VERSION,
        "job_id": job_id,
        "task": spec.get("instruction"),  # the spec's instruction override (None: the demo's own)
        "robots": spec.get("robots"),
        "cost": cost_table(costs, data_s, renders),
        "yield": {
            "configure": {
                "worlds": len(configure),
                "configurations": sum(int(r.get("configurations", 0)) for r in configure),
                "failures": [r.get("failures") for r in configure if r.get("failures")],
            },
            "plan": planning,
            "render": {"trajectories": render["trajectories"] if render else 0},
            "package": {"episodes": sum(int(p.get("episodes", 0)) for p in packages)},
        },
        "by_robot": robot_table(planning, renders, packages),
        "stages": stage_health(shards),
        "cse": {
            "enabled": bool(spec.get("cse", {}).get("enabled", False)),
            "expansion_types": dict(Counter(str(t.get("expansion_type", "none")) for t in accepted)),
            "applied": dict(applied),
            "coverage": _coverage_figures(objects, starts),
            # what a drifting policy reaches that the data covers (services.expansion.drift_coverage)
            "drift_coverage": {
                g: {m: v["coverage"].get("") for m, v in summary(r).items()} for g, r in (drift or {}).items()
            },
            "drift_coverage_by_contact": {
                g: {m: {k: c.get("") for k, c in v["by_contact"].items()} for m, v in summary(r).items()}
                for g, r in (drift or {}).items()
            },
        },
        "render": render,
        "datasets": [
            {
                "robot": p["robot"],
                "episodes": p.get("episodes", 0),
                "frames": p.get("frames", 0),
                "data_s": p.get("data_s", 0.0),
                "cameras": p.get("cameras", []),
                "formats": p.get("formats", {}),
            }
            for p in packages
        ],
        "figures": {},  # name -> artifact name, filled in by the report stage
    }
