"""Foreground of factorized rendering on the CPU rasterizer of :mod:`services.rendering.mesh_raster`.

The same renderer as :class:`services.rendering.foreground.PybulletForegroundRenderer` (the
:class:`~services.rendering.foreground.ForegroundRenderer` interface, same outputs, same label scheme),
without pybullet: ``getCameraImage`` costs ~15-20 ms per call even for a
tiny image, more than this whole render of a robot at 448x448. The default of ``RenderConfig.fg_backend``.

Geometry is what pybullet draws. The robot: the visual geometry of the robot's URDF on pinocchio's
*full* model (planar root as :class:`Robot`, but the locked joints kept as joints so that the grippers
can close; locked joints are held at :attr:`Robot.locked_values` as pybullet holds them), without the
registry's ``pybullet_drop_links`` subtrees, STL meshes decimated to ``pybullet_visual_max_faces`` as
given to pybullet (the same cached files), ``meshScale`` applied (mirrored meshes re-wound),
boxes / cylinders / spheres tessellated from their coal dimensions, one colour per link from the URDF
material. Objects: the trimesh meshes given, in their own frame, coloured per face as
:func:`services.rendering.foreground.face_colour_atlas` colours them. Shading normals follow pybullet:
the faces' own normals for meshes, the normalised vertex positions (averaged over each face) for the
tessellated primitives.

Mesh scales: pinocchio's visual model keeps the URDF's meshes with their ``meshScale``; this renderer
scales the vertices itself and re-winds a mirrored mesh (negative determinant) so that its outside stays
outside. pybullet is given mesh copies with the same scaling baked in (:mod:`services.robots.pybullet_urdf`:
its renderers cache one shape per mesh file and frame whatever the scale, and do not re-wind a mirror),
so both draw the same geometry; tests/test_rendering_mesh_raster.py compares them image for image.

Frames: base poses ``(x, y, yaw)`` and ``T_world_obj`` in the trajectory's world frame, cameras
:class:`RenderCamera` (OpenCV ``K``) at ``T_world_cam`` (OpenCV optical frame). Outputs as
:class:`ForegroundRender`: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres along the optical
axis (``inf`` where nothing is hit), ``labels`` (H, W) uint8 (0 nothing, :data:`ROBOT_LABEL` the robot,
then one label per object in :attr:`NumbaForegroundRenderer.labels`, in sorted name order).
"""

from __future__ import annotations

import fnmatch
import functools
from pathlib import Path

import numpy as np
import pinocchio as pin
import trimesh

from services.geometry.transforms import invert
from services.rendering.cameras import RenderCamera
from services.rendering.foreground import (
    DEFAULT_LIGHT,
    ROBOT_LABEL,
    ForegroundRender,
    Light,
    face_colour_atlas,
)
from services.rendering.mesh_raster import (
    FloatArray,
    MeshPart,
    PartSet,
    render_parts,
)
from services.robots.model import Robot
from services.robots.pybullet_urdf import decimated_mesh
from services.robots.registry import example_robot_data_share, model_urdf

CYLINDER_SECTIONS = 32  # pybullet tessellates URDF cylinders with 32 steps
SPHERE_SUBDIVISIONS = 2


