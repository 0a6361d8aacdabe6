"""2D ray casting on a grid, vectorised over origins x rays x steps.

One mechanism serves every "what can be seen from here" question of the project: the
expected new area S (unknown treated as free), robot-to-robot line of sight and the AND region
(unknown blocking), and the mapper's free-space carving. A polar sweep: from each origin, `n_rays`
rays at equal angles are cast with Open3D's RaycastingScene against the vertical faces between
blocked and free cells (the grid edge is a wall), capped at the range limit; a cell is then visible when its centre lies no farther than the free range of the ray
whose angle is nearest to it.

Coordinates are continuous cell coordinates (u, v) = (column, row) with cell (i, j) spanning
[i, i+1) x [j, j+1); ranges are in cells unless a name says `_m`. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi


def rays_for_range(max_range_cells: float, spacing_cells: float = 0.7) -> int:
    """Rays needed so that neighbouring rays are at most `spacing_cells` apart at full range."""
    return int(max(16, np.ceil(TWO_PI * max_range_cells / spacing_cells)))


def wall_faces(blocked: np.ndarray):
    """Vertices (V, 3) and triangles (T, 3) of the vertical faces between blocked and free cells
    of `blocked`, in cell units, z in [0, 1]. The grid's outer edge is a wall too."""
    b = np.pad(np.asarray(blocked, dtype=bool), 1, constant_values=True)
    # faces across columns: between b[:, i] and b[:, i+1] -> at u = i (in unpadded coords)
    vj, vi = np.nonzero(b[1:-1, :-1] != b[1:-1, 1:])          # vertical edges x = vi
    hj, hi = np.nonzero(b[:-1, 1:-1] != b[1:, 1:-1])          # horizontal edges y = hj
    # segment endpoints (u0, v0) -> (u1, v1)
    seg = np.concatenate([
        np.stack([vi, vj, vi, vj + 1], axis=1),
        np.stack([hi, hj, hi + 1, hj], axis=1)]).astype(np.float32)
    n = seg.shape[0]
    verts = np.empty((n, 4, 3), dtype=np.float32)
    verts[:, 0] = np.stack([seg[:, 0], seg[:, 1], np.zeros(n, np.float32)], axis=1)
    verts[:, 1] = np.stack([seg[:, 2], seg[:, 3], np.zeros(n, np.float32)], axis=1)
    verts[:, 2] = np.stack([seg[:, 2], seg[:, 3], np.ones(n, np.float32)], axis=1)
    verts[:, 3] = np.stack([seg[:, 0], seg[:, 1], np.ones(n, np.float32)], axis=1)
    base = (np.arange(n, dtype=np.uint32) * 4)[:, None]
    tris = np.concatenate([base + np.array([0, 1, 2], np.uint32),
                           base + np.array([0, 2, 3], np.uint32)])
    return verts.reshape(-1, 3), tris


class GridRayCaster:
    """Open3D `RaycastingScene` over the wall faces of a blocked-cell mask: one scene per mask,
    any number of casts. Rays run in the plane z = 0.5 (cell units)."""

    def __init__(self, blocked: np.ndarray):
        import open3d as o3d  # heavy import, only where ray casting is used

        self.blocked = np.asarray(blocked, dtype=bool)
        verts, tris = wall_faces(self.blocked)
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
        t = self._scene.cast_rays(self._o3d.core.Tensor(rays))['t_hit'].numpy()
        t = np.minimum(t, np.float32(max_range_cells)).astype(float)
        h, w = self.blocked.shape
        iu = np.floor(o[:, 0]).astype(np.int64)
        iv = np.floor(o[:, 1]).astype(np.int64)
        inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        bad = ~inside
        bad[inside] = self.blocked[iv[inside], iu[inside]]
        t[bad] = 0.0
        return t

    def cast_fans(self, origins_uv, n_rays: int, max_range_cells: float) -> np.ndarray:
        """(K, n_rays) free ranges of full 360-degree fans; ray r at angle 2*pi*r/n_rays."""
        o = np.atleast_2d(np.asarray(origins_uv, dtype=float))
        ang = np.arange(n_rays) * (TWO_PI / n_rays)
        dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        k = o.shape[0]
        t = self.cast(np.repeat(o, n_rays, axis=0), np.tile(dirs, (k, 1)), max_range_cells)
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


def visible_cells(shape, origin_uv, ranges: np.ndarray, max_range_cells: float,
                  include_hit: bool = True) -> VisibleCells:
    """Cells whose centres are visible from `origin_uv` given one origin's `ranges` (n_rays,)
    from `cast_rays`. With `include_hit`, the blocked cell that stops a ray counts as seen
    (half a cell of slack), as a wall face seen by a scanner does."""
    n_rays = ranges.shape[0]
    i0, i1, j0, j1 = _window(shape, origin_uv, max_range_cells)
    jj, ii = np.mgrid[j0:j1, i0:i1]
    du = ii + 0.5 - origin_uv[0]
    dv = jj + 0.5 - origin_uv[1]
    dist = np.hypot(du, dv)
    bins = np.rint(np.arctan2(dv, du) * (n_rays / TWO_PI)).astype(np.int64) % n_rays
    limit = ranges[bins] + (0.501 if include_hit else 0.0)
    ok = (dist <= limit) & (dist <= max_range_cells)
    return VisibleCells(rows=jj[ok], cols=ii[ok], dist_cells=dist[ok])


def visibility_mask(blocked: np.ndarray, origin_uv, max_range_cells: float,
                    n_rays: int | None = None, include_hit: bool = True) -> np.ndarray:
    """Boolean (h, w) mask of cells visible from one origin (convenience wrapper)."""
    n_rays = n_rays or rays_for_range(max_range_cells)
    r = cast_rays(blocked, [origin_uv], n_rays, max_range_cells)[0]
    return visible_cells(blocked.shape, origin_uv, r, max_range_cells, include_hit).mask(
        blocked.shape)


def segment_clear(blocked: np.ndarray, a_uv, b_uv) -> np.ndarray:
    """Line of sight between point pairs on `blocked` (see GridRayCaster.segments_clear)."""
    return GridRayCaster(blocked).segments_clear(a_uv, b_uv)
