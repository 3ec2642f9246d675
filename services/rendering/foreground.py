"""Foreground of factorized rendering: the target robot and the task objects as meshes, per camera.

One pybullet DIRECT client per renderer holds the robot (its URDF visuals, see
:mod:`services.robots.pybullet_urdf`) and one body per reconstructed object mesh; nothing else, so
every pixel that hits something is foreground. Rendering uses pybullet's EGL plugin (Mesa llvmpipe on
a CPU host, the GPU's driver on a GPU host) with TinyRenderer as the fallback.

Frames: base poses ``(x, y, yaw)`` and ``T_world_obj`` in the trajectory's world frame; cameras are
:class:`RenderCamera` (OpenCV ``K``) at ``T_world_cam`` (OpenCV optical); the OpenGL matrices come
from :mod:`services.rendering.gl`. Outputs: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres
along the optical axis (``inf`` where nothing is hit), ``labels`` (H, W) uint8 (0 nothing,
:data:`ROBOT_LABEL` the robot, then one label per object in :attr:`ForegroundRenderer.labels`).

Object colour. The reconstructed meshes carry per-vertex colours, which pybullet cannot draw; each
object is written as an OBJ whose triangles each map to one texel of a small atlas holding the mean
colour of its three vertices (flat-shaded faces; at the TSDF's few-millimetre triangles that is below
a pixel at both render resolutions).

Lighting. The key-light direction is passed to the renderer (both renderers use it); the ambient /
diffuse coefficients only affect TinyRenderer, pybullet's OpenGL path has fixed coefficients.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import pybullet as p
import trimesh
from numpy.typing import NDArray
from trimesh.visual.color import ColorVisuals

from services.rendering.cameras import RenderCamera
from services.rendering.egl import disable_egl, enable_egl, renderer
from services.rendering.gl import linearize_depth, projection_matrix_gl, to_pybullet, view_matrix_gl
from services.robots.model import FloatArray, Robot
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state
from services.scenes.textured_mesh import Material, TexturedMesh, write_obj

ROBOT_LABEL = 1
DEFAULT_LIGHT_DIRECTION = (0.35, 0.25, 0.90)  # world frame, towards the light


@dataclass(frozen=True)
class Light:
    """Key light of one episode: ``direction`` (world frame, towards the light), ambient and diffuse mix."""

    direction: tuple[float, float, float] = DEFAULT_LIGHT_DIRECTION
    ambient: float = 0.5
    diffuse: float = 0.55


DEFAULT_LIGHT = Light()


@dataclass(frozen=True)
class ForegroundRender:
    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    labels: NDArray[np.uint8]


def face_colour_atlas(mesh: trimesh.Trimesh) -> tuple[TexturedMesh, NDArray[np.uint8]]:
    """``mesh`` (object frame) as un-shared triangles with one atlas texel per face, and the atlas
    (S, S, 3) RGB: texel ``k`` (row-major from the top) holds the mean vertex colour of face ``k``."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n = len(faces)
    if n == 0:
        raise ValueError("object mesh has no faces")
    visual = mesh.visual
    vc = (
        np.asarray(visual.vertex_colors)[:, :3]
        if isinstance(visual, ColorVisuals) and visual.kind == "vertex"
        else None
    )
    if vc is None or len(vc) != len(mesh.vertices):
        colours = np.full((n, 3), 160, dtype=np.uint8)
    else:
        colours = np.round(vc[faces].astype(np.float64).mean(axis=1)).astype(np.uint8)
    side = int(np.ceil(np.sqrt(n)))
    atlas = np.zeros((side, side, 3), dtype=np.uint8)
    atlas.reshape(-1, 3)[:n] = colours
    k = np.arange(n)
    # OBJ texture coordinates: v up, texel centres
    uv = np.stack([(k % side + 0.5) / side, 1.0 - (k // side + 0.5) / side], axis=1)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)[faces.reshape(-1)]
    normals = np.repeat(np.asarray(mesh.face_normals, dtype=np.float64), 3, axis=0)
    textured = TexturedMesh(
        vertices, np.arange(3 * n).reshape(n, 3), np.repeat(uv, 3, axis=0), normals, Material("scan")
    )
    return textured, atlas


def _write_object_asset(name: str, mesh: trimesh.Trimesh, folder: Path) -> Path:
    textured, atlas = face_colour_atlas(mesh)
    folder.mkdir(parents=True, exist_ok=True)
    tex = folder / f"{name}.png"
    if not cv2.imwrite(str(tex), atlas[..., ::-1]):
        raise OSError(f"could not write {tex}")
    return write_obj(textured, folder / f"{name}.obj", tex)


def _pose_xyzw(T: FloatArray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()  # x, y, z, w
    return [float(v) for v in np.asarray(T)[:3, 3]], [float(v) for v in q]


class ForegroundRenderer(Protocol):
    """What the trajectory renderer asks of a foreground renderer: pybullet's
    (:class:`PybulletForegroundRenderer`, EGL or TinyRenderer) and the CPU rasterizer
    (:class:`~services.rendering.foreground_numba.NumbaForegroundRenderer`) draw the same colours, depths
    and labels through it."""

    labels: dict[str, int]  # "robot" -> ROBOT_LABEL, then one label per object

    def set_state(
        self,
        base_xyyaw: FloatArray,
        joint_values: dict[str, float],
        grippers: dict[str, float],
        T_world_obj: dict[str, FloatArray],
    ) -> None: ...

    def render(
        self, camera: RenderCamera, T_world_cam: FloatArray, light: Light = ..., labels: bool = True
    ) -> ForegroundRender: ...

    def close(self) -> None: ...


class PybulletForegroundRenderer:
    """The robot and the task objects in their own pybullet client; pose, then render per camera."""

    def __init__(self, robot: Robot, objects: dict[str, trimesh.Trimesh], use_egl: bool = True):
        self.robot = robot
        self.client = p.connect(p.DIRECT)
        self._assets = Path(tempfile.mkdtemp(prefix="wanda-fg-"))
        try:
            self.egl = enable_egl(self.client) if use_egl else False
            self.robot_body, self.joint_index = load_pybullet_robot(self.client, robot)
            self.object_bodies: dict[str, int] = {}
            for name in sorted(objects):
                obj = _write_object_asset(name, objects[name], self._assets)
                visual = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), physicsClientId=self.client)
                self.object_bodies[name] = p.createMultiBody(0, -1, visual, physicsClientId=self.client)
        except BaseException:
            self.close()
            raise
        self.labels: dict[str, int] = {"robot": ROBOT_LABEL}
        self.labels.update({name: ROBOT_LABEL + 1 + k for k, name in enumerate(self.object_bodies)})
        self._label_of_body = np.zeros(
            max([self.robot_body, *self.object_bodies.values()]) + 2, dtype=np.uint8
        )
        self._label_of_body[self.robot_body] = ROBOT_LABEL
        for name, body in self.object_bodies.items():
            self._label_of_body[body] = self.labels[name]

    def close(self) -> None:
        if self.client >= 0:
            disable_egl(self.client)
            p.disconnect(self.client)
            self.client = -1
        shutil.rmtree(self._assets, ignore_errors=True)

    def __enter__(self) -> PybulletForegroundRenderer:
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
        objects (``T_world_obj`` of the object's mesh frame); objects not named keep their pose."""
        values = dict(joint_values)
        for arm, closure in grippers.items():
            values.update(self.robot.gripper_joint_values(arm, float(closure)))
        set_pybullet_state(self.client, self.robot_body, self.joint_index, base_xyyaw, values)
        for name, T in T_world_obj.items():
            body = self.object_bodies.get(name)
            if body is not None:
                pos, quat = _pose_xyzw(T)
                p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)

    def render(
        self, camera: RenderCamera, T_world_cam: FloatArray, light: Light = DEFAULT_LIGHT, labels: bool = True
    ) -> ForegroundRender:
        """RGB, depth and labels of the posed robot and objects seen by ``camera`` at ``T_world_cam``.
        ``labels=False`` skips the segmentation pass (~20% of the render): every hit is then labelled
        :data:`ROBOT_LABEL`."""
        w, h = camera.width, camera.height
        view = to_pybullet(view_matrix_gl(np.asarray(T_world_cam, dtype=np.float64)))
        proj = to_pybullet(projection_matrix_gl(camera.K, w, h, camera.near_m, camera.far_m))
        _, _, rgba, zbuf, seg = p.getCameraImage(
            w,
            h,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=renderer(self.client),
            lightDirection=list(light.direction),
            lightColor=[1.0, 0.98, 0.95],
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=0.05,
            shadow=0,
            flags=0 if labels else p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        depth = linearize_depth(np.asarray(zbuf).reshape(h, w), camera.near_m, camera.far_m)
        if labels:
            body = np.asarray(seg, dtype=np.int64).reshape(h, w)
            hit = body >= 0
            out = np.zeros((h, w), dtype=np.uint8)
            out[hit] = self._label_of_body[np.clip(body[hit], 0, len(self._label_of_body) - 1)]
            depth[~hit] = np.inf
        else:  # only the robot and the objects are in this client: whatever the depth buffer hit is ours
            out = np.where(np.isfinite(depth), np.uint8(ROBOT_LABEL), np.uint8(0)).astype(np.uint8)
        return ForegroundRender(rgb, depth, out)
