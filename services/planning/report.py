"""The plan report of a job: yield and failure causes over every plan shard's ``plan_report.json``."""

from __future__ import annotations

from collections import Counter
from typing import Any


def summarize_reports(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals and per-(world, robot) figures: trajectories requested and accepted, yield, failure causes
    of every failed attempt (and of the trajectories that failed in the end, by their last attempt's
    cause), generated data-seconds, planning CPU-seconds and data-seconds per core-second."""
    groups: dict[str, dict[str, Any]] = {}
    causes: Counter[str] = Counter()
    final: Counter[str] = Counter()
    req = acc = 0
    data_s = cpu_s = 0.0
    for rep in reports:
        key = f"{rep['world']} {rep['robot']}"
        g = groups.setdefault(key, {"requested": 0, "accepted": 0, "data_s": 0.0, "cpu_s": 0.0})
        s = rep["summary"]
        g["requested"] += s["requested"]
        g["accepted"] += s["accepted"]
        g["data_s"] += s["data_s"]
        g["cpu_s"] += s["cpu_s"]
        req, acc = req + s["requested"], acc + s["accepted"]
        data_s, cpu_s = data_s + s["data_s"], cpu_s + s["cpu_s"]
        for t in rep["trajectories"]:
            failed = [a["cause"] for a in t["attempts"] if not a["ok"]]
            causes.update(failed)
            if not any(a["ok"] for a in t["attempts"]) and failed:
                final[failed[-1]] += 1
    for g in groups.values():
        g["yield"] = round(g["accepted"] / g["requested"], 4) if g["requested"] else None
        g["data_s"], g["cpu_s"] = round(g["data_s"], 2), round(g["cpu_s"], 2)
    return {
        "requested": req,
        "accepted": acc,
        "yield": round(acc / req, 4) if req else None,
        "failed_attempts_by_cause": dict(causes),
        "failed_trajectories_by_cause": dict(final),
        "data_s": round(data_s, 2),
        "cpu_s": round(cpu_s, 2),
        "data_s_per_core_s": round(data_s / cpu_s, 4) if cpu_s > 0 else None,
        "by_world_robot": groups,
    }
