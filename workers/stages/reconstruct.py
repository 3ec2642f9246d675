"""reconstruct: the worlds of the job, one shard each.

Shard 0 is the source world from the demo:

* background: scene mesh + 3DGS splats (TSDF fusion of the head camera with drift-corrected FK +
  odometry poses, robot and objects masked out), held-out view comparison (PSNR) and its image;
* objects: per contact segment, the object's 6-DoF track and its object-frame mesh, tracked with the
  background's drift correction so that objects and scene share one frame (hence one shard, in order).

Everything there is in the demo's odometry frame at its start (the source scene's world frame).

Then one shard per generated simulated layout (``scenes.sim_layouts``: the house exported as a world
package, imported like a generated world) and per imported world (``scenes.imports``: Marble exports or
splat + collider worlds, registered to metric z-up), each writing ``scene_mesh.ply``, ``splats.ply`` and
``world.json`` (:mod:`services.reconstruction.world_files`).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from services.spec import TaskSpec
from workers.stages.base import PlanContext, ShardContext
from workers.stages.demo_cache import local_bundle

CONTENT_TYPES = {
    ".ply": "application/ply",
    ".png": "image/png",
    ".json": "application/json",
    ".npz": "application/octet-stream",
}


class ReconstructStage:
    name = "reconstruct"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        if ctx.demo is None:
            raise ValueError("this job has no demo to reconstruct")
        spec = ctx.task_spec
        shards: list[dict[str, Any]] = [{"world": "source", "sha256": ctx.demo.sha256}]
        shards += [{"world": "sim_layout", "layout": lid} for lid in spec.scenes.sim_layouts]
        shards += [
            {"world": "import", "index": i, "sha256": ctx.demo.sha256}
            for i in range(len(spec.scenes.imports))
        ]
        return shards

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.demo.reader import open_bundle
        from services.reconstruction.source_world import reconstruct_source_world
        from services.robots.model import load_robot

        spec = ctx.task_spec
        if params.get("world", "source") != "source":
            return self._other_world(ctx, spec, params)
        assert ctx.demo is not None and ctx.demo.sha256 == params["sha256"]
        root = local_bundle(ctx.storage, ctx.demo, ctx.scratch)
        with open_bundle(root) as bundle, tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            robot = load_robot(bundle.manifest.robot_id)
            files, scene, tracks = reconstruct_source_world(
                bundle, robot, spec.reconstruction, spec.seed, Path(tmp), ctx.check_cancelled
            )
            for name, path in files.items():
                ctx.put_file(name, path, CONTENT_TYPES.get(path.suffix, "application/octet-stream"))
        return {
            "mesh_faces": scene.report["background"]["faces"],
            "splats": scene.report["splats"]["count"],
            "psnr_db_median": scene.report["held_out"]["psnr_db_median"],
            "objects": [f"{t.name}/seg{t.segment_index}" for t in tracks],
            # the space no camera saw, closed for planning (docs/reconstruction.md, unobserved space)
            "unobserved": {
                k: v
                for k, v in scene.report.get("unobserved", {}).items()
                if k in ("frontier_faces", "frontier_area_m2", "unknown_fraction")
            },
        }

    def _other_world(self, ctx: ShardContext, spec: TaskSpec, params: dict[str, Any]) -> dict[str, Any]:
        from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
        from services.reconstruction.importers import import_marble, import_splat_world
        from services.reconstruction.world_files import write_world

        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            work = Path(tmp)
            if params["world"] == "sim_layout":
                pkg = work / "package"
                export_world(int(params["layout"]), pkg)  # a generated world package, metric and z-up
                world = import_splat_world(pkg / SPLATS, pkg / COLLIDER, metres_per_unit=1.0)
                source: dict[str, Any] = {"kind": "sim_layout", "layout": int(params["layout"])}
            elif params["world"] == "import":
                imp = spec.scenes.imports[int(params["index"])]
                local = _fetch_import(ctx, imp.uri, work / "import")
                if imp.kind == "marble":
                    world = import_marble(local, metric_scale_factor=imp.metres_per_unit)
                elif imp.kind == "splat_ply":
                    splats, collider = _splat_and_collider(local)
                    world = import_splat_world(splats, collider, metres_per_unit=imp.metres_per_unit)
                else:
                    raise WorldKindUnsupported(
                        f"scenes.imports[{params['index']}]: kind {imp.kind!r} is not importable yet; export "
                        "the world as splats + collider ('splat_ply') or a Marble export ('marble')"
                    )
                source = {"kind": imp.kind, "uri": imp.uri, "metres_per_unit": imp.metres_per_unit}
            else:
                raise ValueError(f"unknown world kind {params['world']!r} in shard params")
            ctx.check_cancelled()
            files = write_world(world, work / "world", source)
            for name, path in files.items():
                ctx.put_file(name, path, CONTENT_TYPES.get(path.suffix, "application/octet-stream"))
        return {
            "world": params["world"],
            "splats": len(world.splats["x"]),
            "mesh_faces": len(world.mesh.faces),
        }


class WorldKindUnsupported(ValueError):
    pass


def _fetch_import(ctx: ShardContext, uri: str, dest: Path) -> Path:
    """The imported world on this machine: a path inside the demo bundle (``worlds/kitchen/``), or
    ``s3://<bucket>/<key or prefix>`` in the service's own storage (the bucket is the deployment's)."""
    if "://" not in uri:
        assert ctx.demo is not None
        root = local_bundle(ctx.storage, ctx.demo, ctx.scratch)
        local = (root / uri).resolve()
        if not local.is_relative_to(root.resolve()) or not local.exists():
            raise FileNotFoundError(f"scenes.imports uri {uri!r}: no such file or folder in the demo bundle")
        return local
    scheme, _, rest = uri.partition("://")
    if scheme != "s3" or "/" not in rest:
        raise ValueError(f"scenes.imports uri {uri!r}: use a demo-relative path or s3://<bucket>/<key>")
    key = rest.split("/", 1)[1]
    if not key.endswith("/") and ctx.storage.exists(key):
        dest.mkdir(parents=True, exist_ok=True)
        ctx.storage.get_file(key, dest / Path(key).name)
        return dest / Path(key).name
    prefix = key if key.endswith("/") else key + "/"
    objects = ctx.storage.list(prefix)
    if not objects:
        raise FileNotFoundError(f"scenes.imports uri {uri!r}: no object or folder {key!r} in storage")
    for obj in objects:
        target = dest / obj.key[len(prefix) :]
        target.parent.mkdir(parents=True, exist_ok=True)
        ctx.storage.get_file(obj.key, target)
    return dest


def _splat_and_collider(local: Path) -> tuple[Path, Path]:
    """A 'splat_ply' import: the splat ``.ply`` (the uri, or the largest ``.ply`` of the folder) and the
    collider mesh beside it (``collider.*``, else the only other ``.glb``/``.obj``/``.ply``)."""
    folder = local if local.is_dir() else local.parent
    files = sorted(p for p in folder.iterdir() if p.is_file())
    plys = [p for p in files if p.suffix.lower() == ".ply"]
    splats = local if local.is_file() else max(plys, key=lambda p: p.stat().st_size, default=None)
    if splats is None:
        raise FileNotFoundError(f"{folder.name}: no splat .ply to import")
    meshes = [p for p in files if p.suffix.lower() in (".glb", ".obj", ".ply") and p != splats]
    named = [p for p in meshes if p.stem.lower().startswith("collider")]
    if len(named) == 1 or (not named and len(meshes) == 1):
        return splats, (named or meshes)[0]
    raise FileNotFoundError(
        f"{folder.name}: put exactly one collider mesh (collider.glb/.obj/.ply) beside {splats.name}"
    )
