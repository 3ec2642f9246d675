"""configure keeps the demo's approach side of a non-symmetric object open (``demo_side_reachable``).

The replay keeps the hand's pose relative to the object, so a bin turned with the side the demo came from
against a wall cannot be worked from the room side without turning the grasp around: configure rejects
that placement (``approach_blocked``) instead of handing the planner an impossible one.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from services.geometry.transforms import yaw_pose
from services.planning.configure import SIDE_FAN_RAD, demo_side_reachable, drivable_region, reachable_from
from services.planning.occupancy import OccupancyGrid2D, _clearance

RES = 0.05
ROBOT_R = 0.3


def _room() -> OccupancyGrid2D:
    # a 6 x 4 m room (x in [0, 6], y in [0, 4]) with its walls one cell thick
    occ = np.zeros((80, 120), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return OccupancyGrid2D((0.0, 0.0), RES, occ, ~occ, _clearance(occ, RES))


def _contact() -> Any:
    # the demo's base stood 0.8 m in front of the object's +x face, facing it
    T_obj = yaw_pose(2.0, 2.0, 0.3, 0.0)
    base = np.array([[2.8, 2.0, np.pi]])
    return SimpleNamespace(T_world_obj_ref=T_obj, base=base, ref=0)


def test_the_demo_side_against_the_wall_is_blocked_and_the_room_side_is_not() -> None:
    grid = _room()
    reachable = reachable_from(grid, drivable_region(grid, ROBOT_R), ROBOT_R)
    c = _contact()
    # placed 0.35 m from the east wall (x = 6): with yaw 0 the demo's side (+x) faces the wall
    assert not demo_side_reachable(reachable, c, yaw_pose(5.6, 2.0, 0.3, 0.0))
    # turned around, the demo's side faces the room
    assert demo_side_reachable(reachable, c, yaw_pose(5.6, 2.0, 0.3, np.pi))
    # turned a quarter: the demo's side faces along the wall, where a base fits 0.8 m away
    assert demo_side_reachable(reachable, c, yaw_pose(5.6, 2.0, 0.3, np.pi / 2))
    # in the middle of the room every yaw is fine
    assert all(demo_side_reachable(reachable, c, yaw_pose(3.0, 2.0, 0.3, y)) for y in np.linspace(-3, 3, 7))


def test_the_fan_is_what_decides() -> None:
    # free space only at bearings beyond the fan: reachable alone would say yes, the side test no. A base
    # fits only north of the object (everything south of y = 2.45 m is blocked: at 0.8 m and 60 deg from
    # east its centre would be 0.24 m from that), the demo came from the east
    grid = _room()
    occ = grid.occupied.copy()
    occ[:49, :] = True
    blocked = OccupancyGrid2D((0.0, 0.0), RES, occ, ~occ, _clearance(occ, RES))
    reachable = reachable_from(blocked, drivable_region(blocked, ROBOT_R), ROBOT_R)
    c = _contact()
    T = yaw_pose(3.0, 2.0, 0.3, 0.0)
    assert reachable(np.array([3.0, 2.8]), 0.0)  # 0.8 m north of it a base fits
    assert np.pi / 2 > SIDE_FAN_RAD
    assert not demo_side_reachable(reachable, c, T)
    assert demo_side_reachable(reachable, c, yaw_pose(3.0, 2.0, 0.3, np.pi / 2))  # demo side turned north
