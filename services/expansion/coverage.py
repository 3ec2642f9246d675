"""Coverage of the states a set of trajectories visits, as in the paper's CSE figure: where the contact
target sits in the robot base frame when manipulation starts, and where the navigation's last straight
drive begins around the target. Pure functions of :class:`services.planning.trajectory.Trajectory` plus
one scatter-plot writer; used by ``bench/cse.py`` (CSE off vs on) and by the job report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

FloatArray = NDArray[np.float64]
CELL_M = 0.1
OBJ_CELL_M = 0.02
_PANEL_COLOURS = {"off": (200, 130, 0), "on": (40, 40, 220)}  # BGR: blue-ish off, red on
_OTHER_COLOURS = ((40, 150, 40), (160, 60, 160), (0, 140, 200))


def contact_points_base(traj: Any) -> dict[int, FloatArray]:
    """Contact index -> the target's (x, y) in the base frame at the contact segment's first frame."""
    out: dict[int, FloatArray] = {}
    for s in traj.segments:
        if s.kind != "contact" or s.contact is None or s.object is None:
            continue
        b = traj.base[s.start]
        p = traj.objects[s.object][s.start, :2, 3] - b[:2]
        c, sn = np.cos(b[2]), np.sin(b[2])
        out[s.contact] = np.array([c * p[0] + sn * p[1], -sn * p[0] + c * p[1]])
    return out


def final_leg_start(base: FloatArray, eps_m: float = 1e-6) -> FloatArray:
    """(x, y) where the last translating run of a turn-drive-turn base path ``base`` (N, 3) begins."""
    moving = np.linalg.norm(np.diff(base[:, :2], axis=0), axis=1) > eps_m
    idx = np.flatnonzero(moving)
    if len(idx) == 0:
        return np.asarray(base[-1, :2])
    last = int(idx[-1])
    first = last
    while first - 1 >= 0 and moving[first - 1]:
        first -= 1
    return np.asarray(base[first, :2])


def start_points(traj: Any, frame: str = "object") -> dict[int, FloatArray]:
    """Contact index -> the final-leg start of the navigation toward it: relative to the target at rest (its
    pose at the navigation's last frame, before anything touches it) in world axes (``frame="target"``) or
    in the target's own frame (``frame="object"``), or in the navigation endpoint's base frame
    (``frame="endpoint"``)."""
    out: dict[int, FloatArray] = {}
    segs = traj.segments
    for i, s in enumerate(segs):
        if s.kind != "navigation" or s.end - s.start < 2:
            continue
        nxt = next((t for t in segs[i + 1 :] if t.kind == "contact"), None)
        if nxt is None or nxt.contact is None or nxt.object is None:
            continue
        p = np.array([*final_leg_start(traj.base[s.start : s.end]), 0.0])
        if frame in ("object", "target"):
            T = np.array(traj.objects[nxt.object][s.end - 1])
            if frame == "target":
                T[:3, :3] = np.eye(3)
        else:
            b = traj.base[s.end - 1]
            T = np.eye(4)
            T[:2, :2] = [[np.cos(b[2]), -np.sin(b[2])], [np.sin(b[2]), np.cos(b[2])]]
            T[:2, 3] = b[:2]
        out[nxt.contact] = (T[:3, :3].T @ (p - T[:3, 3]))[:2]
    return out


def occupied_area(points: FloatArray, cell_m: float = CELL_M) -> float:
    if len(points) == 0:
        return 0.0
    return float(len({tuple(c) for c in np.floor(points / cell_m).astype(int)})) * cell_m * cell_m


def hull_area(points: FloatArray) -> float:
    if len(points) < 3:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except QhullError:
        return 0.0


def centred(points: dict[int, list[FloatArray]]) -> FloatArray:
    parts = [np.asarray(v) - np.mean(v, axis=0) for v in points.values() if len(v)]
    return np.vstack(parts) if parts else np.zeros((0, 2))


def scatter_plot(
    panels: dict[str, dict[int, list[FloatArray]]],
    path: Path,
    title: str,
    axes: tuple[str, str],
    size: int = 420,
    legend: str = "o contact 0, x contact 1",
) -> Path:
    """Side-by-side scatter panels (one per label: "off"/"on" are drawn as "CSE off"/"CSE on"; the first
    group of points as dots, the others as crosses, as ``legend`` says) on shared metre axes; writes a PNG
    to ``path``."""
    pts = [p for side in panels.values() for v in side.values() for p in v]
    allp = np.asarray(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0) - 0.1, allp.max(axis=0) + 0.1
    span = float(max(hi - lo))
    lo = (lo + hi) / 2 - span / 2
    margin = 40
    img = np.full((size + 2 * margin, len(panels) * (size + margin) + margin, 3), 255, np.uint8)

    def px(p: FloatArray, k: int) -> tuple[int, int]:
        x0 = margin + k * (size + margin)
        u = (p - lo) / span
        return int(x0 + u[0] * size), int(margin + (1 - u[1]) * size)

    for k, (side, contacts) in enumerate(panels.items()):
        x0 = margin + k * (size + margin)
        cv2.rectangle(img, (x0, margin), (x0 + size, margin + size), (0, 0, 0), 1)
        for g in np.arange(np.ceil(lo[0] / 0.25) * 0.25, lo[0] + span, 0.25):
            a, _ = px(np.array([g, lo[1]]), k)
            cv2.line(img, (a, margin), (a, margin + size), (225, 225, 225), 1)
        for g in np.arange(np.ceil(lo[1] / 0.25) * 0.25, lo[1] + span, 0.25):
            _, b = px(np.array([lo[0], g]), k)
            cv2.line(img, (x0, b), (x0 + size, b), (225, 225, 225), 1)
        if np.all(lo <= 0.0) and np.all(lo + span >= 0.0):  # the origin, when in view: base or object
            cv2.drawMarker(img, px(np.zeros(2), k), (0, 0, 0), cv2.MARKER_CROSS, 14, 2)
        for g in (lo[0], lo[0] + span):
            a, _ = px(np.array([g, lo[1]]), k)
            cv2.putText(
                img, f"{g:.2f}", (a - 14, margin + size + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1
            )
        for g in (lo[1], lo[1] + span):
            _, b = px(np.array([lo[0], g]), k)
            cv2.putText(
                img,
                f"{g:.2f}",
                (x0 + 2, b + (12 if g == lo[1] + span else -3)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.35,
                (0, 0, 0),
                1,
            )
        colour = _PANEL_COLOURS.get(side, _OTHER_COLOURS[k % len(_OTHER_COLOURS)])
        for ci, v in contacts.items():
            for p in v:
                c = px(np.asarray(p), k)
                if ci == 0:
                    cv2.circle(img, c, 3, colour, -1)
                else:
                    cv2.drawMarker(img, c, colour, cv2.MARKER_TILTED_CROSS, 8, 1)
        cv2.putText(
            img,
            side if side not in _PANEL_COLOURS else f"CSE {side}",
            (x0 + 5, margin - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (0, 0, 0),
            1,
        )
    cv2.putText(
        img,
        f"{title} ({axes[0]} right, {axes[1]} up, m; grid 0.25 m; + origin; {legend})",
        (margin, size + 2 * margin - 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.42,
        (0, 0, 0),
        1,
    )
    cv2.imwrite(str(path), img)
    return path
