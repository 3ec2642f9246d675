"""Metric registration of pose-free reconstructions against ground-truth similarities and FK trajectories.

Every test builds the truth first (a similarity ``T_fk_pred``, an FK camera trajectory) and maps it into
an arbitrary "predicted" frame, then checks that the registration recovers the truth to a stated bound.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from services.reconstruction.registration import (
    RegistrationError,
    Similarity,
    apply_to_poses,
    camera_height_registration,
    gravity_up_in_frame,
    robust_similarity,
    rotation_from_orientations,
    umeyama,
)
from services.robots.model import FloatArray

CAMERA_HEIGHT_M = 1.1
# OpenCV camera looking along base +x: cam x = -base y, cam y = -base z, cam z = base x.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

scales = st.floats(0.1, 10.0)
quaternions = st.tuples(*[st.floats(-1.0, 1.0)] * 4)
translations = st.tuples(*[st.floats(-10.0, 10.0)] * 3)
seeds = st.integers(0, 2**31 - 1)


def rotation_from_quaternion(q: tuple[float, ...]) -> FloatArray:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_similarity(s: float, q: tuple[float, ...], t: tuple[float, ...]) -> Similarity:
    assume(np.linalg.norm(q) > 0.2)
    return Similarity(s, rotation_from_quaternion(q), np.asarray(t, dtype=np.float64))


def rotation_error_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rot_z(a: FloatArray) -> FloatArray:
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(a: FloatArray) -> FloatArray:
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def head_camera_trajectory(n: int = 120, lateral_m: float = 0.8) -> FloatArray:
    """``T_fk_cam`` (n, 4, 4): an S-shaped drive, OpenCV head camera at a constant 1.1 m, small pitch/yaw.

    The camera sits on the head's pan/tilt axes, so head motion changes its orientation, not its height.
    ``lateral_m=0`` gives a straight drive.
    """
    u = np.linspace(0.0, 1.0, n)
    x, y = 4.0 * u, lateral_m * np.sin(2.0 * np.pi * u)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    head_yaw = 0.2 * np.sin(3.0 * np.pi * u)
    head_pitch = 0.35 + 0.1 * np.sin(5.0 * np.pi * u)  # looking slightly down
    T = np.tile(np.eye(4), (n, 1, 1))
    R_odom_base = rot_z(yaw)
    T[:, :3, :3] = R_odom_base @ rot_z(head_yaw) @ rot_y(head_pitch) @ R_BASE_OPTICAL
    T[:, :3, 3] = np.stack([x, y, np.zeros(n)], -1) + R_odom_base @ np.array([0.15, 0.0, CAMERA_HEIGHT_M])
    return T


def predicted_view(
    T_fk_cam: FloatArray,
    T_fk_pred: Similarity,
    rng: np.random.Generator,
    noise_m: float,
    outlier_ratio: float,
) -> tuple[FloatArray, np.ndarray]:
    """The trajectory as a pose-free reconstruction sees it: in frame ``pred``, noisy, with gross outliers.

    Noise and outlier displacements are metric (applied before mapping into ``pred``).
    """
    T = T_fk_cam.copy()
    n = len(T)
    T[:, :3, 3] += rng.normal(0.0, noise_m, (n, 3))
    is_out = np.zeros(n, dtype=bool)
    is_out[rng.choice(n, int(round(outlier_ratio * n)), replace=False)] = True
    d = rng.normal(size=(is_out.sum(), 3))
    T[is_out, :3, 3] += (
        d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.3, 1.0, (is_out.sum(), 1))
    )
    return apply_to_poses(T_fk_pred.inverse(), T), is_out


def trajectory_errors(T_est: FloatArray, T_true: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per-frame camera height error and position error (m)."""
    return np.abs(T_est[:, 2, 3] - T_true[:, 2, 3]), np.linalg.norm(
        T_est[:, :3, 3] - T_true[:, :3, 3], axis=1
    )


# --- closed form -------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(scales, quaternions, translations, seeds, st.integers(4, 40), st.booleans())
def test_umeyama_recovers_random_similarity(s, q, t, seed, n, planar):
    truth = random_similarity(s, q, t)
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * rng.uniform(0.5, 5.0, 3)
    if planar:  # the usual camera trajectory: a level drive
        src[:, 2] = 0.0
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(sv[1] > 0.05 * sv[0])
    est = umeyama(src, truth.apply(src))
    assert abs(est.s - s) <= 1e-6 * s
    assert np.max(np.abs(est.R - truth.R)) <= 1e-6
    assert np.linalg.norm(est.t - truth.t) <= 1e-6 * (1.0 + np.linalg.norm(truth.t))
    assert np.linalg.det(est.R) == pytest.approx(1.0)


