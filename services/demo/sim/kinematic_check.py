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
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state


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
        body, index = load_pybullet_robot(client, robot)
        statics = [bid for name, bid in world.static.items() if name != "floor"]
        colliding: list[int] = []
        min_dist = np.inf
        for k in range(0, script.n_frames, stride):
            set_pybullet_state(
                client,
                body,
                index,
                script.base[k],
                dict(zip(robot.joint_names, script.joints[k], strict=True)),
            )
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
