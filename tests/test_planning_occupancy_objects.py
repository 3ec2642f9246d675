"""Objects marked into the occupancy grid (``occupancy.with_obstacles``)."""

from __future__ import annotations

import numpy as np

from services.planning.occupancy import OccupancyGrid2D, _clearance, with_obstacles


def _open_grid(size: int = 40, res: float = 0.05) -> OccupancyGrid2D:
    occupied = np.zeros((size, size), dtype=bool)
    known = np.ones_like(occupied)
    return OccupancyGrid2D((0.0, 0.0), res, occupied, known, _clearance(occupied, res))


def _box(centre: tuple[float, float], half: float, z: tuple[float, float]) -> np.ndarray:
    cx, cy = centre
    return np.array([[cx + sx * half, cy + sy * half, zz] for sx in (-1, 1) for sy in (-1, 1) for zz in z])


def test_a_floor_box_blocks_its_footprint_and_lowers_the_clearance_around_it() -> None:
    grid = _open_grid()
    out = with_obstacles(grid, [_box((1.0, 1.0), 0.15, (0.0, 0.4))])
    assert not grid.occupied.any()  # the input is not modified
    centre = out.cell_of(np.array([[1.0, 1.0]]))[0]
    assert out.occupied[centre[0], centre[1]]
    # cells whose centres are inside the 0.3 m square (or within half a cell diagonal of it) are marked
    xy = out.centre_of(np.argwhere(out.occupied))
    assert np.all(np.abs(xy - 1.0).max(axis=1) <= 0.15 + 0.5 * np.sqrt(2) * 0.05 + 1e-9)
    assert out.occupied.sum() >= 36  # at least the 6 x 6 cells inside the square
    # a disc of the base's radius no longer fits next to it, and still fits far away
    assert not out.free(np.array([[1.3, 1.0]]), 0.28)[0] and grid.free(np.array([[1.3, 1.0]]), 0.28)[0]
    assert out.free(np.array([[0.4, 1.0]]), 0.28)[0]


def test_points_outside_the_height_band_do_not_count() -> None:
    grid = _open_grid()
    assert not with_obstacles(grid, [_box((1.0, 1.0), 0.1, (1.9, 2.2))]).occupied.any()  # above the band
    assert not with_obstacles(grid, [_box((1.0, 1.0), 0.1, (0.0, 0.02))]).occupied.any()  # a flat mat
    assert not with_obstacles(grid, []).occupied.any()
    # an object partly off the grid marks only the cells inside it
    out = with_obstacles(grid, [_box((0.0, 0.0), 0.2, (0.1, 0.5))])
    assert out.occupied[0, 0] and out.occupied.sum() < 36
