"""Fidelity benchmark: the source world rendered at generated viewpoints against the simulator's truth.

Usage: ``python bench/fidelity.py --bundle DIR [--ground-truth DIR] [--work DIR] [--trajectories 8]
[--frames 12] [--held-out 12] [--reconstruction JSON] [--recon DIR] [--plans DIR]``

``--bundle`` is a simulated demo (``wanda demo record``), its sidecar ``<bundle>.groundtruth`` by default.
The source world is reconstructed as the ``reconstruct`` stage does (``--reconstruction``: a JSON object of
``spec.reconstruction`` fields, e.g. ``'{"fuse_wrists": false}'``) into ``WORK/recon`` (reused when its
spec matches), or read from ``--recon`` (a folder with ``scene/`` and ``source_task/``, e.g. another
checkout's reconstruction). ``--trajectories`` source-world trajectories are planned as ``bench/plan.py``
plans them (configure, then one plan per configuration until that many are accepted) and kept in
``--plans`` (default ``WORK/plans``; reused when present, so two reconstructions can be measured on the
same trajectories). At ``--frames`` evenly spaced frames of each, every render camera (policy
resolution, the render stage's own intrinsics and level of detail, colour jitter off) is rendered by the
product and by the simulator in the same state (:mod:`services.demo.sim.fidelity`). For reference the
same is done along the demo's own path at ``--held-out`` frames that no camera fused, and with
``--turned N`` at N navigation states turned in place by 90, 180 and 270 degrees in the navigation posture
(``source/turned``: new viewpoints where planning yields no trajectory).

Printed per world (``source``: generated trajectories; ``source/demo_path``; ``source/turned``) and camera
(:class:`services.rendering.image_metrics.ViewStats`): ``hole_fraction``, ``black_fraction``,
``psnr_db``, ``psnr_fit_db`` (after a per-image gain/offset fit), ``ssim``, ``depth_rel_median``, over all
non-robot pixels, ``scene_*`` the same over the pixels that show the world itself (no object in the
truth or ours: the world's completion apart from the objects' appearance), and ``footprint_*`` at the
demo's object footprints (true surface beneath where a demo object stood, no object there now).
Side-by-side PNGs (truth | ours | error) go to ``WORK/sheets/``. Last line: one JSON object keyed
world -> camera -> metric.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def reconstruct(bundle_dir: Path, overrides: dict[str, Any], out: Path) -> Path:
    """The reconstruct stage's source world of ``bundle_dir`` under ``out`` (reused when made with the same
    spec); returns ``out``."""
    from services.demo.reader import open_bundle
    from services.reconstruction.source_world import reconstruct_source_world
    from services.robots.model import load_robot
    from services.spec import ReconstructionSpec

    spec = ReconstructionSpec.model_validate(overrides)
    key = hashlib.sha256(json.dumps([str(bundle_dir.resolve()), spec.model_dump(mode="json")]).encode())
    stamp = out / "spec.sha256"
    if stamp.exists() and stamp.read_text() == key.hexdigest():
        log(f"reusing the reconstruction in {out}")
        return out
    t0 = time.perf_counter()
    with open_bundle(bundle_dir) as b:
        reconstruct_source_world(b, load_robot(b.manifest.robot_id), spec, 0, out)
    stamp.write_text(key.hexdigest())
    log(f"reconstructed in {time.perf_counter() - t0:.0f} s")
    return out


def plan_trajectories(recon: Path, n: int, plans: Path, seed: int) -> list[Path]:
    """``n`` accepted source-world trajectories (bench/plan.py's configure and planner), kept in ``plans``."""
    found = sorted(plans.glob("trajectory_*.npz"))
    if len(found) >= n:
        return found[:n]
    from bench.plan import source_world
    from services.planning.configure import configure_world, source_approaches, torso_height_windows
    from services.planning.planner import PlannerConfig, TrajectoryPlanner, base_radius, swept_radius
    from services.planning.source_task import SourceTask
    from services.planning.trajectory import PlanFailure
    from services.robots.model import load_robot

    source = SourceTask.load(recon / "source_task")
    robot = load_robot(source.robot_id)
    cfg = PlannerConfig()
    world, mesh, frontier = source_world(recon, robot, cfg)
    rng = np.random.default_rng(seed)
    confs = configure_world(
        source,
        mesh,
        world.grid,
        swept_radius(robot, robot.new_data(), robot.navigation_joints()),
        4 * n,
        rng,
        robot_radius_floor_m=base_radius(robot),
        start_near=source.driven_base,
        height_windows=torso_height_windows(robot, source),
        frontier=frontier,
        approach=source_approaches(source, robot),
    )
    log(f"configure: {len(confs.configurations)} of {4 * n} configurations, failures {confs.failures}")
    planner = TrajectoryPlanner(robot, world, source, cfg)
    plans.mkdir(parents=True, exist_ok=True)
    out: list[Path] = []
    for i, conf in enumerate(confs.configurations):
        res = planner.plan(conf["placement"], conf["start_base"], seed + i)
        if isinstance(res, PlanFailure):
            log(f"plan {i}: {res.cause}")
            continue
        out.append(res.save(plans / f"trajectory_{len(out):03d}.npz"))
        log(f"plan {i}: accepted ({len(out)}/{n})")
        if len(out) == n:
            break
    return out


def held_out_frames(recon: Path, n_frames: int, n: int) -> list[int]:
    """``n`` frames evenly spread over the demo, none of them fused by any camera."""
    with np.load(recon / "scene" / "camera_poses.npz") as z:
        fused = {int(f) for key in z.files if key.startswith("frames") for f in z[key]}
    pool = [k for k in range(n_frames) if k not in fused]
    picks = np.linspace(0, len(pool) - 1, min(n, len(pool))).round().astype(int)
    return [pool[i] for i in picks]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--ground-truth", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/wanda_fidelity"))
    ap.add_argument(
        "--recon", type=Path, default=None, help="an existing reconstruction (scene/, source_task/)"
    )
    ap.add_argument("--reconstruction", default="{}", help="spec.reconstruction fields (JSON)")
    ap.add_argument("--plans", type=Path, default=None)
    ap.add_argument("--trajectories", type=int, default=8)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--held-out", type=int, default=12)
    ap.add_argument("--sheet-rows", type=int, default=6)
    ap.add_argument(
        "--turned",
        type=int,
        default=0,
        help="also render this many navigation states turned in place by 90/180/270 deg (source/turned)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from services.demo.reader import open_bundle
    from services.demo.sim.fidelity import (
        GroundTruthComparer,
        ViewPair,
        demo_path_trajectory,
        turned_trajectory,
    )
    from services.planning.source_task import SourceTask
    from services.planning.trajectory import Trajectory
    from services.reconstruction.compare import ComparisonRow, comparison_sheet
    from services.rendering.image_metrics import ViewStats, ssim_map
    from services.rendering.splats import load_splat_scene
    from services.rendering.trajectory_render import RenderConfig
    from services.robots.model import load_robot
    from services.spec import RenderSpec

    gt_dir = args.ground_truth or args.bundle.with_name(args.bundle.name + ".groundtruth")
    recon = args.recon or reconstruct(args.bundle, json.loads(args.reconstruction), args.work / "recon")
    plans = plan_trajectories(recon, args.trajectories, args.plans or args.work / "plans", args.seed)
    source = SourceTask.load(recon / "source_task")
    robot = load_robot(source.robot_id)
    rs = RenderSpec()
    sizes = {c: rs.image_size(c, robot.spec.head_camera) for c in rs.cameras if c in robot.spec.cameras}
    splats = load_splat_scene(recon / "scene" / "splats.ply")
    with open_bundle(args.bundle) as b:
        n_frames = b.n_frames
        grippers = {a: np.asarray(g, dtype=np.float64) for a, g in b.states.grippers.items()}
        navigation = {
            k for sg in b.manifest.segments if sg.kind == "navigation" for k in range(sg.start, sg.end)
        }
    held = held_out_frames(recon, n_frames, args.held_out)
    worlds: dict[str, list[tuple[Trajectory, list[int]]]] = {
        "source": [
            (t, [int(k) for k in np.linspace(0, t.n_frames - 1, args.frames).round()])
            for t in (Trajectory.load(p) for p in plans)
        ],
        "source/demo_path": [
            (demo_path_trajectory(robot, source, gt_dir, grippers, held), list(range(len(held))))
        ],
    }
    if args.turned > 0:
        nav = [k for k in range(n_frames) if k in navigation]
        at = [nav[int(i)] for i in np.linspace(0, len(nav) - 1, args.turned).round()]
        turned = turned_trajectory(robot, source, gt_dir, grippers, at)
        worlds["source/turned"] = [(turned, list(range(turned.n_frames)))]
    sheets = args.work / "sheets"
    sheets.mkdir(parents=True, exist_ok=True)
    result: dict[str, dict[str, dict[str, Any]]] = {}
    t0 = time.perf_counter()
    with GroundTruthComparer(
        robot,
        splats,
        source,
        gt_dir,
        RenderConfig.for_resolution("policy", sizes, False),
        args.work / "sim",
    ) as gtc:
        for world, items in worlds.items():
            stats = {c: ViewStats() for c in sizes}
            fp_stats = {c: ViewStats() for c in sizes}
            scene_stats = {c: ViewStats() for c in sizes}
            rows: dict[str, list[ComparisonRow]] = {c: [] for c in sizes}
            n_views = sum(len(f) for _, f in items)
            pick = set(
                np.linspace(0, n_views - 1, min(args.sheet_rows, n_views)).round().astype(int).tolist()
            )
            v = 0
            for ti, (traj, frames) in enumerate(items):
                for k in frames:
                    pairs: dict[str, ViewPair] = gtc.compare(traj, k)
                    for c, p in pairs.items():
                        ssim = ssim_map(p.truth_rgb, p.ours_rgb)
                        stats[c].add(
                            p.truth_rgb,
                            p.ours_rgb,
                            p.compared,
                            p.holes,
                            p.truth_depth_m,
                            p.ours_depth_m,
                            ssim,
                        )
                        fp_stats[c].add(p.truth_rgb, p.ours_rgb, p.footprint, p.holes, ssim=ssim)
                        scene_stats[c].add(p.truth_rgb, p.ours_rgb, p.scene, p.holes, ssim=ssim)
                        if v in pick:
                            label = f"{world} t{ti} f{k} {c}"
                            rows[c].append(ComparisonRow(label, p.truth_rgb, p.ours_rgb, p.compared))
                    v += 1
            result[world] = {}
            for c in sizes:
                s = stats[c].summary()
                f = fp_stats[c].summary()
                s.update(
                    {f"footprint_{k}": f[k] for k in ("pixels", "black_fraction", "psnr_db", "psnr_fit_db")}
                )
                w = scene_stats[c].summary()
                s.update({f"scene_{k}": w[k] for k in ("pixels", "hole_fraction", "psnr_fit_db", "ssim")})
                result[world][c] = s
                log(f"{world} {c}: {json.dumps(s)}")
                if rows[c]:
                    name = f"{world.replace('/', '_')}_{c}.png"
                    cv2.imwrite(str(sheets / name), comparison_sheet(rows[c], ("truth", "ours"))[..., ::-1])
    log(f"rendered and compared in {time.perf_counter() - t0:.0f} s; sheets in {sheets}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