def _radial_face_normals(mesh: trimesh.Trimesh) -> FloatArray:
    """pybullet's shading normals of a tessellated primitive: vertex normals are the normalised vertex
    positions (from the shape's centre); one per face, their normalised mean."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    vn = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    n = vn[np.asarray(mesh.faces)].sum(axis=1)
    bad = np.linalg.norm(n, axis=1) < 1e-9
    n[bad] = np.asarray(mesh.face_normals)[bad]
    return np.asarray(n / np.linalg.norm(n, axis=1, keepdims=True), dtype=np.float64)


def _geometry_part(geom: pin.GeometryObject, max_faces: int | None) -> MeshPart | None:
    """One visual geometry of the URDF as a part in the geometry's frame (``oMg``), or None if it has
    no drawable triangles."""
    shape = geom.geometry
    kind = type(shape).__name__
    rgb = np.clip(np.asarray(geom.meshColor, dtype=np.float64)[:3], 0.0, 1.0)
    if kind == "Box":
        mesh = trimesh.creation.box(extents=2.0 * np.asarray(shape.halfSide, dtype=np.float64))
        normals = _radial_face_normals(mesh)
    elif kind == "Cylinder":
        mesh = trimesh.creation.cylinder(
            radius=float(shape.radius), height=2.0 * float(shape.halfLength), sections=CYLINDER_SECTIONS
        )
        normals = _radial_face_normals(mesh)
    elif kind == "Sphere":
        mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=float(shape.radius))
        normals = _radial_face_normals(mesh)
    else:
        path = Path(geom.meshPath)
        if max_faces:
            path = decimated_mesh(path, max_faces)
        loaded = trimesh.load(str(path), force="mesh")
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            return None
        scale = np.asarray(geom.meshScale, dtype=np.float64)
        vertices = np.asarray(loaded.vertices, dtype=np.float64) * scale
        faces = np.asarray(loaded.faces, dtype=np.int64)
        if np.prod(scale) < 0:  # a mirror turns the winding inside out
            faces = faces[:, ::-1]
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        normals = np.asarray(mesh.face_normals, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    face_rgb = np.tile(rgb, (len(faces), 1))
    return MeshPart(np.asarray(mesh.vertices, dtype=np.float64), faces, normals, face_rgb, ROBOT_LABEL)


def _object_part(mesh: trimesh.Trimesh, label: int) -> MeshPart:
    """A task object in its mesh frame, one colour per face as the pybullet foreground's atlas."""
    _, atlas = face_colour_atlas(mesh)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    colours = atlas.reshape(-1, 3)[: len(faces)].astype(np.float64) / 255.0
    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    return MeshPart(np.asarray(mesh.vertices, dtype=np.float64), faces, normals, colours, label)


def _dropped(model: pin.Model, frame_id: int, patterns: list[str]) -> bool:
    """Whether the frame or one of its ancestors is a link matched by ``patterns`` (pybullet_drop_links)."""
    while True:
        frame = model.frames[frame_id]
        if any(fnmatch.fnmatchcase(frame.name, pat) for pat in patterns):
            return True
        if frame_id == 0 or frame.parentFrame == frame_id:
            return False
        frame_id = frame.parentFrame


class _RobotVisuals:
    """The robot's full pinocchio model, its visual geometry model and the drawable parts (shared by
    every renderer of that robot: immutable)."""

    def __init__(self, robot: Robot):
        urdf, _ = model_urdf(robot.spec)
        share = str(example_robot_data_share())
        self.model = pin.buildModelFromXML(urdf, pin.JointModelPlanar())
        self.visual = pin.buildGeomFromUrdfString(
            self.model, urdf, pin.GeometryType.VISUAL, package_dirs=[share]
        )
        self.q_index: dict[str, int] = {}
        for jid in range(2, self.model.njoints):  # 0 universe, 1 planar root
            if self.model.joints[jid].nq == 1:
                self.q_index[self.model.names[jid]] = self.model.joints[jid].idx_q
        self.q_ref = pin.neutral(self.model)
        for name, value in robot.locked_values.items():
            if name in self.q_index:
                self.q_ref[self.q_index[name]] = value
        self.geom_ids: list[int] = []
        self.parts: list[MeshPart] = []
        for gid, geom in enumerate(self.visual.geometryObjects):
            if _dropped(self.model, geom.parentFrame, list(robot.spec.pybullet_drop_links)):
                continue
            part = _geometry_part(geom, robot.spec.pybullet_visual_max_faces)
            if part is not None:
                self.geom_ids.append(gid)
                self.parts.append(part)


