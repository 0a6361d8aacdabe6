"""Robot-to-robot visibility and the AND region of the paper (Section IV-B).

A child robot can be positioned by the parent's total station only when the two see each
other, and it must be seen from the parent's current station P *and* from its next station T
(the parent re-localises from the children after moving). The AND region is the set of
known free cells with clearance >= robot radius, visible from both P and T, within the total
station's working distance [min_range_m, max_range_m] of both, and reachable by a child
through traversable space.

Sight is cast on the current map with the shared Open3D grid ray caster
(`raycast2d.GridRayCaster`): unknown cells block sight by default (an unseen wall may be
there). All work is cropped to the bounding box of the known area (outside it every cell is
unknown, hence blocking) and, on maps above WHOLE_BELOW_CELLS, to the window the query
needs (both stations' discs of radius max_range_m); casters and fans are cached per map
analysis and window. Cells count as visible when their centre lies within the free range of
both fan rays that bracket its bearing (conservative next to corners); chosen robot
positions are re-checked with exact line of sight. The region is built from P's side: P's
traversable cells in range and P's sight of them are computed once per station and cached
(a subgoal walk tries many stations T from one P), then cut to T's range and tested
against T's fan. The child planner searches it on a lattice of every second row and column
(`_and_region(..., stride)`), a quarter of the cells.

Coordinates: world (x, y) in metres; internally continuous cell coordinates (u, v) =
(column, row) of the full grid as in `GridMap.world_to_cell_float`. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
import math
import time
import weakref

import numpy as np
from scipy import ndimage

from cps_planner.core.maps import (dilate_box, MapAnalysis, select, unique_ints,
                                   uv_to_world, world_to_uv)
# the planning cores share one error type (defined with the parent planner), re-exported here
from cps_planner.core.parent import PlanningError
from cps_planner.core.raycast2d import GridRayCaster, rays_for_range, TWO_PI

_EIGHT = np.ones((3, 3), dtype=bool)


def check_xy(name: str, xy) -> np.ndarray:
    """`xy` as a float (2,) array; PlanningError naming `name` when not two finite numbers."""
    try:
        a = np.asarray(xy, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise PlanningError(name, xy, 'must be two numbers (x, y) in metres') from None
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise PlanningError(name, xy, 'must be two finite numbers (x, y) in metres')
    return a


def check_xy_array(name: str, xy, min_rows: int = 0) -> np.ndarray:
    """`xy` as a float (N, 2) array of finite numbers with N >= `min_rows`."""
    try:
        a = np.asarray(xy, dtype=float)
    except (TypeError, ValueError):
        raise PlanningError(name, xy, 'must be an (N, 2) array of metres') from None
    if a.ndim == 1 and a.size == 2:
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
        raise PlanningError(name, xy, 'must be an (N, 2) array of finite metres')
    if a.shape[0] < min_rows:
        raise PlanningError(name, a.tolist(), f'needs at least {min_rows} rows')
    return a


def ms_since(t0: float) -> float:
    """Milliseconds elapsed since the `time.perf_counter()` value `t0`."""
    return (time.perf_counter() - t0) * 1e3


@dataclass(frozen=True)
class VisibilityParams:
    """Line-of-sight and total-station range limits.

    min_range_m / max_range_m: working distance of the total station (m); a child must be
    within it of both parent stations. unknown_blocks_sight: unknown cells stop sight (the
    safe default) - when False only occupied cells do. ray_spacing_cells: widest gap between
    neighbouring rays of a visibility fan at full range (cells). sight_margin_cells: blocking
    cells are grown by this many cells for robot-to-robot sight, so that a line the grid
    lets pass a wall corner by less than a cell (where the true wall may stand) is not
    planned on; robots stand >= robot radius from obstacles, outside the margin.
    """

    min_range_m: float = 1.3
    max_range_m: float = 30.0
    unknown_blocks_sight: bool = True
    ray_spacing_cells: float = 0.7
    sight_margin_cells: int = 1

    def __post_init__(self):
        for name in ('min_range_m', 'max_range_m', 'ray_spacing_cells'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlanningError(name, v, 'must be a finite number')
        if self.min_range_m < 0:
            raise PlanningError('min_range_m', self.min_range_m, 'must be >= 0')
        if self.max_range_m <= self.min_range_m:
            raise PlanningError('max_range_m', self.max_range_m,
                                f'must be > min_range_m = {self.min_range_m}')
        if self.ray_spacing_cells <= 0:
            raise PlanningError('ray_spacing_cells', self.ray_spacing_cells, 'must be > 0')


# -- per-analysis caches ---------------------------------------------------------------------
_CACHE: dict = {}
_CACHE_MAX = 64        # entries of dead analyses are dropped first


def cached_for(analysis, key, build):
    """Object built by `build()` for (`analysis`, `key`), kept while `analysis` lives (the
    analysis must not be mutated afterwards). MapAnalysis is unhashable, so entries are keyed
    by id and checked against a weak reference."""
    k = (id(analysis), key)
    hit = _CACHE.get(k)
    if hit is not None and hit[0]() is analysis:
        return hit[1]
    obj = build()
    for kk in [kk for kk, (ref, _) in _CACHE.items() if ref() is None]:
        del _CACHE[kk]
    while len(_CACHE) >= _CACHE_MAX:
        del _CACHE[next(iter(_CACHE))]        # oldest first
    _CACHE[k] = (weakref.ref(analysis), obj)
    return obj


def known_window(analysis: MapAnalysis, margin: int = 1):
    """(j0, j1, i0, i1) bounding box of the known (non-unknown) cells grown by `margin`,
    clipped to the grid; None when nothing is known (cached per analysis)."""
    def build():
        known = ~analysis.unknown
        rows = np.flatnonzero(known.any(axis=1))
        if rows.size == 0:
            return None
        cols = np.flatnonzero(known[rows[0]:rows[-1] + 1].any(axis=0))
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    box = cached_for(analysis, 'known_box', build)
    if box is None:
        return None
    h, w = analysis.unknown.shape
    return (max(0, box[0] - margin), min(h, box[1] + margin),
            max(0, box[2] - margin), min(w, box[3] + margin))


# -- windows: crop every grid-sized structure to the part a query needs ----------------------
def window_around(uv, margin_cells: float, bound) -> tuple[int, int, int, int]:
    """(j0, j1, i0, i1): bounding box of the points `uv` (N, 2) grown by `margin_cells`,
    clipped to `bound`."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    lo = np.floor(uv.min(axis=0) - margin_cells).astype(int)
    hi = np.ceil(uv.max(axis=0) + margin_cells).astype(int) + 1
    return (max(bound[0], int(lo[1])), min(bound[1], int(hi[1])),
            max(bound[2], int(lo[0])), min(bound[3], int(hi[0])))


