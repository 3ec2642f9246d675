"""report: ``report.json`` and ``report.html`` of the finished job (one shard, after package).

The plan step hands the shard every finished stage's shard rows (wall time, CPU time, device: the cost
table is measured from them) and results. The shard fetches the plan shards' ``plan_report.json`` and the
accepted trajectories (for the CSE coverage figures), draws ``cse_objects_base.png`` (contact targets in
the base frame, one panel per expansion type) and ``cse_starts.png`` (navigation starts around the
target), and writes the report (:func:`services.report.build.build_report`) as JSON and as one
self-contained HTML page that inlines those plots, the placement and base-path plots, the first contact
sheets and one preview video.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

from workers.stages.base import PlanContext, ShardContext, artifact_key
from workers.stages.plan import plan_verdict

REPORT_INPUTS = ("configure", "plan", "render", "package")
MAX_TRAJECTORIES = 400  # coverage figures from at most this many trajectories (evenly spaced)
MAX_SHEETS = 4
MAX_VIDEO_BYTES = 8 << 20


class ReportStage:
    name = "report"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        return [
            {
                "shards": ctx.shards,
                "results": {k: ctx.results[k] for k in REPORT_INPUTS if k in ctx.results},
            }
        ]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.expansion.coverage import scatter_plot
        from services.planning.trajectory import Trajectory
        from services.report.build import build_report, coverage_panels
        from services.report.html import Media, render_html

        results: dict[str, list[dict[str, Any]]] = params["results"]
        plan_results = results.get("plan", [])
        plan_reports = [
            json.loads(ctx.storage.get_bytes(artifact_key(ctx.job_id, "plan", p, "plan_report.json")))
            for p in range(len(plan_results))
        ]
        listed = [(p, t) for p, r in enumerate(plan_results) for t in r.get("trajectories", [])]
        step = max(1, -(-len(listed) // MAX_TRAJECTORIES))
        trajectories = []
        for p, t in listed[::step]:
            ctx.check_cancelled()
            data = ctx.storage.get_bytes(artifact_key(ctx.job_id, "plan", p, t["name"]))
            trajectories.append((str(t.get("expansion_type", "none")), Trajectory.from_bytes(data)))
        report = build_report(
            job_id=ctx.job_id,
            spec=ctx.spec,
            shards=params["shards"],
            results=results,
            plan_reports=plan_reports,
            trajectories=trajectories,
        )
        report["cse"]["coverage_trajectories"] = len(trajectories)
        # the same verdict that ends the job (runtime): a job that generated too little says so up top
        min_accepted = ctx.task_spec.min_accepted
        failure = plan_verdict(min_accepted, plan_results) if "plan" in results else None
        report["verdict"] = {"failed": failure is not None, "reason": failure}

        media: list[Media] = []
        with tempfile.TemporaryDirectory(prefix="report-") as tmp:
            work = Path(tmp)
            objects, starts = coverage_panels(trajectories)
            plots = {
                "cse_objects_base.png": (objects, "contact target in the base frame", ("x", "y")),
                "cse_starts.png": (starts, "navigation final-leg starts in the target's frame", ("x", "y")),
            }
            for name, (panels, title, axes) in plots.items():
                if not any(panels.values()):
                    continue
                png = scatter_plot(panels, work / name, title, axes)
                ctx.put_file(name, png, "image/png")
                report["figures"][name] = name
                media.append(Media(f"{title} (by expansion type)", png.read_bytes(), "image/png"))
        media += self._stage_figures(ctx, results)
        report_bytes = json.dumps(report, indent=1).encode()
        ctx.put_bytes("report.json", report_bytes, "application/json")
        ctx.put_bytes("report.html", render_html(report, media).encode(), "text/html; charset=utf-8")
        cost = report["cost"]
        return {
            "report": "report.json",
            "html": "report.html",
            "data_s": cost["data_s"],
            "total_h": cost["total_h"],
            "h_per_data_h": cost["h_per_data_h"],
        }

    @staticmethod
    def _stage_figures(ctx: ShardContext, results: dict[str, list[dict[str, Any]]]) -> list[Any]:
        """The source world's unobserved space, placement and base-path plots of every configure/plan
        shard, the first contact sheets and the first preview video small enough to inline."""
        from services.report.html import Media

        media: list[Media] = []
        key = artifact_key(ctx.job_id, "reconstruct", 0, "unobserved.png")
        if ctx.storage.exists(key):
            title = "source world: space no camera saw (orange to yellow by height), planned as occupied"
            media.append(Media(title, ctx.storage.get_bytes(key), "image/png"))
        for p, r in enumerate(results.get("configure", [])):
            key = artifact_key(ctx.job_id, "configure", p, "placements.png")
            if ctx.storage.exists(key):
                media.append(Media(f"placements: {r.get('world')}", ctx.storage.get_bytes(key), "image/png"))
        for p, r in enumerate(results.get("plan", [])):
            key = artifact_key(ctx.job_id, "plan", p, "base_paths.png")
            if ctx.storage.exists(key):
                title = f"base paths: {r.get('world')} {r.get('robot')}"
                media.append(Media(title, ctx.storage.get_bytes(key), "image/png"))
        listing = ctx.storage.list(f"jobs/{ctx.job_id}/render/")
        sheets = [o for o in listing if o.key.endswith("_sheet.png")][:MAX_SHEETS]
        previews = [o for o in listing if o.key.endswith("_preview.mp4") and o.size <= MAX_VIDEO_BYTES][:1]
        for o in sheets:
            media.append(
                Media(f"contact sheet: {o.key.rsplit('/', 1)[-1]}", ctx.storage.get_bytes(o.key), "image/png")
            )
        for o in previews:
            media.append(
                Media(f"preview: {o.key.rsplit('/', 1)[-1]}", ctx.storage.get_bytes(o.key), "video/mp4")
            )
        return media
