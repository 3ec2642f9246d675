"""Planning benchmark: yield, failure causes, checker collisions, throughput and navigation visibility.

Usage: ``python bench/plan.py --demo DIR [--placements 200] [--robot tiago_dual] [--recon RECON]
[--no-completed-floor] [--no-unobserved-obstacles] [--truth GT] [--cse]``
with ``DIR/bundle`` a recorded demo; its reconstruction is made into ``DIR/recon`` when missing (or read
from ``RECON``); ``--no-completed-floor`` drops the floor the reconstruction completed, as
``spec.planning.completed_floor = false`` does, ``--no-unobserved-obstacles`` the frontier of the space no
camera saw (``spec.planning.unobserved_obstacles = false``: unknown space counts as free). Samples
``--placements`` configurations with ``configure`` on the world's support surfaces, plans one trajectory per
configuration (one attempt, so yield = valid trajectories / placements), re-verifies each with the independent
checker, then plans the same configurations with the visibility cost off (first-feasible policy, zero
weights, no re-spin) to compare the visible fraction of navigation. Last line: one JSON object with keys
``yield``, ``failures``, ``collisions``, ``data_s_per_core_s``, ``hands``, ``visibility_on``,
``visibility_off``, ``truth`` and ``reference_ms``: the machine's speed on a fixed workload
(:func:`reference_ms`), for comparing runs made on different days.

``hands``: over the accepted trajectories, the largest replay error of an end effector against the demo's
pose relative to the relocated object (``replay_max_pos_mm``, ``replay_max_rot_deg``) and, where two
hands hold one object (the bimanual box), the largest drift of their relative pose from the hold's first
frame (``chain_max_pos_mm``, ``chain_max_rot_deg``) over ``chain_frames`` held frames
(:class:`~services.planning.checker.CheckReport`).

``truth``: in the source world of a simulated demo, every trajectory accepted with the visibility cost on
is re-checked against the simulator's true scene (:class:`services.demo.sim.truth_check.TruthChecker`;
``--truth GT``, by default ``DIR/bundle.groundtruth`` when it exists): ``{trajectories, frames,
frames_beyond_1cm, frames_beyond_2cm, trajectories_beyond_1cm, worst_penetration_m, worst: {trajectory
(configuration index), frame, link, body}, by_link: {link or object: frames beyond 1 cm}, cpu_s}``; null
without ground truth or in a sim layout. Its CPU time is left out of ``cpu_s`` and ``data_s_per_core_s``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _reconstruct(root: Path) -> None:
    """The reconstruct stage's source-world files for ``root/bundle`` into ``root/recon``."""
    from services.demo.reader import open_bundle
    from services.reconstruction.source_world import reconstruct_source_world
    from services.robots.model import load_robot
    from services.spec import ReconstructionSpec

    with open_bundle(root / "bundle") as b:
        reconstruct_source_world(b, load_robot(b.manifest.robot_id), ReconstructionSpec(), 0, root / "recon")


def source_world(
    recon: Path, robot: Any, cfg: Any, completed_floor: bool = True, unobserved_obstacles: bool = True
) -> tuple[Any, Any, Any]:
    """``(world, surfaces, frontier)`` of the reconstructed source world in ``recon`` (its ``scene/`` and
    ``source_task/``) as the plan stage builds it (``spec.planning.completed_floor`` and
    ``unobserved_obstacles`` as given); ``surfaces`` are what configure places on, ``world.mesh`` the
    collider (with the frontier of unobserved space)."""
    from services.planning.planner import build_planning_world
    from services.planning.source_task import SourceTask
    from services.reconstruction.completion import planning_meshes

    source = SourceTask.load(recon / "source_task")
    loaded = trimesh.load(recon / "scene" / "scene_mesh.ply", force="mesh", process=False)
    assert isinstance(loaded, trimesh.Trimesh)
    meshes = planning_meshes(loaded, completed_floor, unobserved_obstacles)
    world = build_planning_world("source", meshes.surfaces, robot, cfg, source.driven_base, meshes.frontier)
    return world, meshes.surfaces, meshes.frontier


