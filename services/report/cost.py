"""The job's cost table, measured from its shard rows, in the units of the paper's Table "Per-Task
Data-Generation Cost": data hours, planning hours, foreground and background render hours, their sum, and
hours per data-hour; with the paper's own figures beside ours for reference.

Units: a shard on a CUDA device is charged its wall time in GPU-hours (the GPU is what it holds); a CPU
shard is charged its CPU time in core-hours (``cpu_s`` counts every thread of a shard that had its worker
process to itself, see ``workers.runtime``). The render stage's time is split into foreground, background
and the rest (composite, encode, setup) by the per-step timings each render shard measured.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any

# Table "Per-Task Data-Generation Cost", total row: 251.6 data-hours for 24.6 planning hours (wall clock on
# one 192-core AMD EPYC 9R14 node) and 765 L40S GPU-hours of rendering (453 FG + 311 BG), 3.04 GPU-hours
# per data-hour; and Table "Data-generation time cost": 3.0 h (1 GPU) / 0.38 h (8 GPUs) per data-hour,
# MoMaGen 19.4 / 2.4, a human teleoperator 1.5.
PAPER = {
    "source": "WANDA paper: 'Per-Task Data-Generation Cost' (total row), 'Data-generation time cost'",
    "data_h": 251.6,
    "plan_h": 24.6,
    "plan_unit": "wall-clock hours on one 192-core AMD EPYC 9R14 node",
    "fg_h": 453.0,
    "bg_h": 311.0,
    "render_h": 765.0,
    "render_unit": "L40S GPU-hours",
    "render_h_per_data_h": 3.04,
    "h_per_data_h": {
        "wanda_1gpu": 3.0,
        "wanda_8gpu": 0.38,
        "momagen_1gpu": 19.4,
        "momagen_8gpu": 2.4,
        "human_teleop": 1.5,
    },
}
RENDER_PARTS = ("bg", "fg")  # the rest of a render shard's time (composite, encode, setup) is "other"


@dataclass(frozen=True)
class ShardCost:
    stage: str
    wall_s: float
    cpu_s: float
    device: str = "cpu"

    @property
    def on_gpu(self) -> bool:
        return self.device.startswith("cuda")

    @property
    def charged_s(self) -> float:
        """GPU seconds (wall) on a CUDA device, CPU seconds otherwise."""
        return self.wall_s if self.on_gpu else self.cpu_s


def render_split(renders: list[dict[str, Any]]) -> dict[str, float]:
    """Fractions of render time per part (``bg``, ``fg``, ``other``) from the render shards' measured
    ``ms_per_step`` weighted by their steps and ``setup_s`` (setup counts as ``other``)."""
    totals: dict[str, float] = defaultdict(float)
    for r in renders:
        n = max(int(r["steps"][1]) - int(r["steps"][0]), 0)
        for part, ms in r.get("ms_per_step", {}).items():
            totals[part if part in RENDER_PARTS else "other"] += float(ms) * n / 1e3
        totals["other"] += float(r.get("setup_s", 0.0))
    whole = sum(totals.values())
    if whole <= 0:
        return {"bg": 0.0, "fg": 0.0, "other": 1.0}
    return {k: totals.get(k, 0.0) / whole for k in (*RENDER_PARTS, "other")}


def _h(seconds: float) -> float:
    return round(seconds / 3600.0, 6)


def _per(value_h: float, data_h: float) -> float | None:
    return round(value_h / data_h, 3) if data_h > 0 else None


def cost_table(shards: list[ShardCost], data_s: float, renders: list[dict[str, Any]]) -> dict[str, Any]:
    """The cost table of one job: ``data_s`` seconds of generated video (per camera stream, like the
    paper's Data column), its shards' measured costs and its render shards' records (for the FG/BG split).

    Returns data_h; per stage the charged hours, unit (core-h / GPU-h), wall hours and shard count;
    planning hours (configure + plan), FG/BG/other render hours and the render device(s); total core-hours
    and GPU-hours; hours per data-hour (total and render); and the paper's figures as ``paper``."""
    data_h = data_s / 3600.0
    by_stage: dict[str, dict[str, Any]] = {}
    for sc in shards:
        row = by_stage.setdefault(
            sc.stage, {"shards": 0, "core_h": 0.0, "gpu_h": 0.0, "wall_h": 0.0, "devices": set()}
        )
        row["shards"] += 1
        row["gpu_h" if sc.on_gpu else "core_h"] += sc.charged_s / 3600.0
        row["wall_h"] += sc.wall_s / 3600.0
        row["devices"].add(sc.device)
    for row in by_stage.values():
        row["devices"] = sorted(row["devices"])
        for k in ("core_h", "gpu_h", "wall_h"):
            row[k] = round(row[k], 6)

    def hours(stage: str) -> float:
        row = by_stage.get(stage)
        return float(row["core_h"] + row["gpu_h"]) if row else 0.0

    render_h = hours("render")
    split = render_split(renders)
    render_devices = by_stage.get("render", {}).get("devices", [])
    render_unit = "GPU-h" if any(d.startswith("cuda") for d in render_devices) else "core-h"
    plan_h = hours("configure") + hours("plan")
    core_h = sum(float(r["core_h"]) for r in by_stage.values())
    gpu_h = sum(float(r["gpu_h"]) for r in by_stage.values())
    return {
        "data_h": round(data_h, 6),
        "data_s": round(data_s, 3),
        "plan_h": round(plan_h, 6),
        "plan_unit": "core-h",
        "fg_h": round(render_h * split["fg"], 6),
        "bg_h": round(render_h * split["bg"], 6),
        "other_render_h": round(render_h * split["other"], 6),
        "render_h": round(render_h, 6),
        "render_unit": render_unit,
        "render_devices": render_devices,
        "render_h_per_data_h": _per(render_h, data_h),
        "plan_h_per_data_h": _per(plan_h, data_h),
        "core_h": round(core_h, 6),
        "gpu_h": round(gpu_h, 6),
        "total_h": round(core_h + gpu_h, 6),
        "h_per_data_h": _per(core_h + gpu_h, data_h),
        "wall_h": _h(sum(sc.wall_s for sc in shards)),
        "by_stage": by_stage,
        "paper": PAPER,
    }
