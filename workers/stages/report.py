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
        from services.expansion.config import CSEConfig
        from services.expansion.coverage import scatter_plot
        from services.expansion.drift_coverage import CoverageConfig, by_world_and_robot, coverage_maps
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
        spec = ctx.task_spec
        cse = CSEConfig.from_spec(spec.cse) if spec.cse.enabled else None
        drift = by_world_and_robot([t for _, t in trajectories], CoverageConfig.for_cse(cse), spec.seed)
        report = build_report(
            job_id=ctx.job_id,
            spec=ctx.spec,
            shards=params["shards"],
            results=results,
            plan_reports=plan_reports,
            trajectories=trajectories,
            drift=drift,
        )
        report["cse"]["coverage_trajectories"] = len(trajectories)
        # the same verdict that ends the job (runtime): a job that generated too little says so up top
        min_accepted = spec.min_accepted
        failure = plan_verdict(min_accepted, plan_results) if "plan" in results else None
        report["verdict"] = {"failed": failure is not None, "reason": failure}
        sheets = novel_view_sheets(results.get("render", []), ctx.job_id)
        report["novel_views"] = {k: {"sheet": key, "hole_fraction": h} for k, (key, h) in sheets.items()}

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
            for name, png in coverage_maps(drift, work).items():
                ctx.put_file(name, png, "image/png")
                report["figures"][name] = name
                title = f"drift coverage, {name[len('coverage_') : -len('.png')]} (per world and robot)"
                media.append(Media(title, png.read_bytes(), "image/png"))
        media += self._stage_figures(ctx, results, sheets)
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
    def _stage_figures(
        ctx: ShardContext,
        results: dict[str, list[dict[str, Any]]],
        sheets: dict[str, tuple[str, dict[str, float]]],
    ) -> list[Any]:
        """The source world's unobserved space, placement and base-path plots of every configure/plan
        shard, the source world's completion, one novel-view contact sheet per world and robot and the
        first preview video small enough to inline."""
        from services.reconstruction.scene import COMPLETION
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
        key = artifact_key(ctx.job_id, "reconstruct", 0, COMPLETION)
        if ctx.storage.exists(key):
            title = (
                "source world from above, below the ceiling: its splats (left) and what completion added "
                "(right: structure tinted blue, object footprints red)"
            )
            media.append(Media(title, ctx.storage.get_bytes(key), "image/png"))
        for label, (key, holes) in sheets.items():
            if ctx.storage.exists(key):
                fractions = ", ".join(f"{c} {v:.4f}" for c, v in holes.items())
                title = f"novel views, {label} (hole fraction: {fractions})"
                media.append(Media(title, ctx.storage.get_bytes(key), "image/png"))
        listing = ctx.storage.list(f"jobs/{ctx.job_id}/render/")
        previews = [o for o in listing if o.key.endswith("_preview.mp4") and o.size <= MAX_VIDEO_BYTES][:1]
        for o in previews:
            media.append(
                Media(f"preview: {o.key.rsplit('/', 1)[-1]}", ctx.storage.get_bytes(o.key), "video/mp4")
            )
        return media


def novel_view_sheets(renders: list[dict[str, Any]], job_id: str) -> dict[str, tuple[str, dict[str, float]]]:
    """One contact sheet per world and robot: ``"<world> <robot>: <trajectory>"`` -> (the artifact key of
    the group's first rendered trajectory's ``_sheet.png``, that trajectory's hole fraction per camera over
    all its render shards). ``renders`` are the render shards' results in shard order; the shard that
    starts a trajectory draws its sheet."""
    chosen: dict[tuple[str, str], tuple[str, int]] = {}  # (world, robot) -> (trajectory, its first shard)
    for position, r in enumerate(renders):
        group = (str(r["world"]), str(r["robot"]))
        if r["steps"][0] == 0 and group not in chosen:
            chosen[group] = (str(r["trajectory"]), position)
    out: dict[str, tuple[str, dict[str, float]]] = {}
    for (world, robot), (trajectory, position) in chosen.items():
        shards = [
            r for r in renders if (r["world"], r["robot"], r["trajectory"]) == (world, robot, trajectory)
        ]
        steps = sum(r["steps"][1] - r["steps"][0] for r in shards)
        holes: dict[str, float] = {}
        for r in shards:
            for cam, v in r.get("hole_fraction", {}).items():
                holes[cam] = holes.get(cam, 0.0) + v * (r["steps"][1] - r["steps"][0]) / max(steps, 1)
        stem = Path(trajectory).stem
        key = artifact_key(job_id, "render", position, f"{stem}_sheet.png")
        out[f"{world} {robot}: {stem}"] = (key, holes)
    return out
