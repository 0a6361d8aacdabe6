"""Map analysis shared by every planning stage: masks, clearance, traversability, reachability.

Pure numpy/scipy; no rclpy. All distances in metres, cells indexed [row j, column i].

Cost model: `analyze(grid, crop=True)` works on the bounding box of the known cells plus a
two-cell margin (outside that box every cell is unknown, so nothing is lost), so its cost
follows the known area rather than the grid's. Traversability is computed without a distance
transform (a disc dilation written as a union of a few separable rectangle maxima, exactly
equal to `clearance >= robot radius`); the full clearance layer (Euclidean distance
transform) is computed on first use only, and `clearance_at` gives exact clearances of a
few cells from small windows.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
import math

import numpy as np
from scipy import ndimage

from cps_msgs_py.grid import GridMap

_EIGHT = np.ones((3, 3), dtype=bool)
_FOUR = ndimage.generate_binary_structure(2, 1)
CROP_MARGIN_CELLS = 2


@dataclass(frozen=True)
class MapParams:
    free_thresh: int = 25          # cell value <= this (and >= 0) is free
    occupied_thresh: int = 65      # cell value >= this is occupied
    robot_radius_m: float = 0.3    # clearance a robot needs from any obstacle
    unknown_is_obstacle: bool = True  # for clearance and traversability
    # with unknown_is_obstacle, the space beyond the grid's edge (unknown) too; off for a
    # simulator's truth, whose robots report leaving the map instead
    edge_is_obstacle: bool = True


@dataclass(frozen=True)
class CropBox:
    """Window [j0, j1) x [i0, i1) (rows, columns) of a source grid of shape `source_shape`."""

    i0: int
    j0: int
    i1: int
    j1: int
    source_shape: tuple[int, int]

    @property
    def shape(self) -> tuple[int, int]:
        return (self.j1 - self.j0, self.i1 - self.i0)

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.j0, self.j1), slice(self.i0, self.i1)

    @property
    def is_full(self) -> bool:
        return (self.i0, self.j0) == (0, 0) and self.shape == tuple(self.source_shape)


def select(mask: np.ndarray, *arrays) -> tuple:
    """`(a[mask] for a in arrays)` along the first axis for a 1-D bool `mask` as long as each
    array: the True positions found once and gathered (`np.take`), several times faster
    than boolean indexing of each array when the mask is irregular (tens of thousands of
    entries)."""
    idx = np.flatnonzero(mask)
    return tuple(np.take(a, idx, axis=0) for a in arrays)


def unique_ints(a) -> np.ndarray:
    """Sorted unique values of an integer array (flattened): `np.unique(a)` by sorting, which
    numpy 2.4's hash-table default is 10-25x slower than for arrays of 10^4-10^6 values."""
    k = np.sort(np.asarray(a).ravel())
    if k.size < 2:
        return k
    keep = np.empty(k.size, bool)
    keep[0] = True
    np.not_equal(k[1:], k[:-1], out=keep[1:])
    return k[keep]


def in_sorted(a, table: np.ndarray) -> np.ndarray:
    """`np.isin(a, table)` for a sorted, duplicate-free integer `table` (as `unique_ints`
    gives): one binary search per value, without `np.isin`'s fixed cost (about 0.1 ms,
    which dominates for a few hundred values)."""
    a = np.asarray(a)
    if table.size == 0:
        return np.zeros(a.shape, bool)
    pos = np.minimum(np.searchsorted(table, a), table.size - 1)
    return table[pos] == a


def world_to_uv(grid, xy) -> np.ndarray:
    """World (N, 2) metres -> continuous cell coordinates (u, v) (N, 2) of `grid`."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    u, v = grid.world_to_cell_float(xy[:, 0], xy[:, 1])
    return np.stack([u, v], axis=1)


def uv_to_world(grid, uv) -> np.ndarray:
    """Continuous cell coordinates (u, v) (N, 2) of `grid` -> world (N, 2) metres (cell
    (i, j)'s centre is (i + 0.5, j + 0.5))."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    x, y = grid.cell_to_world(uv[:, 0] - 0.5, uv[:, 1] - 0.5)
    return np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)


def nonzero2(mask: np.ndarray):
    """(rows, cols) of the True cells of a 2-D mask in raster order: `np.nonzero` through
    the flat indices, several times faster for sparse masks (and a floor division and a
    product instead of `np.divmod`, half its cost)."""
    flat = np.flatnonzero(mask)
    rows = flat // mask.shape[1]
    return rows, flat - rows * mask.shape[1]


