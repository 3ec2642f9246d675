"""``wanda`` command line: one entry point, subcommands import their engine module lazily."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import Progress

    from wanda.client import WandaClient


def _demo_record(args: argparse.Namespace) -> int:
    from services.demo.sim.nav2d import NoPathError
    from services.demo.sim.record import RecordConfig, record_demo
    from services.demo.sim.script import ScriptError
    from services.robots.registry import RegistryEntryError, UnknownRobotError

    cfg = RecordConfig(
        task=args.task,
        robot_id=args.robot,
        seed=args.seed,
        layout=args.layout,
        head_resolution=tuple(args.head_resolution),
        wrist_resolution=tuple(args.wrist_resolution),
        fps=args.fps,
        workers=args.workers,
    )
    gt = Path(args.ground_truth) if args.ground_truth else None
    try:
        result = record_demo(cfg, Path(args.out), ground_truth_dir=gt, overwrite=args.overwrite)
    except (UnknownRobotError, RegistryEntryError, ScriptError, NoPathError, FileExistsError) as exc:
        print(f"cannot record {args.task} with {args.robot}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=2))
    return 0


def _print_problems(where: str, problems: list, as_json: bool = False) -> None:
    if as_json:
        print(json.dumps([p.as_dict() for p in problems], indent=2))
        return
    print(f"{where}: {len(problems)} problem(s)")
    for p in problems:
        print(f"  {p.where}: {p.problem}\n      hint: {p.hint}")


def _demo_validate(args: argparse.Namespace) -> int:
    from services.demo.validate import validate_bundle

    problems = validate_bundle(Path(args.dir), full=args.full)
    if not problems:
        print(f"{args.dir}: valid")
        return 0
    _print_problems(args.dir, problems, args.json)
    return 1


def _demo_info(args: argparse.Namespace) -> int:
    from services.demo.problems import BundleError
    from services.demo.reader import bundle_info

    try:
        print(json.dumps(bundle_info(Path(args.dir)), indent=2))
    except BundleError as exc:
        _print_problems(args.dir, exc.problems)
        return 1
    return 0


def _demo_preview(args: argparse.Namespace) -> int:
    from services.demo.preview import contact_sheet
    from services.demo.problems import BundleError

    try:
        print(contact_sheet(Path(args.dir), Path(args.out), per_segment=args.per_segment))
    except BundleError as exc:
        _print_problems(args.dir, exc.problems)
        return 1
    return 0


def _demo_import_lerobot(args: argparse.Namespace) -> int:
    from services.demo.lerobot_import import import_lerobot

    problems = import_lerobot(
        Path(args.dataset), Path(args.annotations), Path(args.out), episode_index=args.episode
    )
    if problems:
        _print_problems(args.out, problems)
    return 1 if problems else 0


def _world_export(args: argparse.Namespace) -> int:
    from services.demo.sim.world_export import export_world

    info = export_world(args.layout, Path(args.out), seed=args.seed, splats_per_m2=args.splats_per_m2)
    print(json.dumps(info, indent=2))
    return 0


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from api.app import create_app
    from shared.settings import get_settings

    settings = get_settings()
    if settings.embedded:
        from shared.dispatch import sweep
        from workers.embedded import embedded_context

        ctx, executor = embedded_context(settings)
        # Work that was queued when a previous embedded server stopped is picked up again.
        sweep(ctx.factory, executor, outbox_age_s=0.0, stale_queued_s=0.0, stale_running_s=0.0)
        executor.start(settings.embedded_workers)
        app = create_app(ctx, on_shutdown=executor.stop)
        logging.getLogger("wanda").info("embedded mode: %s, storage %s", settings.resolved_database_url(),
                                        settings.resolved_storage_url())
    else:
        app = create_app()
    import gc

    gc.collect()
    gc.freeze()  # startup objects (models, routes, numpy...) never die: keep them out of every GC pass
    uvicorn.run(app, host=args.host, port=args.port, log_level="info", access_log=args.access_log)
    return 0


def _worker(args: argparse.Namespace) -> int:
    from shared.settings import get_settings

    settings = get_settings()
    if settings.embedded:
        print("wanda worker needs WANDA_BROKER_URL (e.g. redis://127.0.0.1:6379/0); "
              "without one, `wanda serve` and `wanda run` execute jobs in-process", file=sys.stderr)
        return 2
    from workers.celery_app import app
    from workers.sweeper import start_sweeper

    queues = ",".join(q.strip() for q in args.queues.split(",") if q.strip())
    # Pool processes share the cores: oversubscribed torch/OpenMP threads made a splat render 40x
    # slower under load. Each process gets its share unless the operator chose (inherited by the pool).
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // max(1, args.concurrency))))
    start_sweeper(settings.sweep_interval_s)
    argv = ["worker", "-Q", queues, "-c", str(args.concurrency), "-P", args.pool, "--loglevel", "INFO",
            "-n", args.name or f"wanda-{queues.replace(',', '-')}@%h", "--without-gossip", "--without-mingle"]
    app.worker_main(argv)
    return 0


def _admin_create_key(args: argparse.Namespace) -> int:
    from shared.auth import create_key
    from shared.db import create_schema, make_engine, make_session_factory
    from shared.settings import get_settings

    url = get_settings().resolved_database_url()
    engine = make_engine(url)
    if url.startswith("sqlite"):
        create_schema(engine)
    try:
        key = create_key(make_session_factory(engine), args.tenant)
    except ValueError as exc:
        print(f"cannot create key: {exc}", file=sys.stderr)
        return 2
    print(key)
    print(f"(key for tenant {args.tenant!r}; it is shown once and stored only as a hash)", file=sys.stderr)
    return 0


def _load_spec(path: str | None) -> dict:
    from pydantic import ValidationError

    from services.spec import TaskSpec

    if path is None:
        return TaskSpec().model_dump(mode="json")
    try:
        return TaskSpec.model_validate_json(Path(path).read_text()).model_dump(mode="json")
    except ValidationError as exc:
        from services.demo.problems import format_loc

        lines = [f"  {format_loc(e['loc'])}: {e['msg']}" for e in exc.errors()]
        raise SystemExit(f"{path}: invalid task spec\n" + "\n".join(lines)) from None


def _run(args: argparse.Namespace) -> int:
    from wanda.local_run import run_job

    spec = _load_spec(args.spec)
    view = run_job(Path(args.demo), spec, Path(args.out))
    summary = {k: view[k] for k in ("id", "status", "progress", "error")}
    summary["stages"] = {s["name"]: s["status"] for s in view["stages"]}
    summary["artifacts"] = [a["path"] for a in view["artifacts"]]
    print(json.dumps(summary, indent=2))
    return 0 if view["status"] == "succeeded" else 1


def _spec_example(args: argparse.Namespace) -> int:
    from services.spec import example_spec

    try:
        spec = example_spec(args.task)
        if args.trajectories_per_scene is not None:
            spec = spec.model_copy(update={"trajectories_per_scene": args.trajectories_per_scene})
        overrides = (("fps", args.render_fps), ("resolution", args.resolution))
        render = {k: v for k, v in overrides if v is not None}
        if render:
            spec = spec.model_copy(update={"render": spec.render.model_copy(update=render)})
        # through validation once more: the overrides meet the same checks as a spec file
        print(type(spec).model_validate(spec.model_dump()).model_dump_json(indent=2))
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    return 0


# ------------------------------------------------------------------------------------------------------
# Client commands: talk to a running API (`wanda serve`) over HTTP through wanda/client.py.


class _Usage(Exception):
    """A problem with the command's own inputs (exit 2)."""


