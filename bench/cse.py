"""Corrective State Expansion benchmark: drift coverage with CSE off vs on, acceptance, planning cost.

Usage: ``python bench/cse.py --demo DIR [--trajectories 60] [--layout 1] [--out DIR/cse_bench] [--cse JSON]
[--sides on]`` with
``DIR/bundle`` a recorded demo (its reconstruction is made into ``DIR/recon`` when missing, as in
``bench/plan.py``). Samples configurations with ``configure`` in the world (the exported sim layout, or
the source world with ``--layout 0``), then plans them in order, one attempt each (seed ``--seed + i``),
with CSE off and with the spec's default CSE on, until each has ``--trajectories`` trajectories that
pass the independent checker (or ``--max-attempts`` configurations are used up). Both sides are measured
on the same number of trajectories (the smaller count).

Figures (last line, one JSON object), each ``{off, on}`` where it has two sides:

* ``coverage``: the four drift-coverage metrics of :mod:`services.expansion.drift_coverage`
  (``manipulation_start``, ``navigation``, ``arm_drift``, ``approach``), nominal states from the CSE-off
  side, each side's dataset its accepted trajectories; per contact too.
* ``acceptance``: per expansion kind over the CSE-on side's planned trajectories: ``sampler`` (applied /
  drawn), ``checker`` (of the planned trajectories it was applied to, the share the independent checker
  accepts), ``rejections`` by cause (the sampler's ``<kind>:<cause>`` counts and the checker's kinds).
* ``yield`` per side (checker-verified / attempts) and failures by cause;
* ``extra_plan_cpu_ratio``: planning CPU per attempt with CSE on over off, over the configurations both
  sides planned (the same configurations and seeds).

``--out`` gets ``coverage_<metric>_c<contact>.png`` (samples covered / not, off | on),
``trajectories/{off,on}_<i>.npz`` (the accepted trajectories) and ``planning.json`` (attempts, failures,
CPU seconds); ``--analyse-only`` recomputes the figures from them.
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
from services.expansion.drift_coverage import coverage_maps, drift_coverage, summary  # noqa: E402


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
    cfg_on = PlannerConfig.from_spec(planning, CSESpec.model_validate(json.loads(args.cse)))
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
        if side not in args.sides:
            continue
        planner = TrajectoryPlanner(robot, world, source, cfg)
        accepted: list[str] = []
        failures: Counter[str] = Counter()
        cpu: list[float] = []
        attempts: list[dict[str, Any]] = []  # per planned trajectory: what CSE did and what the checker said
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
            rec = res.feasibility.get("cse") or {}
            checker_kinds = [k for k, v in rep.counts.items() if v]
            attempts.append(
                {
                    "i": i,
                    "checker_ok": rep.ok,
                    "checker_kinds": checker_kinds,
                    "applied": [e["kind"] for e in rec.get("events", [])],  # one per applied expansion
                    "drawn": rec.get("drawn", {}),
                    "rejected": rec.get("rejected", {}),
                }
            )
            if not rep.ok:
                failures["checker:" + ",".join(checker_kinds)] += 1
                continue
            name = f"{side}_{i:04d}.npz"
            res.save(traj_dir / name)
            accepted.append(name)
            log(f"[{side}] {i + 1} attempts, {len(accepted)} accepted ({sum(cpu):.0f} CPU-s)")
        doc["sides"][side] = {
            "accepted": accepted,
            "failures": dict(failures),
            "cpu_s": cpu,
            "planned": attempts,
        }
    checker.close()
    return doc


def acceptance(planned: list[dict[str, Any]]) -> dict[str, Any]:
    """Per expansion kind over the planned trajectories of the CSE-on side (module docstring): ``sampler``
    is expansions applied over opportunities drawn, ``checker`` the share of the planned trajectories an
    expansion was applied to that the independent checker accepts."""
    drawn: Counter[str] = Counter()
    applied: Counter[str] = Counter()
    with_kind: Counter[str] = Counter()
    checked_ok: Counter[str] = Counter()
    rejections: dict[str, Counter[str]] = {}
    for a in planned:
        drawn.update(a["drawn"])
        applied.update(a["applied"])
        for kind in set(a["applied"]):
            with_kind[kind] += 1
            checked_ok[kind] += int(a["checker_ok"])
            if not a["checker_ok"]:
                rejections.setdefault(kind, Counter()).update(f"checker:{c}" for c in a["checker_kinds"])
        for cause, n in a["rejected"].items():
            rejections.setdefault(cause.split(":", 1)[0], Counter())[cause] += int(n)
    return {
        kind: {
            "drawn": drawn[kind],
            "applied": applied[kind],
            "sampler": round(applied[kind] / drawn[kind], 3) if drawn[kind] else None,
            "checker": round(checked_ok[kind] / with_kind[kind], 3) if with_kind[kind] else None,
            "rejections": dict(rejections.get(kind, Counter()).most_common()),
        }
        for kind in sorted(set(drawn) | set(rejections))
    }


def analyse(doc: dict[str, Any], traj_dir: Path, out_dir: Path) -> dict[str, Any]:
    """The figures of the module docstring from ``planning.json``'s content and the saved trajectories."""
    from services.planning.trajectory import Trajectory
    from services.robots.model import load_robot

    sides = doc["sides"]
    n = min(len(sides["off"]["accepted"]), len(sides["on"]["accepted"]))
    trajs = {s: [Trajectory.load(traj_dir / name) for name in sides[s]["accepted"][:n]] for s in sides}
    robot = load_robot(doc["robot"])
    by_name = {name: t for name, t in zip(sides["on"]["accepted"], trajs["on"], strict=False)}
    for a in sides["on"].get("planned", []):
        t = by_name.get(f"on_{a['i']:04d}.npz")
        if t is not None:
            a["applied"] = [e["kind"] for e in (t.feasibility.get("cse") or {}).get("events", [])]
    t0 = time.process_time()
    results = drift_coverage(trajs["off"], trajs, robot)
    log(f"coverage of {n} trajectories per side in {time.process_time() - t0:.1f} CPU-s")
    maps = coverage_maps({"": results}, out_dir)
    labels: Counter[str] = Counter(t.feasibility.get("expansion_type", "none") for t in trajs["on"])
    cpu = {s: sides[s]["cpu_s"] for s in sides}
    m = min(len(cpu["off"]), len(cpu["on"]))  # configurations both sides planned
    per_attempt = {s: float(np.mean(cpu[s][:m])) if m else 0.0 for s in cpu}
    return {
        "task": doc["task"],
        "robot": doc["robot"],
        "world": doc["world"],
        "policy": doc.get("policy", "min_cost"),
        "trajectories_per_side": n,
        "coverage": summary(results),
        "acceptance": acceptance(sides["on"].get("planned", [])),
        "expansion_types": dict(labels),
        "yield": {s: round(len(sides[s]["accepted"]) / max(1, len(cpu[s])), 3) for s in ("off", "on")},
        "attempts": {s: len(cpu[s]) for s in cpu},
        "failures": {s: sides[s]["failures"] for s in sides},
        "plan_cpu_s_per_attempt": {s: round(v, 3) for s, v in per_attempt.items()},
        "extra_plan_cpu_ratio": round(per_attempt["on"] / per_attempt["off"], 3)
        if per_attempt["off"]
        else None,
        "plots": [str(p) for p in maps.values()],
    }


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", type=Path, required=True)
    ap.add_argument("--trajectories", type=int, default=60, help="accepted trajectories wanted per side")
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
    ap.add_argument("--cse", default="{}", help="the CSE-on side's spec.cse fields (JSON; default: defaults)")
    ap.add_argument(
        "--sides",
        nargs="+",
        choices=("off", "on"),
        default=["off", "on"],
        help="plan only these sides, the others kept from --out's planning.json (e.g. after a CSE change)",
    )
    args = ap.parse_args()
    out_dir = args.out or args.demo / "cse_bench"
    traj_dir = out_dir / "trajectories"
    traj_dir.mkdir(parents=True, exist_ok=True)
    if args.analyse_only:
        doc = json.loads((out_dir / "planning.json").read_text())
    else:
        doc = plan_sides(args, traj_dir)
        kept = set(doc["sides"]) ^ {"off", "on"}
        if kept:
            doc["sides"].update(
                {
                    s: v
                    for s, v in json.loads((out_dir / "planning.json").read_text())["sides"].items()
                    if s in kept
                }
            )
        (out_dir / "planning.json").write_text(json.dumps(doc))
    print(json.dumps(analyse(doc, traj_dir, out_dir)))


if __name__ == "__main__":
    main()
