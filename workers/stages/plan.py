"""configure and plan: placements per world, then trajectories in shards.

* ``configure``: one shard per world (same order as reconstruct's shards: the source scene, each sim
  layout, each import). Reads the world's ``scene_mesh.ply`` and the source task (written by reconstruct's
  source shard), samples ``scenes.placements_per_scene`` configurations (object placements on support
  surfaces + a robot start pose) and writes ``placements.json`` and ``placements.png``.
* ``plan``: shards = worlds x robots x groups of ``plan_shard_size`` trajectories. Each trajectory has a
  deterministic seed; attempts draw configurations from the world's pool until one plans and passes the
  independent checker (``planning.attempts_per_trajectory`` attempts). Writes ``trajectory_<i>.npz`` per
  accepted trajectory, ``plan_report.json`` (every attempt with its cause and timings, check reports) and
  ``base_paths.png`` (top-down base paths over the scene).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.spec import TaskSpec
from workers.cache import MIB, file_digest, folder_digest
from workers.stages.base import PlanContext, ShardContext, artifact_key

COLLISION_KINDS = ("robot_scene", "self", "robot_object", "object_scene")


def world_ids(spec: TaskSpec) -> list[tuple[int, str]]:
    """``(reconstruct shard position, world id)`` of the job's worlds (the source scene is reconstructed
    for its objects even when no trajectory is generated in it)."""
    ids = [(0, "source")] if spec.scenes.source else []
    ids += [(1 + i, f"sim_layout/{lid}") for i, lid in enumerate(spec.scenes.sim_layouts)]
    n = 1 + len(spec.scenes.sim_layouts)
    ids += [(n + i, f"import/{i}") for i in range(len(spec.scenes.imports))]
    return ids


def trajectory_seed(seed: int, world: str, robot: str, index: int) -> int:
    h = hashlib.sha256(f"{seed}/{world}/{robot}/{index}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def _fetch(ctx: ShardContext, stage: str, position: int, names: list[str], dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        ctx.storage.get_file(artifact_key(ctx.job_id, stage, position, name), dest / name)
    return dest


def load_source_task(ctx: ShardContext, dest: Path) -> Any:
    from services.planning.source_task import SourceTask

    doc_dir = _fetch(ctx, "reconstruct", 0, ["source_task.json"], dest)
    doc = json.loads((doc_dir / "source_task.json").read_text())
    _fetch(ctx, "reconstruct", 0, ["source_task.npz", *(o["mesh"] for o in doc["objects"].values())], dest)
    return SourceTask.load(dest)


def load_mesh(ctx: ShardContext, world_index: int, dest: Path) -> Any:
    """The scene meshes (:class:`services.reconstruction.completion.WorldMeshes`) of reconstruct shard
    ``world_index``: its completed floor (reconstruct's world completion) is dropped unless
    ``spec.planning.completed_floor`` (unknown floor is then not driven on; completed walls and ceiling stay
    obstacles either way), and the frontier of unobserved space joins the collider unless
    ``spec.planning.unobserved_obstacles`` is off."""
    import trimesh

    from services.reconstruction.completion import planning_meshes

    if not (dest / "scene_mesh.ply").exists():
        _fetch(ctx, "reconstruct", world_index, ["scene_mesh.ply"], dest)
    mesh = trimesh.load(dest / "scene_mesh.ply", force="mesh", process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    p = ctx.task_spec.planning
    return planning_meshes(mesh, p.completed_floor, p.unobserved_obstacles)


def driven_base(ctx: ShardContext, world_index: int, source: Any) -> Any:
    """The demo robot's base path in the source world (its floor counts as known), else ``None``."""
    world_id = dict(world_ids(ctx.task_spec))[world_index]
    return source.driven_base if world_id == "source" else None


@dataclass
class PlanTools:
    """What a plan shard builds from its world and task before it plans (kept in the worker cache): the
    source task, the planning world, the planner and the independent checker (a pybullet client)."""

    source: Any
    world: Any
    planner: Any
    checker: Any

    def estimated_bytes(self) -> int:
        """The collider's arrays several times over (coal tiles and BVHs, the checker's pybullet meshes,
        grids and ray caster), plus the robot models and clients."""
        mesh = self.world.mesh
        return int(12 * (mesh.vertices.nbytes + mesh.faces.nbytes) + 64 * MIB)

    def close(self) -> None:
        self.checker.close()


class ConfigureStage:
    name = "configure"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        spec = ctx.task_spec
        return [{"world": w, "index": i, "position": k} for k, (i, w) in enumerate(world_ids(spec))]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.planning.collision_world import scene_collider
        from services.planning.configure import configure_world, source_approaches, torso_height_windows
        from services.planning.planner import PlannerConfig, base_radius, planning_grid, swept_radius
        from services.robots.model import load_robot
        from services.scenes.placement import placements_plot

        spec = ctx.task_spec
        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            work = Path(tmp)
            source = load_source_task(ctx, work / "source")
            # one pool of configurations for every robot of the job, sampled for the first one (reachability
            # and start poses); a robot that cannot use a configuration records that attempt's failure
            robot = load_robot(spec.robots[0])
            wi = int(params["index"])
            meshes = load_mesh(ctx, wi, work / "world")
            mesh = meshes.surfaces
            driven = driven_base(ctx, wi, source)
            grid = planning_grid(scene_collider(mesh, meshes.frontier), robot, PlannerConfig(), driven)
            rng = np.random.default_rng(trajectory_seed(spec.seed, params["world"], "configure", 0))
            res = configure_world(
                source,
                mesh,
                grid,
                swept_radius(robot, robot.new_data(), robot.navigation_joints()),
                spec.scenes.placements_per_scene,
                rng,
                robot_radius_floor_m=base_radius(robot),
                start_near=driven,
                height_windows=torso_height_windows(robot, source),
                frontier=meshes.frontier,
                approach=source_approaches(source, load_robot(source.robot_id)),
            )
            doc = {
                "world": params["world"],
                "frame": "world: z up, metres",
                "configurations": [
                    {
                        "placement": {str(k): np.round(T, 6).tolist() for k, T in c["placement"].items()},
                        "start_base": np.round(c["start_base"], 4).tolist(),
                        "regions": {str(k): r for k, r in c["regions"].items()},
                    }
                    for c in res.configurations
                ],
                "report": res.report,
            }
            ctx.put_bytes("placements.json", json.dumps(doc, indent=1).encode(), "application/json")
            from services.scenes.placement import Placement

            confs = [
                {
                    f"contact{k}": Placement(f"contact{k}", c["regions"][k], T, 0.0)
                    for k, T in c["placement"].items()
                }
                for c in res.configurations
            ]
            png = placements_plot(
                res.surfaces,
                [r for regs in res.regions.values() for r in regs],
                confs,
                work / "placements.png",
                np.asarray(mesh.vertices)[:: max(1, len(mesh.vertices) // 20000)],
                footprints={f"contact{k}": f for k, f in res.footprints.items()},
            )
            ctx.put_file("placements.png", png, "image/png")
        # a world where nothing fits is not an error of the job: its trajectories are recorded as
        # "no_placement" failures by plan, and the report says why (the failure counts above)
        return {"world": params["world"], "configurations": len(res.configurations), "failures": res.failures}


def plan_verdict(min_accepted: int, results: list[dict[str, Any]]) -> str | None:
    """Why the job must fail after planning, or None: fewer accepted trajectories than ``min_accepted``.

    The message names the counts, the failed attempts by cause (most frequent first) and, with several
    worlds or robots, which of them came up short, e.g. ``plan accepted 0 of 4 trajectories: ik 20,
    no_placement 2 (source/tiago_dual 0 of 2, sim_layout/1/tiago_dual 0 of 2); see plan_report.json``."""
    accepted = sum(int(r.get("accepted", 0)) for r in results)
    if accepted >= min_accepted:
        return None
    requested = sum(int(r.get("requested", 0)) for r in results)
    causes: dict[str, int] = {}
    groups: dict[str, list[int]] = {}
    for r in results:
        for cause, n in (r.get("failed_attempts_by_cause") or {}).items():
            causes[cause] = causes.get(cause, 0) + int(n)
        g = groups.setdefault(f"{r.get('world')}/{r.get('robot')}", [0, 0])
        g[0] += int(r.get("accepted", 0))
        g[1] += int(r.get("requested", 0))
    text = f"plan accepted {accepted} of {requested} trajectories"
    if min_accepted > 1:
        text += f" (the spec's min_accepted is {min_accepted})"
    ranked = sorted(causes.items(), key=lambda kv: (-kv[1], kv[0]))
    text += ": " + (", ".join(f"{c} {n}" for c, n in ranked) if ranked else "no attempt was made")
    if len(groups) > 1:
        text += " (" + ", ".join(f"{k} {a} of {n}" for k, (a, n) in groups.items()) + ")"
    return text + "; see plan_report.json"


def _causes(trajectories: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for t in trajectories:
        for a in t["attempts"]:
            if not a["ok"]:
                out[a["cause"]] = out.get(a["cause"], 0) + 1
    return dict(sorted(out.items()))


class PlanStage:
    name = "plan"

    def verdict(self, ctx: PlanContext) -> str | None:
        """Checked when the job's last stage is done: a job that generated too little has failed."""
        return plan_verdict(ctx.task_spec.min_accepted, ctx.results.get("plan", []))

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        spec = ctx.task_spec
        shards = []
        for k, (wi, w) in enumerate(world_ids(spec)):
            for robot in spec.robots:
                for first in range(0, spec.trajectories_per_scene, spec.plan_shard_size):
                    last = min(first + spec.plan_shard_size, spec.trajectories_per_scene)
                    shards.append(
                        {
                            "world": w,
                            "world_index": wi,
                            "configure_position": k,
                            "robot": robot,
                            "trajectories": [first, last],
                        }
                    )
        return shards

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.planning.checker import CheckConfig, TrajectoryChecker
        from services.planning.planner import PlannerConfig, TrajectoryPlanner, build_planning_world
        from services.robots.model import load_robot

        spec = ctx.task_spec
        wi = int(params["world_index"])
        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            work = Path(tmp)
            t_setup = time.perf_counter()
            loaded = load_source_task(ctx, work / "source")
            robot = load_robot(params["robot"])
            cfg = PlannerConfig.from_spec(spec.planning, spec.cse)
            world_id = dict(world_ids(spec))[wi]
            _fetch(ctx, "reconstruct", wi, ["scene_mesh.ply"], work / "world")
            _fetch(ctx, "configure", int(params["configure_position"]), ["placements.json"], work)
            pool = json.loads((work / "placements.json").read_text())["configurations"]
            # what the planner and the checker are built from, by content: the same world and task of
            # another shard (or job) in this process finds them built
            key = (
                "plan",
                world_id,
                folder_digest(work / "source"),
                file_digest([work / "world" / "scene_mesh.ply"]),
                robot.id,
                cfg,
                spec.planning.completed_floor,
                spec.planning.unobserved_obstacles,
            )

            def build() -> tuple[PlanTools, int]:
                meshes = load_mesh(ctx, wi, work / "world")
                world = build_planning_world(
                    world_id, meshes.surfaces, robot, cfg, driven_base(ctx, wi, loaded), meshes.frontier
                )
                checker = TrajectoryChecker(
                    robot,
                    np.asarray(world.mesh.vertices),
                    np.asarray(world.mesh.faces),
                    {n: o.mesh for n, o in loaded.objects.items()},
                    CheckConfig(),
                )
                tools = PlanTools(loaded, world, TrajectoryPlanner(robot, world, loaded, cfg), checker)
                return tools, tools.estimated_bytes()

            with ctx.cache.borrow(key, build) as (tools, cache_hit):
                summary = self._plan_trajectories(ctx, params, tools, pool, robot, work, t_setup, cache_hit)
        return summary

    def _plan_trajectories(
        self,
        ctx: ShardContext,
        params: dict[str, Any],
        tools: PlanTools,
        pool: list[dict[str, Any]],
        robot: Any,
        work: Path,
        t_setup: float,
        cache_hit: bool,
    ) -> dict[str, Any]:
        from services.planning.plot import base_paths_plot
        from services.planning.trajectory import PlanFailure

        spec = ctx.task_spec
        source, world, planner, checker = tools.source, tools.world, tools.planner, tools.checker
        setup_s = time.perf_counter() - t_setup
        report: dict[str, Any] = {"world": params["world"], "robot": robot.id}
        report["trajectories"] = []
        accepted, paths = [], []
        listed: list[dict[str, Any]] = []  # the accepted trajectories, for render's shards
        t_shard = time.process_time()
        for t in range(*params["trajectories"]):
            ctx.check_cancelled()
            seed = trajectory_seed(spec.seed, params["world"], robot.id, t)
            rng = np.random.default_rng(seed)
            attempts: list[dict[str, Any]] = []
            if not pool:
                attempts.append(
                    {
                        "ok": False,
                        "cause": "no_placement",
                        "cpu_s": 0.0,
                        "detail": f"configure placed nothing in {params['world']}",
                    }
                )
            for a in range(spec.planning.attempts_per_trajectory if pool else 0):
                conf = pool[int(rng.integers(len(pool)))]
                placement = {int(k): np.asarray(T) for k, T in conf["placement"].items()}
                t0 = time.process_time()
                res = planner.plan(placement, np.asarray(conf["start_base"]), seed + a)
                plan_s = time.process_time() - t0
                if isinstance(res, PlanFailure):
                    attempts.append(
                        {"ok": False, "cause": res.cause, "detail": res.detail, "cpu_s": plan_s}
                    )
                    continue
                t0 = time.process_time()
                check = checker.check(res, source)
                check_s = time.process_time() - t0
                if not check.ok:
                    attempts.append(
                        {
                            "ok": False,
                            "cause": "collision"
                            if any(check.counts.get(k) for k in COLLISION_KINDS)
                            else "check",
                            "detail": "; ".join(check.violations[:3]),
                            "cpu_s": plan_s + check_s,
                            "check": check.to_json(),
                        }
                    )
                    continue
                res.feasibility["check"] = check.to_json()
                name = f"trajectory_{t:05d}.npz"
                ctx.put_bytes(name, res.to_bytes(), "application/octet-stream")
                attempts.append(
                    {
                        "ok": True,
                        "cpu_s": plan_s + check_s,
                        "plan_cpu_s": plan_s,
                        "check_cpu_s": check_s,
                        "frames": res.n_frames,
                        "data_s": round(res.duration_s, 3),
                        "expansion_type": res.feasibility.get("expansion_type", "none"),
                        "cse_applied": res.feasibility.get("cse", {}).get("applied", []),
                    }
                )
                accepted.append(res.duration_s)
                listed.append(
                    {
                        "name": name,
                        "index": t,
                        "seed": seed,
                        "frames": res.n_frames,
                        "fps": res.fps,
                        "expansion_type": res.feasibility.get("expansion_type", "none"),
                    }
                )
                paths.append(res.base)
                break
            report["trajectories"].append({"index": t, "seed": seed, "attempts": attempts})
        cpu_s = time.process_time() - t_shard
        report["summary"] = {
            "accepted": len(accepted),
            "requested": params["trajectories"][1] - params["trajectories"][0],
            "data_s": round(sum(accepted), 3),
            "cpu_s": round(cpu_s, 3),
            "data_s_per_core_s": round(sum(accepted) / cpu_s, 3) if cpu_s > 0 else None,
            "failed_attempts_by_cause": _causes(report["trajectories"]),
            "setup_s": round(setup_s, 3),  # wall: inputs fetched, world and checker built (or cached)
            "world_cached": cache_hit,
        }
        ctx.put_bytes("plan_report.json", json.dumps(report, indent=1).encode(), "application/json")
        png = base_paths_plot(
            world.mesh, world.grid, paths, work / "base_paths.png", title=f"{params['world']} {robot.id}"
        )
        ctx.put_file("base_paths.png", png, "image/png")
        return {"world": params["world"], "robot": robot.id, **report["summary"], "trajectories": listed}