def _err(message: str) -> None:
    print(message, file=sys.stderr)


def _remote(args: argparse.Namespace, body: Callable[[WandaClient], int]) -> int:
    """Run ``body`` with a client for ``--api``/``--key``; API errors are printed (exit 1), problems with
    the command's inputs or connection settings too (exit 2) — never a traceback."""
    from wanda.client import ApiError, ApiUnreachable, ConfigError, WandaClient, resolve_connection

    if not args.verbose:  # one line per request is noise next to the progress bars
        logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        api, key = resolve_connection(args.api, args.key)
        if not key:
            raise ConfigError(
                "no API key: pass --key, set WANDA_API_KEY, or put {\"key\": ...} in the config file "
                "($WANDA_CONFIG or ~/.config/wanda/config.json); an operator creates one with "
                "`wanda admin create-key --tenant NAME`"
            )
        with WandaClient(api, key) as client:
            return body(client)
    except (ConfigError, _Usage) as exc:
        _err(f"wanda {args.command}: {exc}")
        return 2
    except ApiUnreachable as exc:
        _err(f"wanda {args.command}: {exc}")
        return 1
    except ApiError as exc:
        lines = exc.message.splitlines() or [""]
        head = f"wanda {args.command}: HTTP {exc.status}: "
        _err(head + lines[0] if len(lines) == 1 else head + "\n  " + "\n  ".join(lines))
        if exc.status == 401:
            _err("  (check --key, WANDA_API_KEY or the config file)")
        return 1
    except KeyboardInterrupt:
        _err(f"wanda {args.command}: interrupted" + (" (the job goes on)" if args.command == "watch" else ""))
        return 130


