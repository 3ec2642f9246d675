"""Bimanual contacts: the box lifted with both hands, carried and put down on another table.

The source task is the simulator's own script of ``bimanual_box`` (true states, no recording or
reconstruction: :mod:`services.demo.sim.script_task`), planned in exported sim layout 1 and re-verified by
the independent checker, whose ``closed_chain`` check holds the hands' relative pose on every frame both
hold the box. The cases that must fail: a trajectory whose left hand slips along the box mid-carry, a
source task whose demo hands slid on the box, and a box placed out of every base's reach.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator

import numpy as np
import pytest

from services.demo.sim.layout import house_layout
from services.demo.sim.script_task import script_source_task
from services.demo.sim.tasks import TASK_SCRIPTS
from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
from services.planning.checker import TrajectoryChecker
from services.planning.closed_chain import hands_relative
from services.planning.configure import configure_world, torso_height_windows
from services.planning.planner import (
    PlannerConfig,
    TrajectoryPlanner,
    base_radius,
    build_planning_world,
    swept_radius,
)
from services.planning.source_task import contact_window
from services.planning.trajectory import PlanFailure, Trajectory
from services.reconstruction.importers import import_splat_world
from services.robots.kinematics import ee_pose
from services.robots.model import load_robot

FPS = 10.0


@pytest.fixture(scope="module")
def planned(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    robot = load_robot("tiago_dual")
    layout = house_layout(0, 0)
    script = TASK_SCRIPTS["bimanual_box"](layout, robot, FPS, np.random.default_rng(0))
    source = script_source_task(script, layout, robot, "bimanual_box")
    out = tmp_path_factory.mktemp("layout1")
    export_world(1, out, splats_per_m2=5.0)
    mesh = import_splat_world(out / SPLATS, out / COLLIDER, metres_per_unit=1.0).mesh
    cfg = PlannerConfig()
    world = build_planning_world("sim_layout/1", mesh, robot, cfg)
    confs = configure_world(
        source,
        mesh,
        world.grid,
        swept_radius(robot, robot.new_data(), robot.navigation_joints()),
        3,
        np.random.default_rng(1),
        robot_radius_floor_m=base_radius(robot),
        height_windows=torso_height_windows(robot, source),
    )
    planner = TrajectoryPlanner(robot, world, source, cfg)
    results = [
        planner.plan(c["placement"], c["start_base"], seed=i) for i, c in enumerate(confs.configurations)
    ]
    checker = TrajectoryChecker(
        robot, world.mesh.vertices, world.mesh.faces, {n: o.mesh for n, o in source.objects.items()}
    )
    yield {
        "robot": robot,
        "source": source,
        "confs": confs,
        "results": results,
        "planner": planner,
        "checker": checker,
    }
    checker.close()


def _first(planned: dict) -> Trajectory:
    trajs = [r for r in planned["results"] if isinstance(r, Trajectory)]
    assert trajs, [r.detail for r in planned["results"]]
    return trajs[0]


def test_source_task_holds_the_box_with_both_hands(planned: dict) -> None:
    lift, place = planned["source"].contacts
    assert lift.two_handed_out and not lift.two_handed_in
    assert place.two_handed_in and not place.two_handed_out
    assert sorted(lift.holding_arms(lift.n_frames - 1)) == ["left", "right"]
    # the lift is replayed to its end (the demo's carrying posture), the place from its start
    assert contact_window(lift)[1] == lift.n_frames and contact_window(place)[0] == 0


def test_configure_places_the_box_square_to_open_floor(planned: dict) -> None:
    confs = planned["confs"]
    assert len(confs.configurations) == 3, confs.failures


def test_bimanual_trajectories_are_planned_and_pass_the_checker(planned: dict) -> None:
    source, checker = planned["source"], planned["checker"]
    trajs = [r for r in planned["results"] if isinstance(r, Trajectory)]
    assert len(trajs) >= 2, [r.detail for r in planned["results"] if isinstance(r, PlanFailure)]
    for traj in trajs:
        rep = checker.check(traj, source)
        assert rep.ok, rep.violations
        # both hands on the box from the lift's grasp to the place's release: lift, carry, put down
        assert rep.chain_frames >= 0.5 * sum(s.end - s.start for s in traj.segments if s.kind != "navigation")
        assert rep.max_chain_pos_err_m <= 0.002 and rep.max_chain_rot_err_deg <= 1.0
        assert rep.max_ee_pos_err_m <= 0.002 and rep.max_ee_rot_err_deg <= 1.0
        kinds = [s.kind for s in traj.segments]
        assert kinds.count("contact") == 2


def test_box_rides_between_the_hands(planned: dict) -> None:
    traj, robot = _first(planned), planned["robot"]
    data = robot.new_data()
    carry = next(s for s in traj.segments if s.kind == "navigation" and "place" in s.label)
    for i in range(carry.start, carry.end, 5):
        q = robot.q(traj.base[i], traj.joints[i])
        p_box = traj.objects["box"][i][:3, 3]
        hands = [ee_pose(robot, data, q, a)[:3, 3] for a in ("left", "right")]
        # the box centre between the hands, each hand at the box's side
        assert np.linalg.norm(p_box - 0.5 * (hands[0] + hands[1])) < 0.06
        assert traj.object_contact["box"][i]


def test_a_hand_slipping_on_the_box_fails_the_closed_chain(planned: dict) -> None:
    traj, source, checker = copy.deepcopy(_first(planned)), planned["source"], planned["checker"]
    carry = next(s for s in traj.segments if s.kind == "navigation" and "place" in s.label)
    # the left arm's shoulder turned a little for a stretch of the carry: its hand leaves its grip
    j = traj.joint_names.index("arm_left_1_joint")
    mid = (carry.start + carry.end) // 2
    ramp = np.concatenate([np.linspace(0, 0.05, 10), np.full(5, 0.05), np.linspace(0.05, 0, 10)])
    traj.joints[mid : mid + len(ramp), j] += ramp
    rep = checker.check(traj, source)
    assert rep.counts["closed_chain"] > 0
    assert rep.max_chain_pos_err_m > 0.01
    assert all(mid <= f < mid + len(ramp) for f in rep.frames["closed_chain"])


def test_the_demo_hands_hold_the_box_rigidly(planned: dict) -> None:
    # the simulated operator's tremor moves both hands together while they hold the box (the box is rigid)
    for c in planned["source"].contacts:
        held = [i for i in range(c.n_frames) if len(c.holding_arms(i)) == 2]
        rel = np.stack([hands_relative(c.T_world_ee["left"][i], c.T_world_ee["right"][i]) for i in held])
        assert np.linalg.norm(rel[:, :3, 3] - rel[0, :3, 3], axis=1).max() < 0.002


def test_box_out_of_reach_fails_with_a_cause(planned: dict) -> None:
    conf = planned["confs"].configurations[0]
    placement = {k: T.copy() for k, T in conf["placement"].items()}
    placement[0][:2, 3] += (20.0, 20.0)  # outside the house
    res = planned["planner"].plan(placement, conf["start_base"], seed=0)
    assert isinstance(res, PlanFailure) and res.contact == 0
    assert res.cause in ("no_base_pose", "ik", "nav_plan")


def test_source_task_without_a_two_handed_hold_is_single_armed(planned: dict) -> None:
    # the case that must fail the two-handed reading: the left gripper opened during the carry
    lift = copy.deepcopy(planned["source"].contacts[0])
    lift.gripper["left"] = np.zeros_like(lift.gripper["left"])
    assert not lift.two_handed_out
    assert lift.holding_arms(lift.n_frames - 1) == ["right"]


def test_two_handed_approach_points_follow_the_carried_box(planned: dict) -> None:
    from services.planning.configure import approach_points

    robot, (lift, place) = planned["robot"], planned["source"].contacts
    up = approach_points(robot, lift)
    # the lift's window raises the box out of its support: the hands' points rise with it, relative to
    # where it stood; the place's come down to where it is put
    assert up[:, 2].max() > 0.1 and up[:, 2].min() > -0.1
    down = approach_points(robot, place)
    assert len(down) == len(up) and down[:, 2].max() > 0.1 and abs(down[:, 2].min() - up[:, 2].min()) < 0.03
