"""render: observations of every accepted trajectory, per camera, in shards of time steps.

Shards = accepted trajectories (from plan's shard results) x ranges of ``render_frames_per_shard`` time
steps at ``render.fps`` (all cameras of a step in one shard). A shard fetches its trajectory, the world's
splats (reconstruct's ``splats.ply``) and the task objects' meshes (the source task), resamples the
trajectory to the render rate and renders each step: splat background + mesh foreground, composited by
depth, then the episode's colour jitter. Per camera it writes ``<trajectory>_<camera>.mp4`` (H.264 or AV1)
and, when ``render.depth``, ``<trajectory>_<camera>_depth.mkv`` (lossless uint16 mm); the first shard of a
trajectory also writes ``<trajectory>_sheet.png`` (a contact sheet of its cameras) and a side-by-side
``<trajectory>_preview.mp4``. Chunks of one trajectory are joined without re-encoding by the package
stage (:func:`services.rendering.video.concat_videos`).

The stage runs on the ``gpu`` queue; on a CUDA worker the background uses gsplat, anywhere else the CPU
rasterizer (a CPU worker can consume the gpu queue too: ``wanda worker --queues cpu,gpu``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.spec import TaskSpec
from workers.cache import file_digest, folder_digest
from workers.stages.base import PlanContext, ShardContext
from workers.stages.plan import _fetch, load_source_task, world_ids

log = logging.getLogger(__name__)

PREVIEW_STEPS = 6  # time steps in a contact sheet
PREVIEW_SECONDS = 4.0  # preview video: the first seconds of the trajectory
PREVIEW_HEIGHT = 240  # rows of each camera's tile in the preview video


def randomization_seed(spec: TaskSpec, world: str, robot: str, index: int) -> int:
    dr = spec.render.domain_randomization
    base = spec.seed if dr.seed is None else dr.seed
    h = hashlib.sha256(f"render/{base}/{world}/{robot}/{index}".encode()).digest()
    return int.from_bytes(h[:8], "little")


class RenderStage:
    name = "render"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        from services.planning.trajectory import resampled_frames

        spec = ctx.task_spec
        index_of_world = {w: i for i, w in world_ids(spec)}
        shards = []
        for position, res in enumerate(ctx.results.get("plan", [])):
            for tr in res.get("trajectories", []):
                n = resampled_frames(int(tr["frames"]), float(tr["fps"]), spec.render.fps)
                for first in range(0, n, spec.render_frames_per_shard):
                    shards.append(
                        {
                            "plan_position": position,
                            "trajectory": tr["name"],
                            "index": int(tr["index"]),
                            "world": res["world"],
                            "world_index": index_of_world[res["world"]],
                            "robot": res["robot"],
                            "steps": [first, min(n, first + spec.render_frames_per_shard)],
                            "n_steps": n,
                        }
                    )
        return shards

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.planning.trajectory import Trajectory, resample
        from services.rendering.color import color_jitter, sample_domain_randomization
        from services.rendering.foreground import Light
        from services.rendering.splats import load_splat_scene
        from services.rendering.trajectory_render import RenderConfig, TrajectoryRenderer, holes
        from services.rendering.video import (
            CameraVideoWriter,
            DepthVideoWriter,
            contact_sheet,
            evenly_spaced,
            fit_height,
            preview_video,
        )
        from services.robots.model import load_robot

        spec = ctx.task_spec
        rs = spec.render
        stem = Path(params["trajectory"]).stem
        first, last = (int(v) for v in params["steps"])
        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            work = Path(tmp)
            _fetch(ctx, "plan", int(params["plan_position"]), [params["trajectory"]], work)
            traj = resample(Trajectory.load(work / params["trajectory"]), rs.fps)
            if traj.n_frames != int(params["n_steps"]):
                raise ValueError(
                    f"{params['trajectory']}: {traj.n_frames} steps at {rs.fps} fps, planned for "
                    f"{params['n_steps']}"
                )
            robot = load_robot(traj.robot_id)
            cameras = [c for c in rs.cameras if c in robot.spec.cameras]
            if not cameras:
                raise ValueError(f"robot {robot.id} has none of the render cameras {rs.cameras}")
            sizes = {c: rs.image_size(c, robot.spec.head_camera) for c in cameras}
            t_load = time.perf_counter()
            source = load_source_task(ctx, work / "source")
            _fetch(ctx, "reconstruct", int(params["world_index"]), ["splats.ply"], work / "world")
            cuda = ctx.device.startswith("cuda")
            cfg = RenderConfig.for_resolution(rs.resolution, sizes, cuda)
            # the splats with their level-of-detail levels and the foreground's meshes, by content: the
            # next trajectory of this world rendered in this process finds them built
            key = (
                "render",
                file_digest([work / "world" / "splats.ply"]),
                folder_digest(work / "source"),
                robot.id,
                ctx.device,
                repr(cfg),
            )

            def build() -> tuple[TrajectoryRenderer, int]:
                splats = load_splat_scene(work / "world" / "splats.ply")
                if cuda:
                    splats = splats.to(ctx.device)
                objects = {n: o.mesh for n, o in source.objects.items()}
                renderer = TrajectoryRenderer(robot, splats, objects, cfg)
                return renderer, renderer.estimated_bytes()
            dr = sample_domain_randomization(
                rs.domain_randomization,
                np.random.default_rng(
                    randomization_seed(spec, params["world"], robot.id, int(params["index"]))
                ),
            )
            light = Light(direction=dr.light_direction, ambient=dr.ambient)
            post = (lambda rgb: color_jitter(rgb, dr)) if rs.domain_randomization.enabled else None
            names = {c: f"{stem}_{c}.mp4" for c in cameras}
            depth_names = {c: f"{stem}_{c}_depth.mkv" for c in cameras} if rs.depth else {}
            preview_frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
            sheet_steps = (
                {first + i for i in evenly_spaced(last - first, PREVIEW_STEPS)} if first == 0 else set()
            )
            n_preview = min(last, int(PREVIEW_SECONDS * rs.fps)) if first == 0 else 0
            with ctx.cache.borrow(key, build) as (r, cache_hit):
                r.reset_timings()
                setup_s = time.perf_counter() - t_load
                writers = {
                    c: CameraVideoWriter(work / names[c], *sizes[c], rs.fps, codec=rs.codec) for c in cameras
                }
                depth_writers = {
                    c: DepthVideoWriter(work / depth_names[c], *sizes[c], rs.fps) for c in depth_names
                }
                encode_ms = 0.0
                sheet: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
                # pixels neither splats nor foreground cover, from the render alone (no ground truth needed)
                hole_px = dict.fromkeys(cameras, 0)
                t0 = time.perf_counter()
                try:
                    for k in range(first, last):
                        ctx.check_cancelled()
                        frames = r.render_step(traj, k, light, post)
                        te = time.perf_counter()
                        for c, f in frames.items():
                            hole_px[c] += int(holes(f).sum())
                            writers[c].add(f.rgb)
                            if c in depth_writers:
                                depth_writers[c].add(f.depth_mm)
                            if k in sheet_steps:
                                sheet[c].append(f.rgb)
                            if k < n_preview:  # kept small: full-resolution frames would be ~0.5 GB
                                preview_frames[c].append(fit_height(f.rgb, PREVIEW_HEIGHT))
                        encode_ms += (time.perf_counter() - te) * 1e3
                        done = k + 1 - first
                        if done % 25 == 0 or k + 1 == last:
                            rate = done / max(time.perf_counter() - t0, 1e-9)
                            log.info("render %s steps %d/%d (%.2f steps/s)", stem, k + 1, last, rate)
                    te = time.perf_counter()
                    for w in [*writers.values(), *depth_writers.values()]:
                        w.close()
                    encode_ms += (time.perf_counter() - te) * 1e3
                except BaseException:
                    for w in [*writers.values(), *depth_writers.values()]:
                        w.abort()
                    raise
                wall_s = time.perf_counter() - t0
                timings = {k_: round(v, 1) for k_, v in r.timings_ms.items()}
                n_splats = {c: r.n_splats(c) for c in cameras}
            for c in cameras:
                ctx.put_file(names[c], work / names[c], "video/mp4")
                if c in depth_names:
                    ctx.put_file(depth_names[c], work / depth_names[c], "video/x-matroska")
            if first == 0:
                sheet_png = work / f"{stem}_sheet.png"
                from services.demo.media import write_png

                write_png(sheet_png, contact_sheet(sheet, n_columns=PREVIEW_STEPS))
                ctx.put_file(sheet_png.name, sheet_png, "image/png")
                prev = preview_video(
                    preview_frames, work / f"{stem}_preview.mp4", rs.fps, height=PREVIEW_HEIGHT
                )
                ctx.put_file(prev.name, prev, "video/mp4")
            steps = last - first
            timings["encode"] = round(encode_ms, 1)
            result = {
                "trajectory": params["trajectory"],
                "plan_position": int(params["plan_position"]),
                "index": int(params["index"]),
                "world": params["world"],
                "robot": robot.id,
                "steps": [first, last],
                "n_steps": traj.n_frames,
                "fps": rs.fps,
                "data_s": round(steps / rs.fps, 3),
                "cameras": {
                    c: {"size": list(sizes[c]), "video": names[c], "depth": depth_names.get(c)}
                    for c in cameras
                },
                "resolution": rs.resolution,
                "device": ctx.device,
                "backend": cfg.backend,
                "n_splats": n_splats,
                "hole_fraction": {
                    c: round(hole_px[c] / max(1, steps * sizes[c][0] * sizes[c][1]), 5) for c in cameras
                },
                "setup_s": round(setup_s, 2),
                "world_cached": cache_hit,
                "wall_s": round(wall_s, 2),
                "ms_per_step": {k_: round(v / max(steps, 1), 1) for k_, v in timings.items()},
                "domain_randomization": dr.to_json(),
            }
            ctx.put_bytes(f"{stem}_render.json", json.dumps(result, indent=1).encode(), "application/json")
        return result