def _read_spec_file(path: str | None) -> dict | None:
    """The spec file's JSON as written (the API fills in defaults), checked here first so a typo is
    reported before a large upload; None when no file is given."""
    if path is None:
        return None
    from pydantic import ValidationError

    from services.demo.problems import format_loc
    from services.spec import TaskSpec

    try:
        raw = json.loads(Path(path).read_text())
    except OSError as exc:
        raise _Usage(f"cannot read spec {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise _Usage(f"{path} is not valid JSON: {exc}") from None
    try:
        TaskSpec.model_validate(raw)
    except ValidationError as exc:
        lines = [f"  {format_loc(e['loc']) or '(top level)'}: {e['msg']}" for e in exc.errors()]
        raise _Usage(f"{path}: invalid task spec\n" + "\n".join(lines)) from None
    return dict(raw)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def _transfer_progress() -> Progress:
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TransferSpeedColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
        console=Console(stderr=True), transient=False,
    )


def _submit(args: argparse.Namespace) -> int:
    import tempfile

    from wanda.client import pack_bundle

    def body(client: WandaClient) -> int:
        demo = Path(args.demo)
        if not demo.exists():
            raise _Usage(f"{demo}: no such bundle folder or archive")
        spec = _read_spec_file(args.spec)
        with tempfile.TemporaryDirectory(prefix="wanda-submit-") as tmp:
            if demo.is_dir():
                _err(f"packing {demo} ...")
                archive = pack_bundle(demo, Path(tmp) / f"{demo.name}.tar.gz")
            else:
                archive = demo
            size = archive.stat().st_size
            with _transfer_progress() as progress:
                task = progress.add_task(f"upload {archive.name}", total=size)
                upload = client.upload_demo(archive, on_progress=lambda n: progress.advance(task, n))
        demo_id = upload.demo["id"]
        _err(f"demo {demo_id}: {'uploaded' if upload.created else 'already uploaded (same bytes)'}, "
             f"{_size(size)}")
        job = client.submit_job(demo_id, spec, idempotency_key=args.idempotency_key)
        _err(f"job {job['id']}: {job['status']}; follow it with `wanda watch {job['id']}`")
        print(job["id"])
        return 0

    return _remote(args, body)


def _age(iso: str | None) -> str:
    """'12s', '5m', '3h', '2d' since an ISO timestamp (naive = UTC, as SQLite returns them)."""
    from datetime import UTC, datetime

    if not iso:
        return "-"
    t = datetime.fromisoformat(iso)
    seconds = max(0.0, (datetime.now(UTC) - (t if t.tzinfo else t.replace(tzinfo=UTC))).total_seconds())
    for unit, size in (("d", 86400), ("h", 3600), ("m", 60)):
        if seconds >= size:
            return f"{int(seconds // size)}{unit}"
    return f"{int(seconds)}s"


def _print_job(view: dict) -> None:
    status = view["status"] + (" (cancel requested)" if view.get("cancel_requested") else "")
    print(f"job       {view['id']}")
    print(f"status    {status}")
    print(f"progress  {100 * view.get('progress', 0.0):.0f}%")
    print(f"demo      {view.get('demo_id')}")
    print(f"created   {view.get('created_at')} ({_age(view.get('created_at'))} ago)")
    if view.get("finished_at"):
        print(f"finished  {view['finished_at']}")
    stages = view.get("stages") or []
    if stages:
        width = max(12, *(len(s["name"]) for s in stages))
        print(f"\n{'stage':<{width}}  {'status':<10} {'done':>6} {'failed':>6} {'total':>6}")
        for s in stages:
            print(f"{s['name']:<{width}}  {s['status']:<10} {s['shards_done']:>6} {s['shards_failed']:>6} "
                  f"{s['shards_total']:>6}" + (f"  {s['error']}" if s.get("error") else ""))
    if view.get("error"):
        print(f"\nerror     {view['error']}")
    cost = view.get("cost")
    if cost:
        print(f"\ncost      wall {cost['wall_s']:.1f} s, cpu {cost['cpu_s']:.1f} s "
              f"({cost['core_hours']:.4f} core-hours), {cost['gpu_hours']:.4f} GPU-hours")
    _print_failures(view, file=sys.stdout)


