"""Image comparisons of renders against recorded views: masked PSNR and a labelled comparison sheet."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray


def psnr(
    recorded: NDArray[np.uint8], rendered: NDArray[np.uint8], mask: NDArray[np.bool_] | None = None
) -> float:
    """PSNR in dB of ``rendered`` against ``recorded`` (HxWx3 uint8) over the pixels where ``mask`` is
    true (default: all). Returns ``inf`` for identical images; raises :class:`ValueError` for an empty
    mask or mismatched shapes."""
    if recorded.shape != rendered.shape:
        raise ValueError(f"image shapes differ: recorded {recorded.shape}, rendered {rendered.shape}")
    sel = np.ones(recorded.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if not sel.any():
        raise ValueError("the PSNR mask selects no pixel")
    diff = recorded[sel].astype(np.float64) - rendered[sel].astype(np.float64)
    mse = float(np.mean(diff**2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


class ComparisonRow(NamedTuple):
    label: str  # e.g. "frame 120: 24.1 dB"
    recorded: NDArray[np.uint8]  # HxWx3
    rendered: NDArray[np.uint8]  # HxWx3
    mask: NDArray[np.bool_]  # HxW, pixels compared (the rest is greyed out in the error panel)


def _labelled(image: NDArray[np.uint8], text: str) -> NDArray[np.uint8]:
    out = np.ascontiguousarray(image.copy())
    scale = max(0.35, image.shape[1] / 900)
    org = (4, int(14 * scale / 0.35))
    for colour, thickness in (((0, 0, 0), 3), ((255, 255, 255), 1)):  # outlined: legible on any image
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)
    return out


def error_image(row: ComparisonRow) -> NDArray[np.uint8]:
    """Per-pixel absolute colour error (mean over channels) as a heat map, 0 -> black, >= 64/255 -> white-
    hot; pixels outside the mask are grey."""
    err = np.abs(row.recorded.astype(np.float32) - row.rendered.astype(np.float32)).mean(axis=2)
    heat = cv2.applyColorMap(np.clip(err * 4.0, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    heat[~row.mask] = 96
    return np.ascontiguousarray(heat)


def comparison_sheet(
    rows: Sequence[ComparisonRow], titles: tuple[str, str] = ("recorded", "rendered")
) -> NDArray[np.uint8]:
    """One row per view: recorded | rendered | error heat map, each labelled (RGB uint8 image); ``titles``
    name the first two panels (e.g. ``("truth", "ours")`` against a simulator's render)."""
    if not rows:
        raise ValueError("no views to compare")
    lines = []
    for r in rows:
        lines.append(
            np.concatenate(
                [
                    _labelled(r.recorded, f"{titles[0]} {r.label}"),
                    _labelled(r.rendered, titles[1]),
                    _labelled(error_image(r), "|error| (grey: robot/objects)"),
                ],
                axis=1,
            )
        )
    width = max(line.shape[1] for line in lines)
    lines = [np.pad(line, ((0, 2), (0, width - line.shape[1]), (0, 0))) for line in lines]
    return np.concatenate(lines, axis=0)


def overlay_points(
    rgb: NDArray[np.uint8],
    p_cam: NDArray[np.float64],
    K: NDArray[np.float64],
    colour: tuple[int, int, int] = (0, 255, 0),
) -> NDArray[np.uint8]:
    """``rgb`` with the points ``p_cam`` (M, 3; OpenCV optical camera frame) drawn as dots where they
    project in front of the camera (pinhole ``K``)."""
    out = np.ascontiguousarray(rgb.copy())
    front = p_cam[:, 2] > 1e-3
    uv = p_cam[front, :2] / p_cam[front, 2:3] * np.diag(K)[:2] + K[:2, 2]
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    h, w = out.shape[:2]
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out[v[ok], u[ok]] = colour
    return out
