"""Expected newly scanned area S of candidate scan positions (Sec. IV-A-2, Eq. 1).

S counts the cells within the scanner's range that are visible from a candidate and unknown
now, under the paper's assumption that nothing but the obstacles measured so far exists
(unknown is see-through; known occupied cells and the grid's edge block). Visibility: fans of
rays cast with the shared `raycast2d.GridRayCaster` against the wall faces of the occupied
cells; a cell is visible when its centre
lies within the free range of the ray nearest in angle (the convention of
`raycast2d.visible_cells` with `include_hit=False`).

Counting is vectorised over candidates x cells with one precomputed disc template of
offsets, distances and ray bins, sorted by (ray bin, distance): the blocks a ray sees are a
prefix of its bin, found by one binary search per ray over running sums of the block
counts. With `stride` s > 1 the plane around each candidate is tiled by s x s blocks; a
block counts its unknown cells when its centre is visible. Stride 1 is the exact per-cell
count; stride 2 (default, half the rays) is within 1.5 % of stride 1 for S > 2000 cells
(p95 1.0 % over a 12-state default-campus exploration, same Eq. 1 target in every state)
at about half the time. Candidates far apart on a large map get separate windows
(`_groups`), so the cost follows the candidates, not the map.

Units: ranges in cells unless a name says `_m`; cells (i, j) = (column, row). No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import math

import numpy as np

from cps_planner.core.maps import MapAnalysis
from cps_planner.core.raycast2d import GridRayCaster, rays_for_range, TWO_PI, visible_cells


@dataclass(frozen=True)
class GainParams:
    range_m: float = 20.0           # scanner's maximum range
    stride: int = 2                 # block size (cells) of the count; 1 = exact per cell
    ray_spacing_cells: float = 0.7  # ray spacing at full range, per unit of stride
    n_rays: int | None = None       # rays per candidate; None: from range and spacing


@dataclass(frozen=True)
class GainResult:
    """S of each candidate plus what is needed to redraw it.

    `new_cells` (K,): unknown cells visible (block-weighted at stride > 1);
    `ranges_cells` (K, n_rays): free range of ray r at angle 2*pi*r/n_rays from each
    candidate's cell centre; `window_ij0` (i0, j0): source-grid index of the corner of the
    (first) window the ranges were cast in (origins are candidate cell centres either way).
    """

    new_cells: np.ndarray
    ranges_cells: np.ndarray
    n_rays: int
    range_cells: float
    stride: int
    window_ij0: tuple[int, int]


@lru_cache(maxsize=16)
def _template(range_cells: float, n_rays: int, stride: int):
    """Blocks of the disc around a candidate cell: anchor offsets (dj, di) of each block's
    first cell, the block centre's distance (cells) from the candidate's cell centre and its
    ray bin. Sorted by distance."""
    s = int(stride)
    c0 = (s - 1) // 2
    nb = int(math.ceil(range_cells / s)) + 1
    a = np.arange(-nb, nb + 1)
    bj, bi = np.meshgrid(a, a, indexing='ij')
    cu = s * bi + s / 2.0 - c0 - 0.5  # block centre relative to the candidate cell centre
    cv = s * bj + s / 2.0 - c0 - 0.5
    dist = np.hypot(cu, cv)
    inside = dist <= range_cells
    cu, cv, dist = cu[inside], cv[inside], dist[inside]
    bins = np.rint(np.arctan2(cv, cu) * (n_rays / TWO_PI)).astype(np.int64) % n_rays
    dj = (s * bj[inside] - c0).astype(np.int64)
    di = (s * bi[inside] - c0).astype(np.int64)
    order = np.argsort(dist, kind='stable')
    return dj[order], di[order], dist[order].astype(np.float32), bins[order].astype(np.int32)


@lru_cache(maxsize=16)
def _bin_template(range_cells: float, n_rays: int, stride: int):
    """`_template` sorted by (ray bin, distance): anchor offsets (dj, di), the search keys
    bin * 1024 + distance (exact in float64: bins < 2^20, float32 distances < 1024) and
    the first entry of each bin (n_rays + 1). Within a bin the visible blocks are a prefix
    (those no farther than the ray's free range)."""
    dj, di, dist, bins = _template(range_cells, n_rays, stride)
    if dist.size and float(dist.max()) >= 1024.0:
        raise ValueError(f'range_cells {range_cells} too large for the bin keys (< 1024)')
    order = np.lexsort((dist, bins))
    key = bins[order].astype(np.float64) * 1024.0 + dist[order].astype(np.float64)
    starts = np.searchsorted(bins[order], np.arange(n_rays + 1))
    return dj[order], di[order], key, starts


def _sums_in_place(out: np.ndarray, s: int) -> np.ndarray:
    """`out` (uint8) replaced by its s x s block sums out[j, i] = sum over [j, j+s) x
    [i, i+s) (zero beyond): s - 1 row and s - 1 column additions, the first of each
    written straight into its destination (one scratch array, no copies)."""
    ph, pw = out.shape
    if s == 1:
        return out
    tmp = np.empty_like(out)           # sums along rows of the s cells [i, i + s)
    if pw >= 2:
        np.add(out[:, :-1], out[:, 1:], out=tmp[:, :-1])
        tmp[:, -1] = out[:, -1]
    else:
        np.copyto(tmp, out)
    for dx in range(2, min(s, pw)):
        tmp[:, :pw - dx] += out[:, dx:]
    if ph >= 2:
        np.add(tmp[:-1], tmp[1:], out=out[:-1])
        out[-1] = tmp[-1]
    else:
        np.copyto(out, tmp)
    for dy in range(2, min(s, ph)):
        out[:ph - dy] += tmp[dy:]
    return out


def block_sums(mask: np.ndarray, s: int, pad=((0, 0), (0, 0))) -> np.ndarray:
    """out[j, i] = number of True cells of `mask` in [j, j+s) x [i, i+s) (zero beyond), of
    `mask` padded by `pad` ((top, bottom), (left, right)) zero cells (uint8). The sums are
    computed on the mask and the s - 1 padding rows and columns before it only (elsewhere
    in the padding they are zero), then placed into the zero padded array."""
    (t, b), (l, r) = pad
    h, w = np.shape(mask)
    et, el = min(t, s - 1), min(l, s - 1)
    part = np.zeros((h + et, w + el), np.uint8)
    part[et:, el:] = mask
    _sums_in_place(part, s)
    if (t, b, l, r) == (et, 0, el, 0):
        return part
    out = np.zeros((h + t + b, w + l + r), np.uint8)
    out[t - et:t + h, l - el:l + w] = part
    return out


def count_visible(blocked: np.ndarray, weight: np.ndarray, cells_ij, range_cells: float,
                  stride: int = 2, n_rays: int | None = None,
                  ray_spacing_cells: float = 0.7):
    """For each origin cell (K, 2) (i, j) of a window: the number of `weight` cells visible
    within `range_cells` (rays stopped by `blocked` and the window's edge).

    Cells beyond the window count nothing. Returns (counts (K,), ranges (K, n_rays), n_rays).
    """
    cells = np.asarray(cells_ij, dtype=np.int64).reshape(-1, 2)
    s = int(stride)
    if n_rays is None:
        n_rays = rays_for_range(range_cells, ray_spacing_cells * s)
    k = cells.shape[0]
    if k == 0:
        return np.zeros(0), np.zeros((0, n_rays)), n_rays
    ranges = GridRayCaster(blocked).cast_fans(cells + 0.5, n_rays, range_cells)
    dj, di, key, starts = _bin_template(float(range_cells), int(n_rays), s)
    # block sums over zero margins just wide enough for every disc: no bounds checks
    h, w = np.shape(weight)
    lo = np.maximum(0, -(cells.min(axis=0) + [di.min(), dj.min()]))
    hi = np.maximum(0, cells.max(axis=0) + [di.max(), dj.max()] + s - [w, h])
    wsum = block_sums(np.asarray(weight, dtype=bool), s, ((lo[1], hi[1]), (lo[0], hi[0])))
    c = cells + lo
    # per candidate: its block counts in (bin, distance) order gathered into one reused row,
    # their running sum (int32 from the uint8 counts: numpy's fast casting cumsum), and per
    # ray the sum over the prefix of its bin no farther than its free range as a difference
    # of two running sums (one binary search per ray); small reused buffers, no array of
    # candidates x disc (whose fresh pages cost more than the sums)
    w = wsum.shape[1]
    m = dj.size
    q = np.arange(n_rays) * 1024.0 + ranges
    pos = np.searchsorted(key, q.ravel(), side='right').reshape(q.shape)
    first = starts[:-1]
    flat, off = wsum.ravel(), dj * w + di
    row = np.empty(m, np.uint8)
    idx = np.empty(m, np.int64)
    # int32 running sums are exact below 2^31 (at most s * s per block)
    run = np.zeros(m + 1, np.int32 if m * s * s < 2 ** 31 else np.int64)
    counts = np.empty(k)
    for r in range(k):                             # one candidate's disc at a time (cache)
        np.add(off, c[r, 1] * w + c[r, 0], out=idx)
        np.take(flat, idx, out=row)
        np.cumsum(row, dtype=run.dtype, out=run[1:])
        counts[r] = int(run[pos[r]].sum()) - int(run[first].sum())
    return counts, ranges, n_rays


def _groups(src: np.ndarray, m: int, shape) -> list:
    """Candidates (indices) sharing one window: recursive halving along the longer side of
    a group's window while that window is larger than its members' own windows together
    (far-apart candidates on a large map get their own windows, so the cost follows the
    candidates, not the map)."""
    sh, sw = shape
    src = np.asarray(src, dtype=np.int64)
    # each candidate's own window (clipped to the grid) and its area, all at once
    lo = np.maximum(0, src - m)
    hi = np.minimum([sw, sh], src + m + 1)
    own = (hi[:, 0] - lo[:, 0]) * (hi[:, 1] - lo[:, 1])

    def box(ix):
        i0, j0 = lo[ix].min(axis=0)
        i1, j1 = hi[ix].max(axis=0)
        return int(i0), int(j0), int(i1), int(j1)

    def area(b):
        return (b[2] - b[0]) * (b[3] - b[1])

    out, todo = [], [np.arange(src.shape[0])]
    while todo:
        ix = todo.pop()
        b = box(ix)
        if ix.size == 1 or area(b) <= int(own[ix].sum()):
            out.append(ix)
            continue
        axis = 0 if b[2] - b[0] >= b[3] - b[1] else 1
        order = ix[np.argsort(src[ix, axis], kind='stable')]
        todo += [order[:ix.size // 2], order[ix.size // 2:]]
    return sorted(out, key=lambda ix: int(ix.min()))


def expected_new_cells(analysis: MapAnalysis, cells_ij, params: GainParams | None = None
                       ) -> GainResult:
    """S of candidate cells `cells_ij` (K, 2) of `analysis.grid`: unknown cells visible
    within the scanner's range, unknown treated as free. Works on windows of the source
    grid around the candidates (`_groups`; outside `analysis`'s crop every cell is unknown
    and free for the rays; beyond the source grid nothing exists and rays stop)."""
    p = params or GainParams()
    cells = np.asarray(cells_ij, dtype=np.int64).reshape(-1, 2)
    res = analysis.resolution
    rc = p.range_m / res
    n_rays = p.n_rays or rays_for_range(rc, p.ray_spacing_cells * p.stride)
    if cells.shape[0] == 0:
        return GainResult(np.zeros(0), np.zeros((0, n_rays)), n_rays, rc, p.stride, (0, 0))
    box = analysis.box
    ci0, cj0 = (box.i0, box.j0) if box is not None else (0, 0)
    sh, sw = box.source_shape if box is not None else analysis.grid.shape
    ah, aw = analysis.occupied.shape
    src = cells + np.array([ci0, cj0])
    # windows: candidates +- range, clipped to the source grid (whose edge stops the rays)
    m = int(math.ceil(rc)) + p.stride + 1
    counts = np.zeros(cells.shape[0])
    ranges = np.zeros((cells.shape[0], n_rays))
    corner = None
    for ix in _groups(src, m, (sh, sw)):
        i0, j0 = max(0, int(src[ix, 0].min()) - m), max(0, int(src[ix, 1].min()) - m)
        i1 = min(sw, int(src[ix, 0].max()) + m + 1)
        j1 = min(sh, int(src[ix, 1].max()) + m + 1)
        corner = corner or (i0, j0)
        a0, a1 = max(i0, ci0), min(i1, ci0 + aw)
        b0, b1 = max(j0, cj0), min(j1, cj0 + ah)
        if (a0, a1, b0, b1) == (i0, i1, j0, j1):
            # the window lies inside the analysed crop: its masks as they are (views, only
            # read by the count)
            crop = (slice(j0 - cj0, j1 - cj0), slice(i0 - ci0, i1 - ci0))
            blocked, unknown = analysis.occupied[crop], analysis.unknown[crop]
        else:
            # outside the analysed crop every cell is unknown and free for the rays
            blocked = np.zeros((j1 - j0, i1 - i0), bool)
            unknown = np.ones((j1 - j0, i1 - i0), bool)
            if a1 > a0 and b1 > b0:
                win = (slice(b0 - j0, b1 - j0), slice(a0 - i0, a1 - i0))
                crop = (slice(b0 - cj0, b1 - cj0), slice(a0 - ci0, a1 - ci0))
                blocked[win] = analysis.occupied[crop]
                unknown[win] = analysis.unknown[crop]
        counts[ix], ranges[ix], _ = count_visible(
            blocked, unknown, src[ix] - np.array([i0, j0]), rc, p.stride, n_rays,
            p.ray_spacing_cells)
    return GainResult(new_cells=counts, ranges_cells=ranges, n_rays=n_rays, range_cells=rc,
                      stride=p.stride, window_ij0=corner)


def visible_mask(blocked: np.ndarray, cell_ij, range_cells: float, n_rays: int | None = None,
                 ray_spacing_cells: float = 0.7) -> np.ndarray:
    """(h, w) bool: the cells the stride-1 count sees from cell `cell_ij` = (i, j) (centre
    within the free range of the nearest ray), for drawing and checking."""
    n_rays = n_rays or rays_for_range(range_cells, ray_spacing_cells)
    o = (cell_ij[0] + 0.5, cell_ij[1] + 0.5)
    ranges = GridRayCaster(blocked).cast_fans([o], n_rays, range_cells)[0]
    return visible_cells(blocked.shape, o, ranges.astype(np.float32).astype(float),
                         range_cells, include_hit=False).mask(blocked.shape)
