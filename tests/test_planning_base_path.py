"""Base navigation (occupancy map of a scene mesh, SE(2) RRT-Connect, retiming) against hand-computed values.

Scenes: a 6 x 6 m floor at z = 0 spanning [-3, 3]^2 plus trimesh boxes. With the default 0.5 m
padding and 0.05 m cells the grid origin is (-3.5, -3.5), so cell boundaries lie on multiples of
0.05 m; box faces are placed off those lines so each cell's expected state is unambiguous.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import trimesh

from services.geometry.motion import trapezoid_duration, wrap_angle
from services.geometry.transforms import base_velocities, cumulative_yaw, path_length_xy
from services.planning.base_path import BasePathConfig, plan_base_path, retime_base_path
from services.planning.occupancy import OccupancyGrid2D, PlanningInputError, occupancy_from_mesh

RES = 0.05
ORIGIN = -3.5
RADIUS = 0.25


def _box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _floor(half: float = 3.0) -> trimesh.Trimesh:
    v = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _wall(x0: float, x1: float, y0: float, y1: float, height: float = 1.0) -> trimesh.Trimesh:
    return _box(((x0 + x1) / 2, (y0 + y1) / 2, height / 2), (x1 - x0, y1 - y0, height))


def _arrays(parts: list[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of several meshes stacked into one triangle soup."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    v = np.concatenate([p.vertices for p in parts])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offsets[:-1], strict=True)])
    return v, f


def _grid(*parts: trimesh.Trimesh, require_floor: bool = True) -> OccupancyGrid2D:
    v, f = _arrays(list(parts))
    return occupancy_from_mesh(v, f, require_floor=require_floor)


def _overlap_cells(lo: float, hi: float, n: int) -> np.ndarray:
    """Cells (index along one axis) whose [ORIGIN + i RES, ORIGIN + (i + 1) RES] overlaps [lo, hi]."""
    i = np.arange(n)
    return (ORIGIN + (i + 1) * RES > lo) & (ORIGIN + i * RES < hi)


def _room() -> list[trimesh.Trimesh]:
    """Floor plus four 0.1 m thick, 1 m high walls along its edges (inner faces at +-2.9)."""
    return [
        _floor(),
        _wall(-3.0, 3.0, -3.0, -2.9),
        _wall(-3.0, 3.0, 2.9, 3.0),
        _wall(-3.0, -2.9, -3.0, 3.0),
        _wall(2.9, 3.0, -3.0, 3.0),
    ]


def _corridor() -> OccupancyGrid2D:
    """Room split by a wall along y in [-0.04, 0.06] with a gap for x in [1.02, 1.98]."""
    return _grid(*_room(), _wall(-3.0, 1.02, -0.04, 0.06), _wall(1.98, 3.0, -0.04, 0.06))


# ---------------------------------------------------------------------------------------------- occupancy


def test_box_footprint_occupied_floor_known_and_clearance_matches_distance() -> None:
    g = _grid(_floor(), _box((1.0, 0.5, 0.4), (0.62, 0.42, 0.8)))  # x in [0.69, 1.31], y in [0.29, 0.71]
    assert g.origin_xy == pytest.approx((ORIGIN, ORIGIN))
    assert g.occupied.shape == (140, 140)
    assert g.bounds == pytest.approx((-3.5, -3.5, 3.5, 3.5))
    expected = _overlap_cells(0.29, 0.71, 140)[:, None] & _overlap_cells(0.69, 1.31, 140)[None, :]
    assert expected.sum() == 14 * 10
    np.testing.assert_array_equal(g.occupied, expected)
    centres = ORIGIN + (np.arange(140) + 0.5) * RES
    inside = np.abs(centres) < 3.0
    np.testing.assert_array_equal(g.known_floor, inside[:, None] & inside[None, :])

    # (2.0, 0.5) faces the box's +x face at 0.69 m; (-2.6, -2.0) is 0.4 m from the floor's edge x = -3.
    pts = np.array([[2.0, 0.5], [-2.6, -2.0], [1.0, 0.5], [3.2, 0.0]])
    c = g.clearance_at(pts)
    assert abs(c[0] - 0.69) <= RES
    assert abs(c[1] - 0.40) <= RES
    assert c[2] == 0.0 and c[3] == 0.0
    assert g.clearance_at(np.array([[10.0, 0.0], [0.0, -4.0]])).tolist() == [0.0, 0.0]
    np.testing.assert_array_equal(g.free(pts, 0.35), [True, True, False, False])
    np.testing.assert_array_equal(
        g.cell_of(np.array([[-3.5, -3.5], [1.0, 0.5], [-3.58, 0.0]])), [[0, 0], [80, 90], [70, -2]]
    )


def test_table_top_on_thin_legs_blocks_its_footprint_but_a_high_canopy_does_not() -> None:
    legs = [_box((sx * 0.47, sy * 0.27, 0.365), (0.04, 0.04, 0.73)) for sx in (-1, 1) for sy in (-1, 1)]
    top = _box((0.0, 0.0, 0.75), (1.02, 0.62, 0.04))  # x in [-0.51, 0.51], y in [-0.31, 0.31]
    canopy = _box((-1.8, -1.8, 2.1), (0.8, 0.8, 0.05))  # 2.075 m above the floor: above z_max
    g = _grid(_floor(), top, canopy, *legs)
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(-0.3, 0.3, 13))
    under = np.column_stack([xs.ravel(), ys.ravel()])
    rc = g.cell_of(under)
    assert g.occupied[rc[:, 0], rc[:, 1]].all()
    beside = np.array([[0.58, 0.0], [-0.58, 0.0], [0.0, 0.38], [0.0, -0.38]])
    rc = g.cell_of(beside)
    assert not g.occupied[rc[:, 0], rc[:, 1]].any()
    expected = _overlap_cells(-0.31, 0.31, 140)[:, None] & _overlap_cells(-0.51, 0.51, 140)[None, :]
    np.testing.assert_array_equal(g.occupied, expected)  # the canopy marks nothing
    assert g.free(np.array([[-1.8, -1.8]]), 0.3)[0]


def test_unobserved_floor_is_blocked_only_when_required() -> None:
    parts = (_floor(), _box((1.0, 0.5, 0.4), (0.62, 0.42, 0.8)))
    g = _grid(*parts)
    p = np.array([[3.3, 0.0]])  # in the padding: no floor observed
    assert not g.known_floor[tuple(g.cell_of(p)[0])]
    assert g.clearance_at(p)[0] == 0.0 and not g.free(p, 0.1)[0]
    g2 = _grid(*parts, require_floor=False)
    # Only the map edge at x = 3.5 bounds it: cell centre 3.325 is 0.2 m from the outside ring's centre.
    assert g2.clearance_at(p)[0] == pytest.approx(0.2)
    assert g2.free(p, 0.1)[0] and not g2.free(p, 0.25)[0]
    np.testing.assert_array_equal(g2.occupied, g.occupied)


def test_small_floor_holes_are_closed_and_large_ones_stay_blocked() -> None:
    # Floor of 0.1 m quads; drop one quad (a 2 x 2 cell hole) and a 3 x 3 block (a 6 x 6 cell hole).
    n = 60
    xs = np.linspace(-3.0, 3.0, n + 1)
    vx, vy = np.meshgrid(xs, xs)
    v = np.column_stack([vx.ravel(), vy.ravel(), np.zeros(vx.size)])
    qi, qj = np.meshgrid(np.arange(n), np.arange(n))  # quad (row qj, col qi)
    small = (qj == 40) & (qi == 40)  # x, y in [1.0, 1.1]
    large = (qj >= 10) & (qj < 13) & (qi >= 10) & (qi < 13)  # x, y in [-2.0, -1.7]
    a = (qj * (n + 1) + qi)[~(small | large)]
    f = np.concatenate([np.column_stack([a, a + 1, a + n + 2]), np.column_stack([a, a + n + 2, a + n + 1])])
    g = occupancy_from_mesh(v, f)
    # Small hole: cell centres 1.025, 1.075 -> rows/cols 90, 91. Large: centres -1.975..-1.725 -> 30..35.
    np.testing.assert_array_equal(
        g.cell_of(np.array([[1.025, 1.075], [-1.975, -1.725]])), [[91, 90], [35, 30]]
    )
    assert g.known_floor[90:92, 90:92].all()
    assert g.free(np.array([[1.05, 1.05]]), 0.3)[0]
    assert not g.known_floor[30:36, 30:36].any()
    assert g.known_floor.sum() == 120 * 120 - 36  # the floor square minus exactly the large hole
    assert g.clearance_at(np.array([[-1.85, -1.85]]))[0] == 0.0


def test_large_mesh_rasterises_fast_and_agrees_with_the_simple_scene() -> None:
    rng = np.random.default_rng(0)
    n = 318  # a noisy 6 x 6 m floor of 2 * 317^2 = 200,978 triangles, like a TSDF reconstruction
    xs = np.linspace(-3.0, 3.0, n)
    vx, vy = np.meshgrid(xs, xs)
    v = np.column_stack([vx.ravel(), vy.ravel(), rng.normal(0.0, 0.002, vx.size)])
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    f = np.concatenate([np.column_stack([a, a + 1, a + n]), np.column_stack([a + 1, a + n + 1, a + n])])
    box = _box((1.0, 0.5, 0.4), (0.62, 0.42, 0.8)).subdivide().subdivide()
    mv, mf = _arrays([trimesh.Trimesh(v, f, process=False), box])
    assert len(mf) > 200_000
    t0 = time.perf_counter()
    g = occupancy_from_mesh(mv, mf)
    elapsed = time.perf_counter() - t0
    print(f"occupancy_from_mesh: {len(mf)} triangles, {g.occupied.size} cells: {elapsed * 1e3:.0f} ms")
    assert elapsed < 2.0
    expected = _overlap_cells(0.29, 0.71, 140)[:, None] & _overlap_cells(0.69, 1.31, 140)[None, :]
    np.testing.assert_array_equal(g.occupied, expected)
    centres = ORIGIN + (np.arange(140) + 0.5) * RES
    inside = np.abs(centres) < 3.0
    np.testing.assert_array_equal(g.known_floor, inside[:, None] & inside[None, :])


def test_bad_mesh_inputs_raise_planning_input_error() -> None:
    with pytest.raises(PlanningInputError, match="non-empty"):
        occupancy_from_mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    with pytest.raises(PlanningInputError, match="outside"):
        occupancy_from_mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(PlanningInputError, match="z_min_m"):
        occupancy_from_mesh(np.eye(3), np.array([[0, 1, 2]]), z_min_m=0.02)


# ---------------------------------------------------------------------------------------------- planning


def test_empty_room_straight_path_is_exact_two_waypoints() -> None:
    g = _grid(*_room())
    r = plan_base_path(g, (-1.0, -1.0), (1.5, 1.0), RADIUS)
    assert r.reason == "ok"
    assert r.waypoints is not None
    np.testing.assert_array_equal(r.waypoints, [[-1.0, -1.0], [1.5, 1.0]])
    same = plan_base_path(g, (0.2, 0.3), (0.2005, 0.3), RADIUS)
    np.testing.assert_array_equal(same.waypoints, [[0.2, 0.3], [0.2005, 0.3]])


def test_blocked_corridor_forces_a_detour_through_the_gap() -> None:
    g = _corridor()
    start, goal = np.array([-1.5, -1.5]), np.array([-1.5, 1.5])
    assert not g.segment_free(start, goal, RADIUS)
    r = plan_base_path(g, start, goal, RADIUS)
    assert r.reason == "ok" and r.waypoints is not None
    w = r.waypoints
    print(f"plan_base_path (corridor): {r.planning_time_s * 1e3:.1f} ms, {len(w)} waypoints")
    np.testing.assert_array_equal(w[0], start)
    np.testing.assert_array_equal(w[-1], goal)
    assert all(g.segment_free(w[i], w[i + 1], RADIUS) for i in range(len(w) - 1))
    # Where the polyline crosses the wall's line y = 0.01, it is inside the gap.
    crossings = [
        a[0] + (0.01 - a[1]) / (b[1] - a[1]) * (b[0] - a[0])
        for a, b in zip(w[:-1], w[1:], strict=True)
        if (a[1] - 0.01) * (b[1] - 0.01) < 0
    ]
    assert len(crossings) == 1
    assert 1.02 + RADIUS - RES <= crossings[0] <= 1.98 - RADIUS + RES
    length = float(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1)))
    # Lower bound: bending round the wall's end (1.02, +-0.05) at distance RADIUS.
    bound = 2 * math.hypot(1.02 + RADIUS - start[0], 1.5 - 0.06)
    assert length > np.linalg.norm(goal - start) + 2.0
    assert bound - 2 * RES < length < 1.15 * bound


def test_goals_near_an_earlier_answer_reuse_its_way_through_the_gap() -> None:
    g = _corridor()
    start = np.array([-1.5, -1.5])
    previous: list[np.ndarray] = []
    first = plan_base_path(g, start, (-1.5, 1.5), RADIUS, previous=previous)
    assert first.reason == "ok" and len(previous) == 1  # a search's answer is kept
    assert previous[0] is first.waypoints
    for goal in (np.array([-1.2, 1.6]), np.array([-1.8, 1.2]), np.array([0.0, 1.5])):
        r = plan_base_path(g, start, goal, RADIUS, previous=previous)
        assert r.reason == "ok" and r.waypoints is not None
        w = r.waypoints
        np.testing.assert_array_equal(w[0], start)
        np.testing.assert_array_equal(w[-1], goal)
        assert all(g.segment_free(w[i], w[i + 1], RADIUS) for i in range(len(w) - 1))
        assert len(previous) == 1  # reused: no new search
    # another start does not reuse the first start's answers
    other = plan_base_path(g, (1.5, -1.5), (-1.5, 1.5), RADIUS, previous=previous)
    assert other.reason == "ok" and len(previous) == 2


def test_start_or_goal_in_collision_and_walled_off_goal() -> None:
    g = _corridor()
    assert plan_base_path(g, (-1.5, -1.5), (-1.0, 0.0), RADIUS).reason == "goal_in_collision"
    assert plan_base_path(g, (0.0, 0.1), (-1.0, -1.5), RADIUS).reason == "start_in_collision"
    assert plan_base_path(g, (0.0, -1.0), (3.2, 0.0), RADIUS).reason == "goal_in_collision"  # off the floor

    # A closed 1.4 m square pen round (1.5, 1.5): free inside but unreachable.
    pen = [
        _wall(0.75, 2.25, 0.75, 0.85),
        _wall(0.75, 2.25, 2.15, 2.25),
        _wall(0.75, 0.85, 0.75, 2.25),
        _wall(2.15, 2.25, 0.75, 2.25),
    ]
    gp = _grid(*_room(), *pen)
    assert gp.free(np.array([[1.5, 1.5]]), RADIUS)[0]
    assert not gp.connected(np.array([-1.5, -1.5]), np.array([1.5, 1.5]), RADIUS)
    # the pen's inside is another component of the free cells: no search is started, so its time limit
    # is not spent
    cfg = BasePathConfig(time_limit_s=5.0)
    r = plan_base_path(gp, (-1.5, -1.5), (1.5, 1.5), RADIUS, cfg)
    assert r.reason == "no_path" and r.waypoints is None
    assert r.planning_time_s < cfg.time_limit_s


def test_connected_components_are_eight_connected_and_per_radius() -> None:
    # two free cells touching only at a corner: half-cell samples can pass from one to the other
    free = np.zeros((5, 5), dtype=bool)
    free[1, 1] = free[2, 2] = True
    free[4, 0:5] = True
    clearance = np.where(free, 1.0, 0.0)
    g = OccupancyGrid2D((0.0, 0.0), 1.0, ~free, np.ones_like(free), clearance)
    assert g.connected(np.array([1.5, 1.5]), np.array([2.5, 2.5]), 0.5)
    assert not g.connected(np.array([1.5, 1.5]), np.array([0.5, 4.5]), 0.5)  # the bottom row is apart
    assert g.connected(np.array([0.5, 4.5]), np.array([4.9, 4.1]), 0.5)
    assert not g.connected(np.array([1.5, 1.5]), np.array([1.5, 1.5]), 1.5)  # not free at that radius
    assert not g.connected(np.array([1.5, 1.5]), np.array([-0.5, 1.5]), 0.5)  # off the grid
    # the corridor's two halves join through the gap for the base, not for a disc wider than the gap
    c = _corridor()
    a, b = np.array([-1.5, -1.5]), np.array([-1.5, 1.5])
    assert c.connected(a, b, RADIUS)
    assert not c.connected(a, b, 0.6)
    assert plan_base_path(c, a, b, 0.6).reason == "no_path"


def test_same_seed_gives_identical_waypoints() -> None:
    g = _corridor()
    start, goal = (-1.5, -1.5), (-1.5, 1.5)
    a = plan_base_path(g, start, goal, RADIUS, BasePathConfig(seed=3))
    b = plan_base_path(g, start, goal, RADIUS, BasePathConfig(seed=3))
    assert a.waypoints is not None and b.waypoints is not None
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    # Without OMPL's simplification the kept vertices are RRT samples: the seed visibly matters.
    raw = [plan_base_path(g, start, goal, RADIUS, BasePathConfig(seed=s, simplify=False)) for s in (0, 0, 1)]
    assert all(r.reason == "ok" for r in raw)
    np.testing.assert_array_equal(raw[0].waypoints, raw[1].waypoints)
    w0, w2 = raw[0].waypoints, raw[2].waypoints
    assert w0 is not None and w2 is not None
    assert w0.shape != w2.shape or not np.array_equal(w0, w2)


# ---------------------------------------------------------------------------------------------- retiming

FPS, V, W, A, ALPHA = 30.0, 0.5, 1.0, 0.8, 1.5


def test_retime_single_edge_has_hand_computed_duration() -> None:
    traj = retime_base_path(np.array([[0.0, 0.0], [2.0, 0.0]]), 0.0, 0.0, FPS, V, W, A, ALPHA)
    # Aligned already: one drive of 2 m, T = 2 / 0.5 + 0.5 / 0.8 = 4.625 s -> ceil(138.75) = 139 steps.
    assert trapezoid_duration(2.0, V, A) == pytest.approx(4.625)
    assert traj.shape == (1 + 139, 3)
    np.testing.assert_array_equal(traj[0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(traj[-1], [2.0, 0.0, 0.0])
    assert path_length_xy(traj) == pytest.approx(2.0)
    assert cumulative_yaw(traj) == 0.0


def test_retime_corridor_path_respects_limits_and_ends_at_goal() -> None:
    g = _corridor()
    w = plan_base_path(g, (-1.5, -1.5), (-1.5, 1.5), RADIUS).waypoints
    assert w is not None
    start_yaw, end_yaw = 3.0, -2.5
    traj = retime_base_path(w, start_yaw, end_yaw, FPS, V, W, A, ALPHA)
    np.testing.assert_array_equal(traj[0], [w[0, 0], w[0, 1], start_yaw])
    np.testing.assert_array_equal(traj[-1, :2], w[-1])
    assert abs(float(wrap_angle(traj[-1, 2] - end_yaw))) < 1e-9

    dt = 1.0 / FPS
    dp = np.diff(traj[:, :2], axis=0)
    dyaw = np.diff(traj[:, 2])
    tol = 1e-6
    assert np.max(np.linalg.norm(dp, axis=1)) / dt <= V + tol
    assert np.max(np.abs(dyaw)) / dt <= W + tol  # also shows yaw is unwrapped
    assert np.max(np.linalg.norm(np.diff(dp, axis=0), axis=1)) / dt**2 <= A + tol
    assert np.max(np.abs(np.diff(dyaw))) / dt**2 <= ALPHA + tol
    # Turn, then drive: never both in one step.
    assert not np.any((np.linalg.norm(dp, axis=1) > 1e-12) & (np.abs(dyaw) > 1e-12))

    seg_len = np.linalg.norm(np.diff(w, axis=0), axis=1)
    assert path_length_xy(traj) == pytest.approx(float(seg_len.sum()), abs=1e-9)
    headings = np.arctan2(np.diff(w[:, 1]), np.diff(w[:, 0]))
    yaws = np.concatenate([[start_yaw], headings, [end_yaw]])
    expected_turn = float(np.sum(np.abs(wrap_angle(np.diff(yaws)))))
    assert cumulative_yaw(traj) == pytest.approx(expected_turn, abs=1e-9)


def test_base_velocities_integrate_back_to_the_path() -> None:
    w = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 2.0], [-0.5, 2.2]])
    traj = retime_base_path(w, -3.0, 2.0, FPS, V, W, A, ALPHA)
    vel = base_velocities(traj, FPS)
    assert vel.shape == traj.shape
    np.testing.assert_array_equal(vel[-1], [0.0, 0.0, 0.0])
    assert np.max(np.abs(vel[:, 1])) < 1e-9  # turn-drive-turn never slides sideways
    assert np.max(vel[:, 0]) <= V + 1e-6 and np.min(vel[:, 0]) >= -1e-9
    assert np.max(np.abs(vel[:, 2])) <= W + 1e-6
    pose = traj[0].copy()
    rebuilt = [pose.copy()]
    for vx, vy, wz in vel[:-1]:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose += np.array([c * vx - s * vy, s * vx + c * vy, wz]) / FPS
        rebuilt.append(pose.copy())
    np.testing.assert_allclose(np.array(rebuilt), traj, atol=1e-9)


def test_cell_centres_and_containment() -> None:
    grid = OccupancyGrid2D(
        origin_xy=(-1.0, 2.0),
        resolution_m=0.1,
        occupied=np.zeros((20, 30), dtype=bool),
        known_floor=np.ones((20, 30), dtype=bool),
        clearance_m=np.ones((20, 30)),
    )
    xy = np.array([[-0.96, 2.04], [1.94, 3.97], [-1.01, 2.5]])
    rc = grid.cell_of(xy)
    assert rc.tolist() == [[0, 0], [19, 29], [5, -1]]
    assert grid.contains(rc).tolist() == [True, True, False]
    np.testing.assert_allclose(grid.centre_of(rc[:2]), [[-0.95, 2.05], [1.95, 3.95]], atol=1e-12)


def test_holonomic_drive_slides_sideways_where_turn_drive_turn_turns() -> None:
    """A base 1.5 m to the robot's left, same heading at the end: the holonomic base slides there without
    turning, in less time; the differential one turns a quarter turn each way. The checker's
    differential-drive rule passes the turn-drive-turn motion and rejects the slide."""
    from services.planning.check_report import CheckConfig, Messages
    from services.planning.kinematic_checks import check_base_limits
    from services.robots.registry import get_robot_spec

    w = np.array([[0.0, 0.0], [0.0, 1.5]])
    diff = retime_base_path(w, 0.0, 0.0, FPS, V, W, A, ALPHA)
    holo = retime_base_path(w, 0.0, 0.0, FPS, V, W, A, ALPHA, holonomic=True)
    v_diff, v_holo = base_velocities(diff, FPS), base_velocities(holo, FPS)
    assert np.max(np.abs(v_diff[:, 1])) < 1e-9 and cumulative_yaw(diff) == pytest.approx(np.pi)
    assert np.max(np.abs(v_holo[:, 1])) == pytest.approx(V) and cumulative_yaw(holo) == 0.0
    assert len(holo) < len(diff) - 2 * FPS  # the two quarter turns took over two seconds
    np.testing.assert_array_equal(holo[-1], [0.0, 1.5, 0.0])

    def sideways(drive: str, base: np.ndarray) -> int:
        spec = get_robot_spec("tiago_dual").base.model_copy(update={"drive": drive})
        msgs = Messages(CheckConfig())
        check_base_limits(spec, base, FPS, CheckConfig(), msgs)
        return sum("sideways" in t for t in msgs.text["base_limits"])

    assert sideways("differential", diff) == 0
    assert sideways("differential", holo) > 0  # must fail: a differential drive cannot slide
    assert sideways("holonomic", holo) == 0


def test_holonomic_drive_turns_while_it_drives_within_limits() -> None:
    w = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 2.0]])
    traj = retime_base_path(w, 3.0, -2.5, FPS, V, W, A, ALPHA, holonomic=True)
    np.testing.assert_array_equal(traj[0], [0.0, 0.0, 3.0])
    np.testing.assert_array_equal(traj[-1, :2], w[-1])
    assert abs(float(wrap_angle(traj[-1, 2] + 2.5))) < 1e-9
    dt, tol = 1.0 / FPS, 1e-6
    dp, dyaw = np.diff(traj[:, :2], axis=0), np.diff(traj[:, 2])
    assert np.max(np.linalg.norm(dp, axis=1)) / dt <= V + tol
    assert np.max(np.abs(dyaw)) / dt <= W + tol
    assert np.max(np.linalg.norm(np.diff(dp, axis=0), axis=1)) / dt**2 <= A + tol
    assert np.max(np.abs(np.diff(dyaw))) / dt**2 <= ALPHA + tol
    assert np.any((np.linalg.norm(dp, axis=1) > 1e-6) & (np.abs(dyaw) > 1e-6))  # both in one step
    assert path_length_xy(traj) == pytest.approx(float(np.linalg.norm(np.diff(w, axis=0), axis=1).sum()))
    assert cumulative_yaw(traj) == pytest.approx(abs(float(wrap_angle(-2.5 - 3.0))), abs=1e-9)
    # the last edge (the straight-in leg to furniture) is driven at the goal heading, as planned for
    last = np.linalg.norm(traj[:, :2] - w[1], axis=1).argmin()
    assert np.all(np.abs(wrap_angle(traj[last:, 2] + 2.5)) < 1e-9)
