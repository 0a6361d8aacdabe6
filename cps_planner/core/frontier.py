"""Borders between known free and unknown space, and parent candidates by K-means (Sec. IV-A-1).

Steps, as in the paper: (1) border cells: known free cells 4-adjacent to an unknown cell (the
cyan lines of Fig. 4; walls, red, are occupied cells 4-adjacent to known free cells); border
fragments (8-connected) shorter than `min_fragment_m` are noise and dropped. (2) Candidate
points scattered uniformly over the band of cells closer than `band_m` to a kept border cell
that are traversable (clearance >= robot radius) and reachable from the robot. (3) K-means
(scikit-learn's `KMeans`, `n_init` fixed, `random_state=seed`) with
k = clip(max(F, round(B / cluster_length_m)), 1, k_max), B the total length and F the number of
the border fragments that have band points (so two distant fragments never share one
centroid). (4) Each centroid snapped to its cluster's band point nearest to it: a valid cell
(reachable, clearance >= robot radius) inside the band even when the cluster is bent.

The border fragments are labelled as a graph over the border cells only (`label8`, the
same labels as `ndimage.label`): the cost follows the border, not the map.

Lengths in metres; cells (i, j) = (column, row) of the analysis grid. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
import math

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from cps_planner.core.maps import dilate_box, MapAnalysis, unique_ints

_POOL: list = []


def _single_thread():
    """Context limiting OpenMP to one thread: K-means on a few hundred points gains nothing
    from threads, and on a loaded 2-core machine OpenMP spin-waits cost 10-100x."""
    if not _POOL:
        from threadpoolctl import ThreadpoolController
        _POOL.append(ThreadpoolController())
    return _POOL[0].limit(limits=1, user_api='openmp')


def kmeans(x: np.ndarray, k: int, n_init: int = 1, seed: int = 0):
    """(labels (N,), centres (k, d)): scikit-learn's K-means of the points `x` (N, d) with
    k clusters (k <= N), seeded."""
    import sklearn  # heavy import, only where clustering is used
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=int(k), n_init=int(n_init), random_state=int(seed) % (2 ** 32))
    # the parameters are valid and x finite by construction: scikit-learn's checks skipped
    # (the same clustering; they cost about a tenth of a small fit)
    with _single_thread(), sklearn.config_context(assume_finite=True,
                                                  skip_parameter_validation=True):
        labels = km.fit_predict(np.asarray(x, dtype=float))
    return labels, km.cluster_centers_


@dataclass(frozen=True)
class FrontierParams:
    band_m: float = 1.5             # candidate points lie closer than this to the border
    min_fragment_m: float = 0.5     # border fragments shorter than this are ignored
    cluster_length_m: float = 5.0   # L0: one K-means cluster per this much border
    k_max: int = 16                 # at most this many candidates
    n_samples: int = 800            # band points scattered for the clustering
    kmeans_n_init: int = 1          # K-means restarts (fixed for determinism and speed)


@dataclass(frozen=True)
class Frontier:
    """Borders and candidate cells of one analysis grid.

    `border` (h, w): kept border cells; `walls` (h, w): occupied cells next to known free;
    `fragment_labels` (h, w) int: 8-connected border fragment of each cell (0 none, dropped
    fragments included) (both computed on first use); `samples_ij` (N, 2) band points
    (cells), `sample_cluster` (N,); `centroids_uv` (k, 2) K-means centroids (continuous cell
    coordinates); `candidates_ij` (K, 2) snapped, unique candidate cells (K <= k).
    """

    border: np.ndarray
    n_fragments: int
    n_fragments_kept: int
    border_length_m: float
    clustered_length_m: float
    samples_ij: np.ndarray
    sample_cluster: np.ndarray
    centroids_uv: np.ndarray
    candidates_ij: np.ndarray
    k: int
    analysis: MapAnalysis | None = field(default=None, repr=False, compare=False)
    fragments: tuple = field(default=(), repr=False, compare=False)   # (flat index, label)
    # (N,) fragment label (from 1) and (N, 2) cell (i, j) of each sample's nearest kept
    # border cell
    sample_fragment: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64),
                                        repr=False, compare=False)
    sample_border_ij: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64),
                                         repr=False, compare=False)

    @property
    def empty(self) -> bool:
        return self.candidates_ij.shape[0] == 0

    @cached_property
    def walls(self) -> np.ndarray:
        """(h, w) occupied cells 4-adjacent to known free cells (the paper's red lines)."""
        a = self.analysis
        return a.occupied & neighbours4(a.free)

    @cached_property
    def fragment_labels(self) -> np.ndarray:
        """(h, w) int32 fragment of each raw border cell (from 1; 0 elsewhere)."""
        return _label_image(self.border.shape, *self.fragments)


def neighbours4(mask: np.ndarray) -> np.ndarray:
    """Cells with a 4-neighbour in `mask` (the cell itself not included)."""
    out = np.zeros(mask.shape, dtype=bool)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _label_sparse(mask: np.ndarray):
    """(flat indices of the True cells of `mask` (sorted), their 8-connected component
    (0-based, numbered in raster order of each component's first cell), count): a graph
    over the True cells only (4 forward neighbours by binary search in their sorted flat
    indices, `csgraph.connected_components`): the cost follows the True cells, plus one scan
    for them."""
    w = mask.shape[1]
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return idx, np.zeros(0, np.int32), 0
    col = idx % w
    ea, eb = [], []
    for off, dc in ((1, 1), (w - 1, -1), (w, 0), (w + 1, 1)):    # E, SW, S, SE
        q = idx + off
        pos = np.minimum(np.searchsorted(idx, q), idx.size - 1)
        ok = (idx[pos] == q) & (col + dc >= 0) & (col + dc < w)
        ea.append(np.flatnonzero(ok))
        eb.append(pos[ok])
    a, b = np.concatenate(ea), np.concatenate(eb)
    g = sparse.csr_matrix((np.ones(a.size, np.int8), (a, b)), shape=(idx.size, idx.size))
    n, lab = csgraph.connected_components(g, directed=True, connection='weak')
    return idx, lab.astype(np.int32), int(n)


def label8(mask: np.ndarray):
    """(labels (h, w) int32, n) of the 8-connected components of `mask`, numbered from 1 in
    raster order of their first cell: `ndimage.label(mask, np.ones((3, 3)))` for sparse
    masks (see `_label_sparse`)."""
    idx, lab, n = _label_sparse(mask)
    out = np.zeros(mask.shape, np.int32)
    out.ravel()[idx] = lab + 1
    return out, n


def _fragments(analysis: MapAnalysis, min_fragment_m: float):
    """(border, (flat indices, fragment label from 1) of the raw border cells, fragment
    count, fragment_length_m, keep): see `border_cells`. No grid-sized label image."""
    raw = neighbours4(analysis.unknown)
    raw &= analysis.free
    idx, lab, n = _label_sparse(raw)
    lab = lab + 1
    length = np.bincount(lab, minlength=n + 1).astype(float) * analysis.resolution
    length[0] = 0.0
    keep = length >= min_fragment_m
    keep[0] = False
    border = raw
    drop = idx[~keep[lab]]
    if drop.size:
        border.ravel()[drop] = False
    return border, (idx, lab), n, length, keep


def _label_image(shape, idx, lab) -> np.ndarray:
    out = np.zeros(shape, np.int32)
    out.ravel()[idx] = lab
    return out


def border_cells(analysis: MapAnalysis, min_fragment_m: float = 0.5):
    """(border, walls, fragment_labels, fragment_length_m, keep) of `analysis`: raw border
    cells with their 8-connected fragments, each fragment's length (cells x resolution) and
    whether it is kept (length >= `min_fragment_m`); `border` holds the kept cells only."""
    border, (idx, lab), _, length, keep = _fragments(analysis, min_fragment_m)
    walls = analysis.occupied & neighbours4(analysis.free)
    return border, walls, _label_image(border.shape, idx, lab), length, keep


SPARSE_BAND_ABOVE_CELLS = 2_000_000     # larger grids: the band from the border cells alone


def square_band(flat_idx: np.ndarray, shape, r: int) -> np.ndarray:
    """Sorted flat indices of the cells within Chebyshev distance `r` of the cells
    `flat_idx` (sorted) of a grid of `shape`: `np.flatnonzero(dilate_box(mask, r, r))`
    from the mask's cells alone (row intervals, merged), for sparse masks on large grids."""
    h, w = shape
    j, i = np.divmod(np.asarray(flat_idx, dtype=np.int64), w)
    dj = np.arange(-r, r + 1)
    rows = (j[None, :] + dj[:, None]).ravel()           # offset-major: sorted runs
    lo = np.tile(np.maximum(i - r, 0), dj.size)
    hi = np.tile(np.minimum(i + r, w - 1), dj.size)
    ok = (rows >= 0) & (rows < h)
    rows, lo, hi = rows[ok], lo[ok], hi[ok]
    order = np.argsort(rows * (w + 1) + lo, kind='stable')
    rows, lo, hi = rows[order], lo[order], hi[order]
    # merge overlapping or touching intervals of each row: running maximum of the ends
    key_hi = np.maximum.accumulate(rows * (w + 1) + hi)
    new = np.ones(rows.size, bool)
    new[1:] = rows[1:] * (w + 1) + lo[1:] > key_hi[:-1] + 1
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], rows.size) - 1
    s_flat = rows[starts] * w + lo[starts]
    e_flat = key_hi[ends] - rows[ends] * (w + 1) + rows[ends] * w      # inclusive
    n = e_flat - s_flat + 1
    return np.repeat(s_flat - np.cumsum(n) + n, n) + np.arange(int(n.sum()))


