"""Spawn a ``WorldLayout`` into a pybullet client and render it.

Frames: pybullet's world frame is the layout's world frame (z up, metres). Static bodies have their
base at the world origin (their meshes and collision shapes are world-posed); each object's base is
its object frame (origin at the geometric centre), so ``getBasePositionAndOrientation`` is
``T_world_obj``. Every call passes ``physicsClientId`` because several clients may live in one process.

Cameras here take an eye point and a target in the world frame and use pybullet's OpenGL convention
(camera looks down its -z, y up). Depth returned by ``render`` is metric distance along the optical
axis (z-depth, metres).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from services.demo.sim.layout import Part, WorldLayout
from services.demo.sim.meshes import LayoutAssets, write_layout_assets
from services.rendering.egl import renderer

log = logging.getLogger(__name__)

# Light from above, slightly from the south-west, like a ceiling lamp plus a window.
LIGHT_DIRECTION = (0.35, 0.5, 1.0)


@dataclass
class SpawnedWorld:
    """Body ids of a spawned layout: ``static[name]`` and ``objects[name]`` (segmentation ids too)."""

    client: int
    layout: WorldLayout
    assets: LayoutAssets
    static: dict[str, int]
    objects: dict[str, int]
    texture_ids: dict[str, int] = field(default_factory=dict)

    def names_by_id(self) -> dict[int, str]:
        """Body id -> name, for reading segmentation masks."""
        return {i: n for n, i in {**self.static, **self.objects}.items()}

    def set_object_pose(self, name: str, T_world_obj: np.ndarray) -> None:
        """Teleport object ``name`` to the 4x4 world pose ``T_world_obj`` and zero its velocity."""
        body = self.objects[name]
        quat = Rotation.from_matrix(np.asarray(T_world_obj)[:3, :3]).as_quat()  # xyzw, as pybullet
        p.resetBasePositionAndOrientation(
            body, T_world_obj[:3, 3].tolist(), quat.tolist(), physicsClientId=self.client
        )
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def object_pose(self, name: str) -> np.ndarray:
        """Current 4x4 world pose ``T_world_obj`` of object ``name``."""
        pos, quat = p.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(quat).as_matrix()
        T[:3, 3] = pos
        return T

    def reset_objects(self) -> None:
        """Put every object back at its initial layout pose."""
        for name, spec in self.layout.objects.items():
            self.set_object_pose(name, spec.T_world_obj)


def _collision_shape(client: int, parts: tuple[Part, ...], T_body_world: np.ndarray | None = None) -> int:
    """A compound collision shape of primitive ``parts`` (posed in the body frame)."""
    types, half, radii, lengths, positions, orientations = [], [], [], [], [], []
    for part in parts:
        types.append(p.GEOM_BOX if part.shape == "box" else p.GEOM_CYLINDER)
        half.append(part.half_extents.tolist())
        radii.append(part.radius)
        lengths.append(part.size[2])
        positions.append(list(part.pose.xyz))
        orientations.append(list(p.getQuaternionFromEuler([0.0, 0.0, part.pose.yaw])))
    return p.createCollisionShapeArray(
        shapeTypes=types,
        halfExtents=half,
        radii=radii,
        lengths=lengths,
        collisionFramePositions=positions,
        collisionFrameOrientations=orientations,
        physicsClientId=client,
    )


def _textured_body(
    client: int,
    obj_file: Path,
    parts: tuple[Part, ...],
    texture_id: int,
    mass: float,
    T_world_body: np.ndarray,
    specular: float,
) -> int:
    """A body with the primitive ``parts`` as collision shape and the textured OBJ as visual."""
    visual = p.createVisualShape(p.GEOM_MESH, fileName=str(obj_file), physicsClientId=client)
    body_id = p.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=_collision_shape(client, parts),
        baseVisualShapeIndex=visual,
        basePosition=T_world_body[:3, 3].tolist(),
        baseOrientation=Rotation.from_matrix(T_world_body[:3, :3]).as_quat().tolist(),
        physicsClientId=client,
    )
    p.changeVisualShape(
        body_id,
        -1,
        textureUniqueId=texture_id,
        rgbaColor=[1, 1, 1, 1],
        specularColor=[specular] * 3,
        physicsClientId=client,
    )
    return int(body_id)


def spawn_world(client: int, layout: WorldLayout, asset_dir: Path) -> SpawnedWorld:
    """Create every static body (mass 0) and object of ``layout`` in pybullet client ``client``.

    Collision shapes are the layout's primitives; visuals are the textured OBJ meshes written under
    ``asset_dir`` (see ``meshes.write_layout_assets``), each textured with ``p.loadTexture``.
    Objects start at their layout poses ``T_world_obj``.
    """
    assets = write_layout_assets(layout, Path(asset_dir))
    textures = {
        key: p.loadTexture(str(path), physicsClientId=client) for key, path in assets.textures.items()
    }
    static: dict[str, int] = {}
    for body in layout.static:
        body_id = _textured_body(
            client,
            assets.static_obj[body.name],
            body.parts,
            textures[body.material.key],
            0.0,
            np.eye(4),
            0.05,
        )
        p.changeDynamics(body_id, -1, lateralFriction=0.8, physicsClientId=client)
        static[body.name] = body_id
    objects: dict[str, int] = {}
    for obj in layout.objects.values():
        body_id = _textured_body(
            client,
            assets.object_obj[obj.name],
            obj.parts,
            textures[obj.material.key],
            obj.mass,
            obj.T_world_obj,
            0.2,
        )
        p.changeDynamics(
            body_id,
            -1,
            lateralFriction=obj.friction,
            spinningFriction=0.002,
            rollingFriction=0.0005,
            physicsClientId=client,
        )
        objects[obj.name] = body_id
    return SpawnedWorld(client, layout, assets, static, objects, textures)


# ---------------------------------------------------------------------------------------------------
# Rendering.


def render_kwargs(renderer_id: int, shadow: bool = True) -> dict[str, Any]:
    """Keyword arguments for ``p.getCameraImage``: renderer, light direction/colour and shading mix.

    The light comes from ``LIGHT_DIRECTION`` (world frame, pointing towards the light). TinyRenderer
    uses all of these; the OpenGL renderer uses its own lighting and ignores most of them.
    """
    return {
        "renderer": renderer_id,
        "lightDirection": list(LIGHT_DIRECTION),
        "lightColor": [1.0, 0.97, 0.92],
        "lightDistance": 6.0,
        "shadow": 1 if shadow else 0,
        "lightAmbientCoeff": 0.55,
        "lightDiffuseCoeff": 0.55,
        "lightSpecularCoeff": 0.05,
    }


@dataclass(frozen=True)
class Render:
    """One rendered view: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) metres along the optical axis,
    ``seg`` (H, W) int body ids (-1 = nothing), and the OpenGL ``view``/``proj`` matrices used."""

    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    view: tuple[float, ...]
    proj: tuple[float, ...]


def look_at(
    eye: tuple[float, float, float] | np.ndarray,
    target: tuple[float, float, float] | np.ndarray,
    width: int,
    height: int,
    fov_deg: float = 60.0,
    near: float = 0.05,
    far: float = 20.0,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """pybullet view and projection matrices for a camera at ``eye`` looking at ``target`` (world,
    z up); ``fov_deg`` is the vertical field of view."""
    view = p.computeViewMatrix(list(map(float, eye)), list(map(float, target)), [0.0, 0.0, 1.0])
    proj = p.computeProjectionMatrixFOV(fov_deg, width / height, near, far)
    return tuple(view), tuple(proj)


def render(
    client: int,
    eye: tuple[float, float, float] | np.ndarray,
    target: tuple[float, float, float] | np.ndarray,
    width: int = 640,
    height: int = 480,
    fov_deg: float = 60.0,
    near: float = 0.05,
    far: float = 20.0,
    shadow: bool = True,
) -> Render:
    """Render client ``client`` from ``eye`` towards ``target`` (world frame) with ``renderer(client)``."""
    view, proj = look_at(eye, target, width, height, fov_deg, near, far)
    _, _, rgba, zbuf, seg = p.getCameraImage(
        width,
        height,
        viewMatrix=list(view),
        projectionMatrix=list(proj),
        physicsClientId=client,
        **render_kwargs(renderer(client), shadow),
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(height, width)
    depth = far * near / (far - (far - near) * zbuf)
    seg_arr = np.asarray(seg, dtype=np.int64).reshape(height, width)
    return Render(rgb, depth, seg_arr, view, proj)


def robot_eye(layout: WorldLayout, height: float = 1.25) -> tuple[np.ndarray, np.ndarray]:
    """A head-camera-like eye at the robot start (``height`` m up) and a target 2 m ahead, 0.6 m lower."""
    x, y, yaw = layout.robot_start
    eye = np.array([x, y, height])
    return eye, eye + np.array([2.0 * math.cos(yaw), 2.0 * math.sin(yaw), -0.6])
