"""The recorder's drop_trash script as test data for the closed-loop evaluation and the policy tests."""

from __future__ import annotations

import numpy as np

from services.demo.sim.layout import BIN, CAN
from services.demo.sim.script import Script
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.robots.model import Robot


def script_trajectory(robot: Robot, script: Script, segments: bool = False) -> Trajectory:
    """The script's true states as a trajectory in the layout's world (the can and the bin as its objects,
    in the simulator's frames); ``segments``: one segment over every frame, as resampling needs."""
    objects = {CAN: script.object_poses[CAN], BIN: script.object_poses[BIN]}
    n = script.n_frames
    return Trajectory(
        robot.id,
        "sim_layout/0",
        script.fps,
        0,
        list(robot.joint_names),
        script.base,
        script.joints,
        dict(script.grippers),
        objects,
        {k: np.zeros(n, dtype=bool) for k in objects},
        {},
        [TrajectorySegment("navigation", 0, n, "all")] if segments else [],
    )