@settings(max_examples=20, deadline=None)
@given(scales, quaternions, translations, seeds)
def test_similarity_matrix_and_inverse_agree(s, q, t, seed):
    sim = random_similarity(s, q, t)
    p = np.random.default_rng(seed).normal(size=(10, 3))
    homogeneous = np.c_[p, np.ones(10)] @ sim.matrix().T
    np.testing.assert_allclose(homogeneous[:, :3], sim.apply(p), atol=1e-9 * (1 + s + np.linalg.norm(t)))
    np.testing.assert_allclose(sim.inverse().apply(sim.apply(p)), p, atol=1e-9 * (1 + np.linalg.norm(t)) / s)
    np.testing.assert_allclose(sim.inverse().matrix(), np.linalg.inv(sim.matrix()), atol=1e-9 * (1 + 1 / s))


def test_umeyama_never_returns_a_reflection():
    src = np.random.default_rng(1).normal(size=(20, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])
    est = umeyama(src, mirrored)
    assert np.linalg.det(est.R) == pytest.approx(1.0)


def test_rigid_fit_keeps_unit_scale():
    src = np.random.default_rng(2).normal(size=(20, 3))
    est = umeyama(src, 3.0 * src, with_scale=False)
    assert est.s == 1.0
    np.testing.assert_allclose(est.R, np.eye(3), atol=1e-12)


# --- robust ------------------------------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(scales, quaternions, translations, seeds)
def test_robust_similarity_rejects_30_percent_gross_outliers(s, q, t, seed):
    truth = random_similarity(s, q, t)
    rng = np.random.default_rng(seed)
    n = 60
    src = rng.uniform(-1.0, 1.0, (n, 3)) * np.array([3.0, 2.0, 1.0]) / s  # dst spans ~6 x 4 x 2 m
    dst = truth.apply(src) + rng.normal(0.0, 1e-3, (n, 3))
    is_out = np.zeros(n, dtype=bool)
    is_out[rng.choice(n, 18, replace=False)] = True
    d = rng.normal(size=(18, 3))
    dst[is_out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.3, 2.0, (18, 1))
    est, inliers = robust_similarity(src, dst, inlier_m=0.02, seed=seed % 1000)
    np.testing.assert_array_equal(inliers, ~is_out)
    assert abs(est.s - s) <= 2e-3 * s
    assert rotation_error_deg(est.R, truth.R) < 0.1
    p_true = truth.apply(src)
    assert np.max(np.linalg.norm(est.apply(src) - p_true, axis=1)) < 3e-3  # metres, every point


def test_plain_umeyama_is_wrecked_by_the_same_outliers():
    """Why RANSAC: the least-squares fit on the contaminated set misses by decimetres."""
    rng = np.random.default_rng(3)
    src = rng.uniform(-1.0, 1.0, (60, 3))
    dst = src.copy()
    dst[:18] += rng.uniform(0.5, 2.0, (18, 3))
    assert np.max(np.linalg.norm(umeyama(src, dst).apply(src[18:]) - dst[18:], axis=1)) > 0.1


def test_degenerate_inputs_raise_typed_errors():
    line = np.outer(np.linspace(0.0, 1.0, 10), [1.0, 2.0, 3.0])
    with pytest.raises(RegistrationError, match="collinear"):
        umeyama(line, 2.0 * line)
    with pytest.raises(RegistrationError, match="collinear"):
        robust_similarity(line, 2.0 * line)
    with pytest.raises(RegistrationError, match="at least 3"):
        umeyama(np.eye(3)[:2], np.eye(3)[:2])
    with pytest.raises(RegistrationError, match="coincide"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)))
    with pytest.raises(RegistrationError, match="pair up"):
        umeyama(np.eye(3), np.eye(4)[:, :3])
    rng = np.random.default_rng(4)
    with pytest.raises(RegistrationError, match="no consensus"):
        robust_similarity(rng.normal(size=(40, 3)), rng.normal(size=(40, 3)), inlier_m=0.01)
    assert issubclass(RegistrationError, ValueError)


# --- camera-height registration ----------------------------------------------------------------------


