"""OpenCV <-> OpenGL camera conventions, in one place.

Our cameras use the OpenCV optical frame (x right, y down, z forward) and
pinhole intrinsics K in pixels. OpenGL (pybullet, EGL) cameras look down -z
with y up, and use a projection matrix mapping eye space to clip space with
NDC depth in [-1, 1]. pybullet takes both matrices as column-major flat lists.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# T_cvcam_glcam: flips y and z (a rotation of pi about x).
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def view_matrix_gl(T_world_cam_cv: FloatArray) -> FloatArray:
    """4x4 OpenGL view matrix (world -> GL eye) from an OpenCV-convention camera pose ``T_world_cam``."""
    T_world_glcam = T_world_cam_cv @ CV_FROM_GL
    return np.asarray(np.linalg.inv(T_world_glcam), dtype=np.float64)


def projection_matrix_gl(K: FloatArray, width: int, height: int, near: float, far: float) -> FloatArray:
    """4x4 OpenGL projection for pinhole ``K`` in the OpenCV convention (pixel centres at integer
    coordinates, (0, 0) the centre of the top-left pixel).

    GL's viewport puts pixel centres at +0.5, hence the half-pixel shift (pybullet's EGL renderer
    follows it; its TinyRenderer fallback rasterises about half a pixel off). Row 0 of the rendered
    image is the top row, as pybullet returns it, so a point projecting to OpenCV pixel (u, v)
    lands at column u, row v of the returned image.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 1.0 - 2.0 * (cx + 0.5) / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def to_pybullet(M: FloatArray) -> list[float]:
    """Column-major flat list, the layout pybullet's getCameraImage expects."""
    return [float(x) for x in np.asarray(M).T.reshape(-1)]


def linearize_depth(zbuffer: NDArray[np.floating], near: float, far: float) -> NDArray[np.float32]:
    """Metric depth along the optical axis (z of the OpenCV camera frame) from a [0, 1] GL depth buffer.

    Pixels at the far plane (no geometry) become ``inf``.
    """
    z = np.asarray(zbuffer, dtype=np.float64)
    depth = far * near / (far - (far - near) * z)
    depth[z >= 1.0 - 1e-7] = np.inf
    return depth.astype(np.float32)


def project_points(
    K: FloatArray, T_world_cam: FloatArray, p_world: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """OpenCV pixel coordinates (N, 2) and depths (N,) of world points (N, 3)."""
    T_cam_world = np.linalg.inv(T_world_cam)
    p_cam = p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uvw = p_cam @ K.T
    return uvw[:, :2] / uvw[:, 2:3], p_cam[:, 2]
