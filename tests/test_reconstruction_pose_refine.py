"""Planar (SE(2)) frame-to-model ICP against odometry drift (services/reconstruction/pose_refine.py).

Synthetic: the analytic room of tests/test_reconstruction_tsdf.py fused into a TSDF, a frame registered
from a pose with a known planar offset; a single wall (free along itself) and a bare floor (nothing
planar to see). Recorded: the drop_trash demo's head-camera poses against the simulator's ground truth
before and after refinement (the mesh is checked in tests/test_reconstruction_background.py), and, marked
slow, the bimanual_box demo.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from services.demo.reader import open_bundle
from services.demo.sim.record import load_ground_truth
from services.reconstruction.background import BackgroundConfig, BackgroundResult, fuse_background
from services.reconstruction.camera_poses import camera_trajectories
from services.reconstruction.pose_refine import (
    DriftCorrector,
    PlanarFit,
    PoseRefineConfig,
    PoseRefineError,
    TSDFSurface,
    depth_points,
    register_planar,
    se2_matrix,
    se2_params,
)
from services.reconstruction.tsdf import TSDFVolume
from services.robots.model import load_robot
from tests.test_reconstruction_tsdf import H, K, W, camera_poses, fuse, look_at, render

F = NDArray[np.float64]

# Offset of the "odometry" from the truth, applied in the odom frame: T_true = C_ERR @ T_odometry.
C_ERR = se2_matrix(0.03, -0.02, np.radians(1.5))
# Clean synthetic depth has no stereo-quantisation noise floor on its normals, so directions as weakly
# observable as a yaw about the camera (~0.02) are trusted here; the default (0.03) is for real depth.
CLEAN = PoseRefineConfig(min_eigenvalue=0.01)


def _register(
    model: TSDFSurface, T_true: F, depth: NDArray[np.float32], cfg: PoseRefineConfig, C_err: F = C_ERR
) -> tuple[F, F, PlanarFit]:
    """Register ``depth`` seen from ``T_true`` but posed at the drifted ``inv(C_err) @ T_true``."""
    T_odo = np.linalg.inv(C_err) @ T_true
    p_cam = depth_points(depth, K, None, cfg.pixel_stride, cfg.max_depth_m)
    fit = register_planar(
        p_cam @ T_odo[:3, :3].T + T_odo[:3, 3], model, None, cfg, cfg.depth_sigma(p_cam[:, 2]), T_odo[:2, 3]
    )
    return T_odo, fit.C @ T_odo, fit


@pytest.fixture(scope="module")
def room_model() -> TSDFSurface:
    return TSDFSurface(fuse(camera_poses(), voxel_m=0.02))


VIEWS = [  # (eye, target) at head height, into the room's corners
    ([1.1, 0.8, 1.3], [2.4, 1.9, 0.6]),
    ([0.5, 0.5, 1.3], [3.0, 2.4, 1.0]),
    ([1.5, 0.4, 1.3], [3.0, 2.4, 0.7]),
]


@pytest.mark.parametrize("eye, target", VIEWS)
def test_planar_icp_recovers_a_known_offset(
    room_model: TSDFSurface, eye: list[float], target: list[float]
) -> None:
    T_true = look_at(np.array(eye), np.array(target))
    depth, _, _ = render(T_true)
    depth = depth + np.random.default_rng(0).normal(0.0, 0.003, depth.shape).astype(np.float32)
    T_odo, T_refined, fit = _register(room_model, T_true, depth, CLEAN)
    assert fit.accepted and fit.constrained == 3, fit
    err_m = np.linalg.norm(T_refined[:3, 3] - T_true[:3, 3])
    yaw_err_deg = np.degrees(se2_params(fit.C @ np.linalg.inv(C_ERR))[2])
    # measured 0.1 mm / 0.01 deg from 1.2 cm / 1.5 deg off
    assert err_m < 0.002 and abs(yaw_err_deg) < 0.05
    assert np.allclose(T_refined[2], T_true[2], atol=1e-9)  # planar: height and tilt untouched
    # the bound has teeth: the drifted pose fails it
    assert np.linalg.norm(T_odo[:3, 3] - T_true[:3, 3]) > 0.01


def test_planar_icp_refuses_an_unmatched_or_non_planar_input(room_model: TSDFSurface) -> None:
    T_true = look_at(np.array([1.1, 0.8, 1.3]), np.array([2.4, 1.9, 0.6]))
    depth, _, _ = render(T_true)
    far = T_true.copy()
    far[:3, 3] += [0.0, 0.0, 5.0]  # the points land outside everything the model observed
    _, _, fit = _register(room_model, far, depth, CLEAN)
    assert not fit.accepted and fit.reason == "too_few_points"
    assert np.array_equal(fit.C, np.eye(4))
    with pytest.raises(PoseRefineError, match="planar"):
        register_planar(np.zeros((10, 3)), room_model, C_init=np.diag([1.0, 1.0, -1.0, 1.0]))


# ---- a single wall x = WALL_X (normal -x towards the cameras), optionally with the floor z = 0 ----------
WALL_X = 2.0


def _planes_depth(T_world_cam: F, wall: bool, floor: bool) -> NDArray[np.float32]:
    """Exact z-depth of the wall and/or floor planes (0 = no hit) for the synthetic pinhole ``K``."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    d = rays @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    t = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if wall:
            t = np.where(d[:, 0] > 1e-9, np.minimum(t, (WALL_X - o[0]) / d[:, 0]), t)
        if floor:
            t = np.where(d[:, 2] < -1e-9, np.minimum(t, -o[2] / d[:, 2]), t)
    return np.where(np.isfinite(t), t, 0.0).reshape(H, W).astype(np.float32)  # unit-z rays: t is z-depth