@settings(max_examples=8, deadline=None)
@given(scales, quaternions, translations, seeds)
def test_s_drive_registers_to_fk_heights_and_positions(s, q, t, seed):
    T_fk_cam = head_camera_trajectory()
    truth = random_similarity(s, q, t)
    rng = np.random.default_rng(seed)
    T_fk_measured = T_fk_cam.copy()
    T_fk_measured[:, :3, 3] += rng.normal(0.0, 2e-3, (len(T_fk_cam), 3))  # FK/odometry noise
    T_pred_cam, is_out = predicted_view(T_fk_cam, truth, rng, noise_m=2e-3, outlier_ratio=0.1)

    sim, report = camera_height_registration(T_pred_cam, T_fk_measured, seed=seed % 1000)

    assert report["rotation_from"] == "positions"
    assert report["planar"]
    assert report["up_error_deg"] < 1.0
    assert abs(report["scale"] - s) <= 5e-3 * s
    assert report["inlier_ratio"] == pytest.approx(0.9)
    T_reg = apply_to_poses(sim, T_pred_cam)
    dz, dp = trajectory_errors(T_reg[~is_out], T_fk_cam[~is_out])
    assert dz.max() < 0.01
    assert dp.max() < 0.02
    rot = np.einsum("nji,njk->nik", T_reg[:, :3, :3], T_fk_cam[:, :3, :3])
    assert np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1))).max() < 0.5


def test_wrong_scale_breaks_the_camera_height_bound():
    T_fk_cam = head_camera_trajectory()
    truth = Similarity(0.37, rotation_from_quaternion((0.3, -0.5, 0.7, 0.2)), np.array([2.0, -1.0, 0.5]))
    T_pred_cam, _ = predicted_view(T_fk_cam, truth, np.random.default_rng(5), noise_m=0.0, outlier_ratio=0.0)
    sim, _ = camera_height_registration(T_pred_cam, T_fk_cam)
    _, dp = trajectory_errors(apply_to_poses(sim, T_pred_cam), T_fk_cam)
    assert dp.max() < 1e-6
    # The same rotation and translation with the scale 5 % off: the trajectory's ends miss by ~10 cm.
    wrong = Similarity(sim.s * 1.05, sim.R, sim.t)
    dz, dp = trajectory_errors(apply_to_poses(wrong, T_pred_cam), T_fk_cam)
    assert dp.max() > 0.02
    # Forcing the wrong scale through the solver: the best rigid fit still fails the bound.
    forced, report = camera_height_registration(T_pred_cam, T_fk_cam, scale=0.37 * 1.05, inlier_m=1.0)
    _, dp = trajectory_errors(apply_to_poses(forced, T_pred_cam), T_fk_cam)
    assert report["scale"] == pytest.approx(0.37 * 1.05)
    assert dp.max() > 0.02


def test_straight_drive_falls_back_to_camera_orientations():
    """On a line, rotation about it is unobservable from positions; the head cameras' orientations fix it."""
    T_fk_cam = head_camera_trajectory(lateral_m=0.0)
    truth = Similarity(2.5, rotation_from_quaternion((0.9, 0.1, -0.3, 0.4)), np.array([-3.0, 1.0, 4.0]))
    T_pred_cam, is_out = predicted_view(
        T_fk_cam, truth, np.random.default_rng(6), noise_m=2e-3, outlier_ratio=0.1
    )
    with pytest.raises(RegistrationError, match="collinear"):
        robust_similarity(T_pred_cam[:, :3, 3], T_fk_cam[:, :3, 3])
    sim, report = camera_height_registration(T_pred_cam, T_fk_cam)
    assert report["rotation_from"] == "orientations"
    assert report["up_error_deg"] < 0.5
    assert rotation_error_deg(sim.R, truth.R) < 0.1
    assert abs(sim.s - 2.5) < 5e-3 * 2.5
    np.testing.assert_array_equal(report["n_inliers"], (~is_out).sum())
    dz, dp = trajectory_errors(apply_to_poses(sim, T_pred_cam)[~is_out], T_fk_cam[~is_out])
    assert dz.max() < 0.01
    assert dp.max() < 0.02


def test_stationary_camera_is_rejected():
    T = np.tile(head_camera_trajectory()[:1], (10, 1, 1))
    with pytest.raises(RegistrationError, match="unobservable"):
        camera_height_registration(T, T)
    with pytest.raises(RegistrationError, match="pair them"):
        camera_height_registration(head_camera_trajectory()[:5], head_camera_trajectory()[:6])


def test_orientation_mean_and_gravity_up():
    T_fk_cam = head_camera_trajectory()
    R = rotation_from_quaternion((0.2, 0.4, -0.1, 0.8))
    R_pred = np.einsum("ji,njk->nik", R, T_fk_cam[:, :3, :3])
    np.testing.assert_allclose(rotation_from_orientations(T_fk_cam[:, :3, :3], R_pred), R, atol=1e-12)
    # Planar drive: the plane normal is gravity up exactly, despite the head pitched ~20 degrees.
    np.testing.assert_allclose(gravity_up_in_frame(T_fk_cam), [0.0, 0.0, 1.0], atol=1e-9)
