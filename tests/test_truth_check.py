"""Trajectories in the source world re-checked against the simulator's true scene.

The recorded demo's own path (true base, joints and object poses, mapped into the odometry frame) must
be clear of the true house; the same path with the base pushed into the dining table, the carried can
put into a shelf board or the bin (a static body of the house and a task object) moved into the
partition must report those frames, the part and the body. The source task is built from the ground
truth itself (canonical object frames = true poses in the odometry frame), so no reconstruction runs.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import trimesh

from services.demo.reader import open_bundle
from services.demo.sim.fidelity import demo_path_trajectory
from services.demo.sim.layout import house_layout
from services.demo.sim.record import load_ground_truth
from services.demo.sim.truth_check import TruthChecker, TruthReport
from services.planning.source_task import SourceContact, SourceObject, SourceSegment, SourceTask
from services.planning.trajectory import Trajectory
from services.robots.model import Robot, load_robot


def _ground_truth_task(robot: Robot, gt_dir: Path) -> SourceTask:
    """Contacts of the recorded segments with the true object poses in the odometry frame."""
    meta, arrays = load_ground_truth(gt_dir)
    T_src_world = np.linalg.inv(arrays["T_world_odom"])
    segments = [
        SourceSegment(s["kind"], s["start"], s["end"], s["label"], list(s["arms"]), s["object"])
        for s in meta["segments"]
    ]
    contacts = []
    for i, s in enumerate(segments):
        if s.kind != "contact" or s.object is None:
            continue
        frames = np.arange(s.start, s.end)
        T_src_obj = T_src_world @ arrays[f"T_world_obj/{s.object}"][frames]
        none = np.zeros((len(frames), 0))
        contacts.append(SourceContact(i, s.label, s.object, s.arms, frames, T_src_obj, {}, {}, none, none, 0))
    objects = {
        c.object: SourceObject(c.object, trimesh.creation.box((0.1, 0.1, 0.1)), False) for c in contacts
    }
    return SourceTask(
        robot.id, float(meta["config"]["fps"]), "", list(robot.joint_names), segments, contacts, objects
    )


@pytest.fixture(scope="module")
def demo(recorded_demo: tuple[Path, Path]) -> Iterator[dict]:
    bundle_dir, gt_dir = recorded_demo
    robot = load_robot("tiago_dual")
    source = _ground_truth_task(robot, gt_dir)
    with open_bundle(bundle_dir) as b:
        grippers = {a: np.asarray(g, dtype=np.float64) for a, g in b.states.grippers.items()}
        n = b.n_frames
    traj = demo_path_trajectory(robot, source, gt_dir, grippers, list(range(n)))
    checker = TruthChecker(robot, gt_dir, source)
    yield {"robot": robot, "source": source, "gt": gt_dir, "traj": traj, "checker": checker}
    checker.close()


def _segment(traj: Trajectory, source: SourceTask, label: str) -> np.ndarray:
    s = next(s for s in source.segments if s.label == label)
    return np.arange(s.start, s.end)


def test_scene_is_the_house_without_floor_and_task_objects(demo: dict) -> None:
    scene = demo["checker"].scene_bodies
    assert {"dining_table", "shelf", "partition", "wall_north"} <= set(scene)
    assert "floor" not in scene and "bin" not in scene and "cola_can" not in scene  # bin: static AND task
    assert "box" in scene  # a layout object no task touches stands where it stood


def test_demo_path_is_clear_of_the_true_scene(demo: dict) -> None:
    rep: TruthReport = demo["checker"].check(demo["traj"])
    assert rep.frames == demo["traj"].n_frames
    assert rep.unmapped == []
    assert (rep.depth_m >= 0).all()
    assert rep.depth_m.max() < 0.01  # the can stands on the table, the hand reaches into the bin: no hits
    assert rep.frames_beyond(0.01) == 0 and rep.summary()["by_link"] == {}


def test_base_pushed_into_the_table_penetrates(demo: dict) -> None:
    # the case that must fail: the grasp's base 0.6 m further towards the table, torso under its top
    traj: Trajectory = copy.deepcopy(demo["traj"])
    frames = _segment(traj, demo["source"], "grasp can")
    yaw = traj.base[frames, 2]
    traj.base[frames, 0] += 0.6 * np.cos(yaw)
    traj.base[frames, 1] += 0.6 * np.sin(yaw)
    rep: TruthReport = demo["checker"].check(traj)
    assert (rep.depth_m[frames] > 0.02).all()
    assert rep.frames_beyond(0.02) == len(frames)  # nowhere else
    assert set(rep.body[k] for k in frames) == {"dining_table"}
    w = rep.worst
    assert w is not None and w.frame in frames and w.depth_m > 0.05
    assert w.part.startswith("torso") or w.part.startswith("arm_") or w.part.startswith("base")
    assert rep.summary()["by_link"][w.part] >= 1


def test_carried_can_through_a_shelf_board_penetrates(demo: dict) -> None:
    # the can (a task object) at the middle of a shelf board during part of the carry
    traj: Trajectory = copy.deepcopy(demo["traj"])
    carry = _segment(traj, demo["source"], "carry to bin")
    frames = carry[len(carry) // 3 : len(carry) // 3 + 10]
    _, arrays = load_ground_truth(demo["gt"])
    board = next(b for b in house_layout(0, 0).static if b.name == "shelf").parts[4]  # a board at 0.46 m
    p_src = np.linalg.inv(arrays["T_world_odom"]) @ np.r_[board.pose.xyz, 1.0]
    traj.objects["cola_can"][frames, :3, 3] = p_src[:3]
    rep: TruthReport = demo["checker"].check(traj)
    assert (rep.depth_m[frames] > 0.02).all()
    assert {rep.part[k] for k in frames} == {"cola_can"} and {rep.body[k] for k in frames} == {"shelf"}
    assert rep.frames_beyond(0.01) == len(frames)
    assert rep.part_frames_beyond(0.01) == {"cola_can": len(frames)}


def test_bin_moved_into_the_partition_penetrates(demo: dict) -> None:
    # the bin is a static body of the simulated house: it is moved by its base to the planned pose
    traj: Trajectory = copy.deepcopy(demo["traj"])
    frames = np.arange(0, 20)
    _, arrays = load_ground_truth(demo["gt"])
    T_src_world = np.linalg.inv(arrays["T_world_odom"])
    dx_src = T_src_world[:3, :3] @ np.array([0.6, 0.0, 0.0])  # bin centre x 1.0 -> the partition at 1.6
    traj.objects["bin"][frames, :3, 3] += dx_src
    rep: TruthReport = demo["checker"].check(traj)
    assert (rep.depth_m[frames] > 0.02).all()
    assert {rep.part[k] for k in frames} == {"bin"} and {rep.body[k] for k in frames} == {"partition"}
    assert rep.frames_beyond(0.01) == len(frames)
