"""Geodesic travel distance over traversable cells, on a block graph (Dijkstra, csgraph).

The fine grid (8-connected, steps 1 and sqrt(2) cells) is grouped into `factor` x `factor`
blocks. factor 1 is the plain fine-grid 8-connected Dijkstra (the reference). factor 2 (the
default): one node per non-empty block at the block centre (a 2 x 2 block's cells are always
8-connected), joined to a neighbouring block when some pair of their cells are
8-neighbours, lengths 2 and 2*sqrt(2) cells: 4x fewer nodes and exactly the fine grid's
topology (no leak through a thin wall, no narrow passage lost). factor >= 3 (large known
areas, `auto_factor`): one node per 8-connected component inside each block, at the mean of
its cells, joined the same way (topology kept, coarser distances); blocks whose cells are
all traversable are one node each without any labelling, only the partly filled blocks
along walls are labelled (as one stack), so the build follows the border and the node
count, not the area. The start and a queried cell are joined to the nodes within `rings`
graph hops by straight segments, and the best of those is used.

Factors 3 and 4 against factor 1 on the six shared maps (same units as below): p95 <= 1.3
and <= 2.1, max <= 2.1 and <= 2.9; on a late default-campus state (317 k reachable cells)
factor 4 (20.5 k nodes instead of 80 k) is within 0.26 m of factor 2 at p95 in about a
third of the time, factor 3 in about two thirds.

Accuracy of factor 2 against factor 1, over every reachable cell of the six shared maps from
two starts each, in units of "one cell plus one cell per 10 m of path": 100 % within on four
maps, >= 96 % on small_house and willow_office (p99 <= 1.1); worst 1.98, in one-cell-wide
diagonal passages (test/test_maps.py asserts p95 <= 1, max <= 2.5).

Units: metres for distances; cells indexed (i, j) = (column, row) of the mask.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from cps_msgs_py.errors import FieldError
from cps_planner.core.maps import in_sorted, nonzero2, unique_ints


class GeodesicError(FieldError):
    """Bad input to the geodesic solver; the message names the field and its value."""


def auto_factor(n_traversable: int, max_nodes: int = 120_000) -> int:
    """Block factor for `n_traversable` cells: 2 while that keeps at most `max_nodes` graph
    nodes (the accurate one-node-per-block graph), else the smallest factor >= 3 with about
    `max_nodes` nodes (labelled blocks; coarser)."""
    n = max(int(n_traversable), 1)
    if n <= 4 * max_nodes:
        return 2
    return max(3, int(math.ceil(math.sqrt(n / max_nodes))))


def _dist(du, dv, metric: str):
    du, dv = np.abs(du), np.abs(dv)
    if metric == 'octile':
        return np.maximum(du, dv) + (math.sqrt(2.0) - 1.0) * np.minimum(du, dv)
    return np.hypot(du, dv)


@dataclass(frozen=True)
class GeodesicField:
    """Shortest travel distances from one start over a traversable mask.

    `mask` (h, w): the fine traversable cells; `ids` (h/f, w/f) node of each block for
    factor <= 2 (one node per non-empty block), for factor >= 3 the node of each full block
    (-1 for the others), with `part_index` (h/f, w/f) the index of a partly filled block
    into `part_nodes` (P, f, f), the node of each of its cells; `node_uv` (n, 2): node
    positions in continuous cell coordinates (u, v); `dist_m` (n,): node distances from the
    start (inf where unreachable); `graph`: the symmetric node graph (edge lengths in
    metres).
    """

    factor: int
    resolution_m: float
    metric: str
    start_uv: tuple[float, float]
    mask: np.ndarray
    ids: np.ndarray
    node_uv: np.ndarray
    dist_m: np.ndarray
    graph: sparse.csr_matrix
    rings: int = 1
    part_index: np.ndarray | None = None
    part_nodes: np.ndarray | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.node_uv.shape[0])

    def node_at(self, i, j) -> np.ndarray:
        """Graph node of fine cells (i, j) (arrays); -1 off the mask."""
        i = np.atleast_1d(np.asarray(i, dtype=np.int64))
        j = np.atleast_1d(np.asarray(j, dtype=np.int64))
        h, w = self.mask.shape
        out = np.full(i.shape, -1, np.int64)
        ok = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        ok[ok] = self.mask[j[ok], i[ok]]
        f = self.factor
        bj, bi = j[ok] // f, i[ok] // f
        out[ok] = self.ids[bj, bi]
        if self.part_index is not None:
            p = self.part_index[bj, bi]
            sel = p >= 0
            nodes = out[ok]
            nodes[sel] = self.part_nodes[p[sel], j[ok][sel] % f, i[ok][sel] % f]
            out[ok] = nodes
        return out

    def at(self, i, j) -> np.ndarray:
        """Travel distance (m) from the start to the centres of fine cells (i, j) (arrays);
        inf for cells not traversable or not reachable. Each cell: the least node distance
        plus straight segment over its node's `rings`-hop neighbourhood (and the straight
        segment from the start when the start joins that node), all cells at once."""
        i = np.atleast_1d(np.asarray(i, dtype=np.int64))
        j = np.atleast_1d(np.asarray(j, dtype=np.int64))
        nodes = self.node_at(i, j)
        out = np.full(i.shape, np.inf)
        g = self.graph
        sn = int(self.node_at(int(self.start_uv[0]), int(self.start_uv[1]))[0])
        near_start = _ring(g, sn, self.rings)
        res = self.resolution_m
        q = np.flatnonzero(nodes >= 0)
        for c in range(0, q.size, 8192):          # bounded (query, node) pair arrays
            k = q[c:c + 8192]
            owner, cand = _ring_pairs(g, nodes[k], self.rings)
            pu, pv = i[k] + 0.5, j[k] + 0.5
            seg = _dist(self.node_uv[cand, 0] - pu[owner], self.node_uv[cand, 1] - pv[owner],
                        self.metric)
            best = np.full(k.size, np.inf)
            np.minimum.at(best, owner, self.dist_m[cand] + seg * res)
            # the start joins the nodes of its own neighbourhood by straight segments too
            joined = in_sorted(nodes[k], near_start)
            direct = _dist(pu - self.start_uv[0], pv - self.start_uv[1], self.metric) * res
            out[k] = np.where(joined, np.minimum(best, direct), best)
        return out

    def layer(self) -> np.ndarray:
        """(h, w) travel distance (m) of every fine cell (node distance plus the segment to
        the cell centre; no neighbour refinement), inf where unreachable. For drawing."""
        out = np.full(self.mask.shape, np.inf)
        jj, ii = np.nonzero(self.mask)
        n = self.node_at(ii, jj)
        seg = _dist(ii + 0.5 - self.node_uv[n, 0], jj + 0.5 - self.node_uv[n, 1], self.metric)
        out[jj, ii] = self.dist_m[n] + seg * self.resolution_m
        return out

    def reachable(self) -> np.ndarray:
        """(h, w) bool: fine cells with a finite distance."""
        return np.isfinite(self.layer())


def _ring(g: sparse.csr_matrix, node: int, rings: int) -> np.ndarray:
    """`node` and the nodes within `rings` graph hops of it (sorted, unique)."""
    out = np.array([node], np.int64)
    for _ in range(rings):
        nxt = [g.indices[g.indptr[k]:g.indptr[k + 1]] for k in out]
        out = unique_ints(np.concatenate([out, *nxt]))
    return out


def _ring_pairs(g: sparse.csr_matrix, nodes: np.ndarray, rings: int):
    """(owner, node) pairs: for each of `nodes` (K,) (owner = its index), the nodes of its
    `_ring` (itself and those within `rings` graph hops), each pair once."""
    n = g.shape[0]
    owner = np.arange(nodes.size, dtype=np.int64)
    cur = np.asarray(nodes, dtype=np.int64)
    for _ in range(rings):
        start = g.indptr[cur].astype(np.int64)
        cnt = g.indptr[cur + 1] - start
        first = np.cumsum(cnt) - cnt
        pos = np.repeat(start - first, cnt) + np.arange(int(cnt.sum()))
        key = unique_ints(np.concatenate([owner * n + cur,
                                          np.repeat(owner, cnt) * n + g.indices[pos]]))
        owner, cur = key // n, key % n
    return owner, cur


def _simple_blocks(t: np.ndarray, f: int):
    """factor 1 or 2: one node per non-empty block, numbered in raster order. Returns ids
    (hb, wb) (-1 for empty blocks), node uv (n, 2) and the symmetric CSR of the block graph
    (edge when some pair of 8-neighbouring fine cells joins two blocks) with edge lengths
    in cells (f or f * sqrt(2)). Work is per non-empty block, on a padded flat layout."""
    h, w = t.shape
    hb, wb = -(-h // f), -(-w // f)
    # block arrays padded by one empty block on every side; flat index p, neighbour p + off
    pw = wb + 2

    def padded(x):
        out = np.zeros((hb + 2, pw), bool)
        out[1:1 + x.shape[0], 1:1 + x.shape[1]] = x
        return out.ravel()

    if f == 1:
        blk = padded(t)
        right = left = bottom = top = br = tl = bl = tr = blk
    else:
        tp = t
        if (hb * 2, wb * 2) != (h, w):
            tp = np.zeros((hb * 2, wb * 2), bool)
            tp[:h, :w] = t
        # the four sub-lattices of the 2 x 2 blocks: t[row offset][column offset]
        t00, t01 = padded(tp[0::2, 0::2]), padded(tp[0::2, 1::2])
        t10, t11 = padded(tp[1::2, 0::2]), padded(tp[1::2, 1::2])
        right, left = t01 | t11, t00 | t10
        bottom, top = t10 | t11, t00 | t01
        blk = right | left
        br, tl, bl, tr = t11, t00, t10, t01
    pos = np.flatnonzero(blk)              # padded flat index of every node, raster order
    n = pos.size
    idp = np.full(blk.size, -1, np.int32)
    idp[pos] = np.arange(n, dtype=np.int32)
    # (direction, offset, this block's side, neighbour's side): E W S N SE NW SW NE
    dirs = ((1, right, left), (-1, left, right), (pw, bottom, top), (-pw, top, bottom),
            (pw + 1, br, tl), (-pw - 1, tl, br), (pw - 1, bl, tr), (-pw + 1, tr, bl))
    nb = np.empty((n, 8), np.int32)
    for d, (off, mine, theirs) in enumerate(dirs):
        q = pos + off
        nb[:, d] = np.where(mine[pos] & theirs[q], idp[q], -1)
    flat = np.flatnonzero(nb.ravel() >= 0)
    step = np.array([f, f, f, f] + [f * math.sqrt(2.0)] * 4)
    indptr = np.zeros(n + 1, np.int32)
    # valid neighbours per row: the 8 bool bytes of a row read as one uint64, bits counted
    np.cumsum(np.bitwise_count((nb >= 0).view(np.uint64).ravel()), out=indptr[1:])
    g = sparse.csr_matrix((step[flat & 7], nb.ravel()[flat], indptr), shape=(n, n))
    pj, pi = np.divmod(pos, pw)
    ids = idp.reshape(hb + 2, pw)[1:-1, 1:-1]
    uv = np.stack([(pi - 1) * f + 0.5 * f, (pj - 1) * f + 0.5 * f], axis=1)  # block centres
    return ids, uv, g


def _block_counts(t: np.ndarray, f: int) -> np.ndarray:
    """(hb, wb) number of True cells of `t` in each f x f block (blocks past the edge padded
    with False): f - 1 additions of whole block rows, then f - 1 of strided columns (numpy's
    reductions over a short axis of length f are several times slower)."""
    h, w = t.shape
    hb, wb = -(-h // f), -(-w // f)
    if (hb * f, wb * f) != (h, w):
        p = np.zeros((hb * f, wb * f), bool)
        p[:h, :w] = t
        t = p
    u = np.ascontiguousarray(t).view(np.uint8).reshape(hb, f, wb * f)
    rows = u[:, 0].astype(np.uint16)                # (hb, wb * f): sums over block rows
    for k in range(1, f):
        rows += u[:, k]
    out = rows[:, 0::f].astype(np.int32)
    for k in range(1, f):
        out += rows[:, k::f]
    return out


def _labelled_blocks(t: np.ndarray, f: int):
    """factor >= 3: one node per 8-connected component of the cells inside each f x f block.

    A block whose cells are all True is one node at its centre (most blocks, no labelling);
    only the partly filled blocks (along walls: their number follows the border, not the
    area) are labelled, all at once as a stack of f x f images. Nodes: the full blocks in
    raster order, then the partial blocks' components, each at the mean of its cells.
    Edges join two components when some pair of their cells are 8-neighbours across a block
    boundary: per cell pair only on boundaries with a partial block, one edge per pair of
    full blocks. Returns (block_node (hb, wb): node of a full block, else -1;
    part_index (hb, wb): index into `part_nodes`, else -1; part_nodes (P, f, f): node of
    each cell of a partial block, -1 off the mask; node uv (n, 2); edges a, b; the number
    of leading edges between two full blocks per direction E, S, SE, SW)."""
    h, w = t.shape
    hb, wb = -(-h // f), -(-w // f)
    cnt = _block_counts(t, f)
    full = cnt == f * f
    part = (cnt > 0) & ~full
    fj, fi = nonzero2(full)
    n_full = fj.size
    # int32 node ids (as `GeodesicField.ids`): half the memory traffic of the edge arrays
    block_node = np.full((hb, wb), -1, np.int32)
    block_node[fj, fi] = np.arange(n_full, dtype=np.int32)
    pj, pi = nonzero2(part)
    part_index = np.full((hb, wb), -1, np.int32)
    part_index[pj, pi] = np.arange(pj.size, dtype=np.int32)
    # the partial blocks' cells as a (P, f, f) stack, labelled plane by plane
    if (hb * f, wb * f) != (h, w):
        tp = np.zeros((hb * f, wb * f), bool)
        tp[:h, :w] = t
    else:
        tp = t
    stack = tp.reshape(hb, f, wb, f)[pj, :, pi, :]
    planar = np.zeros((3, 3, 3), bool)
    planar[1] = True
    lab, n_part = ndimage.label(stack, structure=planar)
    part_nodes = np.where(lab > 0, lab.astype(np.int64) + (n_full - 1), -1)
    n = n_full + n_part
    uv = np.empty((n, 2))
    uv[:n_full, 0] = (fi + 0.5) * f
    uv[:n_full, 1] = (fj + 0.5) * f
    if n_part:
        kk, yy, xx = np.nonzero(lab)
        ll = lab[kk, yy, xx] - 1
        c = np.bincount(ll, minlength=n_part).astype(float)
        uv[n_full:, 0] = np.bincount(ll, pi[kk] * f + xx + 0.5, n_part) / c
        uv[n_full:, 1] = np.bincount(ll, pj[kk] * f + yy + 0.5, n_part) / c
    def side(bj, bi, which):
        """(Q, f) nodes of the cells on one side of blocks (bj, bi) (-1 off the mask)."""
        out = np.repeat(block_node[bj, bi][:, None], f, axis=1)
        p = part_index[bj, bi]
        sel = np.flatnonzero(p >= 0)
        pn = part_nodes[p[sel]]
        out[sel] = {'top': pn[:, 0, :], 'bottom': pn[:, -1, :], 'left': pn[:, :, 0],
                    'right': pn[:, :, -1]}[which]
        return out

    def corner(bj, bi, y, x):
        """(Q,) node of cell (y, x) of blocks (bj, bi)."""
        out = block_node[bj, bi]
        p = part_index[bj, bi]
        sel = np.flatnonzero(p >= 0)
        out[sel] = part_nodes[p[sel], y, x]
        return out

    nonempty = full | part
    fa, fb = [], []     # edges between two full blocks: unique by construction
    pa, pb = [], []     # cell pairs with a partial block: deduplicated below
    k = np.arange(f)
    # side neighbours (east, south) and corner neighbours (south-east, south-west)
    for dj, di, mine, theirs in ((0, 1, 'right', 'left'), (1, 0, 'bottom', 'top'),
                                 (1, 1, None, None), (1, -1, None, None)):
        lo, hi = max(0, -di), wb - max(0, di)
        a_sl = (slice(0, hb - dj), slice(lo, hi))
        b_sl = (slice(dj, hb), slice(lo + di, hi + di))
        both = full[a_sl] & full[b_sl]
        fa.append(block_node[a_sl][both])
        fb.append(block_node[b_sl][both])
        qj, qi = nonzero2(nonempty[a_sl] & nonempty[b_sl] & ~both)
        qi = qi + lo
        if mine is not None:
            sa = side(qj, qi, mine)
            sb = side(qj + dj, qi + di, theirs)
            for da in (-1, 0, 1):          # cell k of one side and k + da of the other
                ka = k[max(0, -da):f - max(0, da)]
                pa.append(sa[:, ka].ravel())
                pb.append(sb[:, ka + da].ravel())
        else:                              # the two cells meeting at the blocks' corner
            xa, xb = (f - 1, 0) if di == 1 else (0, f - 1)
            pa.append(corner(qj, qi, f - 1, xa))
            pb.append(corner(qj + 1, qi + di, 0, xb))
    a, b = np.concatenate(pa), np.concatenate(pb)
    ok = (a >= 0) & (b >= 0)
    a, b = a[ok], b[ok]
    key = unique_ints(np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b))
    # the edge lists written once into int32 arrays (no int64 concatenation)
    sizes = [x.size for x in fa]
    ua, ub = np.empty(sum(sizes) + key.size, np.int32), np.empty(sum(sizes) + key.size, np.int32)
    o = 0
    for x, y in zip(fa, fb):
        ua[o:o + x.size], ub[o:o + x.size] = x, y
        o += x.size
    ua[o:] = key // n
    ub[o:] = key % n
    return block_node, part_index, part_nodes, uv, ua, ub, sizes


def _block_window_nodes(block_node, part_index, part_nodes, bj: int, bi: int, r: int):
    """Nodes of the blocks within `r` blocks (Chebyshev) of block (bj, bi) (labelled
    blocks, factor >= 3): the full blocks' and the partial blocks' components."""
    win = (slice(max(0, bj - r), bj + r + 1), slice(max(0, bi - r), bi + r + 1))
    full = block_node[win].ravel()
    p = part_index[win].ravel()
    pn = part_nodes[p[p >= 0]].ravel()
    return np.concatenate([full[full >= 0], pn[pn >= 0]])


def _edge_ring(ua, ub, n: int, node: int, rings: int, local) -> np.ndarray:
    """`_ring` of `node` (itself and the nodes within `rings` hops, sorted, unique) from the
    undirected edge list (ua, ub) of n nodes: only the edges at the nodes `local` are
    searched, which must hold every node within `rings` - 1 hops of `node`."""
    flag = np.zeros(n, bool)
    flag[local] = True
    sel = np.flatnonzero(flag[ua] | flag[ub])
    la, lb = ua[sel], ub[sel]
    out = np.array([node], np.int64)
    for _ in range(rings):
        out = unique_ints(np.concatenate([out, lb[in_sorted(la, out)], la[in_sorted(lb, out)]]))
    return out


def geodesic(traversable: np.ndarray, start_ij, resolution_m: float, factor: int = 2,
             metric: str = 'octile', rings: int = 2) -> GeodesicField:
    """Travel distances from cell `start_ij` = (i, j) over the 8-connected `traversable` mask
    (block graph with `factor`, see the module docstring). `metric` ('octile' or
    'euclidean') measures edges and end segments; 'octile' matches the fine 8-connected grid
    (steps 1 and sqrt(2)), which is what the coarse graph is checked against. `rings`: how
    many graph hops around the start's and a query's node are joined by straight
    segments."""
    t = np.asarray(traversable, dtype=bool)
    if t.ndim != 2:
        raise GeodesicError('traversable.shape', t.shape, 'must be 2-D')
    if not (isinstance(factor, (int, np.integer)) and factor >= 1):
        raise GeodesicError('factor', factor, 'must be an integer >= 1')
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise GeodesicError('resolution_m', resolution_m, 'must be finite and > 0')
    if metric not in ('octile', 'euclidean'):
        raise GeodesicError('metric', metric, "must be 'octile' or 'euclidean'")
    si, sj = int(start_ij[0]), int(start_ij[1])
    h, w = t.shape
    if not (0 <= si < w and 0 <= sj < h) or not t[sj, si]:
        raise GeodesicError('start_ij', (si, sj), 'must be a traversable cell of the mask')
    f = int(factor)
    part_index = part_nodes = None
    if f <= 2:
        ids, uv, g0 = _simple_blocks(t, f)
        g0.data *= resolution_m
        sn = int(ids[sj // f, si // f])
    else:
        ids, part_index, part_nodes, uv, ua, ub, n_full = _labelled_blocks(t, f)
        sn = int(ids[sj // f, si // f])
        if sn < 0:
            sn = int(part_nodes[part_index[sj // f, si // f], sj % f, si % f])
    n = uv.shape[0]

    def weight(a, b):  # csgraph drops explicit zeros: keep every edge strictly positive
        return np.maximum(_dist(uv[a, 0] - uv[b, 0], uv[a, 1] - uv[b, 1], metric)
                          * resolution_m, 1e-9)

    if f >= 3:
        # edges between two full blocks join block centres one block apart (side, corner):
        # their lengths are two constants; only the edges with a partial block need uv
        step = np.array([[f, 0.0], [f, f]])
        side, diag = np.maximum(_dist(step[:, 0], step[:, 1], metric) * resolution_m, 1e-9)
        nf = int(sum(n_full))
        ns = n_full[0] + n_full[1]
        # the virtual source n (see below) joins the nodes within `rings` hops of the start's
        # node; found from the edges at the nodes of the blocks within `rings` blocks of the
        # start's block (edges join 8-neighbouring blocks only), before the CSR is built,
        # so that its row is part of the one COO -> CSR (no copy of the edge arrays)
        nb = _edge_ring(ua, ub, n, sn, rings,
                        _block_window_nodes(ids, part_index, part_nodes, sj // f, si // f,
                                            rings))
        sw = np.maximum(_dist(uv[nb, 0] - si - 0.5, uv[nb, 1] - sj - 0.5, metric)
                        * resolution_m, 1e-9)
        e = ua.size
        # both directions of every edge: rows (ua, ub), columns (ub, ua), lengths twice;
        # then the virtual source's row
        i32 = np.int32 if n + 1 < 2 ** 31 - 1 else np.int64
        m = 2 * e + nb.size
        rows, cols, wgt = np.empty(m, i32), np.empty(m, i32), np.empty(m)
        rows[:e] = cols[e:2 * e] = ua
        rows[e:2 * e] = cols[:e] = ub
        rows[2 * e:], cols[2 * e:] = n, nb
        wgt[:ns] = side
        wgt[ns:nf] = diag
        wgt[nf:e] = weight(ua[nf:], ub[nf:])
        wgt[e:2 * e] = wgt[:e]
        wgt[2 * e:] = sw
        # the CSR by scipy's counting sort (COO -> CSR). The entries are unique by
        # construction: the COO is declared canonical, which skips the duplicate summing
        # and its sort of each row's columns (Dijkstra's distances and `_ring` do not
        # depend on the order of a row's columns)
        coo = sparse.coo_matrix((wgt, (rows, cols)), shape=(n + 1, n + 1))
        coo.has_canonical_format = True
        g = coo.tocsr()
        # the symmetric node graph: the first n rows (the virtual source's row is last),
        # sharing g's arrays
        g0 = sparse.csr_matrix((g.data[:2 * e], g.indices[:2 * e], g.indptr[:n + 1]),
                               shape=(n, n))
    else:
        # virtual source n: joined to the start's node and its neighbours by straight
        # segments
        nb = _ring(g0, sn, rings)
        sw = np.maximum(_dist(uv[nb, 0] - si - 0.5, uv[nb, 1] - sj - 0.5, metric)
                        * resolution_m, 1e-9)
        g = sparse.csr_matrix(
            (np.concatenate([g0.data, sw]),
             np.concatenate([g0.indices, nb]),
             np.concatenate([g0.indptr, [g0.indptr[-1] + nb.size]])), shape=(n + 1, n + 1))
    # one source as a list with min_only: the same distances, a cheaper code path
    dist = csgraph.dijkstra(g, directed=True, indices=[n], min_only=True)[:n]
    return GeodesicField(factor=f, resolution_m=float(resolution_m), metric=metric,
                         start_uv=(si + 0.5, sj + 0.5), mask=t,
                         ids=ids.astype(np.int32), node_uv=uv, dist_m=dist, graph=g0,
                         rings=int(rings), part_index=part_index, part_nodes=part_nodes)