def window_contains(outer, inner) -> bool:
    return (outer[0] <= inner[0] and outer[1] >= inner[1] and outer[2] <= inner[2]
            and outer[3] >= inner[3])


WHOLE_BELOW_CELLS = 1_500_000


def snap_window(win, bound, block: int = 128, whole_below: int | None = None):
    """`win` grown outwards to multiples of `block` cells, clipped to `bound` (so nearby
    queries share one cached structure); the whole `bound` when that has at most
    `whole_below` (default WHOLE_BELOW_CELLS) cells (one structure per map is then cheaper
    than several)."""
    whole_below = WHOLE_BELOW_CELLS if whole_below is None else whole_below
    if (bound[1] - bound[0]) * (bound[3] - bound[2]) <= whole_below:
        return bound
    return (max(bound[0], (win[0] // block) * block), min(bound[1], -(-win[1] // block) * block),
            max(bound[2], (win[2] // block) * block), min(bound[3], -(-win[3] // block) * block))


def windowed(analysis, kind, need, bound, build, keep: int = 6,
             whole_below: int | None = None, block: int = 128):
    """The cached object of `kind` for `analysis` whose window contains `need`; otherwise
    `build(window)` on `need` snapped outwards (within `bound`, see `snap_window`) is
    cached and returned."""
    reg = cached_for(analysis, ('windows', kind), list)
    for win, obj in reg[::-1]:
        if window_contains(win, need):
            return obj
    win = snap_window(need, bound, block, whole_below)
    obj = build(win)
    reg.append((win, obj))
    del reg[:-keep]
    return obj


@dataclass
class Components:
    """8-connected components of the traversable cells inside a window: `labels` (window
    shaped, 0 = not traversable)."""

    window: tuple[int, int, int, int]
    labels: np.ndarray
    count: int

    def label_at(self, analysis: MapAnalysis, xy) -> int:
        """Component label of the robot at world `xy` (its cell, or the nearest traversable
        cell within one robot radius as `MapAnalysis.nearest_traversable`); 0 if none."""
        i, j = analysis.grid.world_to_cell(xy[0], xy[1])
        cell = analysis.nearest_traversable(int(i), int(j))
        if cell is None:
            return 0
        j0, _, i0, _ = self.window
        return int(self.labels[cell[1] - j0, cell[0] - i0])


def components(analysis: MapAnalysis) -> Components:
    """Traversable components of `analysis` (`MapAnalysis.labels()`, shared with every
    other user of the analysis; cached)."""
    def build():
        if hasattr(analysis, 'labels'):
            lab, n = analysis.labels()
            h, w = lab.shape
            return Components(window=(0, h, 0, w), labels=lab, count=int(n))
        win = known_window(analysis) or (0, 0, 0, 0)
        j0, j1, i0, i1 = win
        lab, n = ndimage.label(analysis.traversable[j0:j1, i0:i1], structure=_EIGHT)
        return Components(window=win, labels=lab, count=int(n))
    return cached_for(analysis, 'components', build)


@lru_cache(maxsize=16)
def _disc_offsets(r: int):
    """Offsets (dj, di) within radius `r` cells, sorted by distance, and their distances."""
    a = np.arange(-r, r + 1)
    dj, di = (o.ravel() for o in np.meshgrid(a, a, indexing='ij'))
    d = np.hypot(dj, di)
    keep = d <= r
    order = np.argsort(d[keep], kind='stable')
    return dj[keep][order], di[keep][order], d[keep][order]


def capped_clearance(analysis: MapAnalysis, rows, cols, cap_m: float) -> np.ndarray:
    """min(clearance, cap_m) (m) of the cells (rows, cols), clearance as
    `MapAnalysis.clearance_m` (centre distance to the nearest obstacle cell minus half a
    cell; cells off the grid count as obstacles). Uses the full layer when it has already
    been computed, else small windows of radius cap_m (no distance transform), each cell's
    value kept per analysis and cap (the subgoal walk scores the same cells many times)."""
    rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
    cols = np.atleast_1d(np.asarray(cols, dtype=np.int64))
    if rows.size == 0:
        return np.zeros(0)
    if 'clearance_m' in analysis.__dict__ or not hasattr(analysis, 'obstacle'):
        return np.minimum(analysis.clearance_m[rows, cols], cap_m)
    h, w = analysis.obstacle.shape
    # values already computed on this analysis: sorted flat cell indices and their values
    memo = cached_for(analysis, ('capped_clearance', float(cap_m)),
                      lambda: [np.zeros(0, np.int64), np.zeros(0)])
    ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    out = np.empty(rows.size)
    flat = rows * w + cols
    keys, vals = memo
    pos = np.minimum(np.searchsorted(keys, flat), max(0, keys.size - 1))
    known = ok & (keys[pos] == flat) if keys.size else np.zeros(rows.size, dtype=bool)
    out[known] = vals[pos[known]]
    todo = np.flatnonzero(~known & ok)
    if todo.size:
        # each distinct cell once (a segment's samples visit most cells two or three times)
        new, inv = np.unique(flat[todo], return_inverse=True)
        nv = _capped_clearance_windows(analysis, new // w, new % w, cap_m)
        out[todo] = nv[inv]
        k = np.concatenate([keys, new])
        order = np.argsort(k, kind='stable')
        memo[0], memo[1] = k[order], np.concatenate([vals, nv])[order]
    off = np.flatnonzero(~ok)
    if off.size:
        out[off] = _capped_clearance_windows(analysis, rows[off], cols[off], cap_m)
    return out


def _capped_clearance_windows(analysis: MapAnalysis, rows, cols, cap_m: float) -> np.ndarray:
    """`capped_clearance` of the cells (rows, cols) from windows of radius cap_m."""
    res = analysis.grid.resolution
    obst = analysis.obstacle
    h, w = obst.shape
    r = max(1, int(math.ceil(cap_m / res + 0.5)))
    out = np.full(rows.size, float(cap_m))
    # cells whose 3 x 3 blocks of r x r cells hold no obstacle have none within r: cap_m
    near = _near_obstacle(analysis, r)
    ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    sel = ~ok
    sel[ok] = near[rows[ok] // r, cols[ok] // r]
    sel = np.flatnonzero(sel)
    if sel.size == 0:
        return out
    dj, di, d = _disc_offsets(r)
    rs, cs = rows[sel], cols[sel]
    if rs.min() >= r and rs.max() < h - r and cs.min() >= r and cs.max() < w - r:
        # every disc inside the grid: one flat gather, no bounds masks
        hit = obst.reshape(-1)[(rs * w + cs)[:, None] + (dj * w + di)[None, :]]
    else:
        jj = rs[:, None] + dj[None, :]
        ii = cs[:, None] + di[None, :]
        inside = (jj >= 0) & (jj < h) & (ii >= 0) & (ii < w)
        hit = ~inside
        hit[inside] = obst[jj[inside], ii[inside]]
    first = np.argmax(hit, axis=1)
    any_hit = hit[np.arange(sel.size), first]
    dist = np.where(any_hit, d[first], np.inf) * res - 0.5 * res
    out[sel] = np.clip(dist, 0.0, cap_m)
    return out


def _near_obstacle(analysis: MapAnalysis, b: int) -> np.ndarray:
    """(ceil(h / b), ceil(w / b)) bool: some obstacle cell (or the grid's outside) lies in
    the 3 x 3 blocks of b x b cells around each block; cached per analysis and b."""
    def build():
        obst = analysis.obstacle
        h, w = obst.shape
        hb, wb = -(-h // b), -(-w // b)
        m = obst
        if (hb * b, wb * b) != (h, w):
            m = np.ones((hb * b, wb * b), bool)
            m[:h, :w] = obst
        blk = m.reshape(hb, b, wb * b).any(axis=1).reshape(hb, wb, b).any(axis=2)
        p = np.pad(blk, 1, constant_values=True)
        near = p[1:-1, 1:-1].copy()
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                near |= p[1 + dj:1 + dj + hb, 1 + di:1 + di + wb]
        return near
    return cached_for(analysis, ('near_obstacle', int(b)), build)


def sight_bound(analysis: MapAnalysis, unknown_blocks_sight: bool = True):
    """The largest window sight can use: the known area when unknown cells block (outside it
    every cell blocks), else the whole grid."""
    if unknown_blocks_sight:
        return known_window(analysis) or (0, 0, 0, 0)
    h, w = analysis.free.shape
    return (0, h, 0, w)


class SightMap:
    """Line of sight on one map analysis inside a window of the grid (cells outside it
    block): the blocking mask, its ray caster (built on first use) and a cache of visibility
    fans per origin. Queries must stay inside the window."""

    def __init__(self, analysis: MapAnalysis, unknown_blocks_sight: bool = True,
                 ray_spacing_cells: float = 0.7, window=None, margin_cells: int = 0):
        self.analysis = analysis
        self.grid = analysis.grid
        self.unknown_blocks_sight = bool(unknown_blocks_sight)
        self.ray_spacing_cells = float(ray_spacing_cells)
        bound = sight_bound(analysis, self.unknown_blocks_sight)
        self.window = bound if window is None else window
        j0, j1, i0, i1 = self.window
        if self.unknown_blocks_sight:
            self.blocked = ~analysis.free[j0:j1, i0:i1]   # unknown and uncertain cells block
        else:
            self.blocked = analysis.occupied[j0:j1, i0:i1]
        if margin_cells > 0:
            # `margin_cells` 3 x 3 dilations = one square of half-side `margin_cells`
            # (separable shifted ORs, several times cheaper than `ndimage.binary_dilation`)
            self.blocked = dilate_box(self.blocked, int(margin_cells), int(margin_cells))
        self.offset_uv = np.array([self.window[2], self.window[0]], dtype=float)
        self._caster = None
        self._fans: dict = {}
        self._brackets: dict = {}
        self._discs: dict = {}
        self.build_ms = 0.0

    # -- coordinates --------------------------------------------------------------------------
    def xy_to_uv(self, xy) -> np.ndarray:
        """World (N, 2) metres -> full-grid continuous cell coordinates (N, 2)."""
        return world_to_uv(self.grid, xy)

    def uv_to_xy(self, uv) -> np.ndarray:
        """Full-grid continuous cell coordinates (N, 2) -> world (N, 2) metres."""
        return uv_to_world(self.grid, uv)

    @property
    def caster(self) -> GridRayCaster:
        if self._caster is None:
            t0 = time.perf_counter()
            self._caster = GridRayCaster(self.blocked)
            self.build_ms = ms_since(t0)
        return self._caster

    # -- queries ------------------------------------------------------------------------------
    def line_of_sight(self, a_xy, b_xy) -> np.ndarray:
        """(M,) bool: nothing blocks the straight line between the world points a and b
        (broadcast (M, 2) / (2,)). A point in a blocking cell sees nothing."""
        a = self.xy_to_uv(a_xy) - self.offset_uv
        b = self.xy_to_uv(b_xy) - self.offset_uv
        a, b = np.broadcast_arrays(a, b)
        if self.blocked.size == 0:
            return np.zeros(a.shape[0], dtype=bool)
        return self.caster.segments_clear(a, b)

    def n_rays(self, max_range_m: float) -> int:
        return rays_for_range(max_range_m / self.grid.resolution, self.ray_spacing_cells)

    def fan(self, xy, max_range_m: float) -> np.ndarray:
        """Free ranges (cells) of a full fan of `n_rays(max_range_m)` rays from world `xy`
        (ray r at angle 2*pi*r/n in cell coordinates); cached per origin."""
        uv = self.xy_to_uv(xy)[0]
        key = (round(float(uv[0]), 6), round(float(uv[1]), 6), float(max_range_m))
        r = self._fans.get(key)
        if r is None:
            n = self.n_rays(max_range_m)
            rc = max_range_m / self.grid.resolution
            if self.blocked.size == 0:
                r = np.zeros(n)
            else:
                r = self.caster.cast_fans((uv - self.offset_uv)[None], n, rc)[0]
            if len(self._fans) > 256:
                self._fans.clear()
            self._fans[key] = r
        return r

    def bracket_ranges(self, xy, max_range_m: float) -> np.ndarray:
        """(n,) float32: min(fan[r], fan[r + 1]) (ray n = ray 0) of `fan(xy, max_range_m)`,
        the free range of the pair of rays bracketing bearings in [r, r + 1) ray steps. The
        fan's ranges are Open3D's float32 hits (capped at a float32 range, or 0), so float32
        holds them exactly. Cached per origin."""
        uv = self.xy_to_uv(xy)[0]
        key = (round(float(uv[0]), 6), round(float(uv[1]), 6), float(max_range_m))
        b = self._brackets.get(key)
        if b is None:
            r = self.fan(xy, max_range_m)
            b = np.minimum(r, np.roll(r, -1)).astype(np.float32)
            if len(self._brackets) > 256:
                self._brackets.clear()
            self._brackets[key] = b
        return b

    def visible_points(self, xy, max_range_m: float, pts_uv: np.ndarray,
                       dist_cells: np.ndarray | None = None) -> np.ndarray:
        """(K,) bool: the full-grid points `pts_uv` (K, 2) lie within the free range of both
        fan rays that bracket their bearing from world `xy` (and within `max_range_m`).
        Conservative next to corners; a corner poking between two rays (< ray spacing) can
        still slip through, so positions that matter get an exact `line_of_sight` check."""
        o = self.xy_to_uv(xy)[0]
        b = self.bracket_ranges(xy, max_range_m)
        n = b.shape[0]
        pts_uv = np.asarray(pts_uv, dtype=np.float32)
        du = pts_uv[:, 0] - np.float32(o[0])
        dv = pts_uv[:, 1] - np.float32(o[1])
        if dist_cells is None:
            dist_cells = np.hypot(du, dv)
        ang = np.arctan2(dv, du)
        ang *= np.float32(n / TWO_PI)
        np.floor(ang, out=ang)
        # conservative: within the free range of both rays bracketing the point's bearing
        # (their minimum, `bracket_ranges`). floor(ang) lies in [-n/2, n/2] (n >= 16), so
        # negative indexing wraps as `% n` would, without an integer modulo per point
        return dist_cells <= b[ang.astype(np.intp)]

    def disc_cells(self, comps, xy, max_range_m: float, min_range_m: float, stride: int):
        """(rows, cols, labels, pts) of the traversable cells (component label > 0 in
        `comps`) of the lattice of rows and columns that are multiples of `stride` whose
        centres lie at [min_range_m, max_range_m] from world `xy` and are visible from it
        (within the free range of both fan rays bracketing each, `visible_points`), raster
        order; `pts` (N, 2) float32 their centres (u, v); then (rows, cols, labels) of all
        those cells, visible or not. Cached per origin (a subgoal walk tries many targets
        from one station, each only cutting the visible set)."""
        uv = self.xy_to_uv(xy)[0]
        key = (round(float(uv[0]), 6), round(float(uv[1]), 6), float(max_range_m),
               float(min_range_m), int(stride), id(comps))
        hit = self._discs.get(key)
        if hit is not None:
            return hit
        res = self.grid.resolution
        rc, rmin = max_range_m / res, min_range_m / res
        cw = comps.window
        j0, j1, i0, i1 = _disc_window(self.window, uv, rc)
        j0, j1, i0, i1 = max(j0, cw[0]), min(j1, cw[1]), max(i0, cw[2]), min(i1, cw[3])
        st = int(stride)
        lr = np.arange(j0 + (-j0) % st, j1, st)
        lc = np.arange(i0 + (-i0) % st, i1, st)
        lab = comps.labels[lr[0] - cw[0]:j1 - cw[0]:st, lc[0] - cw[2]:i1 - cw[2]:st] \
            if lr.size and lc.size else np.zeros((0, 0), np.int32)
        # rows within range: column spans from the half-chords (no per-cell distance yet)
        cu, cv = lc + 0.5, lr + 0.5                    # lattice centres per column / row
        with np.errstate(invalid='ignore'):
            half = np.sqrt(rc * rc - (cv - uv[1]) ** 2)
        ok = lab > 0
        ok &= (cu[None, :] >= uv[0] - half[:, None]) & (cu[None, :] <= uv[0] + half[:, None])
        flat = np.flatnonzero(ok)
        rr = flat // lab.shape[1]
        cc = flat - rr * lab.shape[1]
        # per-cell values gathered from per-row / per-column ones (the same numbers)
        d = np.hypot(np.take(cu - uv[0], cc), np.take(cv - uv[1], rr))
        keep = (d >= rmin) & (d <= rc)
        rr, cc, d = select(keep, rr, cc, d)
        rows, cols = np.take(lr, rr), np.take(lc, cc)
        labels = lab[rr, cc]
        pts = np.empty((rows.size, 2), np.float32)
        np.take(lc.astype(np.float32) + np.float32(0.5), cc, out=pts[:, 0])
        np.take(lr.astype(np.float32) + np.float32(0.5), rr, out=pts[:, 1])
        vis = self.visible_points(xy, max_range_m, pts, d.astype(np.float32))
        if len(self._discs) > 32:
            self._discs.clear()
        self._discs[key] = out = select(vis, rows, cols, labels, pts) + ((rows, cols, labels),)
        return out

    def visibility_field(self, xy, max_range_m: float, min_range_m: float = 0.0) -> np.ndarray:
        """(h, w) bool mask of the cells whose centres are visible from world `xy` at a
        distance in [min_range_m, max_range_m]."""
        out = np.zeros(self.grid.shape, dtype=bool)
        o = self.xy_to_uv(xy)[0]
        rc = max_range_m / self.grid.resolution
        j0, j1, i0, i1 = _disc_window(self.window, o, rc)
        if j1 <= j0 or i1 <= i0:
            return out
        jj, ii = np.mgrid[j0:j1, i0:i1]
        pts = np.stack([ii.ravel() + 0.5, jj.ravel() + 0.5], axis=1)
        d = np.hypot(pts[:, 0] - o[0], pts[:, 1] - o[1])
        ok = (d <= rc) & (d >= min_range_m / self.grid.resolution)
        ok[ok] = self.visible_points(xy, max_range_m, pts[ok], d[ok])
        out[j0:j1, i0:i1] = ok.reshape(j1 - j0, i1 - i0)
        return out


def _disc_window(window, o_uv, radius_cells):
    """Intersection of `window` (j0, j1, i0, i1) with the bounding box of a disc."""
    j0, j1, i0, i1 = window
    return (max(j0, int(math.floor(o_uv[1] - radius_cells))),
            min(j1, int(math.ceil(o_uv[1] + radius_cells)) + 1),
            max(i0, int(math.floor(o_uv[0] - radius_cells))),
            min(i1, int(math.ceil(o_uv[0] + radius_cells)) + 1))


def sight_map(analysis: MapAnalysis, params: VisibilityParams | None = None,
              need=None) -> SightMap:
    """A cached `SightMap` of `analysis` for the blocking rule in `params` whose window
    contains `need` ((j0, j1, i0, i1); None: the whole known area)."""
    params = params or VisibilityParams()
    bound = sight_bound(analysis, params.unknown_blocks_sight)
    need = bound if need is None else need
    kind = ('sight', params.unknown_blocks_sight, params.ray_spacing_cells,
            params.sight_margin_cells)
    return windowed(analysis, kind, need, bound, lambda win: SightMap(
        analysis, params.unknown_blocks_sight, params.ray_spacing_cells, win,
        params.sight_margin_cells))


def pair_window(analysis: MapAnalysis, xy, params: VisibilityParams):
    """The window that sight between the points `xy` (N, 2) and everything within
    max_range_m of them needs."""
    g = analysis.grid
    return window_around(world_to_uv(g, xy), params.max_range_m / g.resolution + 2,
                         sight_bound(analysis, params.unknown_blocks_sight))


def line_of_sight(analysis: MapAnalysis, a_xy, b_xy,
                  unknown_blocks_sight: bool = True) -> np.ndarray:
    """(M,) bool line of sight between world points on the current map (see SightMap)."""
    vis = VisibilityParams(unknown_blocks_sight=unknown_blocks_sight)
    pts = np.concatenate([np.asarray(a_xy, float).reshape(-1, 2),
                          np.asarray(b_xy, float).reshape(-1, 2)])
    g = analysis.grid
    u, v = g.world_to_cell_float(pts[:, 0], pts[:, 1])
    need = window_around(np.stack([u, v], axis=1), 2,
                         sight_bound(analysis, unknown_blocks_sight))
    return sight_map(analysis, vis, need).line_of_sight(a_xy, b_xy)


def visibility_field(analysis: MapAnalysis, xy, max_range_m: float, min_range_m: float = 0.0,
                     unknown_blocks_sight: bool = True) -> np.ndarray:
    """(h, w) bool mask of cells visible from world `xy` within [min_range_m, max_range_m]."""
    xy = check_xy('xy', xy)
    if not (math.isfinite(max_range_m) and max_range_m > 0):
        raise PlanningError('max_range_m', max_range_m, 'must be finite and > 0')
    vis = VisibilityParams(max_range_m=max_range_m, unknown_blocks_sight=unknown_blocks_sight)
    return sight_map(analysis, vis, pair_window(analysis, [xy], vis)).visibility_field(
        xy, max_range_m, min_range_m)


# -- the AND region --------------------------------------------------------------------------
@dataclass(frozen=True)
class AndRegion:
    """Cells from which a child sees both parent stations (paper Section IV-B).

    `rows`, `cols`: full-grid indices of the region's cells; `labels`: their traversable
    component label (a child can reach a cell iff its own label matches); `window`:
    (j0, j1, i0, i1) of the full grid that was searched; `shape`: the full grid's shape.
    `parent_xy` / `target_xy`: the two stations (m). `stages_ms`: time per stage.
    `grid_geometry`: (resolution, origin_x, origin_y, origin_yaw) for `xy`. `stride`: the
    region holds the cells of the lattice of rows and columns that are multiples of it
    (1: every cell), plus the cells of the points it was asked to include.
    """

    shape: tuple[int, int]
    window: tuple[int, int, int, int]
    rows: np.ndarray
    cols: np.ndarray
    labels: np.ndarray
    parent_xy: np.ndarray
    target_xy: np.ndarray
    reason: str = ''
    stages_ms: dict = field(default_factory=dict)
    grid_geometry: tuple = (0.1, 0.0, 0.0, 0.0)
    stride: int = 1

    @property
    def count(self) -> int:
        return int(self.rows.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.count == 0

    @cached_property
    def xy(self) -> np.ndarray:
        """(K, 2) world coordinates (m) of the cell centres."""
        return self.xy_of(np.arange(self.count))

    def xy_of(self, idx) -> np.ndarray:
        """(len(idx), 2) world centres (m) of the cells `idx`."""
        return _cells_to_xy(self.grid_geometry, self.rows[idx], self.cols[idx])

    @cached_property
    def index_image(self) -> np.ndarray:
        """Window-shaped int64 image: index of each cell in `rows`/`cols`, -1 elsewhere."""
        j0, j1, i0, i1 = self.window
        img = np.full((j1 - j0, i1 - i0), -1, dtype=np.int64)
        img[self.rows - j0, self.cols - i0] = np.arange(self.count)
        return img

    def near(self, row: int, col: int, radius_cells: int) -> np.ndarray:
        """Indices of the region's cells in the square of half-side `radius_cells` around
        cell (row, col), in raster order (row, then column; `index_image`'s order), found
        by comparing the cells' rows and columns (no window-sized image per region)."""
        r = int(radius_cells)
        rows, cols = self.rows, self.cols
        sel = np.flatnonzero((rows >= row - r) & (rows <= row + r) &
                             (cols >= col - r) & (cols <= col + r))
        if sel.size < 2:
            return sel
        # the lattice cells come in raster order, the included cells after them: sort (the
        # cells are distinct, so the order is unique)
        j0, _, i0, i1 = self.window
        key = (rows[sel] - j0) * (i1 - i0 + 1) + (cols[sel] - i0)
        if np.all(key[1:] > key[:-1]):
            return sel
        return sel[np.argsort(key, kind='stable')]

    @cached_property
    def mask(self) -> np.ndarray:
        """(h, w) bool mask of the region."""
        m = np.zeros(self.shape, dtype=bool)
        m[self.rows, self.cols] = True
        return m

    def for_label(self, label: int) -> np.ndarray:
        """(K,) bool: cells reachable by a robot in traversable component `label`."""
        if label <= 0:
            return np.zeros(self.count, dtype=bool)
        return self.labels == label


def and_region(analysis: MapAnalysis, parent_xy, target_xy,
               params: VisibilityParams | None = None, reach_from_xy=None) -> AndRegion:
    """The AND region between the parent's current station `parent_xy` and its next station
    `target_xy` (world metres): traversable cells (known free, clearance >= robot radius)
    visible from both, at a distance in [min_range_m, max_range_m] from both. With
    `reach_from_xy` ((N, 2) robot positions) only cells reachable through traversable space
    from at least one of them are kept."""
    params = params or VisibilityParams()
    p = check_xy('parent_xy', parent_xy)
    t = check_xy('target_xy', target_xy)
    sight = sight_map(analysis, params, pair_window(analysis, [p, t], params))
    comps = components(analysis)
    reach = None
    if reach_from_xy is not None:
        pts = check_xy_array('reach_from_xy', reach_from_xy)
        reach = sorted({comps.label_at(analysis, q) for q in pts} - {0})
    return _and_region(sight, comps, p, t, params, reach)


def _geometry(grid) -> tuple:
    return (grid.resolution, grid.origin_x, grid.origin_y, grid.origin_yaw)


def _cells_to_xy(geom, rows, cols) -> np.ndarray:
    """(K, 2) world centres of cells (rows, cols) for geometry (res, ox, oy, yaw)."""
    res, ox, oy, yaw = geom
    u = (np.asarray(cols, dtype=float) + 0.5) * res
    v = (np.asarray(rows, dtype=float) + 0.5) * res
    if yaw != 0.0:
        c, s = math.cos(yaw), math.sin(yaw)
        u, v = c * u - s * v, s * u + c * v
    return np.stack([u + ox, v + oy], axis=1)


def _empty_region(sight: SightMap, p, t, reason, stages):
    z = np.zeros(0, dtype=np.int64)
    return AndRegion(shape=sight.grid.shape, window=(0, 0, 0, 0), rows=z, cols=z,
                     labels=np.zeros(0, np.int32), parent_xy=p, target_xy=t, reason=reason,
                     stages_ms=stages, grid_geometry=_geometry(sight.grid))


def _label_ok(lab: np.ndarray, reach_labels) -> np.ndarray:
    """Cells whose traversable component label is any (None) or one of `reach_labels`."""
    if reach_labels is None:
        return lab > 0
    if len(reach_labels) == 1:
        return lab == reach_labels[0]
    return np.isin(lab, reach_labels)


def check_blocked_lines(name: str, lines) -> np.ndarray:
    """(M, 2, 2) float array of sight lines found blocked, each (station xy, child xy) in
    metres; None or empty -> (0, 2, 2). Raises PlanningError naming `name`."""
    if lines is None:
        return np.zeros((0, 2, 2))
    try:
        a = np.asarray(lines, dtype=float)
    except (TypeError, ValueError):
        raise PlanningError(name, lines, 'must be an (M, 2, 2) array of numbers') from None
    if a.size == 0:
        return np.zeros((0, 2, 2))
    if a.ndim != 3 or a.shape[1:] != (2, 2):
        raise PlanningError(name, list(a.shape), 'must have shape (M, 2, 2): (station xy, '
                            'child xy) per line')
    if not np.all(np.isfinite(a)):
        k = int(np.flatnonzero(~np.isfinite(a).all(axis=(1, 2)))[0])
        raise PlanningError(f'{name}[{k}]', a[k].tolist(), 'must be finite')
    return a


def blocked_by_lines(xy: np.ndarray, p, t, lines: np.ndarray, radius_m: float) -> np.ndarray:
    """(K,) bool: the points `xy` (K, 2) that a sight line found blocked rules out for the
    stations p and t. A line (S, C) applies when S lies within `radius_m` of p or t: the
    instrument at S did not see a child at C, so something the map lacks stands between
    them. Ruled out: the points within `radius_m` of the ray S -> C from C - radius_m
    along it outwards (the obstruction hides what lies behind it in that direction; its
    distance is not known)."""
    out = np.zeros(xy.shape[0], dtype=bool)
    if lines.shape[0] == 0 or xy.shape[0] == 0:
        return out
    st, ch = lines[:, 0], lines[:, 1]
    near = (np.hypot(*(st - p).T) <= radius_m) | (np.hypot(*(st - t).T) <= radius_m)
    for s, c in zip(st[near], ch[near]):
        d = c - s
        n = float(np.hypot(*d))
        if n < 1e-9:
            continue
        d = d / n
        rel = xy - s
        along = rel @ d
        perp = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
        out |= (along >= n - radius_m) & (perp <= radius_m)
    return out


def _and_region(sight: SightMap, comps: Components, p, t, params: VisibilityParams,
                reach_labels=None, stride: int = 1, include_xy=None,
                blocked=None, blocked_radius_m: float = 0.5) -> AndRegion:
    """The AND region (see `and_region`) on the lattice of cells whose row and column are
    multiples of `stride` (1: every cell), plus the cells of the points `include_xy`
    ((N, 2) m, e.g. the children) that qualify. `blocked`: (M, 2, 2) sight lines found
    blocked (`blocked_by_lines`), whose cells are left out."""
    t0 = time.perf_counter()
    stages = {}
    g = sight.grid
    res = g.resolution
    rmax = params.max_range_m / res
    rmin = params.min_range_m / res
    uv = sight.xy_to_uv(np.stack([p, t]))
    po, to = uv[0], uv[1]
    if not (g.in_bounds(int(math.floor(po[0])), int(math.floor(po[1])))):
        raise PlanningError('parent_xy', p.tolist(), 'lies outside the grid')
    if not (g.in_bounds(int(math.floor(to[0])), int(math.floor(to[1])))):
        raise PlanningError('target_xy', t.tolist(), 'lies outside the grid')
    if reach_labels is not None and len(reach_labels) == 0:
        return _empty_region(sight, p, t, 'no robot stands in a traversable component',
                             {'and_region_ms': ms_since(t0)})
    sep = float(np.hypot(*(po - to)))
    if sep > 2.0 * rmax:
        return _empty_region(sight, p, t, f'stations {sep * res:.1f} m apart, more than '
                             f'twice max_range_m', {'and_region_ms': ms_since(t0)})
    # window: both discs' bounding boxes inside the known area (and the components' window)
    win = _disc_window(sight.window, po, rmax)
    win = _disc_window(win, to, rmax)
    cw = comps.window
    win = (max(win[0], cw[0]), min(win[1], cw[1]), max(win[2], cw[2]), min(win[3], cw[3]))
    j0, j1, i0, i1 = win
    if j1 <= j0 or i1 <= i0:
        return _empty_region(sight, p, t, 'no known cell within range of both stations',
                             {'and_region_ms': ms_since(t0)})
    # the lens of the two discs, row by row: column spans from the half-chords, which
    # also trims the window to the rows the lens covers
    cv = np.arange(j0, j1, dtype=float) + 0.5
    with np.errstate(invalid='ignore'):
        hp = np.sqrt(rmax * rmax - (cv - po[1]) ** 2)
        ht = np.sqrt(rmax * rmax - (cv - to[1]) ** 2)
    lo = np.maximum(po[0] - hp, to[0] - ht) - 0.5       # cell centre u = i + 0.5
    hi = np.minimum(po[0] + hp, to[0] + ht) - 0.5
    row_ok = np.flatnonzero(np.isfinite(lo) & np.isfinite(hi) & (hi >= lo))
    if row_ok.size == 0:
        stages['and_region_ms'] = ms_since(t0)
        return _empty_region(sight, p, t, 'no known cell within range of both stations',
                             stages)
    j0, j1 = j0 + int(row_ok[0]), j0 + int(row_ok[-1]) + 1
    lo, hi = lo[row_ok[0]:row_ok[-1] + 1], hi[row_ok[0]:row_ok[-1] + 1]
    i0 = max(i0, int(math.floor(np.nanmin(lo))))
    i1 = min(i1, int(math.ceil(np.nanmax(hi))) + 1)
    win = (j0, j1, i0, i1)
    st = max(1, int(stride))
    if sight._caster is None:
        _ = sight.caster
        stages['sight_caster_ms'] = sight.build_ms
    # the station P's visible lattice cells (traversable, within its range, P's sight
    # tested once per station and cached), cut to T's range and the children's components
    t1 = time.perf_counter()
    rows, cols, labels, pts, every = sight.disc_cells(comps, p, params.max_range_m,
                                                      params.min_range_m, st)
    stages['fan_parent_ms'] = ms_since(t1)

    def in_range(rows, cols, labels):
        d2 = (cols + 0.5 - to[0]) ** 2 + (rows + 0.5 - to[1]) ** 2
        ok = (d2 <= rmax * rmax) & (d2 >= rmin * rmin) & _label_ok(labels, reach_labels)
        ok &= (rows >= j0) & (rows < j1) & (cols >= i0) & (cols < i1)  # float ties, rim
        return ok

    # P's cells are in raster order: only the rows of the lens window can be in range
    a0, a1 = np.searchsorted(rows, [j0, j1])
    rows, cols, labels, pts = rows[a0:a1], cols[a0:a1], labels[a0:a1], pts[a0:a1]
    ok = in_range(rows, cols, labels)
    rows, cols, labels, pts = select(ok, rows, cols, labels, pts)
    any_in_range = rows.size > 0
    if include_xy is not None and st > 1:
        # cells of these points (robots standing there) tested one by one, off the lattice
        q = sight.xy_to_uv(include_xy)
        qi, qj = np.floor(q[:, 0]).astype(np.int64), np.floor(q[:, 1]).astype(np.int64)
        ok = (qj >= j0) & (qj < j1) & (qi >= i0) & (qi < i1) & ((qj % st != 0) | (qi % st != 0))
        qi, qj = qi[ok], qj[ok]
        ql = comps.labels[qj - cw[0], qi - cw[2]]
        cu, cv = qi + 0.5, qj + 0.5
        dp2 = (cu - po[0]) ** 2 + (cv - po[1]) ** 2
        dt2 = (cu - to[0]) ** 2 + (cv - to[1]) ** 2
        ok = _label_ok(ql, reach_labels) & (dp2 <= rmax * rmax) & (dt2 <= rmax * rmax) & \
            (dp2 >= rmin * rmin) & (dt2 >= rmin * rmin)
        if ok.any():
            any_in_range = True
            key = unique_ints(qj[ok] * (i1 + 1) + qi[ok])
            qr, qc = key // (i1 + 1), key % (i1 + 1)
            qpts = np.stack([qc + 0.5, qr + 0.5], axis=1).astype(np.float32)
            vis = sight.visible_points(p, params.max_range_m, qpts)
            rows = np.concatenate([rows, qr[vis]])
            cols = np.concatenate([cols, qc[vis]])
            labels = np.concatenate([labels, comps.labels[qr[vis] - cw[0], qc[vis] - cw[2]]])
            pts = np.concatenate([pts, qpts[vis]])
    stages['and_candidates_ms'] = ms_since(t0)
    if rows.size == 0 and not (any_in_range or in_range(*every).any()):
        stages['and_region_ms'] = ms_since(t0)
        return _empty_region(sight, p, t, 'no traversable cell within the working distance '
                             'of both stations', stages)
    t1 = time.perf_counter()
    ok = sight.visible_points(t, params.max_range_m, pts)
    stages['fan_target_ms'] = ms_since(t1)
    rows, cols, labels = select(ok, rows, cols, labels)
    reason = '' if rows.size else 'no traversable cell in range is visible from both stations'
    if blocked is not None and blocked.shape[0] and rows.size:
        gone = blocked_by_lines(_cells_to_xy(_geometry(g), rows, cols), p, t, blocked,
                                blocked_radius_m)
        if gone.any():
            rows, cols, labels = select(~gone, rows, cols, labels)
            stages['blocked_cells'] = float(gone.sum())
            if not rows.size:
                reason = ('every traversable cell visible from both stations lies behind a '
                          'sight line the total station found blocked')
    stages['and_region_ms'] = ms_since(t0)
    return AndRegion(shape=g.shape, window=win, rows=rows, cols=cols, labels=labels,
                     parent_xy=p, target_xy=t, reason=reason, stages_ms=stages,
                     grid_geometry=_geometry(g), stride=st)