def reference_ms(robot: Any, n: int = 20000, repeats: int = 5) -> float:
    """CPU milliseconds, best of ``repeats``, of a fixed workload made like the planner's inner loops:
    pinocchio forward kinematics and frame placements of ``n`` seeded random postures, a small numpy
    product each, in a Python loop. The 2-core machines this runs on have moved by 3x between days;
    throughput figures from different runs compare only through this (or when run at the same time)."""
    import pinocchio as pin

    data = robot.new_data()
    rng = np.random.default_rng(0)
    qs = [robot.q((0.0, 0.0, 0.0), robot.random_joints(rng)) for _ in range(n)]
    fid = robot.model.nframes - 1
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        for q in qs:
            pin.forwardKinematics(robot.model, data, q)
            pin.updateFramePlacements(robot.model, data)
            M = data.oMf[fid].homogeneous
            _ = M[:3, :3].T @ M[:3, 3]
        best = min(best, time.process_time() - t)
    return 1000.0 * best


def nav_visible_fraction(traj: Any, planner: Any) -> float:
    """Fraction of navigation frames whose head camera sees the next contact's object (in the image, in
    front, ray clear), from the trajectory's own camera poses."""
    from services.planning.visibility import step_visibility

    cam = planner.robot.spec.head_camera
    seen, total = 0, 0
    for s in traj.segments:
        if s.kind != "navigation" or s.object is None:
            continue
        T = traj.cameras[cam][s.start : s.end]
        p_obj = traj.objects[s.object][s.end - 1, :3, 3]
        vis_cfg = planner.ctx.vis_cfg
        vis, _ = step_visibility(T[:, :3, 3], T[:, :3, 2], p_obj, vis_cfg, planner.world.raycaster)
        seen += int(vis.sum())
        total += len(vis)
    return seen / total if total else float("nan")


