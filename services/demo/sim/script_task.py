"""The source task of a simulated demo straight from its script: true states, no reconstruction.

:func:`script_source_task` turns a task script (:mod:`services.demo.sim.tasks`; the per-frame true base,
joints, grippers and object poses a recording renders) into the
:class:`~services.planning.source_task.SourceTask` the planner takes, the way
:mod:`services.reconstruction.source_from_demo` does from a bundle and its reconstruction, but with the
simulator's truth: object tracks are the true poses, the object meshes the simulator's own
(:func:`services.demo.sim.meshes.object_mesh`; a static task object such as drop_trash's bin gets its body's
mesh in its script frame), end-effector poses forward kinematics of the true joints.
Tests and benches use it to plan a task (the bimanual box) without recording and reconstructing it first.

Frames: the sim world of the script's layout (z up, metres); base poses planar ``(x, y, yaw)``.
"""

from __future__ import annotations

import numpy as np
import trimesh

from services.demo.sim.layout import WorldLayout
from services.demo.sim.meshes import body_mesh, object_mesh
from services.demo.sim.script import Script
from services.demo.sim.tasks import TASK_INSTRUCTIONS
from services.planning.source_task import ContactInput, SourceSegment, SourceTask, assemble_source_task
from services.robots.kinematics import ee_pose
from services.robots.model import Robot


def task_object_mesh(layout: WorldLayout, name: str, T_world_obj: np.ndarray) -> trimesh.Trimesh:
    """Task object ``name``'s mesh in its script frame: a movable object's own mesh, or a static body's (the
    bin) moved from the world frame into ``T_world_obj``, its pose in the script."""
    if name in layout.objects:
        return object_mesh(layout.objects[name])
    m = body_mesh(layout.static_body(name))
    T_obj_world = np.linalg.inv(T_world_obj)
    return trimesh.Trimesh(m.vertices @ T_obj_world[:3, :3].T + T_obj_world[:3, 3], m.faces, process=False)


def script_source_task(script: Script, layout: WorldLayout, robot: Robot, task: str) -> SourceTask:
    """The source task of ``script`` (recorded by ``robot`` in ``layout``); see the module docstring."""
    data = robot.new_data()
    segments = [
        SourceSegment(s.kind, s.start, s.end, s.label, list(s.arms), s.object) for s in script.segments
    ]
    ee = {
        arm: np.stack(
            [
                ee_pose(robot, data, robot.q(b, q), arm)
                for b, q in zip(script.base, script.joints, strict=True)
            ]
        )
        for arm in robot.spec.arms
    }
    contacts = []
    for i, s in enumerate(segments):
        if s.kind != "contact" or s.object is None:
            continue
        frames = np.arange(s.start, s.end)
        contacts.append(
            ContactInput(
                segment_index=i,
                label=s.label,
                object=s.object,
                arms=list(s.arms),
                frames=frames,
                T_world_obj_track=script.object_poses[s.object][frames],
                mesh=task_object_mesh(layout, s.object, script.object_poses[s.object][s.start]),
                T_world_ee={a: T[frames] for a, T in ee.items()},
                gripper={a: g[frames] for a, g in script.grippers.items()},
                joints=script.joints[frames],
                base=script.base[frames],
            )
        )
    symmetric = {
        c.object: c.object in layout.objects and layout.objects[c.object].symmetric for c in contacts
    }
    return assemble_source_task(
        robot.id,
        script.fps,
        TASK_INSTRUCTIONS[task],
        list(robot.joint_names),
        segments,
        contacts,
        symmetric,
        driven_base=script.base,
    )
