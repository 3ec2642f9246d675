"""Robot-vs-scene collision check of a scripted demo (pybullet closest points on the true states)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from services.demo.sim.layout import WorldLayout
from services.demo.sim.script import Script
from services.demo.sim.world import spawn_world
from services.robots.model import Robot
from services.robots.pybullet_urdf import pybullet_urdf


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
    client = p.connect(p.DIRECT)
    try:
        world = spawn_world(client, layout, asset_dir)
        body = p.loadURDF(str(pybullet_urdf(robot.spec)), useFixedBase=True, physicsClientId=client)
        index = {
            p.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=client))
        }
        for name, v in robot.locked_values.items():
            if name in index:
                p.resetJointState(body, index[name], v, physicsClientId=client)
        statics = [bid for name, bid in world.static.items() if name != "floor"]
        colliding: list[int] = []
        min_dist = np.inf
        for k in range(0, script.n_frames, stride):
            x, y, yaw = script.base[k]
            p.resetBasePositionAndOrientation(
                body, [x, y, 0], p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client
            )
            for name, v in zip(robot.joint_names, script.joints[k], strict=True):
                p.resetJointState(body, index[name], float(v), physicsClientId=client)
            p.performCollisionDetection(physicsClientId=client)
            hit = False
            for sid in statics:
                for cp in p.getClosestPoints(body, sid, distance=0.05, physicsClientId=client):
                    min_dist = min(min_dist, cp[8])
                    if cp[8] < -tolerance_m:
                        hit = True
            if hit:
                colliding.append(k)
        return {
            "checked_frames": len(range(0, script.n_frames, stride)),
            "colliding_frames": colliding,
            "min_distance_m": float(min_dist) if np.isfinite(min_dist) else None,
        }
    finally:
        p.disconnect(client)