def known_box(grid: GridMap, margin_cells: int = CROP_MARGIN_CELLS) -> CropBox:
    """Bounding box of the known (>= 0) cells of `grid`, grown by `margin_cells` and clipped
    to the grid. An all-unknown grid gives an empty box at (0, 0)."""
    d = grid.data
    if d.size == 0:
        return CropBox(0, 0, 0, 0, grid.shape)
    # known means >= 0: a row/column maximum >= 0 (int8 reductions, no temporary masks)
    rows = np.flatnonzero(d.max(axis=1) >= 0)
    if rows.size == 0:
        return CropBox(0, 0, 0, 0, grid.shape)
    cols = np.flatnonzero(d[rows[0]:rows[-1] + 1].max(axis=0) >= 0)
    h, w = grid.shape
    return CropBox(i0=max(0, int(cols[0]) - margin_cells), j0=max(0, int(rows[0]) - margin_cells),
                   i1=min(w, int(cols[-1]) + 1 + margin_cells),
                   j1=min(h, int(rows[-1]) + 1 + margin_cells), source_shape=grid.shape)


def crop_grid(grid: GridMap, box: CropBox) -> GridMap:
    """The sub-grid of `grid` inside `box`, with its origin moved so world coordinates of
    every cell are unchanged (rotation about the original origin included)."""
    if box.is_full:
        return grid
    c, s = math.cos(grid.origin_yaw), math.sin(grid.origin_yaw)
    du, dv = box.i0 * grid.resolution, box.j0 * grid.resolution
    # a window of a validated grid: built without `GridMap.validate`, whose value scan
    # costs more than the whole crop on a large map (the view shares the cells)
    out = GridMap.__new__(GridMap)
    out.__dict__.update(data=grid.data[box.slices], resolution=grid.resolution,
                        origin_x=grid.origin_x + c * du - s * dv,
                        origin_y=grid.origin_y + s * du + c * dv, origin_yaw=grid.origin_yaw,
                        frame_id=grid.frame_id, stamp_ns=grid.stamp_ns, meta=dict(grid.meta))
    return out


def _slices(ndim: int, axis: int, lo, hi) -> tuple:
    s = [slice(None)] * ndim
    s[axis] = slice(lo, hi)
    return tuple(s)


def _or_shifts(out: np.ndarray, m: np.ndarray, r: int, axis: int, first: bool):
    """out (|)= OR of `m` shifted by -r .. r along `axis` (nothing beyond the ends; `out`
    must not be `m`): with `first` `out` is overwritten, the first shift written by one
    fused OR (no copy); else ORed into `out` in place."""
    n = m.shape[axis]

    def sl(lo, hi):
        return _slices(m.ndim, axis, lo, hi)

    k0 = 1
    if first:
        if r >= 1 and n > 1:
            np.logical_or(m[sl(1, None)], m[sl(None, n - 1)], out=out[sl(1, None)])
            out[sl(None, 1)] = m[sl(None, 1)]
            out[sl(None, n - 1)] |= m[sl(1, None)]
            k0 = 2
        else:
            np.copyto(out, m)
    else:
        out |= m
    for k in range(k0, min(r, n - 1) + 1):
        out[sl(k, None)] |= m[sl(None, n - k)]
        out[sl(None, n - k)] |= m[sl(k, None)]
    return out


