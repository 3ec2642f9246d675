"""The scripted source tasks: what a teleoperator does in the demo house.

* ``drop_trash``: drive to the table, grasp the cola can with the right hand,
  carry it to the bin, drop it in.
* ``bimanual_box``: drive to the side table, lift the box with both hands,
  carry it to the dining table, put it down.

World frame z up, metres. Grasp frames follow the registry's end-effector
frames: x is the approach direction. The hand is rolled so that its thin
side is vertical (the Hey5 hand reaches ~11 cm below its grasp frame when its
z axis points down, ~6 cm when z is horizontal); the TIAGo++ arms are
mirrored, so the left hand's z is the mirror image of the right's, negated.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from services.demo.sim.kinematic_check import SceneCollisionChecker
from services.demo.sim.layout import BIN, BOX, CAN, WorldLayout, pose_matrix
from services.demo.sim.nav2d import OccupancyGrid, astar, occupancy_grid, with_swept_radius
from services.demo.sim.script import Script, ScriptBuilder, ScriptError
from services.geometry.motion import wrap_angle
from services.robots.model import BASE_NQ, Robot

FloatArray = NDArray[np.float64]

TASKS = ("drop_trash", "bimanual_box")
TASK_INSTRUCTIONS = {
    "drop_trash": "pick up the cola can from the table and drop it into the bin",
    "bimanual_box": "lift the box from the side table with both hands and place it on the dining table",
}


def robot_radius(robot: Robot) -> float:
    return float(np.max(np.linalg.norm(np.asarray(robot.spec.base.footprint), axis=1)))


GRASP_RAISE_M = 0.03  # grasp above the object's centre, keeping the hand off the support surface


def heading_matrix(yaw: float, z_axis: tuple[float, float, float] | FloatArray, p: FloatArray) -> FloatArray:
    """Pose at ``p``, x along the horizontal heading ``yaw``, z along ``z_axis`` (perpendicular to x)."""
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.asarray(z_axis, dtype=float)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, p
    return T


def side_grasp(yaw: float, arm: str, p: FloatArray) -> FloatArray:
    """Grasp pose approaching horizontally along ``yaw``; the right hand's z points to the robot's right."""
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return heading_matrix(yaw, right if arm == "right" else -right, p)


def rotate2d(yaw: float, v: tuple[float, float]) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def base_pose_for(
    grid: OccupancyGrid,
    p_target_xy: FloatArray,
    yaw_candidates: list[float],
    offsets: list[tuple[float, float]],
    min_clearance: float,
) -> tuple[FloatArray, float]:
    """First free base pose placing ``p_target_xy`` at ``offset`` in the base frame (offset in metres)."""
    for off in offsets:
        for yaw in yaw_candidates:
            xy = p_target_xy - rotate2d(yaw, off)
            if (
                grid.free((float(xy[0]), float(xy[1])))
                and grid.clearance((float(xy[0]), float(xy[1]))) >= min_clearance
            ):
                return xy, yaw
    raise ScriptError(f"no free base pose near {p_target_xy.tolist()}")


def facing_yaw(layout: WorldLayout, surface_name: str, p_xy: FloatArray) -> float:
    """Yaw facing the table edge nearest to ``p_xy`` (pointing from outside the table into it)."""
    s = layout.tables[surface_name]
    c, sn = math.cos(s.yaw), math.sin(s.yaw)
    d = p_xy - np.asarray(s.center)
    lx, ly = d[0] * c + d[1] * sn, -d[0] * sn + d[1] * c
    gaps = {
        "+x": s.size[0] / 2 - lx,
        "-x": s.size[0] / 2 + lx,
        "+y": s.size[1] / 2 - ly,
        "-y": s.size[1] / 2 + ly,
    }
    edge = min(gaps, key=gaps.__getitem__)
    local_out = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}[edge]
    out = rotate2d(s.yaw, local_out)
    return math.atan2(-out[1], -out[0])


def free_spot_near_edge(
    layout: WorldLayout,
    surface: str,
    yaw_face: float,
    depth_from_edge: float,
    radius: float,
    others: dict[str, tuple[FloatArray, float]],
    clearance: float = 0.03,
) -> FloatArray:
    """A point ``depth_from_edge`` in from the table edge faced with heading ``yaw_face``, as central
    as possible, whose disc of ``radius`` stays on the table and clear of the ``others`` (xy, radius)."""
    s = layout.tables[surface]
    into = rotate2d(yaw_face, (1.0, 0.0))
    lateral = rotate2d(yaw_face, (0.0, 1.0))
    local = rotate2d(-s.yaw, (float(into[0]), float(into[1])))
    half_along = 0.5 * (abs(local[0]) * s.size[0] + abs(local[1]) * s.size[1])
    half_lat = 0.5 * (abs(local[1]) * s.size[0] + abs(local[0]) * s.size[1])
    line = np.asarray(s.center) - into * (half_along - depth_from_edge)
    limit = half_lat - radius
    offsets = sorted(np.arange(-limit, limit + 1e-9, 0.02), key=abs)
    for off in offsets:
        xy = line + off * lateral
        if all(np.linalg.norm(xy - o) >= radius + r + clearance for o, r in others.values()):
            return xy
    raise ScriptError(f"no free spot for a {radius:.2f} m object on {surface}")


def _begin(
    layout: WorldLayout, robot: Robot, fps: float, rng: np.random.Generator, check: SceneCollisionChecker
) -> tuple[ScriptBuilder, OccupancyGrid]:
    objects = {name: o.T_world_obj for name, o in layout.objects.items()}
    objects[BIN] = pose_matrix(
        (layout.bin.center[0], layout.bin.center[1], layout.bin.rim_z / 2), layout.bin.yaw
    )
    b = ScriptBuilder(robot, fps, layout.robot_start, robot.carried_joints(), objects, rng)
    b.scene_collides = check.in_collision
    b.object_radii = {
        name: 0.5 * math.hypot(o.extents[0], o.extents[1]) for name, o in layout.objects.items()
    }
    return b, occupancy_grid(layout, robot_radius(robot), margin=0.06)


FINAL_APPROACH_M = 0.6


def _drive_to(b: ScriptBuilder, grid: OccupancyGrid, xy: FloatArray, yaw: float) -> None:
    """Drive to ``xy`` arriving with heading ``yaw``: A* (inflated by what the arms sweep) to a point
    ``FINAL_APPROACH_M`` before the goal, then straight in, the way an operator parks at furniture."""
    start, goal = (float(b.base[0]), float(b.base[1])), (float(xy[0]), float(xy[1]))
    pre = (goal[0] - FINAL_APPROACH_M * math.cos(yaw), goal[1] - FINAL_APPROACH_M * math.sin(yaw))
    swept = with_swept_radius(grid, b.swept_radius() + 0.05, start, pre, endpoint_zone_m=0.4)
    if swept.free(pre) and grid.segment_free(pre, goal):
        path = [*astar(swept, start, pre), goal]
    else:
        path = astar(with_swept_radius(grid, b.swept_radius() + 0.05, start, goal), start, goal)
    b.drive(path, end_yaw=yaw)


def drop_trash(layout: WorldLayout, robot: Robot, fps: float, rng: np.random.Generator) -> Script:
    with SceneCollisionChecker(robot, layout) as check:
        return _drop_trash(layout, robot, fps, rng, check)


def bimanual_box(layout: WorldLayout, robot: Robot, fps: float, rng: np.random.Generator) -> Script:
    with SceneCollisionChecker(robot, layout) as check:
        return _bimanual_box(layout, robot, fps, rng, check)


def _drop_trash(
    layout: WorldLayout, robot: Robot, fps: float, rng: np.random.Generator, check: SceneCollisionChecker
) -> Script:
    arm = "right" if "right" in robot.spec.arms else next(iter(robot.spec.arms))
    side = 1.0 if arm == "left" else -1.0  # the object sits on the acting arm's side of the base
    can = layout.objects[CAN]
    p_can = can.T_world_obj[:3, 3].copy()
    b, grid = _begin(layout, robot, fps, rng, check)
    r = robot_radius(robot)

    # navigation 1: to the table, the head camera on the can
    b.look_at_point(p_can)
    b.hold(0.6)
    yaw_a = facing_yaw(layout, can.support, p_can[:2])
    xy_a, yaw_a = base_pose_for(
        grid,
        p_can[:2],
        [yaw_a, yaw_a + 0.15, yaw_a - 0.15],
        [(0.62, side * 0.25), (0.66, side * 0.22), (0.70, side * 0.2), (0.62, side * 0.3)],
        r + 0.06,
    )
    _drive_to(b, grid, xy_a, yaw_a)
    b.hold(0.4)
    b.end_segment("navigation", label="approach table")

    # contact 1: grasp the can from the side, lift, bring it in
    T_grasp = side_grasp(yaw_a, arm, p_can + (0.0, 0.0, GRASP_RAISE_M))
    T_pre = T_grasp.copy()
    T_pre[:3, 3] -= 0.12 * T_grasp[:3, 0]
    pre = b.solve_key_pose({arm: T_pre})
    b.move_joints(pre.q[BASE_NQ:], 2.4, arms=[arm])
    b.move_cartesian({arm: T_grasp}, 1.6)
    b.hold(0.2)
    b.set_gripper(arm, 1.0, 0.8)
    b.attach(CAN, arm)
    T_lift = b.ee(arm)
    T_lift[:3, 3] += (0.0, 0.0, 0.10)
    b.move_cartesian({arm: T_lift}, 1.2)
    b.move_joints(robot.carried_joints(b.joints), 2.4, arms=[arm])
    b.end_segment("contact", arms=[arm], obj=CAN, label="grasp can")

    # navigation 2: carry the can to the bin
    p_bin = np.array([layout.bin.center[0], layout.bin.center[1], layout.bin.rim_z])
    b.look_at_point(p_bin)
    toward = math.atan2(p_bin[1] - b.base[1], p_bin[0] - b.base[0])
    yaws = [toward + d for d in (0.0, 0.4, -0.4, 0.8, -0.8, 1.2, -1.2)]
    xy_b, yaw_b = base_pose_for(
        grid, p_bin[:2], yaws, [(0.55, side * 0.30), (0.60, side * 0.30), (0.55, side * 0.38)], r + 0.06
    )
    _drive_to(b, grid, xy_b, yaw_b)
    b.hold(0.4)
    b.end_segment("navigation", label="carry to bin")

    # contact 2: hand over the bin opening, open, let the can fall, retract
    T_over = side_grasp(yaw_b, arm, p_bin + (0.0, 0.0, 0.25))
    over = b.solve_key_pose({arm: T_over})
    b.move_joints(over.q[BASE_NQ:], 2.4, arms=[arm])
    b.hold(0.3)
    b.set_gripper(arm, 0.0, 0.4)
    b.detach(CAN, drop=True)
    b.hold(1.0)
    b.move_joints(robot.carried_joints(b.joints), 2.4, arms=[arm])
    b.hold(0.5)
    b.end_segment("contact", arms=[arm], obj=BIN, label="drop can into bin")
    return b.build(robot.id)


def _bimanual_box(
    layout: WorldLayout, robot: Robot, fps: float, rng: np.random.Generator, check: SceneCollisionChecker
) -> Script:
    if not {"left", "right"} <= set(robot.spec.arms):
        raise ScriptError(
            f"bimanual_box needs a left and a right arm; {robot.id} has {sorted(robot.spec.arms)}"
        )
    box = layout.objects[BOX]
    T_box = box.T_world_obj
    p_box = T_box[:3, 3].copy()
    b, grid = _begin(layout, robot, fps, rng, check)
    r = robot_radius(robot)

    b.look_at_point(p_box)
    b.hold(0.6)
    # face the box square to one of its sides (the hands take the two faces left and right of the
    # robot), preferring the long side and headings close to facing the nearest table edge
    yaw_edge = facing_yaw(layout, box.support, p_box[:2])
    box_yaw = math.atan2(T_box[1, 0], T_box[0, 0])
    long_x = box.extents[0] >= box.extents[1]  # long axis along the box's x: face along its y
    headings = [box_yaw + k * math.pi / 2 for k in range(4)]
    yaw_a_candidates = sorted(
        headings,
        key=lambda y: (
            abs(float(wrap_angle(y - yaw_edge))) > math.pi / 4 + 1e-6,
            (round(abs(math.sin(y - box_yaw))) == 1) != long_x,
            abs(float(wrap_angle(y - yaw_edge))),
        ),
    )
    xy_a, yaw_a = base_pose_for(
        grid, p_box[:2], yaw_a_candidates, [(0.55, 0.0), (0.5, 0.0), (0.6, 0.0)], r + 0.06
    )
    _drive_to(b, grid, xy_a, yaw_a)
    b.hold(0.4)
    b.end_segment("navigation", label="approach side table")

    # grasp the box's two ends (along the robot's lateral axis) with the palms facing inwards
    lateral = np.array([-math.sin(yaw_a), math.cos(yaw_a), 0.0])  # the robot's left
    ext = np.asarray(box.extents)
    R_box = T_box[:3, :3]
    half_lateral = 0.5 * float(np.abs(R_box.T @ lateral) @ ext)  # box half-extent along `lateral`
    grip_off = half_lateral - 0.01
    yaw_right_in = math.atan2(lateral[1], lateral[0])  # right hand approaches toward the robot's left
    yaw_left_in = yaw_right_in + math.pi

    roll = 1.0  # which way the palms' z axes point (forward or back); picked by IK feasibility below

    def grasp_targets(center: FloatArray, back: float) -> dict[str, FloatArray]:
        forward = roll * np.array([lateral[1], -lateral[0], 0.0])
        c = center + (0.0, 0.0, GRASP_RAISE_M)
        return {
            "right": heading_matrix(yaw_right_in, forward, c - (grip_off + back) * lateral),
            "left": heading_matrix(yaw_left_in, -forward, c + (grip_off + back) * lateral),
        }

    # the grasp posture first (clear of the table), then a pre-grasp posture near it, so the final
    # approach is a short joint-space move between two checked postures
    for roll in (1.0, -1.0):
        try:
            grasp = b.solve_key_pose(grasp_targets(p_box, 0.0))
            pre = b.solve_key_pose(grasp_targets(p_box, 0.10), near=grasp.q[BASE_NQ:])
            break
        except ScriptError:
            if roll < 0:
                raise
    b.move_joints(pre.q[BASE_NQ:], 2.6, arms=["left", "right"])
    b.move_joints(grasp.q[BASE_NQ:], 1.5, arms=["left", "right"])
    b.hold(0.2)
    b.set_gripper("left", 0.6, 0.6)
    b.set_gripper("right", 0.6, 0.6)
    b.attach(BOX, "right")
    lift_c = p_box + (0.0, 0.0, 0.12)
    b.move_cartesian(grasp_targets(lift_c, 0.0), 1.4, elbows_up=True)
    carry_c = lift_c.copy()
    carry_c[:2] = b.base[:2] + rotate2d(float(b.base[2]), (0.45, 0.0))
    # carry above every table top so the box clears the destination table's edge
    carry_c[2] = max(lift_c[2], max(t.z for t in layout.tables.values()) + ext[2] / 2 + 0.08)
    b.move_cartesian(grasp_targets(carry_c, 0.0), 1.6, elbows_up=True)
    b.end_segment("contact", arms=["left", "right"], obj=BOX, label="lift box")

    # carry to the dining table
    dining = [n for n in layout.tables if n != box.support][0]
    surf = layout.tables[dining]
    yaw_place = facing_yaw(layout, dining, b.base[:2])  # the edge on the robot's side
    others = {n: T[:2, 3] for n, T in b.objects.items() if n not in (BOX, BIN)}
    xy_place = free_spot_near_edge(
        layout,
        dining,
        yaw_place,
        0.25,
        b.object_radii[BOX],
        {n: (xy, b.object_radii.get(n, 0.1)) for n, xy in others.items()},
    )
    p_place = np.array([xy_place[0], xy_place[1], surf.z + ext[2] / 2])
    b.look_at_point(p_place)
    xy_b, yaw_b = base_pose_for(
        grid, p_place[:2], [yaw_place], [(0.6, 0.0), (0.65, 0.0), (0.55, 0.0)], r + 0.06
    )
    # the carried box sweeps the hands' span: drive with the arms holding the carry pose
    _drive_to(b, grid, xy_b, yaw_b)
    b.hold(0.4)
    b.end_segment("navigation", label="carry box to dining table")

    lateral = np.array([-math.sin(yaw_b), math.cos(yaw_b), 0.0])
    yaw_right_in = math.atan2(lateral[1], lateral[0])
    yaw_left_in = yaw_right_in + math.pi
    above = p_place + (0.0, 0.0, 0.06)
    b.move_cartesian(grasp_targets(above, 0.0), 1.6, elbows_up=True)
    b.move_cartesian(grasp_targets(p_place + (0.0, 0.0, 0.002), 0.0), 1.0, elbows_up=True)
    b.detach(BOX, drop=True)
    b.set_gripper("left", 0.0, 0.5)
    b.set_gripper("right", 0.0, 0.5)
    # hands free again: back off and up to a checked posture near the current one, then tuck the arms
    away = b.solve_key_pose(grasp_targets(p_place + (0.0, 0.0, 0.12), 0.10), near=b.joints)
    b.move_joints(away.q[BASE_NQ:], 1.5, arms=["left", "right"])
    b.move_joints(robot.carried_joints(b.joints), 2.4, arms=["left", "right"])
    b.hold(0.5)
    b.end_segment("contact", arms=["left", "right"], obj=BOX, label="place box")
    return b.build(robot.id)


TASK_SCRIPTS: dict[str, Callable[[WorldLayout, Robot, float, np.random.Generator], Script]] = {
    "drop_trash": drop_trash,
    "bimanual_box": bimanual_box,
}