def _plane_model(wall: bool, floor: bool, targets: list[list[float]]) -> TSDFSurface:
    vol = TSDFVolume([-0.5, -2.5, -0.3], [WALL_X + 0.3, 2.5, 2.6], voxel_m=0.02)
    for target in targets:
        T = look_at(np.array([0.2, 0.0, 1.3]), np.array(target))
        vol.integrate(_planes_depth(T, wall, floor), np.zeros((H, W, 3), np.uint8), K, T)
    return TSDFSurface(vol)


def test_single_wall_fixes_only_the_observable_directions() -> None:
    """A plane is ill-conditioned in-plane: the correction must not slide along the wall."""
    model = _plane_model(True, False, [[WALL_X, y, 1.2] for y in (-0.6, -0.2, 0.2, 0.6)])
    T_true = look_at(np.array([0.3, 0.1, 1.3]), np.array([WALL_X, 0.4, 1.1]))
    C_err = se2_matrix(0.03, 0.05, np.radians(1.0))  # 3 cm across, 5 cm along the wall, 1 deg
    T_odo, T_refined, fit = _register(model, T_true, _planes_depth(T_true, True, False), CLEAN, C_err)
    assert fit.accepted and fit.constrained == 2, fit
    # across the wall and the yaw are recovered ...
    assert abs(T_refined[0, 3] - T_true[0, 3]) < 0.002
    assert abs(np.degrees(se2_params(fit.C @ np.linalg.inv(C_err))[2])) < 0.05
    # ... along it the camera stays where odometry put it (no drift), which is still 5+ cm off the truth
    assert abs(T_refined[1, 3] - T_odo[1, 3]) < 0.001
    assert abs(T_refined[1, 3] - T_true[1, 3]) > 0.04


def test_bare_floor_is_refused_and_the_corrector_keeps_its_correction() -> None:
    model = _plane_model(True, True, [[WALL_X, y, 0.9] for y in (-0.6, 0.0, 0.6)])
    cfg = PoseRefineConfig(min_eigenvalue=0.01, pixel_stride=2, max_step_m=0.015)
    corrector = DriftCorrector(cfg)
    T_wall = look_at(np.array([0.3, 0.1, 1.3]), np.array([WALL_X, 0.2, 0.9]))
    C_small = se2_matrix(0.01, 0.0, np.radians(0.3))
    C1 = corrector.correct(_planes_depth(T_wall, True, True), K, np.linalg.inv(C_small) @ T_wall, model)
    assert corrector.refined == 1 and corrector.partial == 1  # the wall leaves y free
    assert abs(np.degrees(se2_params(C1 @ np.linalg.inv(C_small))[2])) < 0.05
    # looking straight down: only the floor, which constrains no planar direction
    T_floor = look_at(np.array([0.3, 0.1, 1.3]), np.array([0.35, 0.1, 0.0]))
    depth_floor = _planes_depth(T_floor, False, True)
    assert (depth_floor > 0).mean() > 0.99
    C2 = corrector.correct(depth_floor, K, T_floor, model)
    assert np.array_equal(C2, C1) and corrector.reasons == {"too_few_points": 1}
    # a correction that would jump by more than max_step_m versus the previous one is refused too
    C3 = corrector.correct(_planes_depth(T_wall, True, True), K, se2_matrix(-0.03, 0.0, 0.0) @ T_wall, model)
    assert np.array_equal(C3, C1) and corrector.reasons == {"too_few_points": 1, "large_step": 1}
    report = corrector.report()
    assert report["frames_refined"] == 1 and report["frames_rejected"] == 2
    assert set(report) >= {"correction_cm_mean", "correction_cm_max", "correction_deg_max", "icp_s"}


