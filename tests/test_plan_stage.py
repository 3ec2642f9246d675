"""configure + plan end to end in embedded mode on a recorded demo: placements on the world's support
surfaces, every accepted trajectory re-verified, every failed attempt recorded with its cause."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from services.planning.checker import TrajectoryChecker
from services.planning.source_task import SourceTask
from services.planning.trajectory import FAILURE_CAUSES, Trajectory
from services.robots.model import load_robot
from services.scenes.support import detect_support_surfaces


@pytest.fixture(scope="module")
def planned(planned_job: dict) -> dict:
    return planned_job


def _artifacts(planned: dict, stage: str, name: str) -> list[tuple[int, Path]]:
    return sorted(
        ((a["shard"] or 0), Path(planned["out"]) / a["path"])
        for a in planned["view"]["artifacts"]
        if a["stage"] == stage and a["name"] == name
    )


def test_job_runs_through_every_stage(planned: dict) -> None:
    view = planned["view"]
    assert view["status"] == "succeeded", view.get("failures")
    assert [s["name"] for s in view["stages"]] == [
        "ingest",
        "reconstruct",
        "configure",
        "plan",
        "render",
        "package",
        "report",
    ]
    assert len(_artifacts(planned, "configure", "placements.json")) == 2  # source + layout 1
    assert len(_artifacts(planned, "plan", "plan_report.json")) == 6  # 2 worlds x 3 robots x 1 shard
    assert len(_artifacts(planned, "plan", "base_paths.png")) == 6


def test_placements_stand_on_support_surfaces(planned: dict) -> None:
    [(_, task_json)] = _artifacts(planned, "reconstruct", "source_task.json")
    source = SourceTask.load(task_json.parent)
    assert [c.object for c in source.contacts] == ["cola_can", "bin"]
    assert (
        source.contacts[1].carried_in == {"cola_can": "right"} and "cola_can" in source.contacts[1].released
    )
    for (shard, placements), (_, mesh_path) in zip(
        _artifacts(planned, "configure", "placements.json"),
        _artifacts(planned, "reconstruct", "scene_mesh.ply"),
        strict=True,
    ):
        doc = json.loads(placements.read_text())
        assert doc["configurations"], doc["report"]
        heights = np.array([s.height for s in detect_support_surfaces(trimesh.load(mesh_path, force="mesh"))])
        for conf in doc["configurations"]:
            for k, c in enumerate(source.contacts):
                T = np.asarray(conf["placement"][str(k)])
                bottom = T[2, 3] + float(source.objects[c.object].mesh.vertices[:, 2].min())
                assert np.min(np.abs(heights - bottom)) < 0.02, (shard, k, bottom, heights)
            assert (
                np.linalg.norm(
                    np.asarray(conf["placement"]["0"])[:2, 3] - np.asarray(conf["placement"]["1"])[:2, 3]
                )
                > 0.1
            )


def test_every_attempt_is_accounted_for_and_accepted_trajectories_recheck(planned: dict) -> None:
    [(_, task_json)] = _artifacts(planned, "reconstruct", "source_task.json")
    source = SourceTask.load(task_json.parent)
    meshes = dict(_artifacts(planned, "reconstruct", "scene_mesh.ply"))  # shard 0 source, 1 layout 1
    accepted: dict[tuple[str, str], int] = {}
    for _, report_path in _artifacts(planned, "plan", "plan_report.json"):
        report = json.loads(report_path.read_text())
        accepted.setdefault((report["world"], report["robot"]), 0)
        for t in report["trajectories"]:
            assert t["attempts"]
            for a in t["attempts"]:
                assert a["ok"] or a["cause"] in (*FAILURE_CAUSES, "check"), a
        for traj_path in sorted(report_path.parent.glob("trajectory_*.npz")):
            traj = Trajectory.load(traj_path)
            accepted[(report["world"], report["robot"])] += 1
            assert traj.robot_id == report["robot"] and traj.feasibility["check"]["ok"]
            for c in traj.feasibility["contacts"]:
                assert c["replay_max_pos_err_mm"] <= 2.0 and c["replay_max_rot_err_deg"] <= 1.0
            world_mesh = trimesh.load(meshes[0 if report["world"] == "source" else 1], force="mesh")
            with TrajectoryChecker(
                load_robot(traj.robot_id),
                world_mesh.vertices,
                world_mesh.faces,
                {n: o.mesh for n, o in source.objects.items()},
            ) as checker:
                assert checker.check(traj, source).ok
    print(f"accepted trajectories: {accepted}")
    # drop_trash generated in the exported second world (cross-environment), for the demo's robot, the
    # one-armed tiago and the PR2 (cross-embodiment)
    assert accepted[("sim_layout/1", "tiago_dual")] >= 1, accepted
    assert accepted[("sim_layout/1", "tiago")] >= 1, accepted
    assert accepted[("sim_layout/1", "pr2")] >= 1, accepted


def test_source_world_trajectories_keep_out_of_the_true_scene(
    planned: dict, recorded_demo: tuple[Path, Path]
) -> None:
    # the reconstruction closes the space no camera saw (a frontier above the floor layer), planning treats
    # it as occupied, and every accepted source-world trajectory, re-checked against the simulator's TRUE
    # scene, keeps the robot out of it: no link deeper than 1 cm (what a reconstructed surface is off by).
    # A carried object may come closer: this test's demo is coarse (10 fps, every 6th frame fused), and
    # its reconstructed shelf is a few centimetres off (measured: the can 3.8 cm into it while lifted by
    # the one-armed tiago); bench/plan.py measures the 30 fps demo, where nothing goes beyond 1 cm
    from services.demo.sim.truth_check import TruthChecker
    from services.reconstruction.completion import UNOBSERVED, vertex_provenance
    from services.reconstruction.unobserved import UnobservedConfig

    _, ground_truth = recorded_demo
    [(_, task_json)] = _artifacts(planned, "reconstruct", "source_task.json")
    source = SourceTask.load(task_json.parent)
    mesh_path = dict(_artifacts(planned, "reconstruct", "scene_mesh.ply"))[0]
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    frontier = (vertex_provenance(mesh)[mesh.faces] == UNOBSERVED).all(axis=1)
    assert frontier.sum() > 1000
    tops = mesh.vertices[mesh.faces[frontier]][:, :, 2].max(axis=1)
    assert tops.min() >= UnobservedConfig().floor_layer_m - 1e-6
    report = json.loads((mesh_path.parent / "report.json").read_text())
    assert report["unobserved"]["frontier_faces"] == int(frontier.sum())
    [(_, placements)] = [a for a in _artifacts(planned, "configure", "placements.json") if a[0] == 0]
    assert "unobserved_approach" in json.loads(placements.read_text())["report"]["failures"]
    checked = 0
    for _, report_path in _artifacts(planned, "plan", "plan_report.json"):
        if json.loads(report_path.read_text())["world"] != "source":
            continue
        for traj_path in sorted(report_path.parent.glob("trajectory_*.npz")):
            traj = Trajectory.load(traj_path)
            with TruthChecker(load_robot(traj.robot_id), ground_truth, source) as truth:
                rep = truth.check(traj)
            robot_parts = {p: k for p, k in rep.part_frames_beyond(0.01).items() if p not in source.objects}
            assert not robot_parts, (traj_path, robot_parts, rep.worst)
            assert rep.frames_beyond(0.06) == 0, (traj_path, rep.worst)
            checked += 1
    assert checked >= 1


def _walled_world() -> trimesh.Trimesh:
    """An 8 x 8 m floor with a 2 x 2 m closet walled on all four sides, a 0.75 m table inside it."""
    parts = [trimesh.creation.box((8.0, 8.0, 0.02), transform=_at(0.0, 0.0, -0.01))]
    for x, y, sx, sy in [
        (2.0, 1.0, 2.2, 0.1),
        (2.0, -1.0, 2.2, 0.1),
        (1.0, 0.0, 0.1, 2.0),
        (3.0, 0.0, 0.1, 2.0),
    ]:
        parts.append(trimesh.creation.box((sx, sy, 2.0), transform=_at(x, y, 1.0)))
    parts.append(trimesh.creation.box((0.8, 0.8, 0.04), transform=_at(2.0, 0.0, 0.73)))
    return trimesh.util.concatenate(parts)


def _at(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_placement_behind_a_wall_is_a_recorded_failure(planned: dict) -> None:
    from services.planning.planner import TrajectoryPlanner, build_planning_world
    from services.planning.trajectory import PlanFailure

    [(_, task_json)] = _artifacts(planned, "reconstruct", "source_task.json")
    source = SourceTask.load(task_json.parent)
    robot = load_robot("tiago_dual")
    world = build_planning_world("walled", _walled_world(), robot)
    planner = TrajectoryPlanner(robot, world, source)
    can, bin_ = source.contacts[0], source.contacts[1]
    bottom = float(source.objects["cola_can"].mesh.vertices[:, 2].min())
    T_can = _at(2.0, 0.0, 0.75 - bottom + 0.002)
    T_can[:3, :3] = can.T_world_obj_ref[:3, :3]
    T_bin = bin_.T_world_obj_ref.copy()
    T_bin[:2, 3] = (-2.0, -2.0)
    res = planner.plan({0: T_can, 1: T_bin}, np.array([-1.0, 0.0, 0.0]), seed=0)
    assert isinstance(res, PlanFailure), "a can inside a closed closet must not yield a trajectory"
    assert res.contact == 0 and res.cause in FAILURE_CAUSES