def find_frontier(analysis: MapAnalysis, reachable: np.ndarray,
                  params: FrontierParams | None = None, seed: int = 0) -> Frontier:
    """Border cells and K-means candidate cells (see the module docstring). `reachable`
    (h, w): traversable cells reachable from the robot."""
    p = params or FrontierParams()
    res = analysis.resolution
    border, fragments, _, length, keep = _fragments(analysis, p.min_fragment_m)
    n_frag = int(length.size - 1)
    n_kept = int(keep.sum())
    border_len = float(length[keep].sum())
    none = np.zeros((0, 2), np.int64)

    def result(samples=none, clusters=np.zeros(0, np.int64), cents=np.zeros((0, 2)),
               cands=none, k=0, used=0.0, sample_frag=np.zeros(0, np.int64),
               sample_border=none):
        return Frontier(border=border, n_fragments=n_frag,
                        n_fragments_kept=n_kept, border_length_m=border_len,
                        clustered_length_m=used, samples_ij=samples, sample_cluster=clusters,
                        centroids_uv=cents, candidates_ij=cands, k=k, analysis=analysis,
                        fragments=fragments, sample_fragment=sample_frag,
                        sample_border_ij=sample_border)

    if n_kept == 0:
        return result()
    band_cells = p.band_m / res
    r = int(math.ceil(band_cells))
    # square superset of the band (separable maximum), then an exact distance check
    fidx, flab = fragments
    kept = keep[flab]
    if border.size <= SPARSE_BAND_ABOVE_CELLS:
        flat = np.flatnonzero(dilate_box(border, r, r) & reachable)
    else:
        flat = square_band(fidx[kept], border.shape, r)
        flat = flat[reachable.ravel()[flat]]
    if flat.size == 0:
        return result()
    rng = np.random.default_rng(seed)
    m = min(flat.size, 2 * p.n_samples)
    pick = rng.choice(flat.size, size=m, replace=False) if m < flat.size else \
        rng.permutation(m)
    jj, ii = np.divmod(flat[pick], border.shape[1])     # the picked cells only
    s_ij = np.stack([ii, jj], axis=1)
    bj, bi = np.divmod(fidx[kept], border.shape[1])
    tree = cKDTree(np.stack([bi, bj], axis=1).astype(float))
    # the first n_samples samples within the band are kept: queried in chunks, the
    # first one a quarter larger than needed, until enough are in (a sample's nearest
    # border cell does not depend on the others)
    q = s_ij.astype(float)
    oks, idxs, done, n_ok = [], [], 0, 0
    while done < m and n_ok < p.n_samples:
        step = (p.n_samples - n_ok) * 5 // 4 + 16
        dist, idx = tree.query(q[done:done + step], k=1, distance_upper_bound=band_cells)
        oks.append(dist < band_cells)
        idxs.append(idx)
        n_ok += int(oks[-1].sum())
        done += step
    ok = np.concatenate(oks)
    s_ij, idx = s_ij[:ok.size][ok][:p.n_samples], np.concatenate(idxs)[ok][:p.n_samples]
    if s_ij.shape[0] == 0:
        return result()
    sample_frag = flab[kept][idx].astype(np.int64)
    sample_border = np.stack([bi[idx], bj[idx]], axis=1).astype(np.int64)
    frag = unique_ints(sample_frag)
    used = float(length[frag].sum())
    k = max(frag.size, int(round(used / p.cluster_length_m)))
    k = int(min(max(k, 1), p.k_max, s_ij.shape[0]))
    x = (s_ij + 0.5) * res
    cl, cents = kmeans(x, k, p.kmeans_n_init, int(seed))
    cents = cents / res  # continuous cell coordinates
    cands = []
    for c in range(k):
        members = s_ij[cl == c]
        if members.shape[0] == 0:
            continue
        # the cluster's band point nearest to its centroid: a valid cell (reachable,
        # clearance >= robot radius) that stays in the band even when the cluster bends
        d2 = ((members + 0.5 - cents[c]) ** 2).sum(axis=1)
        cands.append(members[int(np.argmin(d2))])
    cands = np.array(cands, dtype=np.int64).reshape(-1, 2)
    _, first = np.unique(cands, axis=0, return_index=True)
    cands = cands[np.sort(first)]
    return result(s_ij, cl.astype(np.int64), cents, cands, k, used, sample_frag,
                  sample_border)