def dilate_axis(m: np.ndarray, r: int, axis: int, out: np.ndarray | None = None,
                scratch: np.ndarray | None = None) -> np.ndarray:
    """OR over the centred window [k - r, k + r] along `axis` (nothing beyond the ends),
    written into `out` (a new array by default; must not be `m`). In-place shifted ORs on
    slices (no transposes, whose copies cost more than the ORs): 2 r passes for r <= 4,
    else windows doubling in O(log r) passes between two buffers (`out` and `scratch`, both
    of m's shape). Fresh grid-sized arrays cost more than the ORs themselves on a loaded
    machine (page faults), hence the reusable buffers."""
    m = np.asarray(m, dtype=bool)
    n = m.shape[axis]
    r = int(min(r, n))
    out = np.empty_like(m) if out is None else out
    if r <= 0:
        np.copyto(out, m)
        return out

    def sl(lo, hi):
        return _slices(m.ndim, axis, lo, hi)

    if r <= 4:
        _or_shifts(out, m, r, axis, first=True)
        return out
    width = 2 * r + 1
    bufs = [out, np.empty_like(m) if scratch is None else scratch]
    win, cur, nxt_i = m, 1, 1  # win[k] = OR of m[k : k + cur]
    while cur < width:
        step = min(cur, width - cur)
        nxt = bufs[nxt_i]
        if step < n:       # one fused pass: nxt[k] = win[k] | win[k + step], tail copied
            np.logical_or(win[sl(None, n - step)], win[sl(step, None)],
                          out=nxt[sl(None, n - step)])
            nxt[sl(n - step, None)] = win[sl(n - step, None)]
        else:
            np.copyto(nxt, win)
        win, cur, nxt_i = nxt, cur + step, 1 - nxt_i
    # shift by r into the other buffer: out[k] = win[k - r]
    res = bufs[nxt_i]
    if r < n:
        res[sl(r, None)] = win[sl(None, n - r)]
    # the first r entries see a window cut by the start: prefix ORs up to k + r
    head = min(r, n)
    pre = np.logical_or.accumulate(m[sl(None, min(2 * r, n))], axis=axis)
    idx = np.minimum(np.arange(head) + r, pre.shape[axis] - 1)
    res[sl(None, head)] = np.take(pre, idx, axis=axis)
    if res is not out:
        np.copyto(out, res)
    return out


def dilate_box(mask: np.ndarray, ry: int, rx: int) -> np.ndarray:
    """Cells within a (2 ry + 1) x (2 rx + 1) box of a True cell of `mask` (beyond the
    array: False): `dilate_axis` along each axis."""
    out = np.asarray(mask, dtype=bool)
    bufs = [np.empty_like(out) for _ in range(2 if max(ry, rx) <= 4 else 3)]
    if ry > 0:
        out = dilate_axis(out, int(ry), 0, out=bufs[0], scratch=bufs[-1])
    if rx > 0:
        out = dilate_axis(out, int(rx), 1, out=bufs[1] if out is bufs[0] else bufs[0],
                          scratch=bufs[-1])
    return out


def disc_dilation(mask: np.ndarray, d2_limit: int) -> np.ndarray:
    """Cells whose squared centre distance (cells^2) to some True cell of `mask` is below
    the integer `d2_limit` (`d2_limit` <= 1: `mask` itself). Written as a union of
    axis-aligned boxes (half widths a, half heights b(a)); the column dilations are shared
    (each box's grows the previous one's), so the cost is a few passes per box."""
    mask = np.asarray(mask, dtype=bool)
    if d2_limit <= 1 or not mask.any():
        return mask.copy()
    r = int(math.isqrt(int(d2_limit) - 1))
    a = np.arange(r + 1)
    inside = (a[:, None] ** 2 + a[None, :] ** 2) < d2_limit   # [a, b]
    # half height b(a) of the disc column at horizontal offset a (inside[a, 0] is True)
    b = r - np.argmax(inside[:, ::-1], axis=1)
    out = np.empty_like(mask)
    box = None
    col_bufs = [np.empty_like(mask), np.empty_like(mask)]
    cols, done = mask, 0
    for q, bb in enumerate(np.unique(b)[::-1]):   # tallest box first: narrowest columns
        aa = int(a[b == bb].max())  # widest column offset with that half height
        if aa > done:
            dst = col_bufs[1] if cols is col_bufs[0] else col_bufs[0]
            cols = dilate_axis(cols, aa - done, 1, out=dst)
        done = aa
        if bb <= 4:     # the box's row dilation ORed straight into `out`
            _or_shifts(out, cols, int(bb), 0, first=q == 0)
        else:
            box = np.empty_like(mask) if box is None else box
            dilate_axis(cols, int(bb), 0, out=box)
            if q == 0:
                np.copyto(out, box)
            else:
                out |= box
    return out


@lru_cache(maxsize=8)
def _window_offsets(r: int):
    """(dj, di, distance) of the (2r + 1)^2 offsets of a square window, raster order
    (read-only, cached per half-size)."""
    off = np.arange(-r, r + 1)
    dj, di = (o.ravel() for o in np.meshgrid(off, off, indexing='ij'))
    d = np.hypot(di, dj)
    for a in (dj, di, d):
        a.flags.writeable = False
    return dj, di, d