def _print_failures(view: dict, file: Any) -> None:
    failures = view.get("failures") or []
    if failures:
        print(f"\nfailures ({len(failures)}):", file=file)
        for f in failures:
            print(f"  {f['stage']} shard {f['shard']} ({f.get('attempts', '?')} attempts): {f['error']}",
                  file=file)


def _status(args: argparse.Namespace) -> int:
    def body(client: WandaClient) -> int:
        if args.job:
            view = client.get_job(args.job)
            if args.json:
                print(json.dumps(view, indent=2))
            else:
                _print_job(view)
            return 0
        page = client.list_jobs(status=args.status, limit=args.limit)
        if args.json:
            print(json.dumps(page, indent=2))
            return 0
        items = page["items"]
        if not items:
            print("no jobs" + (f" with status {args.status}" if args.status else ""))
        else:
            width = max(len(j["id"]) for j in items)
            print(f"{'job':<{width}}  {'status':<10} {'progress':>8}  {'age':>5}")
            for j in items:
                print(f"{j['id']:<{width}}  {j['status']:<10} {100 * j['progress']:>7.0f}%  "
                      f"{_age(j.get('created_at')):>5}")
        if page.get("next_cursor"):
            _err(f"(newest {len(items)} shown; --limit for more)")
        return 0

    return _remote(args, body)


