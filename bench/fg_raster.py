"""Foreground render cost by backend: pybullet's EGL renderer vs the numba CPU rasterizer.

Usage: ``python bench/fg_raster.py [--repeats 10] [--png out/screenshots/fg_numba_vs_pybullet.png]``.
tiago_dual with a 10 cm box 0.6 m ahead of each camera, two postures (arms carried; both hands reaching
in front of the head), every render camera at 448x448 (the policy's 224x224 supersampled twice) and
224x224. Per backend, camera and size: milliseconds per render (min and median of ``--repeats`` after
a warm-up), and per 3-camera step at 448x448. The PNG shows, per view, pybullet and numba side by side:
colour on top, depth below. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REACH_BOTH = [0.024, 0.944, -1.086, 1.962, 2.143, 2.094, 1.068, 0.8, 0.812, -0.997, 1.88, 2.125, -1.125]
REACH_BOTH += [-1.038, 0.742, -0.051, -0.631]
BASE = np.array([0.3, -0.2, 0.4])


def _box() -> trimesh.Trimesh:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.visual.vertex_colors = np.tile([220, 30, 30, 255], (len(box.vertices), 1)).astype(np.uint8)
    return box


def _depth_image(depth: np.ndarray, far: float = 1.5) -> np.ndarray:
    d = np.where(np.isfinite(depth), np.clip(depth / far, 0.0, 1.0), 1.0)
    return cv2.applyColorMap(np.round(255 * (1.0 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--png", type=Path, default=Path("out/screenshots/fg_numba_vs_pybullet.png"))
    args = ap.parse_args()

    from services.rendering.cameras import render_camera
    from services.rendering.foreground import DEFAULT_LIGHT, PybulletForegroundRenderer
    from services.rendering.foreground_numba import NumbaForegroundRenderer
    from services.robots.kinematics import camera_pose
    from services.robots.model import load_robot

    robot = load_robot("tiago_dual")
    data = robot.new_data()
    cams = list(robot.spec.cameras)
    postures = {"carried": robot.carried_joints(), "reach_both": np.asarray(REACH_BOTH)}
    shots = [("reach_both", "head"), ("carried", "right_wrist")]

    def pose(r: Any, posture: str, camera: str) -> np.ndarray:
        joints = postures[posture]
        T_world_cam = camera_pose(robot, data, robot.q(BASE, joints), camera)
        T_box = T_world_cam.copy()
        T_box[:3, 3] += 0.6 * T_world_cam[:3, 2]
        r.set_state(BASE, dict(zip(robot.joint_names, joints, strict=True)), {"right": 0.3}, {"box": T_box})
        return T_world_cam

    def measure(r: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for size in (448, 224):
            for camera in cams:
                cam = render_camera(camera, robot.camera(camera), size, size)
                ms = []
                for posture in postures:
                    T = pose(r, posture, camera)
                    r.render(cam, T, DEFAULT_LIGHT)  # warm-up (EGL context, numba compilation)
                    for _ in range(args.repeats):
                        t0 = time.perf_counter()
                        r.render(cam, T, DEFAULT_LIGHT)
                        ms.append((time.perf_counter() - t0) * 1e3)
                out[f"{camera}_{size}"] = {
                    "min_ms": round(min(ms), 2),
                    "median_ms": round(float(np.median(ms)), 2),
                }
        out["step_448_median_ms"] = round(sum(out[f"{c}_448"]["median_ms"] for c in cams), 1)
        return out

    def shoot(r: Any) -> list[tuple[np.ndarray, np.ndarray]]:
        images = []
        for posture, camera in shots:
            cam = render_camera(camera, robot.camera(camera), 448, 448)
            f = r.render(cam, pose(r, posture, camera), DEFAULT_LIGHT)
            images.append((f.rgb, f.depth))
        return images

    res: dict[str, Any] = {"robot": robot.id, "repeats": args.repeats, "cameras": cams}
    t0 = time.perf_counter()
    with PybulletForegroundRenderer(robot, {"box": _box()}) as pb:
        res["pybullet_setup_s"] = round(time.perf_counter() - t0, 2)
        res["pybullet"] = measure(pb)
        shipped = shoot(pb)
    t0 = time.perf_counter()
    nb = NumbaForegroundRenderer(robot, {"box": _box()})
    res["numba_setup_s"] = round(time.perf_counter() - t0, 2)
    res["numba"] = measure(nb)
    ours = shoot(nb)
    res["speedup_step_448"] = round(
        res["pybullet"]["step_448_median_ms"] / res["numba"]["step_448_median_ms"], 1
    )

    rows = []
    for k in range(len(shots)):
        rows.append(np.concatenate([im[k][0][..., ::-1] for im in (shipped, ours)], axis=1))
        rows.append(np.concatenate([_depth_image(im[k][1]) for im in (shipped, ours)], axis=1))
    sheet = np.concatenate(rows, axis=0)
    for c, title in enumerate(("pybullet", "numba")):
        cv2.putText(sheet, title, (448 * c + 8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
    args.png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.png), sheet)
    res["png"] = str(args.png)
    for backend in ("pybullet", "numba"):
        for key, v in res[backend].items():
            print(f"{backend:8s} {key:20s} {v}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