@functools.lru_cache(maxsize=4)
def _robot_visuals(robot: Robot) -> _RobotVisuals:
    return _RobotVisuals(robot)


class NumbaForegroundRenderer:
    """The robot and the task objects as triangle meshes; pose, then render per camera (CPU)."""

    def __init__(self, robot: Robot, objects: dict[str, trimesh.Trimesh]):
        self.robot = robot
        self._visuals = _robot_visuals(robot)
        self._data = self._visuals.model.createData()
        self._geom_data = self._visuals.visual.createData()
        self._q = self._visuals.q_ref.copy()
        names = sorted(objects)
        self.labels: dict[str, int] = {"robot": ROBOT_LABEL}
        self.labels.update({name: ROBOT_LABEL + 1 + k for k, name in enumerate(names)})
        parts = list(self._visuals.parts)
        parts += [_object_part(objects[name], self.labels[name]) for name in names]
        self.parts = PartSet(parts)
        self._n_robot = len(self._visuals.parts)
        self._object_index = {name: self._n_robot + k for k, name in enumerate(names)}
        # objects never posed stay at the origin of the world, as in the pybullet renderer
        self.T_world_part = np.tile(np.eye(4), (self.parts.n_parts, 1, 1))
        self.set_state(np.zeros(3), {}, {}, {})

    def close(self) -> None:
        """Nothing to release (the :class:`ForegroundRenderer` interface)."""

    def __enter__(self) -> NumbaForegroundRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_state(
        self,
        base_xyyaw: FloatArray,
        joint_values: dict[str, float],
        grippers: dict[str, float],
        T_world_obj: dict[str, FloatArray],
    ) -> None:
        """Pose the robot (planar base in the world, named joints, gripper closures in [0, 1]) and the
        objects (``T_world_obj`` of the object's mesh frame); objects not named keep their pose, and so
        do joints not named (as pybullet keeps them)."""
        values = dict(joint_values)
        for arm, closure in grippers.items():
            values.update(self.robot.gripper_joint_values(arm, float(closure)))
        x, y, yaw = (float(v) for v in base_xyyaw)
        q = self._q
        q[:4] = (x, y, np.cos(yaw), np.sin(yaw))
        for name, value in values.items():
            idx = self._visuals.q_index.get(name)
            if idx is not None:
                q[idx] = float(value)
        vis = self._visuals
        pin.updateGeometryPlacements(vis.model, self._data, vis.visual, self._geom_data, q)
        oMg = self._geom_data.oMg
        for k, gid in enumerate(vis.geom_ids):
            self.T_world_part[k] = oMg[gid].homogeneous
        for name, T in T_world_obj.items():
            part = self._object_index.get(name)
            if part is not None:
                self.T_world_part[part] = np.asarray(T, dtype=np.float64)

    def render(
        self, camera: RenderCamera, T_world_cam: FloatArray, light: Light = DEFAULT_LIGHT, labels: bool = True
    ) -> ForegroundRender:
        """RGB, depth and labels of the posed robot and objects seen by ``camera`` at ``T_world_cam``
        (OpenCV optical frame). ``labels=False``: every hit is labelled :data:`ROBOT_LABEL` (the
        labels cost nothing here; the flag keeps the pybullet renderer's meaning)."""
        T_cam_world = invert(np.asarray(T_world_cam, dtype=np.float64))
        T_cam_part = np.einsum("ij,pjk->pik", T_cam_world, self.T_world_part)
        res = render_parts(
            self.parts,
            T_cam_part,
            np.asarray(camera.K, dtype=np.float64),
            camera.width,
            camera.height,
            camera.near_m,
            camera.far_m,
            T_cam_world,
            np.asarray(light.direction, dtype=np.float64),
        )
        out = res.labels
        if not labels:
            out = np.where(out > 0, np.uint8(ROBOT_LABEL), np.uint8(0)).astype(np.uint8)
        return ForegroundRender(res.rgb, res.depth, out)
