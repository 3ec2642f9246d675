"""Camera poses from recorded joints + odometry (FK, no SLAM) against the simulated demo's ground truth.

The only error sources are wheel-odometry drift and encoder noise, so the bound on each frame's error is
derived from the recorder's noise model (services.demo.sim.sensors.OdometryNoise) and the true path
travelled so far: ~0 at frame 0, growing with distance and rotation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.demo.reader import Bundle, open_bundle
from services.demo.sim.record import ENCODER_NOISE_RAD, load_ground_truth
from services.demo.sim.sensors import OdometryNoise
from services.demo.states import StatesTable
from services.geometry.motion import wrap_angle
from services.reconstruction.camera_poses import (
    ReconstructionInputError,
    base_poses,
    base_trajectory,
    camera_trajectories,
)
from services.robots.kinematics import base_pose_matrix
from services.robots.model import FloatArray, load_robot

N_SIGMA = 4.0  # the run-level odometry scale errors are single draws: allow 4 sigma
ENCODER_POS_M = 1e-3  # encoder noise (2e-4 rad on <= 8 joints of a <= 1 m chain) in camera position
ENCODER_ROT_RAD = 8 * 3 * ENCODER_NOISE_RAD
ODOMETRY = OdometryNoise()  # the noise model the recorder used


def pose_errors(T_est: FloatArray, T_true: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per-frame position error (m) and rotation error (rad) between two (N, 4, 4) pose stacks."""
    pos = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1)
    R = np.einsum("nji,njk->nik", T_est[:, :3, :3], T_true[:, :3, :3])
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return pos, np.arccos(cos)


def drift_bounds(
    base_world: FloatArray, lever_m: FloatArray, cfg: OdometryNoise = ODOMETRY
) -> tuple[FloatArray, FloatArray]:
    """Per-frame upper bounds on camera position (m) and rotation (rad) error from odometry drift.

    ``base_world`` is the true base path (N, 3); ``lever_m`` (N,) the horizontal distance of the camera
    from the base origin (a yaw error moves the camera by yaw * lever). The yaw error is bounded by the
    run's angular scale error on the rotation so far, the per-step noise (a random walk) and the yaw
    bias per metre; the base position error by the linear scale error, its random walk and the yaw
    error integrated along the path.
    """
    step = np.diff(base_world, axis=0)
    dist = np.hypot(step[:, 0], step[:, 1])
    turn = np.abs(wrap_angle(step[:, 2]))
    moving = (dist > 1e-6) | (turn > 1e-6)
    d = np.concatenate([[0.0], np.cumsum(dist)])
    th = np.concatenate([[0.0], np.cumsum(turn)])
    n = np.concatenate([[0], np.cumsum(moving)])
    yaw = (
        N_SIGMA * (cfg.angular_scale_sigma * th + cfg.angular_step_sigma_rad * np.sqrt(n))
        + cfg.yaw_bias_rad_per_m * d
    )
    # a heading error yaw(s) displaces every later step sideways: integrate it along the path
    lateral = np.concatenate([[0.0], np.cumsum(yaw[1:] * dist)])
    pos_base = N_SIGMA * (cfg.linear_scale_sigma * d + cfg.linear_step_sigma_m * np.sqrt(n)) + lateral
    return pos_base + yaw * lever_m + ENCODER_POS_M, yaw + ENCODER_ROT_RAD


@pytest.fixture(scope="module")
def demo(recorded_demo: tuple[Path, Path]) -> tuple[Bundle, dict[str, np.ndarray]]:
    bundle_dir, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    return open_bundle(bundle_dir), gt


