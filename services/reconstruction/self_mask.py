"""Robot self-masks: the robot model rendered at a recorded joint state into a recorded camera.

The reconstruction drops these pixels before fusing the scene (the paper inpaints them away; for
geometry and colour it is enough not to use them). One pybullet DIRECT client per :class:`SelfMasker`
holds the robot alone (URDF from :mod:`services.robots.pybullet_urdf`), loaded once; a frame only sets
joint states and renders. The EGL plugin is used when it loads (as the simulated recorder does),
TinyRenderer otherwise.

Frames: the robot is posed with its base frame (``base_footprint``) at pybullet's origin, so a mask
needs ``T_base_cam`` (camera in the OpenCV optical convention, see
:func:`services.reconstruction.camera_poses.camera_trajectories_in_base`) and never depends on the
drifting odometry. Depth is metric z-depth along the camera's optical axis, ``inf`` where no robot
surface is hit. Images are row 0 at the top, column = OpenCV pixel u, row = v.
"""

from __future__ import annotations

from types import TracebackType
from typing import Literal, NamedTuple

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy import ndimage

from services.demo.reader import Bundle
from services.demo.schema import CameraInfo
from services.reconstruction.camera_poses import (
    ReconstructionInputError,
    camera_trajectories_in_base,
    joints_in_model_order,
)
from services.reconstruction.tsdf import intrinsics_matrix as pinhole_matrix
from services.rendering.egl import disable_egl, enable_egl
from services.rendering.gl import linearize_depth, projection_matrix_gl, to_pybullet, view_matrix_gl
from services.robots.model import FloatArray, Robot, load_robot
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state

BoolArray = NDArray[np.bool_]
DepthArray = NDArray[np.float32]

# Clip planes of the mask renders: the robot is always within a few metres of its own cameras, and a
# near plane closer than any sensor's minimum range keeps fingers right in front of a wrist lens.
NEAR_M = 0.01
FAR_M = 5.0
# principal-point shift (u, v) in pixels that lines TinyRenderer's rasterisation up with OpenGL's
TINY_RENDERER_SHIFT_PX = (-0.5, 0.5)


class SelfMask(NamedTuple):
    """``mask`` (H, W) bool, True on robot pixels; ``depth`` (H, W) float32 metres along the optical
    axis of the nearest robot surface (``inf`` off the robot)."""

    mask: BoolArray
    depth: DepthArray


class RobotFrameState(NamedTuple):
    """What poses the robot in its base frame: ``joints`` (J,) in ``robot.joint_names`` order and each
    arm's gripper closure (0 open .. 1 closed)."""

    joints: FloatArray
    grippers: dict[str, float]


def frame_states(
    bundle: Bundle, robot: Robot, frames: list[int] | NDArray[np.int64]
) -> list[RobotFrameState]:
    """The recorded :class:`RobotFrameState` of each of ``frames``."""
    joints = joints_in_model_order(robot, bundle.states)
    return [
        RobotFrameState(joints[k], {arm: float(g[k]) for arm, g in bundle.states.grippers.items()})
        for k in (int(f) for f in frames)
    ]


def intrinsics_matrix(camera: CameraInfo) -> FloatArray:
    """3x3 pinhole K (OpenCV convention) of a bundle camera."""
    i = camera.intrinsics
    return pinhole_matrix(i.fx, i.fy, i.cx, i.cy)


def _disk(radius: int) -> BoolArray:
    r = np.arange(-radius, radius + 1)
    return np.asarray(r[:, None] ** 2 + r[None, :] ** 2 <= radius * radius + radius, dtype=bool)


def dilate(self_mask: SelfMask, margin_px: int) -> SelfMask:
    """Grow the mask by a disk of ``margin_px`` pixels (covers edge pixels that mix robot and scene,
    and small joint/calibration errors); the depth in the grown ring is the nearest robot depth
    within the margin."""
    if margin_px <= 0:
        return self_mask
    disk = _disk(margin_px)
    mask = ndimage.binary_dilation(self_mask.mask, structure=disk)
    depth = ndimage.minimum_filter(self_mask.depth, footprint=disk, mode="constant", cval=np.inf)
    return SelfMask(mask, np.where(mask, depth, np.inf).astype(np.float32))


def visible_robot(
    self_mask: SelfMask, recorded_depth_m: NDArray[np.floating], margin_m: float = 0.03
) -> BoolArray:
    """The part of the self-mask that the camera really saw as robot: drops pixels whose recorded depth
    (metres, NaN = no reading) is more than ``margin_m`` in front of the rendered robot surface, i.e.
    something (a held object, a table edge) occludes the robot there. Pixels without a reading stay."""
    d = np.asarray(recorded_depth_m, dtype=np.float32)
    in_front = np.isfinite(d) & (d < self_mask.depth - np.float32(margin_m))
    return np.asarray(self_mask.mask & ~in_front, dtype=bool)