def fragment_candidates(fr: Frontier) -> np.ndarray:
    """(K, 2) candidate cells with every border fragment in its own cluster: each K-means
    cluster of `fr` split by the fragment of its samples' nearest border cells, and each
    piece's sample nearest to the piece's mean (first-seen order of the pieces, unique).
    K-means may give two fragments one centroid even with k >= their number (a short
    fragment's samples join a long neighbour's cluster), and the centroid's cell may see
    nothing of the other one; this gives every fragment that has band samples a candidate
    of its own. Only samples that see their nearest border cell (the straight segment
    crosses no occupied cell) count: the band reaches through thin walls, and a point
    behind one sees nothing of the fragment. Empty when `fr` has no such samples."""
    s = fr.samples_ij
    none = np.zeros((0, 2), np.int64)
    if s.shape[0] == 0 or fr.sample_fragment.shape[0] != s.shape[0] or fr.analysis is None:
        return none
    sees = _sees(fr.analysis.occupied, s, fr.sample_border_ij)
    s, frag, clus = s[sees], fr.sample_fragment[sees], fr.sample_cluster[sees]
    if s.shape[0] == 0:
        return none
    key = clus.astype(np.int64) * (int(frag.max()) + 1) + frag
    _, first, piece = np.unique(key, return_index=True, return_inverse=True)
    n = first.size
    cnt = np.bincount(piece, minlength=n).astype(float)
    mean = np.stack([np.bincount(piece, s[:, c] + 0.5, n) / cnt for c in (0, 1)], axis=1)
    d2 = ((s + 0.5 - mean[piece]) ** 2).sum(axis=1)
    order = np.lexsort((d2, piece))                 # per piece, the nearest sample first
    head = order[np.concatenate([[True], piece[order][1:] != piece[order][:-1]])]
    cands = s[head[np.argsort(first)]]              # the pieces in first-seen order
    _, u = np.unique(cands, axis=0, return_index=True)
    return cands[np.sort(u)]


def _sees(blocked: np.ndarray, a_ij: np.ndarray, b_ij: np.ndarray) -> np.ndarray:
    """(N,) bool: the segment between the centres of cells a_ij[n] and b_ij[n] ((N, 2) i, j)
    crosses no `blocked` cell (sampled every quarter cell, both ends included)."""
    d = (b_ij - a_ij).astype(float)
    n = int(np.ceil(np.abs(d).max() * 4)) + 1 if d.size else 1
    t = np.linspace(0.0, 1.0, max(n, 2))
    pts = a_ij[:, None, :] + 0.5 + t[None, :, None] * d[:, None, :]     # (N, T, 2)
    ii = np.clip(np.floor(pts[..., 0]).astype(np.int64), 0, blocked.shape[1] - 1)
    jj = np.clip(np.floor(pts[..., 1]).astype(np.int64), 0, blocked.shape[0] - 1)
    return ~blocked[jj, ii].any(axis=1)