@dataclass(eq=False)
class MapAnalysis:
    """Derived layers of one grid. Arrays are (height, width) of `grid`, which is the input
    grid or, with `analyze(..., crop=True)`, its crop `box` (use `grid` for every world <->
    cell conversion; `to_source_ij` / `from_source_ij` map indices to the input grid)."""

    grid: GridMap
    params: MapParams
    free: np.ndarray           # known free
    occupied: np.ndarray       # known occupied
    unknown: np.ndarray        # never observed
    traversable: np.ndarray    # known free and clearance >= robot radius
    box: CropBox | None = None
    _labels: tuple | None = field(default=None, repr=False)

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    @cached_property
    def obstacle(self) -> np.ndarray:
        """Cells a robot may not stand on for clearance purposes (occupied, + unknown)."""
        if self.params.unknown_is_obstacle:
            return self.occupied | self.unknown
        return self.occupied

    @cached_property
    def clearance_m(self) -> np.ndarray:
        """Distance (m) from each cell centre to the nearest obstacle cell's edge (centre
        distance minus half a cell); 0 on obstacles, inf if there is no obstacle. With
        `unknown_is_obstacle` and `edge_is_obstacle` the cells beyond the grid's edge count
        as obstacles (unknown space). Computed on first use (Euclidean distance transform)."""
        obstacle = self.obstacle
        res = self.grid.resolution
        if obstacle.any():
            dist = ndimage.distance_transform_edt(~obstacle) * res
            clearance = np.maximum(dist - 0.5 * res, 0.0)
        else:
            clearance = np.full(obstacle.shape, np.inf)
        if self.params.unknown_is_obstacle and self.params.edge_is_obstacle:
            # beyond the grid's edge is unknown: an obstacle one cell past the edge, as
            # `traversable_mask` and `capped_clearance` count it
            h, w = obstacle.shape
            er = (np.minimum(np.arange(h), np.arange(h)[::-1]) + 0.5) * res
            ec = (np.minimum(np.arange(w), np.arange(w)[::-1]) + 0.5) * res
            np.minimum(clearance, np.minimum.outer(er, ec), out=clearance)
        clearance[obstacle] = 0.0
        return clearance

    def clearance_at(self, i, j, window_m: float = 3.0) -> np.ndarray:
        """Exact clearance (m, as `clearance_m`: beyond the grid is unknown) of cells (i, j)
        (arrays), from square windows of half-size `window_m` around each, doubled for the
        cells that have no obstacle within their window (no full distance transform)."""
        i = np.atleast_1d(np.asarray(i, dtype=np.int64))
        j = np.atleast_1d(np.asarray(j, dtype=np.int64))
        res = self.grid.resolution
        h, w = self.obstacle.shape
        out = np.full(i.shape, np.inf)
        todo = np.arange(i.size)
        r = max(1, int(math.ceil(window_m / res)))
        flat_obstacle = np.ascontiguousarray(self.obstacle).ravel()
        edge = self.params.unknown_is_obstacle and self.params.edge_is_obstacle
        while todo.size:
            dj, di, d = _window_offsets(r)
            jj = j[todo, None] + dj[None, :]
            ii = i[todo, None] + di[None, :]
            ok = (jj >= 0) & (jj < h) & (ii >= 0) & (ii < w)
            # one flat gather (cheaper than a 2-D fancy index)
            win = flat_obstacle[np.clip(jj, 0, h - 1) * w + np.clip(ii, 0, w - 1)] & ok
            if edge:        # beyond the grid is unknown space, as in `clearance_m`
                win |= ~ok
            dmin = np.where(win, d[None, :], np.inf).min(axis=1)
            found = dmin <= r  # within the inscribed disc: nothing outside can be nearer
            out[todo[found]] = np.maximum(dmin[found] * res - 0.5 * res, 0.0)
            todo = todo[~found]
            if r >= max(h, w):
                break  # no obstacle at all: clearance stays inf
            r *= 2
        return out

    def potential(self) -> np.ndarray:
        """P of the paper: inverse obstacle distance (1/m); inf on obstacles."""
        with np.errstate(divide='ignore'):
            return 1.0 / self.clearance_m

    def labels(self):
        """(labels, n) of the 8-connected components of `traversable` (cached)."""
        if self._labels is None:
            self._labels = ndimage.label(self.traversable, structure=_EIGHT)
        return self._labels

    def reachable_from(self, i: int, j: int) -> np.ndarray:
        """Traversable cells 8-connected to cell (i, j); empty if (i, j) is not traversable.

        A robot standing on a cell that is free but slightly too tight (clearance below the
        radius) still gets the component of its nearest traversable neighbour within one
        robot radius, so a robot parked close to a wall is not declared stuck.
        """
        start = self.nearest_traversable(i, j)
        if start is None:
            return np.zeros_like(self.traversable)
        labels, _ = self.labels()
        return labels == labels[start[1], start[0]]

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

    # -- crop bookkeeping -------------------------------------------------------------------
    def to_source_ij(self, i, j):
        """Indices in this analysis' grid -> indices in the grid given to `analyze`."""
        b = self.box
        return (np.asarray(i) + (b.i0 if b else 0), np.asarray(j) + (b.j0 if b else 0))

    def from_source_ij(self, i, j):
        """Indices in the grid given to `analyze` -> indices in this analysis' grid."""
        b = self.box
        return (np.asarray(i) - (b.i0 if b else 0), np.asarray(j) - (b.j0 if b else 0))


