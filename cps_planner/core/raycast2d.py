"""2D ray casting on a grid, vectorised over origins x rays.

One mechanism serves every "what can be seen from here" question of the project: the
expected new area S (unknown treated as free), robot-to-robot line of sight and the AND region
(unknown blocking), exact segment checks through traversable space, and the mapper's
free-space carving. A polar sweep: from each origin, `n_rays` rays at equal angles are cast
with Open3D's RaycastingScene against the vertical faces between blocked and free cells (the
grid edge is a wall), capped at the range limit; a cell is then visible when its centre lies
no farther than the free range of the ray whose angle is nearest to it.

The faces are merged: every straight run of collinear unit cell edges becomes one quad
(`wall_segments`), the same surfaces with 2-8x fewer triangles, so the scene's BVH (built on
the first cast, the largest part of a single planning query) is that much cheaper; the
ranges equal the unit-face scene's to float precision (`merge_faces=False` keeps one quad
per cell edge, for comparison).

Coordinates are continuous cell coordinates (u, v) = (column, row) with cell (i, j) spanning
[i, i+1) x [j, j+1); ranges are in cells unless a name says `_m`. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

TWO_PI = 2.0 * np.pi
HIT_STEP_CELLS = 1e-3   # a ray's hit cell: the cell just beyond its free range


def rays_for_range(max_range_cells: float, spacing_cells: float = 0.7) -> int:
    """Rays needed so that neighbouring rays are at most `spacing_cells` apart at full range."""
    return int(max(16, np.ceil(TWO_PI * max_range_cells / spacing_cells)))


def _rows_cols(flat: np.ndarray, w: int):
    """(rows, cols) of flat indices into rows of width `w` (`np.divmod` as a floor division
    and a product, half its cost)."""
    rows = flat // w
    return rows, flat - rows * w


def _runs(m: np.ndarray, axis: int, scratch: np.ndarray | None = None):
    """(line, start, end) of the runs of True along `axis` of the 2-D `m` (end exclusive;
    `line` indexes the other axis), sorted by line then start: each run's first and last
    cells are the True cells whose predecessor / successor along the axis is False (sparse
    masks, no transposed copy). `scratch`: a flat bool buffer of at least m.size cells,
    used for both the first- and the last-cell masks (fresh arrays cost page faults)."""
    buf = np.empty(m.size, bool) if scratch is None else scratch
    t = buf[:m.size].reshape(m.shape)
    if axis == 1:                       # a > b on booleans: a and not b, in one pass
        t[:, 0] = m[:, 0]
        np.greater(m[:, 1:], m[:, :-1], out=t[:, 1:])
        fj, fi = _rows_cols(np.flatnonzero(t), m.shape[1])
        t[:, -1] = m[:, -1]
        np.greater(m[:, :-1], m[:, 1:], out=t[:, :-1])
        lj, li = _rows_cols(np.flatnonzero(t), m.shape[1])
        # raster order pairs each row's k-th first cell with its k-th last
        return fj, fi, li + 1
    t[0] = m[0]
    np.greater(m[1:], m[:-1], out=t[1:])
    fj, fi = _rows_cols(np.flatnonzero(t), m.shape[1])
    t[-1] = m[-1]
    np.greater(m[:-1], m[1:], out=t[:-1])
    lj, li = _rows_cols(np.flatnonzero(t), m.shape[1])
    o1, o2 = np.lexsort((fj, fi)), np.lexsort((lj, li))
    return fi[o1], fj[o1], lj[o2] + 1


def wall_segments(blocked: np.ndarray, merge: bool = True) -> np.ndarray:
    """(S, 4) float32 segments (u0, v0, u1, v1) of the boundary between blocked and free
    cells of `blocked` (the grid edge is a wall): one per straight run of collinear unit
    edges, or with `merge=False` one per unit edge. Axis-aligned, in cell units."""
    b = np.pad(np.asarray(blocked, dtype=bool), 1, constant_values=True)
    ve = b[1:-1, :-1] != b[1:-1, 1:]     # (h, w+1): edge at u = i, rows v .. v+1
    he = b[:-1, 1:-1] != b[1:, 1:-1]     # (h+1, w): edge at v = j, columns u .. u+1
    if merge:
        scratch = b.ravel()[:max(ve.size, he.size)]   # b is not needed any more
        vu, vs, vend = _runs(ve, 0, scratch)   # runs along v on line u
        hv, hs, hend = _runs(he, 1, scratch)   # runs along u on line v
    else:
        vs, vu = np.divmod(np.flatnonzero(ve), ve.shape[1])
        vend = vs + 1
        hv, hs = np.divmod(np.flatnonzero(he), he.shape[1])
        hend = hs + 1
    return np.concatenate([np.stack([vu, vs, vu, vend], axis=1),
                           np.stack([hs, hv, hend, hv], axis=1)]).astype(np.float32)


def wall_faces(blocked: np.ndarray, merge: bool = True):
    """Vertices (V, 3) float32 and triangles (T, 3) uint32 of the vertical faces (z in
    [0, 1], cell units) over `wall_segments(blocked, merge)`: two triangles per segment."""
    seg = wall_segments(blocked, merge)
    n = seg.shape[0]
    verts = np.zeros((n, 4, 3), dtype=np.float32)
    verts[:, 0, :2] = seg[:, 0:2]
    verts[:, 1, :2] = seg[:, 2:4]
    verts[:, 2, :2] = seg[:, 2:4]
    verts[:, 3, :2] = seg[:, 0:2]
    verts[:, 2:, 2] = 1.0
    base = (np.arange(n, dtype=np.uint32) * 4)[:, None]
    tris = np.concatenate([base + np.array([0, 1, 2], np.uint32),
                           base + np.array([0, 2, 3], np.uint32)])
    return verts.reshape(-1, 3), tris


@lru_cache(maxsize=32)
def _fan_directions(n_rays: int) -> np.ndarray:
    ang = np.arange(n_rays) * (TWO_PI / n_rays)
    out = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    out.flags.writeable = False
    return out


def fan_directions(n_rays: int) -> np.ndarray:
    """(n_rays, 2) unit directions, ray r at angle 2*pi*r/n_rays (counter-clockwise from +u);
    read-only (cached per ray count)."""
    return _fan_directions(int(n_rays))


class GridRayCaster:
    """Open3D `RaycastingScene` over the wall faces of a blocked-cell mask: one scene per mask,
    any number of casts. Rays run in the plane z = 0.5 (cell units). `merge_faces` (default)
    merges collinear faces (same ranges, fewer triangles); `n_triangles` says how many."""

    def __init__(self, blocked: np.ndarray, merge_faces: bool = True):
        import open3d as o3d  # heavy import, only where ray casting is used

        self.blocked = np.asarray(blocked, dtype=bool)
        verts, tris = wall_faces(self.blocked, merge_faces)
        self.n_triangles = int(tris.shape[0])
        self._scene = o3d.t.geometry.RaycastingScene()
        if tris.shape[0]:
            self._scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
        self._o3d = o3d

    def cast(self, origins_uv, directions_uv, max_range_cells: float) -> np.ndarray:
        """Free distance (cells) from each origin along each unit direction, capped.
        origins (M, 2), directions (M, 2). An origin inside a blocked cell or off the grid
        gets 0."""
        o = np.asarray(origins_uv, dtype=np.float32).reshape(-1, 2)
        d = np.asarray(directions_uv, dtype=np.float32).reshape(-1, 2)
        rays = np.empty((o.shape[0], 6), dtype=np.float32)
        rays[:, 0:2] = o
        rays[:, 2] = 0.5
        rays[:, 3:5] = d
        rays[:, 5] = 0.0
        return self._finish(self._cast(rays), o, max_range_cells)

    def _cast(self, rays: np.ndarray) -> np.ndarray:
        if rays.shape[0] == 0:
            return np.zeros(0, np.float32)
        return self._scene.cast_rays(self._o3d.core.Tensor(rays))['t_hit'].numpy()

    def _finish(self, t, o, max_range_cells):
        """Cap at the range and zero the rays of origins in blocked cells or off the grid."""
        t = np.minimum(t, np.float32(max_range_cells)).astype(float)
        h, w = self.blocked.shape
        iu = np.floor(o[:, 0]).astype(np.int64)
        iv = np.floor(o[:, 1]).astype(np.int64)
        inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        bad = ~inside
        bad[inside] = self.blocked[iv[inside], iu[inside]]
        if t.shape[0] == o.shape[0]:
            t[bad] = 0.0
        else:                                  # fans: (K * n) rays of K origins
            t.reshape(o.shape[0], -1)[bad] = 0.0
        return t

    def cast_fans(self, origins_uv, n_rays: int, max_range_cells: float) -> np.ndarray:
        """(K, n_rays) free ranges of full 360-degree fans; ray r at angle 2*pi*r/n_rays."""
        o = np.asarray(origins_uv, dtype=np.float32).reshape(-1, 2)
        d = fan_directions(n_rays).astype(np.float32)
        k = o.shape[0]
        rays = np.zeros((k, n_rays, 6), np.float32)
        rays[:, :, 0:2] = o[:, None, :]
        rays[:, :, 2] = 0.5
        rays[:, :, 3:5] = d[None]
        t = self._finish(self._cast(rays.reshape(-1, 6)), o, max_range_cells)
        return t.reshape(k, n_rays)

    def segments_clear(self, a_uv, b_uv) -> np.ndarray:
        """Line of sight between point pairs: (M,) bool, True when nothing blocks a -> b.
        Points in blocked cells (a robot at a wall) see nothing."""
        a = np.atleast_2d(np.asarray(a_uv, dtype=float))
        b = np.atleast_2d(np.asarray(b_uv, dtype=float))
        a, b = np.broadcast_arrays(a, b)
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        safe = np.where(length > 0, length, 1.0)
        t = self.cast(a, d / safe[:, None], float(length.max(initial=0.0)) + 1.0)
        ok = t >= length - 1e-4
        ok[length == 0] = True
        return ok


def cast_rays(blocked: np.ndarray, origins_uv, n_rays: int,
              max_range_cells: float) -> np.ndarray:
    """Free range along each ray: (K, n_rays) distances in cells from each origin to the first
    blocked cell's face, capped at `max_range_cells`. Leaving the grid counts as blocked.
    Ray r points at angle 2*pi*r/n_rays (counter-clockwise from +u)."""
    return GridRayCaster(blocked).cast_fans(origins_uv, n_rays, max_range_cells)


@dataclass(frozen=True)
class VisibleCells:
    """Cells seen from one origin: flat row/column indices and their distance in cells."""

    rows: np.ndarray
    cols: np.ndarray
    dist_cells: np.ndarray

    def mask(self, shape) -> np.ndarray:
        m = np.zeros(shape, dtype=bool)
        m[self.rows, self.cols] = True
        return m


def _window(shape, origin_uv, radius):
    h, w = shape
    u, v = origin_uv
    i0, i1 = max(0, int(np.floor(u - radius))), min(w, int(np.ceil(u + radius)) + 1)
    j0, j1 = max(0, int(np.floor(v - radius))), min(h, int(np.ceil(v + radius)) + 1)
    return i0, i1, j0, j1


def hit_cells(shape, origin_uv, ranges: np.ndarray, max_range_cells: float):
    """(rows, cols) of the cell each ray of one fan stops in: the cell a hair beyond its free
    range, for the rays stopped before `max_range_cells` (inside the grid only)."""
    n_rays = ranges.shape[0]
    d = fan_directions(n_rays)
    hit = np.flatnonzero(np.asarray(ranges) < max_range_cells - 1e-6)
    t = np.asarray(ranges, dtype=float)[hit] + HIT_STEP_CELLS
    hi = np.floor(origin_uv[0] + t * d[hit, 0]).astype(np.int64)
    hj = np.floor(origin_uv[1] + t * d[hit, 1]).astype(np.int64)
    ok = (hi >= 0) & (hi < shape[1]) & (hj >= 0) & (hj < shape[0])
    return hj[ok], hi[ok]


def visible_cells(shape, origin_uv, ranges: np.ndarray, max_range_cells: float,
                  include_hit: bool = True) -> VisibleCells:
    """Cells whose centres are visible from `origin_uv` given one origin's `ranges` (n_rays,)
    from `cast_rays` (ray r at angle 2*pi*r/n_rays), each once. With `include_hit`, also the
    blocked cell each ray stops in (`hit_cells`), as a scanner sees a wall face, also when
    the ray meets it at a slant."""
    n_rays = ranges.shape[0]
    i0, i1, j0, j1 = _window(shape, origin_uv, max_range_cells)
    jj, ii = np.mgrid[j0:j1, i0:i1]
    du = ii + 0.5 - origin_uv[0]
    dv = jj + 0.5 - origin_uv[1]
    dist = np.hypot(du, dv)
    bins = np.rint(np.arctan2(dv, du) * (n_rays / TWO_PI)).astype(np.int64) % n_rays
    ok = (dist <= ranges[bins]) & (dist <= max_range_cells)
    if include_hit:
        hj, hi = hit_cells(shape, origin_uv, ranges, max_range_cells)
        ok[hj - j0, hi - i0] = True
    return VisibleCells(rows=jj[ok], cols=ii[ok], dist_cells=dist[ok])


def visibility_mask(blocked: np.ndarray, origin_uv, max_range_cells: float,
                    n_rays: int | None = None, include_hit: bool = True) -> np.ndarray:
    """Boolean (h, w) mask of cells visible from one origin: `visible_cells` of a fan cast on
    the window of `blocked` within range of the origin (the same ranges as on the whole
    mask: the window's edge lies beyond the range)."""
    blocked = np.asarray(blocked, dtype=bool)
    n_rays = n_rays or rays_for_range(max_range_cells)
    i0, i1, j0, j1 = _window(blocked.shape, origin_uv, max_range_cells + 2)
    o = (float(origin_uv[0]) - i0, float(origin_uv[1]) - j0)
    sub = blocked[j0:j1, i0:i1]
    r = GridRayCaster(sub).cast_fans([o], n_rays, max_range_cells)[0]
    out = np.zeros(blocked.shape, dtype=bool)
    out[j0:j1, i0:i1] = visible_cells(sub.shape, o, r, max_range_cells, include_hit).mask(
        sub.shape)
    return out


def segment_clear(blocked: np.ndarray, a_uv, b_uv) -> np.ndarray:
    """Line of sight between point pairs on `blocked` (see GridRayCaster.segments_clear)."""
    return GridRayCaster(blocked).segments_clear(a_uv, b_uv)
