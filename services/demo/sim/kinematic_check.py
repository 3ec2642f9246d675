"""Robot-vs-scene collision checks in pybullet (closest points between robot links and static bodies).

World frame z up, metres. The floor is not checked (the wheels stand on it).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
from numpy.typing import NDArray

from services.demo.sim.layout import WorldLayout
from services.demo.sim.script import Script
from services.demo.sim.world import spawn_world
from services.robots.model import Robot
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state

FloatArray = NDArray[np.float64]


class SceneCollisionChecker:
    """A pybullet client with the layout's static bodies and the robot; call :meth:`close` when done."""

    def __init__(
        self, robot: Robot, layout: WorldLayout, asset_dir: Path | None = None, margin_m: float = 0.05
    ):
        self.robot = robot
        self.margin_m = margin_m
        self._tmp = None if asset_dir is not None else tempfile.TemporaryDirectory(prefix="wanda-check-")
        self.client = p.connect(p.DIRECT)
        try:
            root = Path(asset_dir) if asset_dir is not None else Path(self._tmp.name)  # type: ignore[union-attr]
            self.world = spawn_world(self.client, layout, root)
            self.body, self.index = load_pybullet_robot(self.client, robot)
        except BaseException:
            self.close()
            raise
        self.statics = [bid for name, bid in self.world.static.items() if name != "floor"]

    def set_state(self, base_xyyaw: FloatArray, joint_values: dict[str, float]) -> None:
        """Pose the robot: planar base ``(x, y, yaw)`` in the world frame and the named joints."""
        set_pybullet_state(self.client, self.body, self.index, base_xyyaw, joint_values)

    def min_distance(self, base_xyyaw: FloatArray, joints: FloatArray) -> float:
        """Smallest signed distance (m, negative = penetration) from the robot to the scene, capped at
        ``margin_m``."""
        self.set_state(base_xyyaw, dict(zip(self.robot.joint_names, joints, strict=True)))
        p.performCollisionDetection(physicsClientId=self.client)
        d = self.margin_m
        for sid in self.statics:
            for cp in p.getClosestPoints(self.body, sid, distance=self.margin_m, physicsClientId=self.client):
                d = min(d, cp[8])
        return float(d)

    def in_collision(self, base_xyyaw: FloatArray, joints: FloatArray, tolerance_m: float = 0.002) -> bool:
        return self.min_distance(base_xyyaw, joints) < -tolerance_m

    def close(self) -> None:
        p.disconnect(self.client)
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> SceneCollisionChecker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def scene_collisions(
    robot: Robot,
    layout: WorldLayout,
    script: Script,
    asset_dir: Path,
    stride: int = 3,
    tolerance_m: float = 0.002,
) -> dict[str, Any]:
    """Frames (every ``stride``-th) where a robot link penetrates a static body (floor excluded) deeper
    than ``tolerance_m``; also the smallest robot-scene distance seen."""
    checker = SceneCollisionChecker(robot, layout, asset_dir)
    try:
        frames = range(0, script.n_frames, stride)
        dist = np.array([checker.min_distance(script.base[k], script.joints[k]) for k in frames])
    finally:
        checker.close()
    return {
        "checked_frames": len(frames),
        "colliding_frames": [k for k, d in zip(frames, dist, strict=True) if d < -tolerance_m],
        "min_distance_m": float(dist.min()) if len(dist) else None,
    }
