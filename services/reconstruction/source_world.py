"""The source world of one demo as files: the background (``scene/``), the objects tracked with the
background's drift correction (``objects/``), and the source task for planning (``source_task/``), what the
reconstruct stage's source shard stores and what benches and tests plan in.

Frames: everything in the source scene's world frame, the demo's odometry frame corrected by the
background reconstruction's planar drift correction (:mod:`services.reconstruction.scene`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from services.demo.reader import Bundle
from services.reconstruction.object_config import ObjectReconstructionConfig
from services.reconstruction.object_files import write_objects
from services.reconstruction.objects import ObjectTrack, reconstruct_objects
from services.reconstruction.scene import (
    SceneConfig,
    SceneResult,
    add_frontier,
    reconstruct_scene,
    write_scene,
)
from services.reconstruction.source_from_demo import source_task_from_demo
from services.robots.model import Robot
from services.spec import ReconstructionSpec


def reconstruct_source_world(
    bundle: Bundle,
    robot: Robot,
    spec: ReconstructionSpec,
    seed: int,
    out: Path,
    check_cancelled: Callable[[], None] = lambda: None,
) -> tuple[dict[str, Path], SceneResult, list[ObjectTrack]]:
    """The source world's files under ``out``: the background (``scene/``), the objects with the
    background's drift correction (``objects/``) and the source task for planning (``source_task/``:
    contact segments, end-effector and object tracks in the scene's drift-corrected frame). Returns the
    files by name, the scene and the object tracks."""
    cfg = SceneConfig.from_spec(spec, seed)
    scene = reconstruct_scene(bundle, robot, cfg, lambda _m: check_cancelled())
    tracks = reconstruct_objects(
        bundle, robot, ObjectReconstructionConfig.from_spec(spec, seed), odom_correction=scene.drift
    )
    check_cancelled()
    add_frontier(scene, [(t.mesh, t.T_odom_obj) for t in tracks], cfg.unobserved)
    files = write_scene(scene, out / "scene")
    files.update(write_objects(tracks, out / "objects", bundle, robot, scene.drift))
    source = source_task_from_demo(bundle, robot, out / "scene", out / "objects")
    files.update(source.save(out / "source_task"))
    return files, scene, tracks
