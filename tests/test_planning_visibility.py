"""Navigation visibility (paper eqs. vis_step / vis_cost) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from services.planning.visibility import (
    OcclusionRaycaster,
    VisibilityConfig,
    VisibilityError,
    VisibilityWeights,
    first_lost_step,
    planar_heading,
    select_candidate,
    step_visibility,
    visibility_cost,
)

HEAD = np.array([[0.0, 0.0, 1.2]])
FWD = np.array([[1.0, 0.0, 0.0]])


def _box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def test_from_camera_theta_max() -> None:
    cfg = VisibilityConfig.from_camera(58.0, fov_margin_deg=5.0)
    assert cfg.theta_max_rad == pytest.approx(math.radians(24.0), abs=1e-12)
    assert cfg.c_min == 0.5 and cfg.occlusion
    assert cfg.weights == VisibilityWeights(1.0, 1.0, 0.5, 0.1, 0.1)
    with pytest.raises(VisibilityError, match="margin"):
        VisibilityConfig.from_camera(8.0, fov_margin_deg=5.0)


def test_straight_ahead_off_axis_and_behind() -> None:
    cfg = VisibilityConfig(theta_max_rad=math.radians(24.0), c_min=0.5)
    objs = {
        "ahead": np.array([2.0, 0.0, 1.2]),
        "40deg": np.array([2.0 * math.cos(math.radians(40)), 2.0 * math.sin(math.radians(40)), 1.2]),
        "behind": np.array([-1.0, 0.3, 1.2]),
    }
    vis, c = step_visibility(HEAD, FWD, objs["ahead"], cfg)
    assert vis.tolist() == [True] and c[0] == pytest.approx(1.0, abs=1e-12)
    vis, c = step_visibility(HEAD, FWD, objs["40deg"], cfg)
    assert vis.tolist() == [False] and c[0] == pytest.approx(math.cos(math.radians(40)), abs=1e-12)
    vis, c = step_visibility(HEAD, FWD, objs["behind"], cfg)
    assert vis.tolist() == [False] and c[0] == pytest.approx(-1.0 / math.hypot(1.0, 0.3), abs=1e-12)


def test_vectorised_rows_and_unnormalised_heading() -> None:
    cfg = VisibilityConfig(theta_max_rad=math.radians(30.0), c_min=0.0)
    p = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 3.0, 1.0]])
    d = np.array([[3.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 1.0, 0.0]])  # scaled axes get normalised
    vis, c = step_visibility(p, d, np.array([1.0, 0.0, 1.0]), cfg)
    # row 0: object dead ahead; row 1: object straight below in y (ahead); row 2: object behind-left
    assert c == pytest.approx([1.0, 1.0, -3.0 / math.sqrt(10.0)], abs=1e-12)
    assert vis.tolist() == [True, True, False]


def test_c_min_gate_independent_of_theta_max() -> None:
    cfg = VisibilityConfig(theta_max_rad=math.radians(80.0), c_min=0.9)
    at = lambda deg: np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg)), 1.2])  # noqa: E731
    vis30, c30 = step_visibility(HEAD, FWD, at(30.0), cfg)  # cos 30 = 0.866 < 0.9, inside 80 deg
    vis20, c20 = step_visibility(HEAD, FWD, at(20.0), cfg)  # cos 20 = 0.940 >= 0.9
    assert c30[0] == pytest.approx(math.cos(math.radians(30.0)), abs=1e-12)
    assert vis30.tolist() == [False] and vis20.tolist() == [True]


def test_planar_heading_evaluates_in_the_plane() -> None:
    base = np.array([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
    h = planar_heading(base)
    assert h == pytest.approx(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), abs=1e-15)
    cfg = VisibilityConfig(theta_max_rad=math.radians(10.0), c_min=0.5)
    p_head = np.array([[0.0, 0.0, 1.2], [0.0, 0.0, 1.2]])
    # object 1 m ahead of the second heading and 1 m below the head: planar c = 1 (the 3-D one would be
    # cos 45 deg); the first heading points 90 deg away in the plane
    vis, c = step_visibility(p_head, h, np.array([1.0, 0.0, 0.2]), cfg)
    assert c == pytest.approx([0.0, 1.0], abs=1e-12)
    assert vis.tolist() == [False, True]
    # the same object with a 3-D axis that is not horizontal: 3-D evaluation
    tilted = np.array([[1.0, 0.0, -1e-3]])
    _, c3 = step_visibility(p_head[:1], tilted, np.array([1.0, 0.0, 0.2]), cfg)
    assert c3[0] == pytest.approx((1.0 + 1e-3) / (math.sqrt(2.0) * math.sqrt(1.0 + 1e-6)), abs=1e-12)


def test_occlusion_wall_between_behind_and_table_top() -> None:
    origins = np.array([[0.0, 0.0, 1.2]])
    p_obj = np.array([2.0, 0.0, 0.8])
    wall_between = OcclusionRaycaster(_box((1.0, 0.0, 1.0), (0.1, 2.0, 3.0)))
    wall_behind = OcclusionRaycaster(_box((3.0, 0.0, 1.0), (0.1, 2.0, 3.0)))
    assert wall_between.backend == "embree"
    assert wall_between.blocked(origins, p_obj).tolist() == [True]
    assert wall_behind.blocked(origins, p_obj).tolist() == [False]

    # table top at z = 0.75 over x in [1.5, 2.5]; the ray reaches it only at the target itself
    table = OcclusionRaycaster(_box((2.0, 0.0, 0.375), (1.0, 1.0, 0.75)))
    on_top = np.array([2.0, 0.0, 0.75])
    assert table.blocked(origins, on_top, stop_short_m=0.05).tolist() == [False]
    # a target 0.1 m inside the table is hidden by the top 0.1 m (> stop_short) before it
    assert table.blocked(origins, np.array([2.0, 0.0, 0.65]), stop_short_m=0.05).tolist() == [True]
    # ...but not when stop_short covers that depth
    assert table.blocked(origins, np.array([2.0, 0.0, 0.65]), stop_short_m=0.5).tolist() == [False]


def test_occlusion_per_ray_targets_and_step_visibility() -> None:
    wall = OcclusionRaycaster(_box((1.0, 0.0, 1.0), (0.1, 2.0, 3.0)))  # y in [-1, 1]
    origins = np.array([[0.0, 0.0, 1.2], [0.0, 3.0, 1.2], [0.0, 0.0, 1.2]])
    targets = np.array([[2.0, 0.0, 1.2], [2.0, 3.0, 1.2], [0.5, 0.0, 1.2]])
    assert wall.blocked(origins, targets).tolist() == [True, False, False]

    cfg = VisibilityConfig(theta_max_rad=math.radians(24.0), occlusion=True)
    p_obj = np.array([2.0, 0.0, 1.2])
    vis, c = step_visibility(HEAD, FWD, p_obj, cfg, wall)
    assert c[0] == pytest.approx(1.0, abs=1e-12) and vis.tolist() == [False]
    vis_off, _ = step_visibility(
        HEAD, FWD, p_obj, VisibilityConfig(math.radians(24.0), occlusion=False), wall
    )
    assert vis_off.tolist() == [True]


def test_visibility_cost_three_step_path_by_hand() -> None:
    # object at (2, 0); head 1.2 m above the base origin, planar headings
    base = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 1.0, 0.0]])
    p_head = np.column_stack([base[:, :2], np.full(3, 1.2)])
    cfg = VisibilityConfig(theta_max_rad=math.radians(50.0), c_min=0.5)
    out = visibility_cost(base, p_head, planar_heading(base), np.array([2.0, 0.0, 0.9]), cfg)
    # step 0: object dead ahead, c = 1, visible; step 1: object to the right at 90 deg, c = 0;
    # step 2: object at bearing -45 deg with heading 0, c = cos 45 (45 <= 50 deg, >= 0.5): visible
    s = math.sqrt(0.5)
    assert out.c == pytest.approx([1.0, 0.0, s], abs=1e-12)
    assert out.visible.tolist() == [True, False, True]
    assert out.rho_vis == pytest.approx(2.0 / 3.0, abs=1e-12)
    assert out.c_bar == pytest.approx((1.0 + s) / 3.0, abs=1e-12)
    assert out.theta_err == pytest.approx(math.pi / 4, abs=1e-12)
    assert out.L_xy == pytest.approx(2.0, abs=1e-12)
    assert out.Psi_yaw == pytest.approx(math.pi, abs=1e-12)
    expected = 1.0 * (1 / 3) + 0.5 * (1 - (1 + s) / 3) + 0.5 * 0.25 + 0.1 * 2.0 + 0.1 * 1.0
    assert out.cost == pytest.approx(expected, abs=1e-9)

    w = VisibilityWeights(w_rho=2.0, w_c=0.0, w_f=1.0, w_xy=0.5, w_psi=0.0)
    cfg_w = VisibilityConfig(theta_max_rad=math.radians(50.0), c_min=0.5, weights=w)
    out_w = visibility_cost(base, p_head, planar_heading(base), np.array([2.0, 0.0, 0.9]), cfg_w)
    assert out_w.cost == pytest.approx(2.0 / 3.0 + 0.25 + 1.0, abs=1e-9)


def test_visibility_cost_wraps_yaw_and_terminal_error() -> None:
    # yaw 3.0 -> -3.0 is a 2 pi - 6 turn through pi, not 6 rad; terminal object bearing pi vs yaw -3.0
    base = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, -3.0]])
    p_head = np.column_stack([base[:, :2], np.ones(2)])
    cfg = VisibilityConfig(theta_max_rad=math.radians(30.0), c_min=0.5)
    out = visibility_cost(base, p_head, planar_heading(base), np.array([-1.0, 0.0, 1.0]), cfg)
    assert out.Psi_yaw == pytest.approx(2 * math.pi - 6.0, abs=1e-12)
    assert out.theta_err == pytest.approx(math.pi - 3.0, abs=1e-12)
    assert out.L_xy == 0.0
    assert out.visible.tolist() == [True, True]
    c = math.cos(math.pi - 3.0)
    expected = (
        0.0 + 0.5 * (1 - c) + 0.5 * (math.pi - 3.0) / math.pi + 0.0 + 0.1 * (2 * math.pi - 6.0) / math.pi
    )
    assert out.cost == pytest.approx(expected, abs=1e-9)


def test_select_candidate_policies() -> None:
    costs: list[float | None] = [None, 0.8, None, 0.3, 0.3, 0.5]
    assert select_candidate(costs, "first_feasible") == 1
    assert select_candidate(costs, "min_cost") == 3
    assert select_candidate([None, None], "min_cost") is None
    assert select_candidate([None, None], "first_feasible") is None
    assert select_candidate([], "min_cost") is None
    with pytest.raises(VisibilityError, match="policy"):
        select_candidate(costs, "best")  # type: ignore[arg-type]


def test_first_lost_step() -> None:
    assert first_lost_step(np.array([True, True, False, True, False])) == 2
    assert first_lost_step(np.array([False, False, True, True])) is None
    assert first_lost_step(np.array([False, True, False])) == 2
    assert first_lost_step(np.array([True])) is None
    assert first_lost_step(np.zeros(0, dtype=bool)) is None


def test_bad_inputs_raise() -> None:
    with pytest.raises(VisibilityError, match="theta_max"):
        VisibilityConfig(theta_max_rad=4.0)
    with pytest.raises(VisibilityError, match="c_min"):
        VisibilityConfig(theta_max_rad=0.5, c_min=1.5)
    with pytest.raises(VisibilityError, match="zero-length"):
        step_visibility(HEAD, np.zeros((1, 3)), np.array([1.0, 0.0, 0.0]), VisibilityConfig(0.5))
    with pytest.raises(VisibilityError, match="no faces"):
        OcclusionRaycaster(trimesh.Trimesh())
