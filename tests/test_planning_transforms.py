"""The object-relative replay transform (paper eq. contact_transform) against hand-computed poses."""

from __future__ import annotations

import math

import numpy as np

from services.geometry.transforms import (
    base_matrix,
    base_of_matrix,
    contact_transform,
    invert,
    pose_error,
    relocation,
    replay_object_motion,
    rot_z,
    yaw_pose,
)


def test_replay_transform_moves_the_grasp_with_the_object() -> None:
    # source: can at (1, 0, 0.8), hand 10 cm behind it along -x, facing +x
    T_obj_src = yaw_pose(1.0, 0.0, 0.8, 0.0)
    T_ee_src = yaw_pose(0.9, 0.0, 0.83, 0.0)
    # new: can at (2, 3, 0.7) turned by +90 deg: the hand must be 10 cm along -y of it, facing +y
    T_obj_new = yaw_pose(2.0, 3.0, 0.7, math.pi / 2)
    T_ee = contact_transform(T_obj_new, T_obj_src, T_ee_src)
    np.testing.assert_allclose(T_ee[:3, 3], [2.0, 2.9, 0.73], atol=1e-12)
    np.testing.assert_allclose(T_ee[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    # the grasp in the object frame is unchanged
    np.testing.assert_allclose(invert(T_obj_new) @ T_ee, invert(T_obj_src) @ T_ee_src, atol=1e-12)


def test_replayed_motion_is_the_source_motion_moved_by_one_delta() -> None:
    rng = np.random.default_rng(0)
    T_src = np.stack([yaw_pose(1.0 + 0.01 * i, 0.2, 0.8 + 0.005 * i, 0.02 * i) for i in range(20)])
    ee_src = T_src @ yaw_pose(-0.1, 0.0, 0.03, 0.0)  # the hand holds the object
    T_new0 = yaw_pose(*rng.uniform(-2, 2, 3), 1.3)
    T_obj = replay_object_motion(T_new0, T_src)
    np.testing.assert_allclose(T_obj[0], T_new0, atol=1e-12)
    delta = relocation(T_new0, T_src[0])
    np.testing.assert_allclose(T_obj, delta @ T_src, atol=1e-12)
    # per frame, eq. contact_transform with the replayed object equals Delta applied to the source hand
    np.testing.assert_allclose(contact_transform(T_obj, T_src, ee_src), delta @ ee_src, atol=1e-12)
    dp, dr = pose_error(contact_transform(T_obj, T_src, ee_src), T_obj @ yaw_pose(-0.1, 0.0, 0.03, 0.0))
    assert float(dp.max()) < 1e-12 and float(dr.max()) < 1e-6


def test_base_pose_round_trip_and_rotation() -> None:
    b = np.array([0.5, -1.0, 2.5])
    np.testing.assert_allclose(base_of_matrix(base_matrix(b)), b, atol=1e-12)
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(invert(base_matrix(b)) @ base_matrix(b), np.eye(4), atol=1e-12)
