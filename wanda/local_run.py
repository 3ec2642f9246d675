"""``wanda run``: one job end to end in embedded mode (SQLite + local folder + in-process executor).

The same stage functions and runtime as the distributed service, driven shard by shard in this process,
with one progress bar per stage. The job's state lives in ``<out>/.wanda`` so a run can be inspected
afterwards (``sqlite3 out/.wanda/wanda.db``); artifacts are copied to ``<out>/artifacts/<stage>/...``.
"""

from __future__ import annotations

import hashlib
import json
import tarfile
import tempfile
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from sqlalchemy import select

from api.demos import register_demo
from shared.db import transaction
from shared.jobs import create_job, get_job, job_view, list_artifacts
from shared.models import Tenant
from shared.settings import Settings
from shared.states import TERMINAL
from workers.embedded import embedded_context

LOCAL_TENANT = "local"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def archive_folder(folder: Path, dest: Path) -> Path:
    """Tar a bundle folder (uncompressed: media inside are already compressed)."""
    with tarfile.open(dest, "w") as tar:
        tar.add(folder, arcname=folder.name)
    return dest


def run_job(
    demo: Path, spec: dict[str, Any], out: Path, *, pipeline: str = "wanda", console: Console | None = None
) -> dict[str, Any]:
    """Run one job embedded; returns the final job view (``status`` says how it ended)."""
    console = console or Console(stderr=True)
    out.mkdir(parents=True, exist_ok=True)
    settings = Settings(home=out / ".wanda", database_url=None, broker_url=None, storage_url=None)
    ctx, executor = embedded_context(settings)
    with transaction(ctx.factory) as s:
        tenant = s.scalars(select(Tenant).where(Tenant.name == LOCAL_TENANT)).one_or_none()
        if tenant is None:
            tenant = Tenant(name=LOCAL_TENANT)
            s.add(tenant)
            s.flush()
        tenant_id = tenant.id
    with tempfile.TemporaryDirectory(dir=settings.resolved_scratch_dir()) as tmp:
        archive = archive_folder(demo, Path(tmp) / "bundle.tar") if demo.is_dir() else demo
        registered = register_demo(
            ctx.factory,
            ctx.storage,
            tenant_id=tenant_id,
            archive=archive,
            sha256=sha256_file(archive),
            size_bytes=archive.stat().st_size,
            scratch=settings.resolved_scratch_dir(),
        )
    created = create_job(
        ctx.factory, executor, tenant_id=tenant_id, demo_id=registered.demo.id, spec=spec, pipeline=pipeline
    )
    job_id = created.job_id
    console.print(f"job {job_id}: demo {registered.demo.id} ({registered.demo.size_bytes / 1e6:.1f} MB)")

    with Progress(
        TextColumn("{task.description:<14}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console,
    ) as bars:
        tasks: dict[str, Any] = {}

        def refresh() -> bool:
            with ctx.factory() as s:
                job = get_job(s, job_id)
                for st in job.stages:
                    if st.name not in tasks:
                        tasks[st.name] = bars.add_task(st.name, total=None, status="pending")
                    bars.update(
                        tasks[st.name],
                        total=st.shards_total or None,
                        completed=st.shards_done + st.shards_failed,
                        status=st.status,
                    )
                return job.status in TERMINAL

        executor.run_until(refresh)
    with ctx.factory() as s:
        job = get_job(s, job_id)
        view = job_view(s, job)
        artifacts = list_artifacts(s, job_id)
    for a in artifacts:
        dest = out / "artifacts" / a.stage_name / f"{a.shard_position or 0:05d}" / a.name
        dest.parent.mkdir(parents=True, exist_ok=True)
        ctx.storage.get_file(a.key, dest)
    view["artifacts"] = [
        {
            "stage": a.stage_name,
            "shard": a.shard_position,
            "name": a.name,
            "size_bytes": a.size_bytes,
            "path": str(Path("artifacts") / a.stage_name / f"{a.shard_position or 0:05d}" / a.name),
        }
        for a in artifacts
    ]
    (out / "job.json").write_text(json.dumps(view, indent=2))
    reports = [
        json.loads((out / a["path"]).read_text())
        for a in view["artifacts"]
        if a["name"] == "plan_report.json"
    ]
    if reports:
        from services.planning.report import summarize_reports

        summary = summarize_reports(reports)
        (out / "plan_summary.json").write_text(json.dumps(summary, indent=2))
        console.print(
            f"planned {summary['accepted']}/{summary['requested']} trajectories "
            f"({summary['data_s']:.0f} s of data, {summary['data_s_per_core_s']} data-s per core-s); "
            f"failures by cause {summary['failed_trajectories_by_cause']}; see {out / 'plan_summary.json'} "
            "and artifacts/plan/*/base_paths.png"
        )
    renders = [
        json.loads((out / a["path"]).read_text())
        for a in view["artifacts"]
        if a["name"].endswith("_render.json")
    ]
    if renders:
        from services.rendering.summary import render_summary

        summary = render_summary(renders)
        (out / "render_summary.json").write_text(json.dumps(summary, indent=2))
        console.print(
            f"rendered {summary['trajectories']} trajectories ({summary['steps']} steps x "
            f"{summary['cameras']} cameras, {summary['data_s']:.0f} s of video) at "
            f"{summary['ms_per_step']} ms per step on {summary['devices']}; previews: "
            "artifacts/render/*/trajectory_*_sheet.png and *_preview.mp4"
        )
    datasets = sorted(
        {
            str(Path(a["path"]).parents[1])
            for a in view["artifacts"]
            if a["stage"] == "package" and a["name"].endswith("meta/info.json")
        }
    )
    if datasets:
        console.print("datasets (LeRobot): " + ", ".join(str(out / d) for d in datasets))
    for a in view["artifacts"]:
        if a["stage"] == "report" and a["name"] in ("report.json", "report.html"):
            (out / a["name"]).write_bytes((out / a["path"]).read_bytes())
    if (out / "report.json").exists():
        cost = json.loads((out / "report.json").read_text())["cost"]
        console.print(
            f"report: {out / 'report.html'} ({cost['data_s']:.0f} s of data for {cost['total_h']:.3f} "
            f"core/GPU-hours, {cost['h_per_data_h']} h per data-hour)"
        )
    if view["status"] != "succeeded":
        console.print(f"[red]job {view['status']}[/red]: {view.get('error') or 'see job.json'}")
    ctx.engine.dispose()
    return view