# ---- recorded demos -----------------------------------------------------------------------------------


def _camera_errors(result: BackgroundResult, T_odom_cam_raw: F, gt: dict[str, F]) -> tuple[F, F]:
    """Head-camera position errors (metres) against ground truth, refined and raw, per fused frame."""
    p_world_cam = gt["T_world_cam/head"][result.frames][:, :3, 3]

    def error(T_odom_cam: F) -> F:
        return np.asarray(np.linalg.norm((gt["T_world_odom"] @ T_odom_cam)[:, :3, 3] - p_world_cam, axis=1))

    return error(result.T_odom_cam), error(T_odom_cam_raw)


def _refine_demo(bundle_dir: Path, gt_dir: Path) -> tuple[BackgroundResult, F, F, F]:
    _, gt = load_ground_truth(gt_dir)
    with open_bundle(bundle_dir) as bundle:
        robot = load_robot(bundle.manifest.robot_id)
        result = fuse_background(bundle, robot, BackgroundConfig(frame_stride=4))
        raw = camera_trajectories(bundle, robot, frames=result.frames, cameras=[bundle.manifest.head_camera])
    T_odom_cam_raw = raw[bundle.manifest.head_camera]
    refined_err, raw_err = _camera_errors(result, T_odom_cam_raw, gt)
    cm = [np.round(np.percentile(e, [50, 90, 100]) * 100, 2) for e in (raw_err, refined_err)]
    print(
        f"\nhead camera error cm (median/p90/max): odometry {cm[0]}, refined {cm[1]}; "
        f"{result.report['pose_refine']}"
    )
    return result, T_odom_cam_raw, refined_err, raw_err


def test_refinement_reduces_the_recorded_camera_pose_error(recorded_demo: tuple[Path, Path]) -> None:
    result, T_odom_cam_raw, refined, raw = _refine_demo(*recorded_demo)
    # planar corrections: camera heights and tilts are those of odometry + FK
    assert np.allclose(result.T_odom_cam[:, 2], T_odom_cam_raw[:, 2], atol=1e-9)
    # measured 0.52 / 1.36 / 1.96 cm (median / p90 / max) refined, from 5.80 / 9.88 / 13.93 cm
    assert np.median(refined) <= 0.015
    assert np.percentile(refined, 90) <= 0.035
    assert refined.max() <= 0.05
    assert refined[0] < 0.001  # frame 0 seeds the model and is not moved
    # the bounds have teeth: the odometry poses fail them
    assert np.median(raw) > 0.03 and np.median(refined) < 0.3 * np.median(raw)
    rep = result.report["pose_refine"]
    assert rep["frames_refined"] + rep["frames_rejected"] == len(result.frames) - 1
    assert rep["frames_refined"] >= 0.8 * (len(result.frames) - 1)
    # measured 0.8-1.4 s for 80 frames (320x200) on one loaded core
    assert rep["icp_s"] <= 0.1 * len(result.frames)


@pytest.mark.slow
def test_refinement_on_the_bimanual_demo(tmp_path: Path) -> None:
    from services.demo.sim.record import RecordConfig, record_demo

    cfg = RecordConfig(
        task="bimanual_box",
        fps=10.0,
        head_resolution=(320, 200),
        wrist_resolution=(160, 96),
        workers=2,
        mask_cameras=("head", "left_wrist", "right_wrist"),
    )
    summary = record_demo(cfg, tmp_path / "bundle")
    _, _, refined, raw = _refine_demo(tmp_path / "bundle", Path(summary["ground_truth"]))
    # measured 3.30 / 6.99 / 8.09 cm refined, from 8.39 / 16.65 / 18.81 cm; the carried box hides most
    # of the view during the turn to the dining table, whose drift stays uncorrected
    assert np.median(refined) <= 0.05 and np.percentile(refined, 90) <= 0.10 and refined.max() <= 0.12
    assert np.median(refined) < 0.6 * np.median(raw)
