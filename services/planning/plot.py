"""Top-down pictures of planned base paths over a world (world x right, world y up, metres)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import trimesh

from services.planning.occupancy import OccupancyGrid2D

FloatArray = np.ndarray
_COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (0, 128, 128),
    (170, 110, 40),
]


def base_paths_plot(
    mesh: trimesh.Trimesh,
    grid: OccupancyGrid2D,
    paths: Sequence[FloatArray],
    out: Path,
    title: str = "",
    px_per_m: float = 80.0,
) -> Path:
    """PNG of the occupancy grid (grey: known floor, dark red: obstacles), the scene's vertices above the
    floor (light grey), and each base path (N, 3) as a coloured polyline, start dot and heading arrow at
    the end; ``title`` and a 1 m scale bar."""
    x0, y0, x1, y1 = grid.bounds
    w, h = int((x1 - x0) * px_per_m) + 1, int((y1 - y0) * px_per_m) + 1
    img = np.full((h, w, 3), 255, np.uint8)
    cell = cv2.resize(
        np.where(
            grid.occupied[..., None],
            np.array([40, 40, 160], np.uint8),
            np.where(
                grid.known_floor[..., None],
                np.array([215, 215, 215], np.uint8),
                np.array([255, 255, 255], np.uint8),
            ),
        ).astype(np.uint8),
        (w, h),
        interpolation=cv2.INTER_NEAREST,
    )
    img[:] = cell[::-1]

    def px(xy: FloatArray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.column_stack([(xy[:, 0] - x0) * px_per_m, (y1 - xy[:, 1]) * px_per_m]).astype(np.int32)

    v = np.asarray(mesh.vertices)
    v = v[v[:, 2] > 0.05][:: max(1, len(v) // 30000)]
    for p in px(v[:, :2]):
        img[min(max(p[1], 0), h - 1), min(max(p[0], 0), w - 1)] = (150, 150, 150)
    for k, base in enumerate(paths):
        colour = _COLOURS[k % len(_COLOURS)][::-1]
        pts = px(base[:, :2])
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(c) for c in pts[0]), 5, colour, -1, cv2.LINE_AA)
        end = base[-1]
        tip = px(end[:2] + 0.3 * np.array([np.cos(end[2]), np.sin(end[2])]))[0]
        cv2.arrowedLine(
            img, tuple(int(c) for c in pts[-1]), tuple(int(c) for c in tip), colour, 2, cv2.LINE_AA
        )
    cv2.line(img, (10, h - 12), (10 + int(px_per_m), h - 12), (0, 0, 0), 3)
    cv2.putText(img, "1 m", (14, h - 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        f"{title} ({len(paths)} paths)",
        (8, 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    out = Path(out)
    cv2.imwrite(str(out), img)
    return out
