"""Recorded RGB-D views of the scene with the pixels that are not the scene (robot, objects) marked."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from services.demo.reader import Bundle
from services.reconstruction.self_mask import SelfMasker, frame_states, intrinsics_matrix
from services.robots.model import Robot

FloatArray = NDArray[np.float64]


class View(NamedTuple):
    """One recorded RGB-D view: ``rgb`` HxWx3 uint8, ``depth`` HxW metres (0 or NaN = none), ``ignore``
    HxW bool (pixels that are not the scene: robot, objects), ``K`` 3x3 pinhole (OpenCV), ``T_world_cam``
    4x4 camera -> world, OpenCV optical (x right, y down, z forward)."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    ignore: NDArray[np.bool_]
    K: FloatArray
    T_world_cam: FloatArray


def head_views(
    bundle: Bundle,
    robot: Robot,
    frames: Sequence[int],
    T_odom_cam: FloatArray,
    renderer: Literal["auto", "egl", "tiny"] = "auto",
    self_mask_dilate_px: int = 2,
) -> list[View]:
    """The head camera's recorded RGB-D at ``frames`` posed at ``T_odom_cam`` (N, 4, 4; world = odom),
    with ``ignore`` = the robot's self-mask (rendered at the recorded joints, grown by
    ``self_mask_dilate_px``) or any annotated object's mask."""
    cam = bundle.manifest.head_camera
    return camera_views(bundle, robot, cam, frames, T_odom_cam, renderer, self_mask_dilate_px)


def camera_views(
    bundle: Bundle,
    robot: Robot,
    camera: str,
    frames: Sequence[int],
    T_odom_cam: FloatArray,
    renderer: Literal["auto", "egl", "tiny"] = "auto",
    self_mask_dilate_px: int = 2,
) -> list[View]:
    """Recorded RGB-D of any ``camera`` of the bundle (head or wrist) at ``frames``, as :func:`head_views`
    makes them: posed at ``T_odom_cam``, robot and annotated objects marked ``ignore``. A wrist camera
    sees its own fingers up close: the self-mask covers them as it covers the arm in the head's view."""
    m = bundle.manifest
    info = m.cameras[camera]
    K = intrinsics_matrix(info)
    views = []
    with SelfMasker(robot, {camera: info}, renderer=renderer) as masker:
        for state, k, T in zip(frame_states(bundle, robot, list(frames)), frames, T_odom_cam, strict=True):
            ignore = masker.masks(state, camera, dilate_px=self_mask_dilate_px).mask.copy()
            for obj in m.object_names():
                mask = bundle.mask(camera, obj, k)
                if mask is not None:
                    ignore |= mask
            views.append(
                View(
                    bundle.rgb(camera, k), bundle.depth_m(camera, k), ignore, K, np.array(T, dtype=np.float64)
                )
            )
    return views


def scene_pixels(view: View, max_depth_m: float) -> NDArray[np.bool_]:
    """HxW mask of ``view``'s pixels that show the scene: not ignored (robot, objects) and with a depth
    reading in ``(0, max_depth_m)`` (NaN = no reading). Renders are compared with recordings there."""
    d = np.nan_to_num(view.depth, nan=0.0)
    return np.asarray(~view.ignore & (d > 0) & (d < max_depth_m), dtype=bool)
