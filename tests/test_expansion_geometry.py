"""Corrective State Expansion geometry (paper appendix "Corrective State Expansion") against independent
references: scipy rotations, brute-force root finding, analytic distributions, hand-built poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, stats
from scipy.spatial.transform import Rotation

from services.expansion.cycloid import (
    approach_direction,
    cone_cycloid_path,
    sample_cone_cycloid_start,
)
from services.expansion.drift import sample_drift_offset
from services.expansion.geometry import (
    ExpansionError,
    co_rotate,
    co_rotation_yaw,
    group_pivot,
    head_target_angle,
    ose_accepted,
    perturb_targets,
    perturbation_transform,
    rotate_about,
    rotate_base_about,
    sample_cone_start,
    sample_object_perturbation,
    select_ose_candidate,
    start_yaw,
    stratified_cone_starts,
)
from services.geometry.transforms import base_matrix, invert, pose, pose_error, yaw_pose
from tests.drift_reference import arm_drift_profile, carried_object_pose, ease_out_cubic, graduated_sigmas

FAST = settings(max_examples=60, deadline=None)

coord = st.floats(-5.0, 5.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
seed = st.integers(0, 2**32 - 1)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def random_pose(rng: np.random.Generator, spread: float = 3.0) -> np.ndarray:
    return pose(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-spread, spread, 3))


# ---------------------------------------------------------------- Object State Expansion


@FAST
@given(coord, coord, coord, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.2, 0.2), angle, seed)
def test_perturbation_rotates_about_the_pivot(px, py, pz, dx, dy, dz, dpsi, s) -> None:
    p_piv = np.array([px, py, pz])
    dp = np.array([dx, dy, dz])
    D = perturbation_transform(dp, dpsi, p_piv)
    np.testing.assert_allclose(D[:3, :3], Rotation.from_euler("z", dpsi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(D[:3, :3] @ p_piv + D[:3, 3], p_piv + dp, atol=1e-12)
    # no translation: the pivot is a fixed point; distances to the pivot are kept either way
    D0 = perturbation_transform(np.zeros(3), dpsi, p_piv)
    np.testing.assert_allclose(D0[:3, :3] @ p_piv + D0[:3, 3], p_piv, atol=1e-12)
    pts = np.random.default_rng(s).uniform(-5, 5, (8, 3))
    moved = pts @ D[:3, :3].T + D[:3, 3]
    np.testing.assert_allclose(
        np.linalg.norm(moved - (p_piv + dp), axis=1), np.linalg.norm(pts - p_piv, axis=1), atol=1e-9
    )
    # the yaw of every moved point about the pivot advances by dpsi
    a0 = np.arctan2(pts[:, 1] - py, pts[:, 0] - px)
    a1 = np.arctan2(moved[:, 1] - py - dy, moved[:, 0] - px - dx)
    far = np.hypot(pts[:, 0] - px, pts[:, 1] - py) > 1e-3
    np.testing.assert_allclose([wrap(a) for a in (a1 - a0 - dpsi)[far]], 0.0, atol=1e-7)


@FAST
@given(coord, coord, angle, coord, coord, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), angle)
def test_base_frame_perturbation_is_the_world_one_with_a_rotated_offset(bx, by, byaw, px, py, dx, dy, dpsi):
    T_wb = yaw_pose(bx, by, 0.0, byaw)
    p_piv = np.array([px, py, 0.8])
    dp_base = np.array([dx, dy, 0.03])
    D = perturbation_transform(dp_base, dpsi, p_piv, "base", T_wb)
    D_world = perturbation_transform(T_wb[:3, :3] @ dp_base, dpsi, p_piv, "world")
    np.testing.assert_allclose(D, D_world, atol=1e-9)
    # seen from the parked base the object moved by dp_base
    p_new = D[:3, :3] @ p_piv + D[:3, 3]
    np.testing.assert_allclose(T_wb[:3, :3].T @ (p_new - p_piv), dp_base, atol=1e-9)


def test_perturbation_frame_errors() -> None:
    with pytest.raises(ExpansionError, match="T_world_base"):
        perturbation_transform(np.zeros(3), 0.1, np.zeros(3), "base")
    with pytest.raises(ExpansionError, match="frame"):
        perturbation_transform(np.zeros(3), 0.1, np.zeros(3), "camera")  # type: ignore[arg-type]


@FAST
@given(seed, coord, coord, angle)
def test_targets_of_attached_ees_keep_their_object_relative_pose(s, px, py, dpsi) -> None:
    rng = np.random.default_rng(s)
    T_objs = np.stack([yaw_pose(px + rng.uniform(-0.3, 0.3), py + rng.uniform(-0.3, 0.3), 0.8, 0.0)] * 3)
    T_objs[1:, :3, 3] += rng.uniform(-0.2, 0.2, (2, 3))
    p_piv = group_pivot(T_objs)
    np.testing.assert_allclose(p_piv, T_objs[:, :3, 3].mean(axis=0), atol=1e-12)
    T_obj = T_objs[0]
    T_ee = np.stack([T_obj @ random_pose(rng, 0.2), T_obj @ random_pose(rng, 0.2)])  # left, right grasps
    D = perturbation_transform(rng.uniform(-0.1, 0.1, 3), dpsi, p_piv)
    T_obj_new, T_ee_new = perturb_targets(D, T_obj, T_ee)
    np.testing.assert_allclose(T_obj_new, D @ T_obj, atol=1e-12)
    np.testing.assert_allclose(invert(T_obj_new) @ T_ee_new, invert(T_obj) @ T_ee, atol=1e-9)
    np.testing.assert_allclose(T_ee_new, D @ T_ee, atol=1e-9)
    # per-frame stacks broadcast (a replay segment)
    T_o_seq = np.stack([T_obj @ yaw_pose(0.01 * i, 0.0, 0.0, 0.05 * i) for i in range(5)])
    T_e_seq = T_o_seq @ T_ee[0]
    _, T_e_seq_new = perturb_targets(D, T_o_seq, T_e_seq)
    np.testing.assert_allclose(T_e_seq_new, D @ T_e_seq, atol=1e-9)


def test_object_perturbation_samples_are_uniform_in_asymmetric_ranges() -> None:
    rng = np.random.default_rng(7)
    t_range = [(-0.05, 0.15), (-0.10, 0.02), (0.0, 0.0)]
    draws = [sample_object_perturbation(rng, t_range, (-0.3, 0.6)) for _ in range(4000)]
    dp = np.stack([d for d, _ in draws])
    dpsi = np.array([y for _, y in draws])
    for k, (lo, hi) in enumerate(t_range[:2]):
        assert lo <= dp[:, k].min() and dp[:, k].max() <= hi
        assert stats.kstest((dp[:, k] - lo) / (hi - lo), "uniform").pvalue > 1e-3
    assert np.all(dp[:, 2] == 0.0)
    assert stats.kstest((dpsi + 0.3) / 0.9, "uniform").pvalue > 1e-3
    with pytest.raises(ExpansionError, match="low <= high"):
        sample_object_perturbation(rng, [(0.1, -0.1), (0, 0), (0, 0)], (0, 0))


@FAST
@given(st.integers(1, 6), st.integers(0, 3), seed)
def test_acceptance_and_selection_match_a_brute_force_reference(m, k, s) -> None:
    rng = np.random.default_rng(s)
    e_p = rng.uniform(0, 0.014, (m, k))
    e_R = rng.uniform(0, 0.07, (m, k))
    if m * k:
        e_p.flat[rng.integers(0, m * k)] = np.nan  # an IK failure
    free = rng.uniform(size=m) < 0.8
    eps_p, eps_R = 0.012, 0.06
    ok = ose_accepted(e_p, e_R, free, eps_p, eps_R)
    best, best_err = None, math.inf
    for i in range(m):
        expect = bool(free[i]) and all(e_p[i, j] <= eps_p and e_R[i, j] <= eps_R for j in range(k))
        assert bool(ok[i]) == expect
        worst = max((float(e_p[i, j]) for j in range(k)), default=0.0)
        if expect and worst < best_err:
            best, best_err = i, worst
    assert select_ose_candidate(e_p, e_R, free, eps_p, eps_R) == best


def test_acceptance_uses_the_paper_errors_per_arm() -> None:
    rng = np.random.default_rng(3)
    T_target = np.stack([random_pose(rng), random_pose(rng)])
    # IK-achieved poses: 4 mm / 0.02 rad off on the left arm, 9 mm / 0.05 rad on the right
    off = [(0.004, 0.02), (0.009, 0.05)]
    T_star = T_target.copy()
    for k, (dp, dr) in enumerate(off):
        T_star[k, :3, 3] += dp * np.array([0.6, 0.0, 0.8])
        T_star[k, :3, :3] = (
            Rotation.from_rotvec(dr * np.array([0.0, 1.0, 0.0])).as_matrix() @ T_target[k, :3, :3]
        )
    e_p, e_R = pose_error(T_star, T_target)
    np.testing.assert_allclose(e_p, [0.004, 0.009], atol=1e-12)
    np.testing.assert_allclose(e_R, [0.02, 0.05], atol=1e-7)
    assert ose_accepted(e_p, e_R, True, 0.01, 0.06)
    assert not ose_accepted(e_p, e_R, True, 0.005, 0.06)  # the right arm misses eps_p
    assert not ose_accepted(e_p, e_R, True, [0.01, 0.01], [0.06, 0.04])  # per-arm eps_R
    assert not ose_accepted(e_p, e_R, False, 0.01, 0.06)  # in collision
    assert ose_accepted(e_p[:1], e_R[:1], True, 0.005, 0.03)  # only the left arm tracked
    # the worst arm decides, not the mean: candidate 1 (6 mm, 6 mm) beats candidate 0 (1 mm, 9 mm)
    cand_p = np.array([[0.001, 0.009], [0.006, 0.006], [0.0, 0.0]])
    cand_R = np.array([[0.01, 0.01], [0.01, 0.01], [0.01, 0.2]])
    assert select_ose_candidate(cand_p, cand_R, [True, True, True], 0.01, 0.06) == 1
    assert select_ose_candidate(cand_p, cand_R, [True, False, True], 0.01, 0.06) == 0
    assert select_ose_candidate(cand_p, cand_R, [False, False, True], 0.01, 0.06) is None


# ---------------------------------------------------------------- Robot State Expansion: navigation


def _cone_coords(
    p: np.ndarray, p_e: np.ndarray, d_app: np.ndarray, R: float
) -> tuple[np.ndarray, np.ndarray]:
    """(r^2 / R^2, angle from the cone axis) of planar samples."""
    v = p - p_e
    phi0 = math.atan2(-d_app[1], -d_app[0])
    dtheta = (np.arctan2(v[:, 1], v[:, 0]) - phi0 + np.pi) % (2 * np.pi) - np.pi
    return np.sum(v * v, axis=1) / R**2, dtheta


def test_cone_starts_are_area_uniform_inside_the_cone() -> None:
    rng = np.random.default_rng(11)
    p_e, d_app, R, alpha = np.array([1.5, -0.4]), np.array([0.6, 0.8]), 1.2, math.radians(35)
    p = sample_cone_start(rng, p_e, d_app, R, alpha, size=20000)
    u, dth = _cone_coords(p, p_e, d_app, R)
    assert u.max() <= 1.0 + 1e-12 and np.abs(dth).max() <= alpha + 1e-12
    # behind the approach direction: every start is on the far side of p_e from where the robot goes
    assert np.all((p - p_e) @ d_app <= 1e-12)
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    assert stats.kstest((dth + alpha) / (2 * alpha), "uniform").pvalue > 1e-3
    # equal-area cells (4 radial in u x 5 angular) hold equal counts
    cells = np.minimum((u * 4).astype(int), 3) * 5 + np.minimum(
        ((dth + alpha) / (2 * alpha) * 5).astype(int), 4
    )
    assert stats.chisquare(np.bincount(cells, minlength=20)).pvalue > 1e-3
    # the test has power: a radius uniform in r (not area-uniform) fails it by far
    naive_u = rng.uniform(size=20000) ** 2
    assert stats.kstest(naive_u, "uniform").pvalue < 1e-12
    one = sample_cone_start(rng, p_e, d_app, R, alpha)
    assert one.shape == (2,)


def test_stratified_cone_starts_put_one_start_per_equal_area_cell() -> None:
    rng = np.random.default_rng(5)
    p_e, d_app, R, alpha = np.zeros(2), np.array([-1.0, 0.0]), 2.0, math.radians(50)
    n_r, n_a = 40, 50
    p = stratified_cone_starts(rng, p_e, d_app, R, alpha, n_r, n_a)
    assert p.shape == (n_r * n_a, 2)
    u, dth = _cone_coords(p, p_e, d_app, R)
    i = np.floor(u * n_r).astype(int)
    j = np.floor((dth + alpha) / (2 * alpha) * n_a).astype(int)
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [
        (a, b) for a in range(n_r) for b in range(n_a)
    ]
    assert stats.kstest(u, "uniform").pvalue > 1e-3


def _scene(draw_p_o, draw_r, draw_psi_rel, draw_alpha0):
    p_o = np.array(draw_p_o)
    p_e = p_o + draw_r * np.array([math.cos(draw_alpha0), math.sin(draw_alpha0)])
    return p_o, p_e, wrap(draw_alpha0 + draw_psi_rel)


@FAST
@given(
    st.tuples(coord, coord),
    st.floats(0.3, 1.2),
    angle,
    angle,
    st.floats(0.05, 2.5),
    angle,
)
def test_co_rotation_heads_the_base_from_the_start_at_the_rotated_endpoint(
    p_o_xy, r, psi_rel, alpha0, extra, bearing
) -> None:
    p_o, p_e, psi_e = _scene(p_o_xy, r, psi_rel, alpha0)
    D = r + extra  # D > r: exactly one forward root
    p_s = p_o + D * np.array([math.cos(bearing), math.sin(bearing)])
    dpsi = co_rotation_yaw(p_s, p_o, p_e, psi_e)
    assert dpsi is not None and -math.pi <= dpsi < math.pi
    T_obj = yaw_pose(p_o[0], p_o[1], 0.75, 0.3)
    b_end = np.array([p_e[0], p_e[1], psi_e])
    T_ee = np.stack(
        [base_matrix(b_end) @ yaw_pose(0.5, 0.2, 0.9, 0.1), base_matrix(b_end) @ yaw_pose(0.5, -0.2, 1.0, 0)]
    )
    T_obj2, b_end2, T_ee2 = co_rotate(dpsi, p_o, T_obj, b_end, T_ee)
    to_end = b_end2[:2] - p_s
    assert np.linalg.norm(to_end) >= extra - 1e-9
    # the straight line from p_s arrives heading exactly at the rotated endpoint's yaw, driving forward
    assert abs(wrap(math.atan2(to_end[1], to_end[0]) - b_end2[2])) < 1e-7
    # the object-relative endpoint and EE targets are unchanged
    np.testing.assert_allclose(
        invert(T_obj2) @ base_matrix(b_end2), invert(T_obj) @ base_matrix(b_end), atol=1e-9
    )
    np.testing.assert_allclose(invert(T_obj2) @ T_ee2, invert(T_obj) @ T_ee, atol=1e-9)
    assert abs(np.linalg.norm(b_end2[:2] - p_o) - r) < 1e-9

    # independent reference: every root of the heading-alignment residual, by brute force and brentq
    def rotated(d: float) -> tuple[np.ndarray, np.ndarray]:
        b = rotate_base_about(b_end, p_o, d)
        return b[:2] - p_s, np.array([math.cos(b[2]), math.sin(b[2])])

    def cross(d: float) -> float:
        v, h = rotated(d)
        return float(h[0] * v[1] - h[1] * v[0])

    # offset by an irrational so no root sits on the period boundary or on a grid node for simple inputs
    grid = np.linspace(-math.pi, math.pi, 721) + 1 / math.e
    vals = np.array([cross(g) for g in grid])
    roots = [
        optimize.brentq(cross, a, b, xtol=1e-13)
        for a, b, fa, fb in zip(grid, grid[1:], vals, vals[1:], strict=False)
        if fa * fb < 0
    ]
    fwd = [d for d in roots if float(np.dot(*rotated(d)[::-1])) > 0]
    back = [d for d in roots if float(np.dot(*rotated(d)[::-1])) < 0]
    assert len(fwd) == 1 and len(back) == 1  # the two roots of eq. (corotate): one forward, one reversing
    assert abs(wrap(fwd[0] - dpsi)) < 1e-7


def test_co_rotation_edge_cases() -> None:
    p_o, p_e = np.zeros(2), np.array([1.0, 0.0])
    # endpoint heading tangentially (C = pi/2) and the start closer than r sin C: no root
    assert co_rotation_yaw([0.5, 0.0], p_o, p_e, math.pi / 2) is None
    assert co_rotation_yaw(p_o, p_o, p_e, 0.0) is None
    # D < r with the endpoint facing radially outward (C = 0): both roots drive forward (one lands the
    # endpoint beyond p_s, one on the far side of the object); the smaller turn wins
    p_s = np.array([0.3, 0.5])
    dpsi = co_rotation_yaw(p_s, p_o, p_e, 0.0)
    assert dpsi is not None
    assert abs(dpsi - math.atan2(0.5, 0.3)) < 1e-12  # the other root is -pi + atan2(0.5, 0.3)
    b2 = rotate_base_about([1.0, 0.0, 0.0], p_o, dpsi)
    np.testing.assert_allclose(b2[:2], p_s / np.linalg.norm(p_s), atol=1e-12)
    v = b2[:2] - p_s
    assert abs(wrap(math.atan2(v[1], v[0]) - b2[2])) < 1e-9
    b_other = rotate_base_about([1.0, 0.0, 0.0], p_o, dpsi - math.pi)
    v_other = b_other[:2] - p_s
    assert float(v_other @ [math.cos(b_other[2]), math.sin(b_other[2])]) > 0  # forward as well


@FAST
@given(coord, coord, st.floats(-1.0, 2.0), angle, seed)
def test_rotate_about_keeps_the_pivot_and_distances(px, py, pz, yaw, s) -> None:
    rng = np.random.default_rng(s)
    T = np.stack([random_pose(rng) for _ in range(4)])
    T2 = rotate_about(T, [px, py, pz], yaw)
    pivot_pose = yaw_pose(px, py, pz, 0.2)
    np.testing.assert_allclose(rotate_about(pivot_pose, [px, py], yaw)[:3, 3], [px, py, pz], atol=1e-12)
    d_xy = np.hypot(T[:, 0, 3] - px, T[:, 1, 3] - py)
    np.testing.assert_allclose(np.hypot(T2[:, 0, 3] - px, T2[:, 1, 3] - py), d_xy, atol=1e-9)
    np.testing.assert_allclose(T2[:, 2, 3], T[:, 2, 3], atol=1e-12)
    np.testing.assert_allclose(
        T2[:, :3, :3], Rotation.from_euler("z", yaw).as_matrix() @ T[:, :3, :3], atol=1e-12
    )


def test_start_yaw_picks_the_first_visible_candidate() -> None:
    p_s, p_o = np.array([2.0, 1.0]), np.array([0.0, 1.0, 0.0])  # object due west, at head height 0
    bearing = math.pi
    cands = np.array([0.0, bearing + 0.8, bearing - 0.3, bearing + 0.1])
    ang, _ = head_target_angle(p_s, cands, p_o)
    np.testing.assert_allclose(ang, [abs(wrap(c - bearing)) for c in cands], atol=1e-12)
    assert start_yaw(p_s, p_o, cands, math.radians(30)) == (float(cands[2]), True)
    # an occluded ray moves the choice to the next qualifying candidate
    blocked = {float(cands[2])}
    seen: list[float] = []

    def ray_clear(p_head: np.ndarray, p_obj: np.ndarray) -> bool:
        yaw = math.atan2(p_head[1] - 1.0, p_head[0] - 2.0)  # head is 0.2 m ahead of the base
        seen.append(yaw)
        return min(abs(wrap(yaw - b)) for b in blocked) > 1e-9

    psi, ok = start_yaw(p_s, p_o, cands, math.radians(30), (0.2, 0.0, 0.0), (1.0, 0.0, 0.0), ray_clear)
    assert (psi, ok) == (float(cands[3]), True)
    assert len(seen) == 2  # rays are cast only for candidates passing the angle test
    # none qualifies: the fallback is the candidate with the smallest head-to-object angle
    assert start_yaw(p_s, p_o, cands[:2], math.radians(30)) == (float(cands[1]), False)


@FAST
@given(coord, coord, angle, st.floats(0.0, 0.4), st.floats(1.0, 1.6), st.floats(-0.6, 0.0), seed)
def test_head_angle_matches_a_pose_chain(bx, by, psi, hx, hz, tilt, s) -> None:
    rng = np.random.default_rng(s)
    p_o = np.array([bx, by, 0.0]) + rng.uniform(-3, 3, 3)
    d_base_head = np.array([math.cos(tilt), 0.0, -math.sin(tilt)])
    ang, p_head = head_target_angle([bx, by], psi, p_o, (hx, 0.05, hz), d_base_head)
    T_wh = base_matrix([bx, by, psi]) @ pose(None, (hx, 0.05, hz))
    to_obj = p_o - T_wh[:3, 3]
    ref = math.acos(np.clip(T_wh[:3, :3] @ d_base_head @ to_obj / np.linalg.norm(to_obj), -1, 1))
    np.testing.assert_allclose(p_head[0], T_wh[:3, 3], atol=1e-12)
    assert abs(ang[0] - ref) < 1e-9


# ---------------------------------------------------------------- cone-cycloid approach


def _angle_to(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    v = np.atleast_2d(v)
    n = np.linalg.norm(v, axis=1)
    return np.arccos(np.clip(v @ axis / np.maximum(n, 1e-15), -1, 1))


@FAST
@given(
    seed,
    st.floats(0.02, 0.1),
    st.floats(0.0, 0.2),
    st.floats(0.05, 1.2),
    st.integers(20, 120),
    st.sampled_from([1.0, 2.0]),
)
def test_cycloid_starts_in_the_cone_and_ends_exactly_at_the_target(s, r_min, dr, half, n, power) -> None:
    rng = np.random.default_rng(s)
    T_t = random_pose(rng)
    axis_ee = np.array([1.0, 0.0, 0.0]) if s % 2 else np.array([0.0, 0.0, 1.0])
    T_s = sample_cone_cycloid_start(rng, T_t, r_min, r_min + dr, half, axis_ee, max_rotation=0.4)
    a = approach_direction(T_t, axis_ee)
    off = T_s[:3, 3] - T_t[:3, 3]
    assert r_min - 1e-12 <= np.linalg.norm(off) <= r_min + dr + 1e-12
    start_angle = float(_angle_to(off, -a)[0])
    assert start_angle <= half + 1e-9
    assert pose_error(T_s, T_t)[1] <= 0.4 + 1e-9
    path = cone_cycloid_path(T_s, T_t, n, axis_ee, power)
    assert path.shape == (n, 4, 4)
    assert np.array_equal(path[-1], T_t) and np.array_equal(path[0], T_s)
    # every frame stays in the cone through the start, in the plane of the axis and the start
    rel = path[:, :3, 3] - T_t[:3, 3]
    assert np.all(_angle_to(rel[:-1], -a) <= start_angle + 1e-7)
    normal = np.cross(-a, off)
    if np.linalg.norm(normal) > 1e-6:
        np.testing.assert_allclose(rel @ normal / np.linalg.norm(normal), 0.0, atol=1e-9)
    # it closes in on the target monotonically along the approach axis, arriving along the approach direction
    assert np.all(np.diff(rel @ -a) <= 1e-12)
    last = path[-1, :3, 3] - path[-2, :3, 3]
    assert float(_angle_to(last, a)[0]) < 0.2 * start_angle + 1e-6 or np.linalg.norm(last) < 1e-9
    # orientations are rotations and follow the slerp geodesic monotonically
    Rm = path[:, :3, :3]
    np.testing.assert_allclose(Rm @ np.swapaxes(Rm, 1, 2), np.broadcast_to(np.eye(3), Rm.shape), atol=1e-9)
    to_target = pose_error(path, np.broadcast_to(T_t, path.shape))[1]
    assert np.all(np.diff(to_target) <= 1e-7)


def test_cycloid_position_is_the_fieldgen_half_arch() -> None:
    # target at the origin, gripper approaching along +x (EE z), start 0.3 m behind and 0.1 m across
    T_t = pose(Rotation.from_euler("y", 90, degrees=True).as_matrix(), np.zeros(3))
    np.testing.assert_allclose(approach_direction(T_t), [1.0, 0.0, 0.0], atol=1e-12)
    T_s = pose(T_t[:3, :3], (-0.3, 0.1, 0.0))
    path = cone_cycloid_path(T_s, T_t, 5, density_power=1.0)
    t = math.pi * np.array([1.0, 0.75, 0.5, 0.25, 0.0])
    ref = np.stack([-0.3 / 2 * (1 - np.cos(t)), 0.1 / math.pi * (t - np.sin(t)), np.zeros(5)], axis=1)
    np.testing.assert_allclose(path[:, :3, 3], ref, atol=1e-12)
    with pytest.raises(ExpansionError, match="behind the target"):
        cone_cycloid_path(pose(T_t[:3, :3], (0.2, 0.0, 0.0)), T_t, 10)


def test_cycloid_starts_are_volume_uniform_in_the_cone() -> None:
    rng = np.random.default_rng(21)
    T_t = pose(Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix(), (0.5, 0.1, 0.9))
    r_min, r_max, half = 0.05, 0.2, math.radians(40)
    off = (
        np.stack([sample_cone_cycloid_start(rng, T_t, r_min, r_max, half)[:3, 3] for _ in range(6000)])
        - T_t[:3, 3]
    )
    rho = np.linalg.norm(off, axis=1)
    axis = -approach_direction(T_t)
    cos_t = off @ axis / rho
    assert stats.kstest((rho**3 - r_min**3) / (r_max**3 - r_min**3), "uniform").pvalue > 1e-3
    assert stats.kstest((cos_t - math.cos(half)) / (1 - math.cos(half)), "uniform").pvalue > 1e-3


# ---------------------------------------------------------------- arm drift


def _clipped_normal_std(k: float) -> float:
    """Std of clip(Z, -k, k) for a standard normal Z (analytic)."""
    inside = (2 * stats.norm.cdf(k) - 1) - 2 * k * stats.norm.pdf(k)
    return math.sqrt(inside + 2 * k * k * (1 - stats.norm.cdf(k)))


def test_drift_noise_is_graduated_proximal_to_distal() -> None:
    sig = graduated_sigmas(7, 0.01, 0.07)
    np.testing.assert_allclose(sig, np.linspace(0.01, 0.07, 7), atol=1e-15)
    assert np.all(np.diff(sig) > 0)
    with pytest.raises(ExpansionError, match="shoulder"):
        graduated_sigmas(7, 0.05, 0.01)
    rng = np.random.default_rng(9)
    q, lo, hi = np.zeros(7), np.full(7, -3.0), np.full(7, 3.0)
    d = np.stack([sample_drift_offset(rng, q, sig, lo, hi, 2.0) for _ in range(20000)])
    assert np.all(np.abs(d) <= 2.0 * sig + 1e-15)
    np.testing.assert_allclose(d.std(axis=0), sig * _clipped_normal_std(2.0), rtol=0.03)
    assert np.all(np.diff(d.std(axis=0)) > 0)


@FAST
@given(seed, st.integers(2, 40), st.integers(0, 30), st.floats(0.0, 0.05), st.floats(0.0, 0.3))
def test_drift_profile_is_bounded_and_recovers_to_zero(s, n_rec, slack, sp, extra) -> None:
    rng = np.random.default_rng(s)
    n_frames = n_rec + 1 + slack
    sig = graduated_sigmas(7, sp, sp + extra)
    q = rng.uniform(-1.0, 1.0, 7)
    lo, hi = q - rng.uniform(0.0, 0.1, 7), q + rng.uniform(0.0, 0.1, 7)  # tight limits clip some joints
    off = arm_drift_profile(rng, n_frames, q, lo, hi, sig, n_rec)
    assert off.shape == (n_frames, 7)
    assert np.all(np.abs(off) <= 2.0 * sig + 1e-15)
    assert np.all(q + off >= lo - 1e-12) and np.all(q + off <= hi + 1e-12)
    nz = np.flatnonzero(np.any(off != 0, axis=1))
    if len(nz):
        f = int(nz[0])
        assert f + n_rec <= n_frames - 1
        assert np.all(off[:f] == 0) and np.all(off[f + n_rec :] == 0)
        mag = np.abs(off[f : f + n_rec + 1])
        assert np.all(np.diff(mag, axis=0) <= 1e-15)  # never moves away from the carried pose
        step = np.linalg.norm(np.diff(off[f : f + n_rec + 1], axis=0), axis=1)
        assert np.all(np.diff(step) <= 1e-15)  # ease-out: each recovery step is no larger than the last
    assert np.all(off[-1] == 0)


def test_drift_profile_at_a_given_frame_follows_the_cubic_ease_out() -> None:
    rng = np.random.default_rng(2)
    sig = graduated_sigmas(3, 0.02, 0.06)
    off = arm_drift_profile(rng, 30, np.zeros(3), -np.ones(3), np.ones(3), sig, 10, inject_frame=12)
    delta = off[12]
    assert np.all(off[:12] == 0) and np.all(off[22:] == 0) and np.any(delta != 0)
    k = np.arange(11) / 10
    np.testing.assert_allclose(off[12:23], np.outer((1 - k) ** 3, delta), atol=1e-15)
    np.testing.assert_allclose(ease_out_cubic([0.0, 0.5, 1.0]), [0.0, 0.875, 1.0])
    with pytest.raises(ExpansionError, match="inject_frame"):
        arm_drift_profile(rng, 30, np.zeros(3), -np.ones(3), np.ones(3), sig, 10, inject_frame=20)


def test_held_object_follows_the_hand_rigidly() -> None:
    rng = np.random.default_rng(4)
    T_ee = random_pose(rng)
    T_obj = T_ee @ yaw_pose(0.0, 0.0, 0.12, 0.4)
    T_ee_drift = T_ee @ pose(Rotation.from_rotvec([0.05, -0.02, 0.1]).as_matrix(), (0.01, 0.0, -0.02))
    T_obj2 = carried_object_pose(T_obj, T_ee, T_ee_drift)
    np.testing.assert_allclose(invert(T_ee_drift) @ T_obj2, invert(T_ee) @ T_obj, atol=1e-12)
