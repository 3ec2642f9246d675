"""Corrective State Expansion benchmark: state coverage with CSE off vs on, acceptance, planning cost.

Usage: ``python bench/cse.py --demo DIR [--trajectories 16] [--layout 1] [--out DIR/cse_bench]`` with
``DIR/bundle`` a recorded demo (its reconstruction is made into ``DIR/recon`` when missing, as in
``bench/plan.py``). Samples configurations with ``configure`` in the world (the exported sim layout, or
the source world without ``--layout``), then plans them in order, one attempt each (seed ``--seed + i``),
with CSE off and with the spec's default CSE on, until each has ``--trajectories`` trajectories that
pass the independent checker (or ``--max-attempts`` configurations are used up). Both sides are measured
on the same number of trajectories (the smaller count).

Figures (last line, one JSON object):

* ``obj_spread_ratio_x`` / ``_y``: std of the contact target's position in the robot base frame at the
  first frame of each contact segment (the parked base, the object where the replay starts), CSE on /
  off, per axis of the base frame; each contact's points are centred on their own mean before pooling.
* ``obj_cells_ratio``: the area of occupied 2 cm cells of those positions, on / off (coverage).
* ``start_area_ratio``: area covered by the navigation starts around the target, on / off: per
  navigation segment, the position (in the target object's frame, at rest) where its last straight
  drive begins (the robot drives straight from there into the endpoint: the cone start with CSE, the
  straight-in pre-goal or last waypoint without), as the area of occupied 0.1 m cells (convex hulls too);
  ``start_endpoint_area_ratio`` the same in the frame of the navigation endpoint (the parked base).
* ``acceptance``: per expansion kind, applied / drawn over the accepted CSE-on trajectories; plus the
  count of each ``expansion_type`` label and each side's yield over its attempts.
* ``extra_plan_s``: mean planning CPU seconds per attempt, on minus off, over the configurations both
  sides planned (the same configurations and seeds).

``--out`` gets ``cse_objects_base.png`` (object positions in the base frame, off vs on, per contact) and
``cse_starts.png`` (navigation starts in the object frame, off vs on), as in the paper's CSE figure,
``cse_starts_endpoint.png`` (the same starts in the endpoint's base frame), ``trajectories/{off,on}_<i>.npz``
(the accepted trajectories) and ``planning.json`` (attempts, failures, CPU seconds); ``--analyse-only``
recomputes the figures from them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.plan import _reconstruct, source_world  # noqa: E402
from services.expansion.coverage import (  # noqa: E402
    CELL_M,
    OBJ_CELL_M,
    FloatArray,
    centred,
    contact_points_base,
    hull_area,
    occupied_area,
    scatter_plot,
    start_points,
)


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 3) if b > 0 else None


def plan_sides(args: argparse.Namespace, traj_dir: Path) -> dict[str, Any]:
    """Plan the configurations with CSE off and on (module docstring); writes the accepted trajectories
    into ``traj_dir`` and returns ``planning.json``'s content."""
    from services.planning.checker import TrajectoryChecker
    from services.planning.configure import configure_world, source_approaches, torso_height_windows
    from services.planning.planner import (
        PlannerConfig,
        TrajectoryPlanner,
        base_radius,
        build_planning_world,
        swept_radius,
    )
    from services.planning.source_task import SourceTask
    from services.planning.trajectory import PlanFailure
    from services.robots.model import load_robot
    from services.spec import CSESpec, PlanningSpec

    root = args.demo
    if not (root / "recon" / "source_task" / "source_task.json").exists():
        _reconstruct(root)
    source = SourceTask.load(root / "recon" / "source_task")
    robot = load_robot(args.robot)
    planning = PlanningSpec() if args.policy is None else PlanningSpec(policy=args.policy)
    cfg_on = PlannerConfig.from_spec(planning, CSESpec())
    cfg_off = PlannerConfig.from_spec(planning)
    if args.layout == 0:
        world, mesh, frontier = source_world(root / "recon", robot, cfg_off)
        start_near = source.driven_base
    else:  # as bench/plan.py: the layout exported, then imported like an external splat world
        from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
        from services.reconstruction.importers import import_splat_world

        with tempfile.TemporaryDirectory() as tmp:
            export_world(args.layout, Path(tmp))
            mesh = import_splat_world(Path(tmp) / SPLATS, Path(tmp) / COLLIDER, metres_per_unit=1.0).mesh
        world = build_planning_world(f"sim_layout/{args.layout}", mesh, robot, cfg_off)
        start_near, frontier = None, None
    max_attempts = args.max_attempts or 3 * args.trajectories
    confs = configure_world(
        source,
        mesh,
        world.grid,
        swept_radius(robot, robot.new_data(), robot.navigation_joints()),
        max_attempts,
        np.random.default_rng(args.seed),
        robot_radius_floor_m=base_radius(robot),
        start_near=start_near,
        height_windows=torso_height_windows(robot, source),
        frontier=frontier,
        approach=source_approaches(source, load_robot(source.robot_id)),
    ).configurations
    checker = TrajectoryChecker(
        robot, world.mesh.vertices, world.mesh.faces, {n: o.mesh for n, o in source.objects.items()}
    )
    doc: dict[str, Any] = {
        "task": source.instruction,
        "policy": planning.policy,
        "robot": robot.id,
        "world": world.world_id,
        "sides": {},
    }
    for side, cfg in (("off", cfg_off), ("on", cfg_on)):
        planner = TrajectoryPlanner(robot, world, source, cfg)
        accepted: list[str] = []
        failures: Counter[str] = Counter()
        cpu: list[float] = []
        for i, conf in enumerate(confs[:max_attempts]):
            if len(accepted) >= args.trajectories:
                break
            t0 = time.process_time()
            res = planner.plan(conf["placement"], conf["start_base"], args.seed + i)
            cpu.append(time.process_time() - t0)
            if isinstance(res, PlanFailure):
                failures[res.cause] += 1
                continue
            rep = checker.check(res, source)
            if not rep.ok:
                failures["checker:" + ",".join(k for k, v in rep.counts.items() if v)] += 1
                continue
            name = f"{side}_{i:04d}.npz"
            res.save(traj_dir / name)
            accepted.append(name)
            print(f"[{side}] {i + 1} attempts, {len(accepted)} accepted", file=sys.stderr, flush=True)
        doc["sides"][side] = {"accepted": accepted, "failures": dict(failures), "cpu_s": cpu}
    checker.close()
    return doc