class SelfMasker:
    """Renders robot self-masks into the cameras of a bundle.

    ``cameras`` maps a camera name to its :class:`CameraInfo` (resolution, pinhole intrinsics, mount);
    lens distortion is not modelled, so distorted cameras are refused. ``renderer`` is ``"auto"`` (EGL
    when available, else TinyRenderer), ``"egl"`` (fail without it) or ``"tiny"``. pybullet's EGL
    plugin supports one live EGL client per process: a second one (another masker, the simulator's
    scene) silently breaks the first one's renders, so keep one per process or use ``"tiny"`` for the
    others. Not thread-safe. Close it (or use it as a context manager) to free the pybullet client.
    """

    def __init__(
        self,
        robot: Robot | str,
        cameras: dict[str, CameraInfo],
        renderer: Literal["auto", "egl", "tiny"] = "auto",
    ):
        self.robot = load_robot(robot) if isinstance(robot, str) else robot
        for name, cam in cameras.items():
            if any(abs(c) > 0.0 for c in cam.intrinsics.distortion):
                raise ReconstructionInputError(
                    f"camera {name!r} has lens distortion {cam.intrinsics.distortion}; self-masks render a "
                    "pinhole camera: undistort its images and give zero distortion"
                )
        self.cameras = dict(cameras)
        self._client = p.connect(p.DIRECT)
        self._egl = False
        try:
            if renderer != "tiny":
                self._egl = enable_egl(self._client)
                if renderer == "egl" and not self._egl:
                    raise RuntimeError("the pybullet EGL renderer plugin did not load; use renderer='auto'")
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL if self._egl else p.ER_TINY_RENDERER
            self._body, self._index = load_pybullet_robot(self._client, self.robot)
        except BaseException:
            self.close()
            raise
        self._proj = {name: self._projection(cam) for name, cam in self.cameras.items()}
        self._state: RobotFrameState | None = None

    def _projection(self, cam: CameraInfo) -> list[float]:
        K = intrinsics_matrix(cam)
        if not self._egl:
            # TinyRenderer does not follow GL's pixel-centre rule: measured against EGL on the recorded
            # demo, this shift raises the masks' IoU with EGL's from 0.93 to 0.97
            K[0, 2] += TINY_RENDERER_SHIFT_PX[0]
            K[1, 2] += TINY_RENDERER_SHIFT_PX[1]
        return to_pybullet(projection_matrix_gl(K, cam.width, cam.height, NEAR_M, FAR_M))

    @property
    def uses_egl(self) -> bool:
        return self._egl

    def close(self) -> None:
        if self._client >= 0:
            if self._egl:
                disable_egl(self._client)
            p.disconnect(self._client)
            self._client = -1

    def __enter__(self) -> SelfMasker:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def set_state(self, state: RobotFrameState) -> None:
        """Pose the robot (base at the origin, joints and grippers as given); a repeated state is free."""
        last = self._state
        if last is not None and np.array_equal(last.joints, state.joints) and last.grippers == state.grippers:
            return
        values = dict(zip(self.robot.joint_names, (float(v) for v in state.joints), strict=True))
        for arm, closure in state.grippers.items():
            values.update(self.robot.gripper_joint_values(arm, closure))
        set_pybullet_state(self._client, self._body, self._index, np.zeros(3), values)
        self._state = RobotFrameState(np.array(state.joints, dtype=np.float64), dict(state.grippers))

    def render(self, camera: str, T_base_cam: FloatArray, dilate_px: int = 0) -> SelfMask:
        """Self-mask of the robot in its current state (:meth:`set_state`) seen from ``T_base_cam``
        (OpenCV optical camera frame in the base frame), grown by ``dilate_px`` pixels."""
        if self._state is None:
            raise RuntimeError("call set_state before render")
        cam = self.cameras[camera]
        w, h = cam.width, cam.height
        # the client holds the robot alone, so every pixel that hits geometry is robot: the depth buffer
        # is the mask, and skipping the segmentation pass saves ~20 % of an EGL render
        _, _, _, zbuf, _ = p.getCameraImage(
            w,
            h,
            viewMatrix=to_pybullet(view_matrix_gl(T_base_cam)),
            projectionMatrix=self._proj[camera],
            renderer=self._renderer,
            shadow=0,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self._client,
        )
        depth = linearize_depth(np.asarray(zbuf, dtype=np.float64).reshape(h, w), NEAR_M, FAR_M)
        mask = np.isfinite(depth)
        return dilate(SelfMask(mask, depth), dilate_px)

    def masks(self, state: RobotFrameState, camera: str, dilate_px: int = 0) -> SelfMask:
        """Set ``state`` and render its self-mask in ``camera`` (camera pose by forward kinematics on
        ``state.joints`` and the camera's mount)."""
        self.set_state(state)
        T_base_cam = camera_trajectories_in_base(
            self.robot, state.joints[None], {camera: self.cameras[camera]}
        )
        return self.render(camera, T_base_cam[camera][0], dilate_px)