def _errors_and_bounds(
    bundle: Bundle, gt: dict[str, np.ndarray]
) -> dict[str, tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
    robot = load_robot(bundle.manifest.robot_id)
    T_odom_cam = camera_trajectories(bundle, robot)
    base_true = gt["base_world"]
    out = {}
    for cam, T in T_odom_cam.items():
        T_true = gt[f"T_world_cam/{cam}"]
        pos, rot = pose_errors(gt["T_world_odom"] @ T, T_true)
        lever = np.hypot(*(T_true[:, :2, 3] - base_true[:, :2]).T)
        pos_bound, rot_bound = drift_bounds(base_true, lever)
        out[cam] = (pos, rot, pos_bound, rot_bound)
    return out


def test_fk_camera_poses_match_ground_truth_within_odometry_drift(demo) -> None:
    bundle, gt = demo
    results = _errors_and_bounds(bundle, gt)
    assert set(results) == {"head", "left_wrist", "right_wrist"}
    for cam, (pos, rot, pos_bound, rot_bound) in results.items():
        print(
            f"{cam}: pos median {np.median(pos) * 100:.2f} cm max {pos.max() * 100:.2f} cm, "
            f"rot median {np.degrees(np.median(rot)):.3f} deg max {np.degrees(rot.max()):.3f} deg, "
            f"frame 0 {pos[0] * 1000:.3f} mm; bound at the end {pos_bound[-1] * 100:.1f} cm"
        )
        assert pos[0] < 1e-3 and rot[0] < np.radians(0.1), cam  # odometry starts exact
        assert np.all(pos <= pos_bound), (cam, np.flatnonzero(pos > pos_bound)[:5])
        assert np.all(rot <= rot_bound), (cam, np.flatnonzero(rot > rot_bound)[:5])
        assert np.median(pos) < 0.08 and pos.max() < 0.25, cam
        assert np.degrees(rot.max()) < 5.0, cam
    # drift grows with the distance travelled: the last frames are worse than the first ones
    pos = results["head"][0]
    assert pos[-10:].mean() > 10 * max(pos[:3].mean(), 1e-4)


def test_shifted_base_pose_breaks_the_bound(demo) -> None:
    """A base pose 3 cm / 1 deg off (e.g. a wrong odometry origin) must fail the drift bound."""
    bundle, gt = demo
    st = bundle.states
    shifted = StatesTable(st.joint_names, st.timestamps, st.base + [0.03, 0.0, np.radians(1.0)], st.joints)
    wrong = Bundle(bundle.root, bundle.manifest, shifted)
    for pos, rot, pos_bound, rot_bound in _errors_and_bounds(wrong, gt).values():
        assert pos[0] > 0.02
        assert np.any(pos > pos_bound) or np.any(rot > rot_bound)


def test_base_poses_and_frame_selection(demo) -> None:
    bundle, gt = demo
    robot = load_robot(bundle.manifest.robot_id)
    frames = [0, 7, bundle.n_frames - 1]
    T = base_poses(bundle, frames)
    x, y, yaw = bundle.states.base[7]
    assert np.allclose(T[1], base_pose_matrix(x, y, yaw))
    assert np.allclose(base_trajectory(bundle.states.base)[frames], T)
    some = camera_trajectories(bundle, robot, frames=frames, cameras=["head"])
    full = camera_trajectories(bundle, robot)
    assert list(some) == ["head"] and np.allclose(some["head"], full["head"][frames])
    # odometry at the true start pose: odom == world there
    assert np.allclose(T[0], np.eye(4))
    assert np.allclose(gt["T_world_odom"] @ T[0], base_pose_matrix(*gt["base_world"][0]), atol=1e-9)


def test_wrong_inputs_raise_typed_errors(demo) -> None:
    bundle, _ = demo
    with pytest.raises(ReconstructionInputError, match="recorded on robot"):
        camera_trajectories(bundle, load_robot("tiago"))
    robot = load_robot(bundle.manifest.robot_id)
    with pytest.raises(ReconstructionInputError, match="no camera"):
        camera_trajectories(bundle, robot, cameras=["nose"])
    with pytest.raises(ReconstructionInputError, match="frames must lie"):
        camera_trajectories(bundle, robot, frames=[bundle.n_frames])