def analyse(doc: dict[str, Any], traj_dir: Path, out_dir: Path) -> dict[str, Any]:
    """The figures of the module docstring from ``planning.json``'s content and the saved trajectories."""
    from services.planning.trajectory import Trajectory

    sides = doc["sides"]
    n = min(len(sides["off"]["accepted"]), len(sides["on"]["accepted"]))
    trajs = {s: [Trajectory.load(traj_dir / name) for name in sides[s]["accepted"][:n]] for s in sides}
    objects: dict[str, dict[int, list[FloatArray]]] = {}
    starts: dict[str, dict[int, list[FloatArray]]] = {}
    starts_end: dict[str, dict[int, list[FloatArray]]] = {}
    starts_obj: dict[str, dict[int, list[FloatArray]]] = {}
    for side in ("off", "on"):
        objects[side], starts[side], starts_end[side], starts_obj[side] = {}, {}, {}, {}
        for traj in trajs[side]:
            for k, p in contact_points_base(traj).items():
                objects[side].setdefault(k, []).append(p)
            for k, p in start_points(traj, "target").items():
                starts[side].setdefault(k, []).append(p)
            for k, p in start_points(traj, "object").items():
                starts_obj[side].setdefault(k, []).append(p)
            for k, p in start_points(traj, "endpoint").items():
                starts_end[side].setdefault(k, []).append(p)

    def cells(points: dict[int, list[FloatArray]], cell_m: float) -> float:
        # per contact, summed: the contacts' frames are different frames
        return sum(occupied_area(np.asarray(v), cell_m) for v in points.values())

    def hulls(points: dict[int, list[FloatArray]]) -> float:
        return sum(hull_area(np.asarray(v)) for v in points.values())

    std = {s: centred(objects[s]).std(axis=0) if n > 1 else np.zeros(2) for s in objects}
    # coverage besides spread: plain planning parks at a few discrete candidate poses, which a std over
    # far-apart clusters does not tell from a filled region
    obj_cells = {s: cells(objects[s], OBJ_CELL_M) for s in objects}
    area = {s: cells(starts[s], CELL_M) for s in starts}
    hull = {s: hulls(starts[s]) for s in starts}
    area_obj = {s: cells(starts_obj[s], CELL_M) for s in starts_obj}
    hull_obj = {s: hulls(starts_obj[s]) for s in starts_obj}
    area_end = {s: cells(starts_end[s], CELL_M) for s in starts_end}
    hull_end = {s: hulls(starts_end[s]) for s in starts_end}
    per_contact = {
        str(k): {
            "obj_std_m": {
                s: np.round(np.std(objects[s].get(k, [np.zeros(2)]), axis=0), 4).tolist() for s in objects
            },
            "start_cells_area_m2": {
                s: round(occupied_area(np.asarray(starts[s].get(k, []))), 3) for s in starts
            },
            "start_hull_area_m2": {
                s: round(hull_area(np.asarray(starts[s].get(k, np.zeros((0, 2))))), 3) for s in starts
            },
        }
        for k in sorted(objects["off"])
    }
    drawn: Counter[str] = Counter()
    applied: Counter[str] = Counter()
    labels: Counter[str] = Counter()
    for traj in trajs["on"]:
        rec = traj.feasibility["cse"]
        drawn.update(rec["drawn"])
        applied.update(e["kind"] for e in rec["events"])
        labels[traj.feasibility["expansion_type"]] += 1
    cpu = {s: sides[s]["cpu_s"] for s in sides}
    plan_s = {s: float(np.mean(v)) if v else 0.0 for s, v in cpu.items()}
    m = min(len(cpu["off"]), len(cpu["on"]))  # configurations both sides planned
    extra = float(np.mean(np.subtract(cpu["on"][:m], cpu["off"][:m]))) if m else 0.0
    scatter_plot(
        objects, out_dir / "cse_objects_base.png", "target at grasp start, robot base frame", ("x", "y")
    )
    scatter_plot(
        starts, out_dir / "cse_starts.png", "navigation starts around the target, world axes", ("x", "y")
    )
    scatter_plot(
        starts_obj, out_dir / "cse_starts_object.png", "navigation starts, target object frame", ("x", "y")
    )
    scatter_plot(
        starts_end, out_dir / "cse_starts_endpoint.png", "navigation starts, endpoint frame", ("x", "y")
    )
    return {
        "task": doc["task"],
        "robot": doc["robot"],
        "world": doc["world"],
        "policy": doc.get("policy", "min_cost"),
        "trajectories_per_side": n,
        "yield": {s: round(len(sides[s]["accepted"]) / max(1, len(cpu[s])), 3) for s in ("off", "on")},
        "failures": {s: sides[s]["failures"] for s in sides},
        "obj_std_m": {s: np.round(std[s], 4).tolist() for s in std},
        "obj_spread_ratio_x": _ratio(float(std["on"][0]), float(std["off"][0])),
        "obj_spread_ratio_y": _ratio(float(std["on"][1]), float(std["off"][1])),
        "obj_cells_area_m2": {s: round(v, 4) for s, v in obj_cells.items()},
        "obj_cells_ratio": _ratio(obj_cells["on"], obj_cells["off"]),
        "start_cells_area_m2": {s: round(v, 3) for s, v in area.items()},
        "start_hull_area_m2": {s: round(v, 3) for s, v in hull.items()},
        "start_area_ratio": _ratio(area["on"], area["off"]),
        "start_hull_ratio": _ratio(hull["on"], hull["off"]),
        "start_object_frame_cells_area_m2": {s: round(v, 3) for s, v in area_obj.items()},
        "start_object_frame_hull_area_m2": {s: round(v, 3) for s, v in hull_obj.items()},
        "start_object_frame_area_ratio": _ratio(area_obj["on"], area_obj["off"]),
        "start_endpoint_cells_area_m2": {s: round(v, 3) for s, v in area_end.items()},
        "start_endpoint_hull_area_m2": {s: round(v, 3) for s, v in hull_end.items()},
        "start_endpoint_area_ratio": _ratio(area_end["on"], area_end["off"]),
        "per_contact": per_contact,
        "acceptance": {k: round(applied[k] / drawn[k], 3) for k in sorted(drawn) if drawn[k]},
        "expansion_types": dict(labels),
        "plan_cpu_s_per_attempt": {s: round(v, 3) for s, v in plan_s.items()},
        "plan_cpu_s_per_accepted": {
            s: round(sum(cpu[s]) / max(1, len(sides[s]["accepted"])), 3) for s in sides
        },
        "extra_plan_s": round(extra, 3),
        "plots": [
            str(out_dir / f)
            for f in (
                "cse_objects_base.png",
                "cse_starts.png",
                "cse_starts_object.png",
                "cse_starts_endpoint.png",
            )
        ],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", type=Path, required=True)
    ap.add_argument("--trajectories", type=int, default=16, help="accepted trajectories wanted per side")
    ap.add_argument("--max-attempts", type=int, default=None, help="configurations tried per side (3x)")
    ap.add_argument("--robot", default="tiago_dual")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layout", type=int, default=1, help="exported sim layout; 0 = the source world")
    ap.add_argument(
        "--policy",
        choices=("min_cost", "first_feasible"),
        default=None,
        help="candidate policy of both sides (default: the spec's); first_feasible parks at the first "
        "feasible candidate in generation order (the source-relative pose first), min_cost by visibility",
    )
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--analyse-only", action="store_true", help="recompute the figures from --out")
    args = ap.parse_args()
    out_dir = args.out or args.demo / "cse_bench"
    traj_dir = out_dir / "trajectories"
    traj_dir.mkdir(parents=True, exist_ok=True)
    if args.analyse_only:
        doc = json.loads((out_dir / "planning.json").read_text())
    else:
        doc = plan_sides(args, traj_dir)
        (out_dir / "planning.json").write_text(json.dumps(doc))
    print(json.dumps(analyse(doc, traj_dir, out_dir)))


if __name__ == "__main__":
    main()
