"""Map analysis shared by every planning stage: masks, clearance, traversability, reachability.

Pure numpy/scipy; no rclpy. All distances in metres, cells indexed [row j, column i].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from cps_msgs_py.grid import GridMap

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class MapParams:
    free_thresh: int = 25          # cell value <= this (and >= 0) is free
    occupied_thresh: int = 65      # cell value >= this is occupied
    robot_radius_m: float = 0.3    # clearance a robot needs from any obstacle
    unknown_is_obstacle: bool = True  # for clearance and traversability


@dataclass
class MapAnalysis:
    """Derived layers of one grid. Arrays are (height, width)."""

    grid: GridMap
    params: MapParams
    free: np.ndarray           # known free
    occupied: np.ndarray       # known occupied
    unknown: np.ndarray        # never observed
    clearance_m: np.ndarray    # distance from each cell centre to the nearest obstacle cell
    traversable: np.ndarray    # known free and clearance >= robot radius

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    def potential(self) -> np.ndarray:
        """P of the paper: inverse obstacle distance (1/m); inf on obstacles."""
        with np.errstate(divide='ignore'):
            return 1.0 / self.clearance_m

    def reachable_from(self, i: int, j: int) -> np.ndarray:
        """Traversable cells 8-connected to cell (i, j); empty if (i, j) is not traversable.

        A robot standing on a cell that is free but slightly too tight (clearance below the
        radius) still gets the component of its nearest traversable neighbour within one
        robot radius, so a robot parked close to a wall is not declared stuck.
        """
        start = self.nearest_traversable(i, j)
        out = np.zeros_like(self.traversable)
        if start is None:
            return out
        labels, _ = ndimage.label(self.traversable, structure=_EIGHT)
        lab = labels[start[1], start[0]]
        return labels == lab

    def nearest_traversable(self, i: int, j: int, max_m: float | None = None):
        """(i, j) of the traversable cell nearest to (i, j) within `max_m` (default robot
        radius + one cell), or None."""
        g = self.grid
        if not g.in_bounds(i, j):
            return None
        if self.traversable[j, i]:
            return int(i), int(j)
        max_m = self.params.robot_radius_m + g.resolution if max_m is None else max_m
        r = int(np.ceil(max_m / g.resolution))
        j0, j1 = max(0, j - r), min(g.height, j + r + 1)
        i0, i1 = max(0, i - r), min(g.width, i + r + 1)
        win = self.traversable[j0:j1, i0:i1]
        if not win.any():
            return None
        jj, ii = np.nonzero(win)
        d2 = (ii + i0 - i) ** 2 + (jj + j0 - j) ** 2
        k = int(np.argmin(d2))
        if d2[k] * g.resolution ** 2 > max_m ** 2:
            return None
        return int(ii[k] + i0), int(jj[k] + j0)


def analyze(grid: GridMap, params: MapParams | None = None) -> MapAnalysis:
    """Masks, clearance (Euclidean distance transform) and traversability of `grid`."""
    params = params or MapParams()
    d = grid.data
    unknown = d < 0
    occupied = d >= params.occupied_thresh
    free = (d >= 0) & (d <= params.free_thresh)
    obstacle = occupied | unknown if params.unknown_is_obstacle else occupied
    # distance from each non-obstacle cell centre to the nearest obstacle cell centre, minus
    # half a cell so it measures to the obstacle cell's edge
    if obstacle.any():
        dist = ndimage.distance_transform_edt(~obstacle) * grid.resolution
        clearance = np.maximum(dist - 0.5 * grid.resolution, 0.0)
    else:
        clearance = np.full(d.shape, np.inf)
    clearance[obstacle] = 0.0
    traversable = free & (clearance >= params.robot_radius_m)
    return MapAnalysis(grid=grid, params=params, free=free, occupied=occupied,
                       unknown=unknown, clearance_m=clearance, traversable=traversable)
