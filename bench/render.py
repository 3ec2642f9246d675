"""Rendering benchmark: milliseconds per 3-camera time step by part, and core-hours per data-hour.

Usage: ``python bench/render.py [--run out/run] [--steps 12] [--device cpu|cuda] [--world sim_layout/1]
[--fg-backend pybullet|numba] [--modes policy,full]``
with ``--run`` the output folder of ``wanda run`` (``make demo`` writes ``out/run``): its first accepted
trajectory in ``--world`` (default: the first world with one), the world's splats and the task objects.
Renders ``--steps`` evenly spaced time steps of that trajectory with every render camera the robot has,
in policy mode (224x224, LOD background, 2x supersampled foreground) and full mode (head 1280x800, wrists
800x480), with domain randomisation on, and encodes them (H.264) as the render stage does.

Figures per mode: ``bg_ms``, ``fg_ms``, ``composite_ms`` (composite + colour jitter), ``encode_ms`` and
``ms_per_step`` (wall per time step, all cameras), ``core_s_per_step`` (process CPU time: llvmpipe and
torch threads count), and ``core_h_per_data_h`` = core-seconds per step x steps per data-second (the
render rate). Top-level keys ``policy_ms_per_step``, ``full_ms_per_step``, ``bg_ms``, ``fg_ms``,
``composite_ms``, ``encode_ms`` and ``core_h_per_data_h`` are the policy-mode figures (the default). Last
line: one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

if TYPE_CHECKING:
    from services.rendering.trajectory_render import ForegroundBackend


def _first_trajectory(run: Path, world: str | None) -> tuple[Path, dict[str, Any]]:
    job = json.loads((run / "job.json").read_text())
    for a in job["artifacts"]:
        if a["stage"] == "plan" and a["name"] == "plan_report.json":
            report = json.loads((run / a["path"]).read_text())
            if world is not None and report["world"] != world:
                continue
            found = sorted((run / a["path"]).parent.glob("trajectory_*.npz"))
            if found:
                return found[0], report
    raise SystemExit(f"no accepted trajectory{' in ' + world if world else ''} under {run}")


def _mode(
    mode: str,
    traj: Any,
    robot: Any,
    splats: Any,
    objects: dict[str, Any],
    steps: list[int],
    device: str,
    fg_backend: ForegroundBackend = "numba",
) -> dict[str, Any]:
    from services.rendering.color import color_jitter, sample_domain_randomization
    from services.rendering.foreground import Light
    from services.rendering.trajectory_render import RenderConfig, TrajectoryRenderer
    from services.rendering.video import CameraVideoWriter
    from services.spec import RenderSpec

    rs = RenderSpec(resolution=mode)
    cams = [c for c in rs.cameras if c in robot.spec.cameras]
    sizes = {c: rs.image_size(c, robot.spec.head_camera) for c in cams}
    base_cfg = RenderConfig.for_resolution(mode, sizes, device == "cuda")
    cfg = dataclasses.replace(base_cfg, fg_backend=fg_backend)
    dr = sample_domain_randomization(rs.domain_randomization, np.random.default_rng(0))
    light = Light(direction=dr.light_direction, ambient=dr.ambient)
    t_setup = time.perf_counter()
    with (
        TrajectoryRenderer(robot, splats, objects, cfg) as r,
        tempfile.TemporaryDirectory() as tmp,
    ):
        setup_s = time.perf_counter() - t_setup
        writers = {c: CameraVideoWriter(Path(tmp) / f"{c}.mp4", *sizes[c], rs.fps) for c in cams}
        # warm-up (EGL context, compiled kernels' caches, and each encoder, which opens at its first frame:
        # a per-shard cost, amortised over the shard's frames, not a per-step one)
        for c, f in r.render_step(traj, steps[0], light, lambda x: color_jitter(x, dr)).items():
            writers[c].add(f.rgb)
        r.timings_ms = dict.fromkeys(r.timings_ms, 0.0)
        encode_ms = 0.0
        cpu0, t0 = time.process_time(), time.perf_counter()
        for k in steps:
            frames = r.render_step(traj, k, light, lambda x: color_jitter(x, dr))
            te = time.perf_counter()
            for c, f in frames.items():
                writers[c].add(f.rgb)
            encode_ms += (time.perf_counter() - te) * 1e3
        te = time.perf_counter()
        for w in writers.values():
            w.close()
        encode_ms += (time.perf_counter() - te) * 1e3
        wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
        n = len(steps)
        out: dict[str, Any] = {k + "_ms": round(v / n, 1) for k, v in r.timings_ms.items()}
        out["encode_ms"] = round(encode_ms / n, 1)
        out["ms_per_step"] = round(1e3 * wall_s / n, 1)
        out["core_s_per_step"] = round(cpu_s / n, 3)
        out["core_h_per_data_h"] = round(cpu_s / n * rs.fps, 2)
        out["cameras"] = {c: list(sizes[c]) for c in cams}
        out["n_splats"] = {c: r.n_splats(c) for c in cams}
        out["setup_s"] = round(setup_s, 1)
        out["fps"] = rs.fps
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, default=Path("out/run"))
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--world", default=None)
    ap.add_argument(
        "--trajectory",
        type=Path,
        default=None,
        help="a trajectory .npz of --run's --world instead of its first",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 = the per-core figure)")
    ap.add_argument(
        "--fg-backend",
        default="numba",
        choices=["pybullet", "numba"],
        help="foreground renderer: pybullet's EGL one or the numba CPU rasterizer",
    )
    ap.add_argument("--modes", default="policy,full", help="render modes to measure (comma-separated)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    modes = args.modes.split(",")

    from services.planning.source_task import SourceTask
    from services.planning.trajectory import Trajectory, resample
    from services.rendering.splats import load_splat_scene
    from services.robots.model import load_robot
    from services.spec import RenderSpec, TaskSpec
    from workers.stages.plan import world_ids

    if args.trajectory is not None:
        traj_path, report = args.trajectory, {"world": args.world or "source"}
    else:
        traj_path, report = _first_trajectory(args.run, args.world)
    job = json.loads((args.run / "job.json").read_text())
    spec = TaskSpec.model_validate(job["spec"])
    position = dict((w, i) for i, w in world_ids(spec))[report["world"]]
    splats_path = args.run / "artifacts" / "reconstruct" / f"{position:05d}" / "splats.ply"
    source = SourceTask.load(args.run / "artifacts" / "reconstruct" / "00000")
    traj = resample(Trajectory.load(traj_path), RenderSpec().fps)
    robot = load_robot(traj.robot_id)
    splats = load_splat_scene(splats_path, device=args.device)
    objects = {n: o.mesh for n, o in source.objects.items()}
    steps = [int(round(v)) for v in np.linspace(0, traj.n_frames - 1, args.steps)]
    res: dict[str, Any] = {
        "device": args.device,
        "world": report["world"],
        "robot": robot.id,
        "trajectory": traj_path.name,
        "steps": len(steps),
        "splats": splats.n,
        "fg_backend": args.fg_backend,
    }
    for mode in modes:
        res[mode] = _mode(mode, traj, robot, splats, objects, steps, args.device, args.fg_backend)
    p = res["policy"]
    res.update(
        policy_ms_per_step=p["ms_per_step"],
        full_ms_per_step=res["full"]["ms_per_step"] if "full" in res else None,
        bg_ms=p["bg_ms"],
        fg_ms=p["fg_ms"],
        composite_ms=p["composite_ms"],
        encode_ms=p["encode_ms"],
        core_h_per_data_h=p["core_h_per_data_h"],
    )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
