"""2D navigation for the scripted teleoperator: occupancy grid of a layout, A*, shortcut smoothing.

World frame xy in metres. The grid marks every static part that rises from the
floor below ``max_obstacle_bottom_z`` (walls, table legs and tops, bin,
shelf), inflated by the robot's radius plus a margin.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from services.demo.sim.layout import WorldLayout

FloatArray = NDArray[np.float64]


class NoPathError(RuntimeError):
    pass


@dataclass(frozen=True)
class OccupancyGrid:
    origin: tuple[float, float]
    resolution: float
    occupied: NDArray[np.bool_]  # (ny, nx), True = blocked for the robot centre
    clearance_m: NDArray[np.float64]  # distance to the nearest raw obstacle cell

    def cell(self, xy: tuple[float, float]) -> tuple[int, int]:
        return (
            int(math.floor((xy[1] - self.origin[1]) / self.resolution)),
            int(math.floor((xy[0] - self.origin[0]) / self.resolution)),
        )

    def center(self, ij: tuple[int, int]) -> tuple[float, float]:
        return (
            self.origin[0] + (ij[1] + 0.5) * self.resolution,
            self.origin[1] + (ij[0] + 0.5) * self.resolution,
        )

    def free(self, xy: tuple[float, float]) -> bool:
        i, j = self.cell(xy)
        ny, nx = self.occupied.shape
        return 0 <= i < ny and 0 <= j < nx and not self.occupied[i, j]

    def clearance(self, xy: tuple[float, float]) -> float:
        i, j = self.cell(xy)
        ny, nx = self.occupied.shape
        if not (0 <= i < ny and 0 <= j < nx):
            return 0.0
        return float(self.clearance_m[i, j])

    def segment_free(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / (0.5 * self.resolution)) + 1)
        return all(
            self.free((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))) for t in np.linspace(0, 1, n)
        )


def occupancy_grid(
    layout: WorldLayout,
    robot_radius: float,
    margin: float = 0.05,
    resolution: float = 0.05,
    max_obstacle_bottom_z: float = 1.6,
) -> OccupancyGrid:
    xmin, ymin, xmax, ymax = layout.room_bounds
    pad = 0.5
    origin = (xmin - pad, ymin - pad)
    nx = int(math.ceil((xmax - xmin + 2 * pad) / resolution))
    ny = int(math.ceil((ymax - ymin + 2 * pad) / resolution))
    xs = origin[0] + (np.arange(nx) + 0.5) * resolution
    ys = origin[1] + (np.arange(ny) + 0.5) * resolution
    X, Y = np.meshgrid(xs, ys)
    raw = np.zeros((ny, nx), dtype=bool)
    for body in layout.static:
        if body.kind == "floor":
            continue
        for part in body.parts:
            bottom, _ = part.z_range()
            if bottom > max_obstacle_bottom_z:
                continue
            poly = part.footprint()
            raw |= _inside_convex(poly, X, Y)
    raw |= (xmin > X) | (xmax < X) | (ymin > Y) | (ymax < Y)
    dist = ndimage.distance_transform_edt(~raw) * resolution
    return OccupancyGrid(origin, resolution, dist < robot_radius + margin, dist)


def _inside_convex(poly: FloatArray, X: FloatArray, Y: FloatArray) -> NDArray[np.bool_]:
    inside = np.ones_like(X, dtype=bool)
    n = len(poly)
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        inside &= (x1 - x0) * (Y - y0) - (y1 - y0) * (X - x0) >= 0
    return inside


def with_swept_radius(
    grid: OccupancyGrid,
    swept_radius: float,
    start: tuple[float, float],
    goal: tuple[float, float],
    endpoint_zone_m: float = 0.6,
) -> OccupancyGrid:
    """The grid for a robot whose arms (or load) sweep ``swept_radius`` around the base centre.

    Within ``endpoint_zone_m`` of the start and the goal the grid keeps its own (base-only)
    inflation: the robot parks close to furniture there and only turns away from it.
    """
    ys, xs = np.indices(grid.occupied.shape)
    cx = grid.origin[0] + (xs + 0.5) * grid.resolution
    cy = grid.origin[1] + (ys + 0.5) * grid.resolution
    near = np.zeros_like(grid.occupied)
    for px, py in (start, goal):
        near |= np.hypot(cx - px, cy - py) < endpoint_zone_m
    occupied = np.where(near, grid.occupied, grid.occupied | (grid.clearance_m < swept_radius))
    return OccupancyGrid(grid.origin, grid.resolution, occupied, grid.clearance_m)


def astar(
    grid: OccupancyGrid, start: tuple[float, float], goal: tuple[float, float]
) -> list[tuple[float, float]]:
    """Shortest 8-connected grid path from ``start`` to ``goal`` (world xy), shortened by line of sight."""
    s, g = grid.cell(start), grid.cell(goal)
    for name, c in (("start", start), ("goal", goal)):
        if not grid.free(c):
            raise NoPathError(f"{name} {c} is inside an obstacle (clearance {grid.clearance(c):.2f} m)")
    ny, nx = grid.occupied.shape
    moves = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    # prefer cells away from obstacles: a small cost for low clearance keeps paths off furniture
    penalty = 0.5 * np.exp(-grid.clearance_m / 0.25)
    best = {s: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(math.hypot(s[0] - g[0], s[1] - g[1]), 0.0, s)]
    while heap:
        _, cost_so_far, cur = heapq.heappop(heap)
        if cost_so_far > best[cur]:
            continue  # a stale entry: cur was reached more cheaply since
        if cur == g:
            break
        for di, dj, cost in moves:
            nb = (cur[0] + di, cur[1] + dj)
            if not (0 <= nb[0] < ny and 0 <= nb[1] < nx) or grid.occupied[nb]:
                continue
            if di and dj and (grid.occupied[cur[0] + di, cur[1]] or grid.occupied[cur[0], cur[1] + dj]):
                continue  # no corner cutting between two blocked cells
            nc = best[cur] + cost * (1.0 + penalty[nb])
            if nc < best.get(nb, math.inf):
                best[nb] = nc
                parent[nb] = cur
                heapq.heappush(heap, (nc + math.hypot(nb[0] - g[0], nb[1] - g[1]), nc, nb))
    if g not in best:
        raise NoPathError(f"no collision-free path from {start} to {goal}")
    cells = [g]
    while cells[-1] != s:
        cells.append(parent[cells[-1]])
    pts = [start] + [grid.center(c) for c in reversed(cells[1:-1])] + [goal]
    return shortcut(grid, pts)


def shortcut(grid: OccupancyGrid, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Greedy line-of-sight simplification: keep the farthest visible point from each kept point."""
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not grid.segment_free(pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return out