def truth_summary(reports: dict[int, Any]) -> dict[str, Any]:
    """The ``truth`` entry: :class:`~services.demo.sim.truth_check.TruthReport` per configuration index,
    pooled."""
    worst: dict[str, Any] | None = None
    worst_m = 0.0
    by_link: Counter[str] = Counter()
    for i, r in reports.items():
        by_link.update(r.part_frames_beyond(0.01))
        w = r.worst
        if w is not None and w.depth_m > worst_m:
            worst_m = w.depth_m
            worst = {"trajectory": i, "frame": w.frame, "link": w.part, "body": w.body}
    return {
        "trajectories": len(reports),
        "frames": sum(r.frames for r in reports.values()),
        "frames_beyond_1cm": sum(r.frames_beyond(0.01) for r in reports.values()),
        "frames_beyond_2cm": sum(r.frames_beyond(0.02) for r in reports.values()),
        "trajectories_beyond_1cm": sum(r.frames_beyond(0.01) > 0 for r in reports.values()),
        "worst_penetration_m": round(worst_m, 4),
        "worst": worst,
        "by_link": dict(by_link.most_common()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", type=Path, required=True)
    ap.add_argument("--placements", type=int, default=200)
    ap.add_argument("--robot", default="tiago_dual")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--layout",
        type=int,
        default=None,
        help="plan in this exported sim layout instead of the source world",
    )
    ap.add_argument(
        "--details",
        type=Path,
        default=None,
        help="write one JSON line per configuration (side, index, outcome, cause, detail, CPU s) here",
    )
    ap.add_argument(
        "--completed-floor",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="plan on the floor the reconstruction completed (spec.planning.completed_floor)",
    )
    ap.add_argument(
        "--unobserved-obstacles",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="treat space no camera saw as occupied (spec.planning.unobserved_obstacles)",
    )
    ap.add_argument(
        "--recon",
        type=Path,
        default=None,
        help="the source world's reconstruction (scene/, source_task/) instead of DIR/recon",
    )
    ap.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="ground-truth sidecar of the demo (default: DIR/bundle.groundtruth when it exists): re-check "
        "accepted source-world trajectories against the simulator's true scene",
    )
    ap.add_argument(
        "--cse",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="plan with Corrective State Expansion on (every expansion at its spec default), as a job does",
    )
    ap.add_argument(
        "--visibility-off",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also plan with the visibility cost off (visibility_off); --no-visibility-off skips it",
    )
    args = ap.parse_args()

    from services.expansion.config import CSEConfig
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
    from services.planning.visibility import VisibilityWeights
    from services.robots.model import load_robot

    root = args.demo
    recon = args.recon or root / "recon"
    if args.recon is None and not (recon / "source_task" / "source_task.json").exists():
        _reconstruct(root)
    source = SourceTask.load(recon / "source_task")
    robot = load_robot(args.robot)
    cfg = PlannerConfig(cse=CSEConfig()) if args.cse else PlannerConfig()
    if args.layout is None:
        world, mesh, frontier = source_world(
            recon, robot, cfg, args.completed_floor, args.unobserved_obstacles
        )
        start_near = source.driven_base
    else:
        import tempfile

        from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
        from services.reconstruction.importers import import_splat_world

        with tempfile.TemporaryDirectory() as tmp:
            export_world(args.layout, Path(tmp))
            mesh = import_splat_world(Path(tmp) / SPLATS, Path(tmp) / COLLIDER, metres_per_unit=1.0).mesh
        world = build_planning_world(f"sim_layout/{args.layout}", mesh, robot, cfg)
        start_near, frontier = None, None
    rng = np.random.default_rng(args.seed)
    confs = configure_world(
        source,
        mesh,
        world.grid,
        swept_radius(robot, robot.new_data(), robot.navigation_joints()),
        args.placements,
        rng,
        robot_radius_floor_m=base_radius(robot),
        start_near=start_near,
        height_windows=torso_height_windows(robot, source),
        frontier=frontier,
        approach=source_approaches(source, load_robot(source.robot_id)),
    )
    # the collider: surfaces and the frontier of unobserved space (world.mesh)
    checker = TrajectoryChecker(
        robot, world.mesh.vertices, world.mesh.faces, {n: o.mesh for n, o in source.objects.items()}
    )
    out: dict[str, object] = {
        "task": source.instruction,
        "robot": robot.id,
        "placements": len(confs.configurations),
    }
    vis: dict[str, list[float]] = {"on": [], "off": []}
    off_cfg = dataclasses.replace(
        cfg, policy="first_feasible", respin=False, weights=VisibilityWeights(0.0, 0.0, 0.0, 0.0, 0.0)
    )
    details = args.details.open("w") if args.details else None
    truth_dir = args.truth or (root / "bundle.groundtruth")
    truth = None
    if args.layout is None and (truth_dir / "ground_truth.json").exists():
        from services.demo.sim.truth_check import TruthChecker

        truth = TruthChecker(robot, truth_dir, source)
    elif args.truth is not None:
        raise SystemExit(f"--truth {args.truth}: no ground_truth.json there, or planning in a sim layout")
    truth_reports: dict[int, Any] = {}
    truth_cpu = 0.0
    # over the accepted trajectories (visibility on): the hands' replay error against the demo's relocated
    # poses (relative to the object) and their relative pose's drift while two hold one object
    hands = {"replay_max_pos_mm": 0.0, "replay_max_rot_deg": 0.0, "chain_max_pos_mm": 0.0}
    hands |= {"chain_max_rot_deg": 0.0, "chain_frames": 0}

    def detail(**row: Any) -> None:
        if details is not None:
            details.write(json.dumps(row) + "\n")
            details.flush()

    sides = [("on", cfg), ("off", off_cfg)] if args.visibility_off else [("on", cfg)]
    for label, c in sides:
        planner = TrajectoryPlanner(robot, world, source, c)
        failures: Counter[str] = Counter()
        accepted, collisions, data_s = 0, 0, 0.0
        t_cpu = time.process_time()
        for i, conf in enumerate(confs.configurations):
            t_one = time.process_time()
            res = planner.plan(conf["placement"], conf["start_base"], args.seed + i)
            if isinstance(res, PlanFailure):
                failures[res.cause] += 1
                detail(
                    side=label,
                    index=i,
                    ok=False,
                    cause=res.cause,
                    detail=res.detail,
                    contact=res.contact,
                    cpu_s=round(time.process_time() - t_one, 2),
                )
                continue
            rep = checker.check(res, source)
            if not rep.ok:
                collisions += int(
                    sum(v for k, v in rep.counts.items() if k in ("robot_scene", "self", "robot_object")) > 0
                )
                cause = "checker:" + ",".join(k for k, v in rep.counts.items() if v)
                failures[cause] += 1
                detail(
                    side=label,
                    index=i,
                    ok=False,
                    cause=cause,
                    detail="; ".join(rep.violations[:3]),
                    contact=None,
                    cpu_s=round(time.process_time() - t_one, 2),
                )
                continue
            cpu_one = time.process_time() - t_one
            if label == "on":
                hands["replay_max_pos_mm"] = max(hands["replay_max_pos_mm"], 1e3 * rep.max_ee_pos_err_m)
                hands["replay_max_rot_deg"] = max(hands["replay_max_rot_deg"], rep.max_ee_rot_err_deg)
                hands["chain_max_pos_mm"] = max(hands["chain_max_pos_mm"], 1e3 * rep.max_chain_pos_err_m)
                hands["chain_max_rot_deg"] = max(hands["chain_max_rot_deg"], rep.max_chain_rot_err_deg)
                hands["chain_frames"] += rep.chain_frames
            truth_row = None
            if truth is not None and label == "on":
                t_truth = time.process_time()
                tr = truth_reports[i] = truth.check(res)
                truth_cpu += time.process_time() - t_truth
                truth_row = tr.summary()
                if tr.worst is not None:
                    w = tr.worst
                    print(
                        f"[truth] {i}: {tr.frames_beyond(0.01)}/{tr.frames} frames beyond 1 cm, "
                        f"{tr.frames_beyond(0.02)} beyond 2 cm; worst {100 * w.depth_m:.1f} cm at frame "
                        f"{w.frame}: {w.part} in {w.body}",
                        file=sys.stderr,
                        flush=True,
                    )
            detail(
                side=label,
                index=i,
                ok=True,
                duration_s=round(res.duration_s, 2),
                cpu_s=round(cpu_one, 2),
                truth=truth_row,
            )
            accepted += 1
            data_s += res.duration_s
            vis[label].append(nav_visible_fraction(res, planner))
            print(
                f"[{label}] {i + 1}/{len(confs.configurations)} accepted={accepted}",
                file=sys.stderr,
                flush=True,
            )
        cpu = time.process_time() - t_cpu - (truth_cpu if label == "on" else 0.0)
        if label == "on":
            n = max(1, len(confs.configurations))
            out.update(
                {
                    "yield": round(accepted / n, 4),
                    "failures": dict(failures),
                    "configure_failures": confs.failures,
                    "collisions": collisions,
                    "data_s": round(data_s, 2),
                    "cpu_s": round(cpu, 2),
                    "data_s_per_core_s": round(data_s / cpu, 4) if cpu else None,
                    "hands": {k: round(v, 3) for k, v in hands.items()},
                }
            )
    checker.close()
    out["truth"] = None
    if truth is not None:
        truth.close()
        out["truth"] = {**truth_summary(truth_reports), "cpu_s": round(truth_cpu, 2)}
    if details is not None:
        details.close()
    out["visibility_on"] = round(float(np.mean(vis["on"])), 4) if vis["on"] else None
    out["visibility_off"] = round(float(np.mean(vis["off"])), 4) if vis["off"] else None
    out["reference_ms"] = round(reference_ms(robot), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
