"""Reconstruction benchmark: accuracy against the simulator's ground truth, wall time and peak memory.

For each task (default ``drop_trash`` and ``bimanual_box``) a demo is recorded with the recorder's
defaults (30 fps, head 640x400, wrists 400x240, masks in every camera; reused from ``--demos`` when
present), then reconstructed in a fresh process (so peak RSS is the reconstruction's alone) with the
pipeline defaults of the ``reconstruct`` stage: background (drift-corrected TSDF mesh + splats, held-out
head views rendered) and objects (tracked in the drift-corrected frame).

Figures per task:
* ``bg_median_cm`` / ``bg_p90_cm``: distance of scene-mesh vertices to the true scene surface;
* ``obj_trans_median_cm`` / ``obj_rot_median_deg`` (and ``_max``): object motion errors over every contact
  frame (:func:`services.reconstruction.objects.object_pose_errors`; symmetric objects: axis only);
* ``obj_chamfer_mm``: symmetric Chamfer distance of each object mesh's shape to the complete true mesh
  (mean over objects with a true mesh): the mesh placed at its first tracked pose, then rigidly aligned
  to the true mesh at the true pose by ICP, so the figure is the shape's; the offset that alignment
  removed is ``obj_placement_cm`` (the world placement error: tracking plus residual odometry drift),
  and each object's ``chamfer_placed_mm`` is the figure without alignment. The true mesh includes
  surfaces no camera saw (a can's bottom): ``obj_chamfer_observed_mm`` restricts the true side to what
  the cameras observed and ``obj_accuracy_mm`` gives the one-sided estimate -> truth mean;
* ``psnr_db``: median PSNR of the splats rendered at the held-out head views vs the recorded RGB over
  scene pixels (robot and objects masked);
* ``wall_s``, ``peak_rss_mb``, ``demo_s`` (the demo's duration).

Last line: one JSON object keyed by task name.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def record(task: str, demos: Path, fps: float, head: list[int], wrist: list[int]) -> Path:
    bundle = demos / task
    if (bundle / "manifest.json").exists() and (demos / f"{task}.groundtruth" / "ground_truth.json").exists():
        log(f"{task}: reusing {bundle}")
        return bundle
    log(f"{task}: recording at {fps} fps, head {head}, wrists {wrist}")
    cmd = [
        sys.executable,
        "-m",
        "wanda",
        "demo",
        "record",
        "--task",
        task,
        "--out",
        str(bundle),
        "--overwrite",
        "--fps",
        str(fps),
        "--head-resolution",
        *map(str, head),
        "--wrist-resolution",
        *map(str, wrist),
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return bundle


def _surface_samples(mesh: Any, n: int, seed: int) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


def measure(bundle_dir: Path) -> dict[str, Any]:
    import trimesh

    from services.demo.reader import open_bundle
    from services.demo.sim.record import load_ground_truth
    from services.reconstruction.icp import estimate_normals, point_to_plane_icp
    from services.reconstruction.metrics import mesh_surface_distance
    from services.reconstruction.object_metrics import (
        chamfer_distance,
        nearest_distances,
        object_pose_errors,
        observed_points,
    )
    from services.reconstruction.objects import reconstruct_objects
    from services.reconstruction.scene import reconstruct_scene
    from services.reconstruction.self_mask import intrinsics_matrix
    from services.robots.model import load_robot

    gt_dir = bundle_dir.with_name(bundle_dir.name + ".groundtruth")
    _, gt = load_ground_truth(gt_dir)
    T_world_odom = gt["T_world_odom"]
    with open_bundle(bundle_dir) as bundle:
        robot = load_robot(bundle.manifest.robot_id)
        t0 = time.perf_counter()
        scene = reconstruct_scene(
            bundle, robot, progress=lambda m: log(f"  {time.perf_counter() - t0:6.1f}s {m}")
        )
        log(f"  {time.perf_counter() - t0:6.1f}s tracking objects")
        tracks = reconstruct_objects(bundle, robot, odom_correction=scene.drift)
        wall = time.perf_counter() - t0
        log(f"  {wall:6.1f}s done")

        true_scene = trimesh.load(gt_dir / "scene.glb", force="mesh")
        assert isinstance(true_scene, trimesh.Trimesh)
        mesh = scene.background.mesh.copy()
        mesh.apply_transform(T_world_odom)
        rng = np.random.default_rng(0)
        pts = mesh.vertices[rng.choice(len(mesh.vertices), min(20_000, len(mesh.vertices)), replace=False)]
        bg = mesh_surface_distance(pts, true_scene.triangles)

        trans, rot, chamfer, chamfer_obs, accuracy, placement = [], [], [], [], [], []
        per_object = []
        for t in tracks:
            axis = (0.0, 0.0, 1.0) if t.symmetric else None
            T_world_obj = T_world_odom @ t.T_odom_obj
            T_true = gt[f"T_world_obj/{t.name}"][t.frames]
            e = object_pose_errors(T_world_obj, T_true, t.mesh.vertices, axis)
            trans.append(e.translation_m)
            rot.append(e.rotation_deg)
            row: dict[str, Any] = {
                "object": f"{t.name}/seg{t.segment_index}",
                "trans_median_mm": round(float(np.median(e.translation_m)) * 1e3, 2),
                "trans_max_mm": round(float(e.translation_m.max()) * 1e3, 2),
                "rot_median_deg": round(float(np.median(e.rotation_deg)), 3),
            }
            true_mesh_path = gt_dir / "objects" / f"{t.name}.glb"
            if true_mesh_path.exists() and len(t.mesh.faces):
                true_mesh = trimesh.load(true_mesh_path, force="mesh")
                true_pts = _surface_samples(true_mesh, 20_000, 1)
                true_pts = true_pts @ T_true[0, :3, :3].T + T_true[0, :3, 3]
                est_pts = _surface_samples(t.mesh, 20_000, 2)
                est_pts = est_pts @ T_world_obj[0, :3, :3].T + T_world_obj[0, :3, 3]
                seen = np.zeros(len(true_pts), dtype=bool)
                for cam, info in bundle.manifest.cameras.items():
                    T_cams = gt.get(f"T_world_cam/{cam}")
                    if T_cams is None or not bundle.has_depth(cam):
                        continue
                    K = intrinsics_matrix(info)
                    # the object moves: bring its true surface along to each frame
                    for i in range(0, len(t.frames), 3):
                        k = int(t.frames[i])
                        T_rel = T_true[i] @ np.linalg.inv(T_true[0])
                        p = true_pts @ T_rel[:3, :3].T + T_rel[:3, 3]
                        seen |= observed_points(p, bundle.depth_m(cam, k), K, T_cams[k])
                # placement (the world pose at the first frame) is the tracking's and the drift correction's
                # error; the mesh's own is its shape: align it rigidly to the truth before comparing
                fit = point_to_plane_icp(
                    est_pts,
                    true_pts,
                    estimate_normals(true_pts),
                    max_correspondence_m=0.08,
                    min_correspondence_m=0.005,
                    inlier_m=0.005,
                )
                aligned = est_pts @ fit.T_target_source[:3, :3].T + fit.T_target_source[:3, 3]
                placement.append(float(np.linalg.norm(aligned.mean(axis=0) - est_pts.mean(axis=0))))
                chamfer.append(chamfer_distance(aligned, true_pts))
                accuracy.append(float(nearest_distances(aligned, true_pts).mean()))
                if seen.any():
                    chamfer_obs.append(chamfer_distance(aligned, true_pts[seen]))
                row.update(
                    chamfer_mm=round(chamfer[-1] * 1e3, 2),
                    chamfer_placed_mm=round(chamfer_distance(est_pts, true_pts) * 1e3, 2),
                    placement_cm=round(placement[-1] * 100, 2),
                    observed_fraction=round(float(seen.mean()), 3),
                )
            per_object.append(row)
        all_trans = np.concatenate(trans) if trans else np.array([np.nan])
        all_rot = np.concatenate(rot) if rot else np.array([np.nan])

        def mean_mm(values: list[float]) -> float | None:
            return round(float(np.mean(values)) * 1e3, 2) if values else None

        return {
            "bg_median_cm": round(float(np.median(bg)) * 100, 2),
            "bg_p90_cm": round(float(np.percentile(bg, 90)) * 100, 2),
            "obj_trans_median_cm": round(float(np.median(all_trans)) * 100, 3),
            "obj_trans_max_cm": round(float(np.max(all_trans)) * 100, 3),
            "obj_rot_median_deg": round(float(np.median(all_rot)), 3),
            "obj_rot_max_deg": round(float(np.max(all_rot)), 3),
            "obj_chamfer_mm": mean_mm(chamfer),
            "obj_chamfer_observed_mm": mean_mm(chamfer_obs),
            "obj_accuracy_mm": mean_mm(accuracy),
            "obj_placement_cm": round(float(np.mean(placement)) * 100, 2) if placement else None,
            "psnr_db": scene.report["held_out"]["psnr_db_median"],
            "wall_s": round(wall, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "demo_s": round(bundle.n_frames / bundle.manifest.fps, 1),
            "frames": bundle.n_frames,
            "objects": per_object,
            "pose_refine": scene.report["background"].get("pose_refine"),
            "timings_s": scene.report["timings_s"],
            "splats": scene.report["splats"]["count"],
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="drop_trash,bimanual_box")
    ap.add_argument("--demos", type=Path, default=Path("out/bench_demos"), help="recordings (reused)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--head-resolution", type=int, nargs=2, default=[640, 400])
    ap.add_argument("--wrist-resolution", type=int, nargs=2, default=[400, 240])
    ap.add_argument("--measure", type=Path, help=argparse.SUPPRESS)  # internal: one bundle, this process
    args = ap.parse_args()
    if args.measure is not None:
        print(json.dumps(measure(args.measure)))
        return
    results = {}
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        bundle = record(task, args.demos, args.fps, args.head_resolution, args.wrist_resolution)
        log(f"{task}: reconstructing")
        run = subprocess.run(
            [sys.executable, "-m", "bench.reconstruction", "--measure", str(bundle)],
            check=True,
            stdout=subprocess.PIPE,
            text=True,
        )
        results[task] = json.loads(run.stdout.strip().splitlines()[-1])
        log(f"{task}: {json.dumps(results[task])}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