def traversable_mask(free: np.ndarray, obstacle: np.ndarray, resolution: float,
                     robot_radius_m: float, edge_is_obstacle: bool = True) -> np.ndarray:
    """Free cells whose clearance (centre distance to the nearest obstacle cell centre minus
    half a cell) is >= `robot_radius_m`: exactly the distance-transform definition of
    `MapAnalysis.clearance_m`, without a distance transform. `edge_is_obstacle`: the
    cells beyond the grid's edge count as obstacles (as unknown cells do by default), so
    no robot is placed where its body would stand off the map."""
    # an obstacle at squared offset d2 (cells^2) blocks when sqrt(d2)*res - res/2 < radius;
    # evaluate that same float expression to find the first d2 that does not block
    rho = robot_radius_m / resolution + 0.5
    d2 = np.arange(int(math.ceil(rho + 2)) ** 2 + 1)
    blocks = np.sqrt(d2) * resolution - 0.5 * resolution < robot_radius_m
    d2_limit = int(np.argmin(blocks))
    blocked = disc_dilation(obstacle, d2_limit)
    np.greater(free, blocked, out=blocked)        # free and not blocked, in place
    if edge_is_obstacle:
        # the cells beyond the grid's edge as obstacles (unknown space): an edge cell at
        # index k (from the edge) has one at axis offset k + 1, which blocks when
        # (k + 1)^2 < d2_limit
        b = int(math.isqrt(max(d2_limit - 1, 0)))
        if b:
            blocked[:b] = False
            blocked[-b:] = False
            blocked[:, :b] = False
            blocked[:, -b:] = False
    return blocked


def analyze(grid: GridMap, params: MapParams | None = None, crop: bool = False) -> MapAnalysis:
    """Masks and traversability of `grid` (clearance on first use).

    With `crop`, the analysis covers only the known cells' bounding box plus a margin
    (`MapAnalysis.grid` is that sub-grid, `MapAnalysis.box` the window): same values there
    as without crop, at a cost that follows the known area.
    """
    params = params or MapParams()
    box = known_box(grid) if crop else None
    g = crop_grid(grid, box) if box is not None else grid
    d = np.ascontiguousarray(g.data)     # a crop is a strided view: one copy, then fast ops
    unknown = d < 0
    occupied = d >= params.occupied_thresh
    # int8 seen as uint8: the unknown -1 becomes 255, so one comparison per mask
    u = d.view(np.uint8)
    free = u <= params.free_thresh if params.free_thresh >= 0 else np.zeros(d.shape, bool)
    if params.unknown_is_obstacle and 0 <= params.occupied_thresh <= 127:
        obstacle = u >= params.occupied_thresh
    else:
        obstacle = occupied | unknown if params.unknown_is_obstacle else occupied
    traversable = traversable_mask(free, obstacle, g.resolution, params.robot_radius_m,
                                   params.unknown_is_obstacle and params.edge_is_obstacle)
    out = MapAnalysis(grid=g, params=params, free=free, occupied=occupied, unknown=unknown,
                      traversable=traversable, box=box)
    out.__dict__['obstacle'] = obstacle  # seed the cached property
    return out