def _watch(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

    def body(client: WandaClient) -> int:
        tasks: dict[str, TaskID] = {}
        view: dict = {}
        with Progress(
            TextColumn("{task.description:<12}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[status]:<10}"), TextColumn("[red]{task.fields[failed]}"),
            TimeElapsedColumn(), console=Console(stderr=True),
        ) as progress:
            for view in client.watch(args.job, interval_s=args.interval):
                for s in view["stages"]:
                    failed = f"{s['shards_failed']} failed" if s["shards_failed"] else ""
                    total = s["shards_total"] or None  # unknown until the stage is planned
                    if s["name"] not in tasks:
                        tasks[s["name"]] = progress.add_task(s["name"], total=total, status="", failed="")
                    progress.update(tasks[s["name"]], total=total, completed=s["shards_done"],
                                    status=s["status"], failed=failed)
        _err(f"job {view['id']}: {view['status']}" + (f": {view['error']}" if view.get("error") else ""))
        _print_failures(view, file=sys.stderr)
        print(view["status"])
        return 0 if view["status"] == "succeeded" else 1

    return _remote(args, body)


def _artifact_path(key: str, job_id: str) -> PurePosixPath:
    """An artifact key relative to ``jobs/<id>/``; refuses anything that would leave the output folder."""
    prefix = f"jobs/{job_id}/"
    rel = PurePosixPath(key[len(prefix):] if key.startswith(prefix) else key)
    if rel.is_absolute() or not rel.parts or any(p in ("", ".", "..") for p in rel.parts):
        raise _Usage(f"the API listed an artifact key {key!r} that is not a relative path; refusing it")
    return rel


def _download(args: argparse.Namespace) -> int:
    def body(client: WandaClient) -> int:
        items = client.artifacts(args.job)
        if args.stage:
            stages = sorted({a["stage"] for a in items})
            items = [a for a in items if a["stage"] == args.stage]
            if not items:
                listing = ", ".join(stages) or "none yet"
                _err(f"wanda download: job {args.job} has no artifacts of stage {args.stage!r} "
                     f"(stages with artifacts: {listing})")
                return 1
        out = Path(args.out)
        todo: list[tuple[dict, Path]] = []
        skipped = 0
        for a in items:
            dest = out.joinpath(*_artifact_path(a["key"], args.job).parts)
            if a.get("size_bytes") is not None and dest.is_file() and dest.stat().st_size == a["size_bytes"]:
                skipped += 1
            else:
                todo.append((a, dest))
        total = sum(a.get("size_bytes") or 0 for a, _ in todo)
        if todo:
            with _transfer_progress() as progress:
                task = progress.add_task(f"{len(todo)} file(s)", total=total or None)
                for a, dest in todo:
                    client.download(a["url"], dest, on_progress=lambda k: progress.advance(task, k),
                                    expected_bytes=a.get("size_bytes"))
        print(f"{len(todo)} downloaded ({_size(total)}), {skipped} skipped (already present) -> {out}")
        return 0

    return _remote(args, body)


def _cancel(args: argparse.Namespace) -> int:
    def body(client: WandaClient) -> int:
        view = client.cancel(args.job)
        note = ""
        if view["status"] not in ("succeeded", "failed", "cancelled"):
            note = " (cancel requested: running shards stop at their next check)"
        print(f"job {view['id']}: {view['status']}{note}")
        return 0

    return _remote(args, body)


def _retry(args: argparse.Namespace) -> int:
    def body(client: WandaClient) -> int:
        view = client.retry(args.job)
        print(f"job {view['id']}: {view['status']}, {view.get('shards_requeued', 0)} shard(s) re-queued")
        return 0

    return _remote(args, body)


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wanda", description="WANDA synthetic data engine")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="source demonstrations: record (simulated), validate, inspect, import")
    demo_sub = demo.add_subparsers(dest="demo_command", required=True)

    rec = demo_sub.add_parser("record", help="record a simulated teleoperated demo as a bundle")
    rec.add_argument("--task", default="drop_trash", choices=["drop_trash", "bimanual_box"])
    rec.add_argument("--out", required=True, help="bundle directory to write")
    rec.add_argument("--ground-truth", help="ground-truth sidecar directory (default: <out>.groundtruth)")
    rec.add_argument("--robot", default="tiago_dual", help="robot registry id (tiago_dual, tiago, ...)")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--layout", type=int, default=0, help="house layout (0 = the demo house)")
    rec.add_argument("--fps", type=_positive_float, default=30.0)
    rec.add_argument("--head-resolution", type=_positive_int, nargs=2, default=(640, 400), metavar=("W", "H"))
    rec.add_argument(
        "--wrist-resolution", type=_positive_int, nargs=2, default=(400, 240), metavar=("W", "H")
    )
    rec.add_argument("--workers", type=_positive_int, default=2, help="render processes")
    rec.add_argument("--overwrite", action="store_true", help="replace a previous recording at --out")
    rec.set_defaults(func=_demo_record)

    val = demo_sub.add_parser("validate", help="check a bundle; exit 0 when valid, 1 with the problems")
    val.add_argument("dir")
    val.add_argument("--json", action="store_true", help="print problems as JSON")
    val.add_argument("--full", action="store_true", help="decode every image and video frame (slow)")
    val.set_defaults(func=_demo_validate)

    info = demo_sub.add_parser("info", help="summarise a bundle as JSON")
    info.add_argument("dir")
    info.set_defaults(func=_demo_info)

    prev = demo_sub.add_parser("preview", help="contact sheet PNG of a bundle (RGB + masks, depth, wrists)")
    prev.add_argument("dir")
    prev.add_argument("--out", required=True, help="PNG file to write")
    prev.add_argument("--per-segment", type=_positive_int, default=2, help="frames sampled per segment")
    prev.set_defaults(func=_demo_preview)

    imp = demo_sub.add_parser("import-lerobot", help="convert one episode of a LeRobot dataset into a bundle")
    imp.add_argument("dataset", help="LeRobot dataset root (v2.1 or v3.0 layout)")
    imp.add_argument("--annotations", required=True, help="annotations JSON (segments, objects, cameras)")
    imp.add_argument("--out", required=True)
    imp.add_argument("--episode", type=int, default=0)
    imp.set_defaults(func=_demo_import_lerobot)

    world = sub.add_parser("world", help="generated worlds")
    world_sub = world.add_subparsers(dest="world_command", required=True)
    exp = world_sub.add_parser("export", help="export a simulated room as a world package (mesh + splats)")
    exp.add_argument("--layout", type=int, default=1)
    exp.add_argument("--out", required=True)
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--splats-per-m2", type=float, default=2000.0, help="Gaussian density on surfaces")
    exp.set_defaults(func=_world_export)

    srv = sub.add_parser("serve", help="run the HTTP API (embedded mode when WANDA_BROKER_URL is unset)")
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=_positive_int, default=8000)
    srv.add_argument("--access-log", action="store_true", help="log every request")
    srv.set_defaults(func=_serve)

    wrk = sub.add_parser("worker", help="run a Celery worker for the given queues")
    wrk.add_argument(
        "--queues",
        default="cpu,gpu",
        help="comma-separated: cpu, gpu (default both: one worker runs a whole job; render uses the CPU "
        "rasterizer where there is no CUDA)",
    )
    wrk.add_argument("--concurrency", type=_positive_int, default=1, help="parallel shards in this worker")
    wrk.add_argument("--pool", default="prefork", choices=["prefork", "solo", "threads"])
    wrk.add_argument("--name", help="worker node name (default wanda-<queues>@<host>)")
    wrk.set_defaults(func=_worker)

    adm = sub.add_parser("admin", help="administration")
    adm_sub = adm.add_subparsers(dest="admin_command", required=True)
    ck = adm_sub.add_parser("create-key", help="create an API key for a tenant (created if new)")
    ck.add_argument("--tenant", required=True)
    ck.set_defaults(func=_admin_create_key)

    run = sub.add_parser("run", help="run a whole job embedded (SQLite, local folder, in-process)")
    run.add_argument("--demo", required=True, help="bundle folder or archive")
    run.add_argument("--spec", help="task spec JSON (default: every field at its default)")
    run.add_argument("--out", required=True, help="output folder (job state, artifacts, job.json)")
    run.set_defaults(func=_run)

    spec = sub.add_parser("spec", help="task specs")
    spec_sub = spec.add_subparsers(dest="spec_command", required=True)
    ex = spec_sub.add_parser("example", help="print a valid example spec")
    ex.add_argument("--task", default="drop_trash")
    ex.add_argument(
        "--trajectories-per-scene", type=_positive_int, help="scale the job up (default: the example's)"
    )
    ex.add_argument("--render-fps", type=_positive_int, help="dataset frame rate (default: the spec's)")
    ex.add_argument("--resolution", choices=["policy", "full"], help="render resolution mode")
    ex.set_defaults(func=_spec_example)

    # Client commands: a running API over HTTP.
    conn = argparse.ArgumentParser(add_help=False)
    conn.add_argument(
        "--api", metavar="URL", help="API base URL (default: $WANDA_API_URL, the config file's \"api\", "
        "else http://127.0.0.1:8000)"
    )
    conn.add_argument("--key", help="API key (default: $WANDA_API_KEY, else the config file's \"key\")")
    sm = sub.add_parser("submit", parents=[conn], help="upload a demo and submit a job; prints the job id")
    sm.add_argument("--demo", required=True, help="bundle folder (packed as .tar.gz on the fly) or archive")
    sm.add_argument("--spec", help="task spec JSON (default: every field at its default)")
    sm.add_argument("--idempotency-key", help="resubmitting with the same key returns the same job")
    sm.set_defaults(func=_submit)
    st = sub.add_parser("status", parents=[conn], help="one job's status and stages, or the list of jobs")
    st.add_argument("job", nargs="?", help="job id (omit to list the newest jobs)")
    st.add_argument("--json", action="store_true", help="print the API's JSON")
    st.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"],
                    help="list only jobs in this status")
    st.add_argument("--limit", type=_positive_int, default=50, help="jobs listed (default 50)")
    st.set_defaults(func=_status)
    wa = sub.add_parser("watch", parents=[conn], help="progress bars per stage until the job ends; exit 0 "
                        "when it succeeded, 1 when it failed or was cancelled")
    wa.add_argument("job")
    wa.add_argument("--interval", type=_positive_float, default=1.0, help="seconds between polls")
    wa.set_defaults(func=_watch)
    dl = sub.add_parser("download", parents=[conn], help="download a job's artifacts into a folder")
    dl.add_argument("job")
    dl.add_argument("--out", required=True, help="folder; files land at <stage>/<shard>/<name>")
    dl.add_argument("--stage", help="only this stage's artifacts (e.g. ingest, package)")
    dl.set_defaults(func=_download)
    ca = sub.add_parser("cancel", parents=[conn], help="cancel a queued or running job")
    ca.add_argument("job")
    ca.set_defaults(func=_cancel)
    rt = sub.add_parser("retry", parents=[conn], help="re-run the failed shards of a failed job")
    rt.add_argument("job")
    rt.set_defaults(func=_retry)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
