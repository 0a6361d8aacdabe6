"""Safe robot paths along Voronoi edges (paper Section IV-D).

The roadmap is the Voronoi diagram of the obstacle boundary points of the known map (cells
that are not known free and touch a free cell, thinned to one per `boundary_spacing_m`
square), computed as the dual of their Delaunay triangulation (`scipy.spatial.Delaunay`:
Voronoi vertices are the triangles' circumcentres, a Voronoi edge joins two adjacent
triangles; the same diagram as `scipy.spatial.Voronoi`, about 3x faster to build). Only
edges all of whose cells are traversable (known free, clearance >= robot radius) are kept:
what remains runs along the middle of the free space. Long edges are split every
`max_edge_m`, coincident vertices merged, and pieces of the roadmap that the pruning split
apart are re-joined by straight clear bridges to their nearest nodes. A path is: start -> a
roadmap node (straight, collision free) -> along the roadmap (shortest path, scipy csgraph
Dijkstra) -> the goal (straight, collision free); the best entry and exit among the
`connect_k` nearest nodes are chosen by the search itself. If the straight segment start ->
goal keeps clearance >= robot radius + `direct_margin_m` everywhere it is returned directly.
When the roadmap cannot connect the two (a passage traversable only through a diagonal
pinch of cells, which no straight Voronoi edge crosses), the 8-connected grid path over the
traversable cells, pulled taut, is used instead (it keeps the clearance, not the middle).

Every segment is checked on every cell it passes through (the exact supercover, from its
grid-line crossings): each must be traversable, i.e. have clearance >= robot radius.
Roadmaps are cached per map analysis and window: on maps above WHOLE_BELOW_CELLS (1.5 M
cells) a roadmap covers the bounding box of start and goal grown by `window_margin_m`
(doubled while the pieces around start and goal reach the window's edge without meeting),
below that the whole known area, shared by every robot's query. Coordinates: world metres
outside, full-grid continuous cell coordinates (u, v) inside. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
import math
import time

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import Delaunay, QhullError

from cps_planner.core.maps import MapAnalysis, nonzero2, unique_ints, uv_to_world, world_to_uv
from cps_planner.core.raycast2d import GridRayCaster
from cps_planner.core.visibility import (
    cached_for, capped_clearance, check_xy, components, known_window, ms_since,
    PlanningError, snap_window, window_around, window_contains, windowed)


class PathError(PlanningError):
    """No safe path: the message names the point (usually the goal) that cannot be reached."""


@dataclass(frozen=True)
class PathParams:
    """boundary_spacing_m: spacing of the obstacle boundary points of the Voronoi diagram
    (m). direct_margin_m: the straight segment is used when its clearance is >= robot radius
    + this margin everywhere (m); None always routes over the roadmap. connect_k: roadmap
    nodes tried when joining and leaving it. max_edge_m: longer roadmap edges are split
    (m). simplify_tol_m: tolerance of the final polyline simplification (m; each
    simplified segment is re-checked). clearance_report_cap_m: `SafePath.min_clearance_m` is
    exact up to this value (m) and reported as the cap above it (no distance transform).
    window_margin_m: a roadmap is built over the bounding box of start and goal grown by
    max(this, half their distance) (m), doubled while no route is found there, up to the
    whole known area (None: always the whole known area)."""

    boundary_spacing_m: float = 0.3
    direct_margin_m: float | None = 0.2
    connect_k: int = 16
    max_edge_m: float = 0.5
    simplify_tol_m: float = 0.05
    clearance_report_cap_m: float = 0.6
    window_margin_m: float | None = 10.0

    def __post_init__(self):
        for name in ('boundary_spacing_m', 'max_edge_m',
                     'clearance_report_cap_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise PlanningError(name, v, 'must be a finite number > 0')
        if self.direct_margin_m is not None and (
                not math.isfinite(self.direct_margin_m) or self.direct_margin_m < 0):
            raise PlanningError('direct_margin_m', self.direct_margin_m,
                                'must be None or a finite number >= 0')
        if not math.isfinite(self.simplify_tol_m) or self.simplify_tol_m < 0:
            raise PlanningError('simplify_tol_m', self.simplify_tol_m, 'must be >= 0')
        if self.window_margin_m is not None and (
                not math.isfinite(self.window_margin_m) or self.window_margin_m <= 0):
            raise PlanningError('window_margin_m', self.window_margin_m,
                                'must be None or a finite number > 0')
        if not isinstance(self.connect_k, int) or self.connect_k < 1:
            raise PlanningError('connect_k', self.connect_k, 'must be an int >= 1')


@dataclass(frozen=True)
class SafePath:
    """xy: (N, 2) waypoints (m), start first, goal last. length_m: polyline length.
    min_clearance_m: least clearance of the sampled cells along it (cell level, the escape
    leg of a robot parked closer than its radius to a wall excluded). direct: the straight
    segment was used. stages_ms: time per stage."""

    xy: np.ndarray
    length_m: float
    min_clearance_m: float
    direct: bool
    stages_ms: dict = field(default_factory=dict)


@dataclass
class Roadmap:
    """Voronoi roadmap: nodes (V, 2) in full-grid cell coordinates, undirected edges (E, 2)
    with lengths (cells), and the symmetric sparse adjacency `matrix` (cells)."""

    nodes_uv: np.ndarray
    edges: np.ndarray
    lengths_cells: np.ndarray
    matrix: sparse.csr_matrix
    resolution: float
    node_xy: np.ndarray
    n_points: int
    build_ms: float
    piece: np.ndarray = None        # (V,) connected piece of each node
    piece_open: np.ndarray = None   # (pieces,) piece reaches a window edge inside the map

    @cached_property
    def coo(self) -> sparse.coo_matrix:
        """`matrix` as COO (each route query appends its start and goal edges to it)."""
        return self.matrix.tocoo()

    @cached_property
    def graph(self):
        """The roadmap as a networkx.Graph: nodes carry 'xy' (m), edges 'weight' (m)."""
        import networkx as nx

        g = nx.Graph()
        g.add_nodes_from((k, {'xy': tuple(self.node_xy[k])}) for k in range(len(self.node_xy)))
        g.add_weighted_edges_from(zip(self.edges[:, 0].tolist(), self.edges[:, 1].tolist(),
                                      (self.lengths_cells * self.resolution).tolist()))
        return g


def _densify(nodes: np.ndarray, e: np.ndarray, max_len: float):
    """Split every edge longer than `max_len` into equal pieces with new nodes in between, so
    a robot can join or leave the roadmap part-way along an edge."""
    if e.shape[0] == 0:
        return nodes, e
    a, b = nodes[e[:, 0]], nodes[e[:, 1]]
    n = np.maximum(1, np.ceil(np.hypot(*(b - a).T) / max_len).astype(np.int64))
    long = n > 1
    if not long.any():
        return nodes, e
    el, al, bl, nl = e[long], a[long], b[long], n[long]
    m = nl - 1                                   # new nodes per long edge
    owner = np.repeat(np.arange(el.shape[0]), m)
    k = np.arange(owner.size) - np.repeat(np.cumsum(m) - m, m) + 1
    f = (k / nl[owner])[:, None]
    new = al[owner] + (bl[owner] - al[owner]) * f
    ids = nodes.shape[0] + np.arange(owner.size)
    # chain per long edge: a, new_1, ..., new_m, b
    first = np.cumsum(m) - m
    chain_a = np.concatenate([el[:, 0], ids])
    nxt = np.empty(owner.size, dtype=np.int64)
    last = np.zeros(owner.size, dtype=bool)
    last[first + m - 1] = True
    nxt[~last] = ids[1:][~last[:-1]] if owner.size > 1 else ids[:0]
    nxt[last] = el[:, 1]
    chain_b = np.concatenate([ids[first], nxt])
    edges = np.concatenate([e[~long], np.stack([chain_a, chain_b], axis=1)])
    return np.concatenate([nodes, new]), edges


def _circumcentres(p: np.ndarray, tri: np.ndarray):
    """Circumcentres (T, 2) of triangles `tri` (T, 3) over points `p`; and a mask of the
    non-degenerate ones."""
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    bx, by = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    cx, cy = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    d = 2.0 * (bx * cy - by * cx)
    ok = np.abs(d) > 1e-9
    d = np.where(ok, d, 1.0)
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    ux = (cy * b2 - by * c2) / d
    uy = (bx * c2 - cx * b2) / d
    return np.stack([ux + a[:, 0], uy + a[:, 1]], axis=1), ok


class SafePathPlanner:
    """Voronoi-edge paths on one map analysis (roadmap built on first use, then reused)."""

    def __init__(self, analysis: MapAnalysis, params: PathParams | None = None):
        self.analysis = analysis
        self.params = params or PathParams()
        self.grid = analysis.grid
        self.res = analysis.grid.resolution
        self.radius_m = analysis.params.robot_radius_m
        self._roadmaps = []          # (window, spacing, Roadmap)
        self._last = None
        self._grid = None
        self.bound = known_window(analysis, margin=2) or (0, 0, 0, 0)

    # -- coordinates and checks ---------------------------------------------------------------
    def _uv(self, xy) -> np.ndarray:
        return world_to_uv(self.grid, xy)

    def _xy(self, uv) -> np.ndarray:
        return uv_to_world(self.grid, uv)

    def _samples(self, a_uv, b_uv):
        """One point inside every cell that the segments a -> b (M, 2) pass through: a hair
        (1e-7 cell) before and after each grid-line crossing, plus the end points, i.e. an
        exact supercover (a segment through a lattice point enters only the two diagonal
        cells, as 8-connected moves do): (points (S, 2), owner (S,)). No sorting. The
        points are written into one preallocated array, each coordinate from 1-D gathers
        (the ends, then per axis the crossings a hair before and a hair after)."""
        a = np.atleast_2d(np.asarray(a_uv, dtype=float))
        b = np.atleast_2d(np.asarray(b_uv, dtype=float))
        a, b = np.broadcast_arrays(a, b)
        m = a.shape[0]
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        hair = 1e-7 / np.maximum(length, 1e-300)
        lines = []
        for ax in (0, 1):
            lo = np.minimum(a[:, ax], b[:, ax])
            hi = np.maximum(a[:, ax], b[:, ax])
            first = np.floor(lo) + 1.0                      # first grid line above lo
            n = np.maximum(0, np.ceil(hi) - first).astype(np.int64)   # lines in (lo, hi)
            lines.append((first, n, int(n.sum())))
        size = 2 * m + 2 * sum(c for _, _, c in lines)
        pts = np.empty((size, 2))
        owner = np.empty(size, dtype=np.int64)
        ar = np.arange(m)
        pts[:m], pts[m:2 * m] = a, b
        owner[:m], owner[m:2 * m] = ar, ar
        pos = 2 * m
        side = np.array([-1.0, 1.0])[:, None]
        for ax, (first, n, cnt) in enumerate(lines):
            if cnt == 0:
                continue
            own = np.repeat(ar, n)
            k = np.arange(cnt) - np.repeat(np.cumsum(n) - n, n)
            au, av, du, dv = a[own, 0], a[own, 1], d[own, 0], d[own, 1]
            t = (first[own] + k - (au, av)[ax]) / (du, dv)[ax]
            ts = t + side * hair[own]                      # (2, cnt): before, after
            blk = pts[pos:pos + 2 * cnt].reshape(2, cnt, 2)
            blk[..., 0] = au + du * ts
            blk[..., 1] = av + dv * ts
            owner[pos:pos + 2 * cnt].reshape(2, cnt)[:] = own
            pos += 2 * cnt
        return pts, owner

    def _cell_values(self, pts, layer, outside):
        i = np.floor(pts[:, 0]).astype(np.int64)
        j = np.floor(pts[:, 1]).astype(np.int64)
        h, w = layer.shape
        ok = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        if ok.all():
            return layer[j, i]
        out = np.full(pts.shape[0], outside, dtype=layer.dtype)
        out[ok] = layer[j[ok], i[ok]]
        return out

    def segments_clear(self, a_uv, b_uv, min_clearance_m: float | None = None) -> np.ndarray:
        """(M,) bool: every cell that a -> b passes through is traversable and, with
        `min_clearance_m`, has at least that clearance."""
        a, b = np.broadcast_arrays(np.atleast_2d(np.asarray(a_uv, dtype=float)),
                                   np.atleast_2d(np.asarray(b_uv, dtype=float)))
        pts, owner = self._samples(a, b)
        ok = self._cell_values(pts, self.analysis.traversable, False)
        if min_clearance_m is not None:
            # the clearance only of the samples of segments that no blocked cell fails yet
            failed = np.bincount(owner[~ok], minlength=a.shape[0]) > 0
            sel = np.flatnonzero(ok & ~failed[owner])
            if sel.size:
                cells = np.floor(pts[sel]).astype(np.int64)
                c = capped_clearance(self.analysis, cells[:, 1], cells[:, 0], min_clearance_m)
                ok[sel[c < min_clearance_m - 1e-9]] = False
        bad = np.bincount(owner[~ok], minlength=a.shape[0])
        return bad == 0

    def min_clearance(self, uv: np.ndarray) -> float:
        """Least clearance (m, capped at `clearance_report_cap_m`) of the cells sampled
        along the polyline `uv` (N, 2)."""
        if uv.shape[0] >= 2:
            uv, _ = self._samples(uv[:-1], uv[1:])
        cells = np.floor(uv).astype(np.int64)
        h, w = self.analysis.traversable.shape
        if ((cells < 0) | (cells >= [w, h])).any():
            return 0.0
        flat = unique_ints(cells[:, 1] * w + cells[:, 0])
        return float(capped_clearance(self.analysis, flat // w, flat % w,
                                      self.params.clearance_report_cap_m).min())

    # -- the roadmap --------------------------------------------------------------------------
    @property
    def roadmap_(self) -> Roadmap:
        """The roadmap of the last routed query (over the whole known area if none yet)."""
        if self._last is None:
            self._last = self._roadmap_for(self.bound, self.params.boundary_spacing_m)[0]
        return self._last

    def _roadmap_for(self, need, spacing_m: float):
        """(roadmap whose window contains `need`, built now?) - cached per window."""
        for win, sp, rm in self._roadmaps[::-1]:
            if sp == spacing_m and window_contains(win, need):
                return rm, False
        win = snap_window(need, self.bound)
        rm = self._build(spacing_m, win)
        self._roadmaps.append((win, spacing_m, rm))
        del self._roadmaps[:-6]
        return rm, True

    def _build(self, spacing_m: float, win) -> Roadmap:
        """Voronoi roadmap of the obstacle boundary inside window `win` (its edge counts as
        an obstacle)."""
        t0 = time.perf_counter()
        a = self.analysis
        j0, j1, i0, i1 = win
        free = a.free[j0:j1, i0:i1]
        obst = np.pad(~free, 1, constant_values=True)
        fr = ~obst
        touch = np.zeros_like(obst)
        touch[1:] |= fr[:-1]
        touch[:-1] |= fr[1:]
        touch[:, 1:] |= fr[:, :-1]
        touch[:, :-1] |= fr[:, 1:]
        jj, ii = nonzero2(obst & touch)              # padded window indices
        k = max(1, int(round(spacing_m / self.res)))
        if k > 1 and jj.size:
            ids = (jj // k) * ((obst.shape[1] // k) + 1) + ii // k
            order = np.argsort(ids, kind='stable')          # first boundary cell per block
            srt = ids[order]
            keep = order[np.concatenate([[True], srt[1:] != srt[:-1]])]
            jj, ii = jj[keep], ii[keep]
        pts = np.stack([ii + i0 - 1 + 0.5, jj + j0 - 1 + 0.5], axis=1).astype(float)
        empty = Roadmap(np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0),
                        sparse.csr_matrix((0, 0)), self.res, np.zeros((0, 2)), len(pts), 0.0,
                        np.zeros(0, np.int64), np.zeros(0, bool))
        if pts.shape[0] < 3:
            return empty
        # a tiny fixed jitter breaks the co-circular quadruples of grid points, which makes
        # qhull about 1.5x faster; it moves Voronoi vertices by < 0.01 cell
        jit = np.random.default_rng(0).uniform(-1e-3, 1e-3, pts.shape)
        try:
            tri = Delaunay(pts + jit)
        except QhullError:
            return empty
        cc, ok_t = _circumcentres(pts, tri.simplices)
        # a Voronoi vertex's distance to its nearest boundary point is its circumradius:
        # vertices closer to the boundary than the robot radius (less the point spacing)
        # cannot be traversable, drop them before sampling any cell
        rad = np.hypot(*(cc - pts[tri.simplices[:, 0]]).T)
        ok_t &= rad >= self.radius_m / self.res + 0.5 - k * 0.75
        nb = tri.neighbors
        t_idx = np.repeat(np.arange(nb.shape[0]), 3)
        n_idx = nb.ravel()
        sel = (n_idx > t_idx) & ok_t[t_idx] & ok_t[np.maximum(n_idx, 0)]
        e = np.stack([t_idx[sel], n_idx[sel]], axis=1)
        # keep edges whose both ends and sampled cells are traversable
        trav = a.traversable
        end_ok = self._cell_values(cc, trav, False)
        e = e[end_ok[e[:, 0]] & end_ok[e[:, 1]]]
        if e.shape[0]:
            e = e[self.segments_clear(cc[e[:, 0]], cc[e[:, 1]])]
        # merge coincident Voronoi vertices (co-circular boundary points) and drop loops
        key = np.round(cc / 1e-3).astype(np.int64)
        key = key[:, 0] * 1_000_000_007 + key[:, 1]
        _, rep, vid = np.unique(key, return_index=True, return_inverse=True)
        e = vid[e]
        e = np.sort(e[e[:, 0] != e[:, 1]], axis=1)
        big = int(e.max()) + 1 if e.size else 1
        ek = unique_ints(e[:, 0] * big + e[:, 1])
        e = np.stack([ek // big, ek % big], axis=1)
        used, inv = np.unique(e.ravel(), return_inverse=True)
        e = inv.reshape(-1, 2)
        nodes, e = _densify(cc[rep[used]], e, self.params.max_edge_m / self.res)
        e = np.concatenate([e, self._bridges(nodes, e)])
        length = np.hypot(*(nodes[e[:, 0]] - nodes[e[:, 1]]).T)
        w = np.maximum(length, 1e-6)
        v = nodes.shape[0]
        mat = sparse.coo_matrix((np.concatenate([w, w]),
                                 (np.concatenate([e[:, 0], e[:, 1]]),
                                  np.concatenate([e[:, 1], e[:, 0]]))), shape=(v, v)).tocsr()
        _, piece = csgraph.connected_components(mat, directed=False)
        # pieces that come near a window edge which is not the known area's edge: a larger
        # window may extend them
        near = self.radius_m / self.res + 2 * k + 2
        u, vv = nodes[:, 0], nodes[:, 1]
        b = self.bound
        at_open = np.zeros(v, dtype=bool)
        if j0 > b[0]:
            at_open |= vv - j0 < near
        if j1 < b[1]:
            at_open |= j1 - vv < near
        if i0 > b[2]:
            at_open |= u - i0 < near
        if i1 < b[3]:
            at_open |= i1 - u < near
        piece_open = np.zeros(int(piece.max()) + 1 if v else 0, dtype=bool)
        piece_open[piece[at_open]] = True
        return Roadmap(nodes_uv=nodes, edges=e, lengths_cells=length, matrix=mat,
                       resolution=self.res, node_xy=self._xy(nodes), n_points=len(pts),
                       build_ms=ms_since(t0), piece=piece, piece_open=piece_open)

    def _bridges(self, nodes: np.ndarray, e: np.ndarray, k: int = 8,
                 reach_m: float = 3.0) -> np.ndarray:
        """Edges joining different connected pieces of the roadmap: in passages barely wider
        than the robot the sampled Voronoi edge can graze a non-traversable cell and is
        dropped, splitting the roadmap; every node is tried against its `k` nearest nodes of
        other pieces within `reach_m`, kept when the straight segment is clear."""
        from scipy.spatial import cKDTree

        v = nodes.shape[0]
        if v < 2:
            return np.zeros((0, 2), np.int64)
        mat = sparse.coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(v, v))
        n_comp, comp = csgraph.connected_components(mat, directed=False)
        if n_comp == 1:
            return np.zeros((0, 2), np.int64)
        kk = min(k + 1, v)
        d, nb = cKDTree(nodes).query(nodes, k=kk, distance_upper_bound=reach_m / self.res)
        a = np.repeat(np.arange(v), kk)
        b = nb.ravel()
        ok = np.isfinite(d.ravel()) & (b < v)
        a, b = a[ok], b[ok]
        ok = comp[a] != comp[np.minimum(b, v - 1)]
        a, b = a[ok], b[ok]
        keep = a < b
        a, b = a[keep], b[keep]
        if a.size == 0:
            return np.zeros((0, 2), np.int64)
        clear = self.segments_clear(nodes[a], nodes[b])
        return np.stack([a[clear], b[clear]], axis=1)

    # -- queries ------------------------------------------------------------------------------
    def _anchor(self, name, xy):
        """(uv of the robot, uv of the traversable point the path really starts from, label)."""
        uv = self._uv(xy)[0]
        i, j = int(math.floor(uv[0])), int(math.floor(uv[1]))
        if not self.grid.in_bounds(i, j):
            raise PathError(name, xy.tolist(), 'lies outside the grid')
        cell = self.analysis.nearest_traversable(i, j)
        if cell is None:
            raise PathError(name, xy.tolist(), 'is not in traversable space (known free with '
                            f'clearance >= {self.radius_m} m) nor within one robot radius '
                            'of it')
        comps = components(self.analysis)
        j0, _, i0, _ = comps.window
        lab = int(comps.labels[cell[1] - j0, cell[0] - i0])
        if cell == (i, j):
            return uv, uv, lab
        return uv, np.array([cell[0] + 0.5, cell[1] + 0.5]), lab

    def plan(self, start_xy, goal_xy) -> SafePath:
        """Safe path from `start_xy` to `goal_xy` (world m). Raises PathError naming the
        goal when it cannot be reached (or the start when it is not in free space)."""
        t0 = time.perf_counter()
        stages = {}
        uv, n_head, n_tail, direct = self._plan_uv(start_xy, goal_xy, stages)
        return self._result(uv, n_head, n_tail, direct, stages, t0)

    def route_uv(self, start_xy, goal_xy) -> np.ndarray:
        """The waypoints (N, 2) of `plan(start_xy, goal_xy)` in full-grid cell coordinates,
        without its clearance report. Raises PathError as `plan`."""
        return self._plan_uv(start_xy, goal_xy, {})[0]

    def _plan_uv(self, start_xy, goal_xy, stages):
        """(waypoints uv, leading escape points, trailing escape points, direct)."""
        t0 = time.perf_counter()
        s_xy = check_xy('start_xy', start_xy)
        g_xy = check_xy('goal_xy', goal_xy)
        s_uv, s_eff, s_lab = self._anchor('start_xy', s_xy)
        g_uv, g_eff, g_lab = self._anchor('goal_xy', g_xy)
        if s_lab != g_lab:
            raise PathError('goal_xy', g_xy.tolist(), 'is not reachable from start_xy '
                            f'{s_xy.tolist()} through traversable space')
        stages['anchor_ms'] = ms_since(t0)
        head = [s_uv] if s_eff is not s_uv else []
        tail = [g_uv] if g_eff is not g_uv else []
        t1 = time.perf_counter()
        margin = self.params.direct_margin_m
        if margin is not None and self.segments_clear(
                s_eff, g_eff, self.radius_m + margin)[0]:
            stages['direct_check_ms'] = ms_since(t1)
            return np.array(head + [s_eff, g_eff] + tail), len(head), len(tail), True
        stages['direct_check_ms'] = ms_since(t1)
        t1 = time.perf_counter()
        route = None
        spacing = self.params.boundary_spacing_m
        wm = self.params.window_margin_m
        margin = max(wm / self.res, 0.5 * float(np.hypot(*(g_eff - s_eff)))) \
            if wm is not None else None
        built_ms = 0.0
        for _ in range(16):
            need = self.bound if margin is None else window_around(
                np.array([s_eff, g_eff]), margin, self.bound)
            rm, built = self._roadmap_for(need, spacing)
            built_ms += rm.build_ms if built else 0.0
            route, grow = self._route(rm, s_eff, g_eff)
            if route is not None or need == self.bound or not grow:
                break
            margin *= 2.0
        self._last = rm
        if built_ms:
            stages['roadmap_ms'] = built_ms
        if route is None:
            # the pieces of the roadmap around start and goal do not meet (a passage that
            # is traversable only through a diagonal pinch of cells, which no straight
            # Voronoi edge can cross): the 8-connected grid path, pulled taut
            t2 = time.perf_counter()
            route = self._grid_route(s_eff, g_eff)
            stages['grid_fallback_ms'] = ms_since(t2)
        if built_ms:
            stages['roadmap_ms'] = built_ms
        stages['route_ms'] = ms_since(t1)
        if route is None:
            raise PathError('goal_xy', g_xy.tolist(), 'has no safe route over the Voronoi '
                            f'roadmap from start_xy {s_xy.tolist()}')
        t1 = time.perf_counter()
        route = self._simplify(route)
        stages['simplify_ms'] = ms_since(t1)
        return np.array(head + list(route) + tail), len(head), len(tail), False

    def _route(self, rm: Roadmap, s_uv, g_uv):
        """(start -> roadmap -> goal polyline (uv) or None, whether a larger window could
        help: both ends joined pieces that reach an open window edge)."""
        v = rm.nodes_uv.shape[0]
        if v == 0:
            return None, True
        joined, weights = [], []
        for end in (s_uv, g_uv):
            d = np.hypot(*(rm.nodes_uv - end).T)
            found = False
            for k in (self.params.connect_k, 4 * self.params.connect_k):
                k = min(k, v)
                near = np.argpartition(d, k - 1)[:k] if k < v else np.arange(v)
                ok = self.segments_clear(np.repeat(end[None], near.size, 0), rm.nodes_uv[near])
                if ok.any():
                    found = True
                    break
            if not found:
                return None, True
            near = near[ok]
            joined.append(near)
            weights.append(np.maximum(d[near], 1e-6))
        if not set(rm.piece[joined[0]].tolist()) & set(rm.piece[joined[1]].tolist()):
            grow = rm.piece_open[rm.piece[joined[0]]].any() and \
                rm.piece_open[rm.piece[joined[1]]].any()
            return None, bool(grow)
        # the roadmap plus the start (node v) and goal (v + 1) edges, only when they can meet:
        # two rows appended to the roadmap's CSR, one direction each (an undirected search
        # uses every edge both ways)
        base = rm.matrix
        n0, n1 = joined[0].size, joined[1].size
        end = base.indptr[-1]
        mat = sparse.csr_matrix(
            (np.concatenate([base.data, weights[0], weights[1]]),
             np.concatenate([base.indices, joined[0], joined[1]]),
             np.concatenate([base.indptr, [end + n0, end + n0 + n1]])), shape=(v + 2, v + 2))
        dist, pred = csgraph.dijkstra(mat, directed=False, indices=v, return_predecessors=True)
        if not np.isfinite(dist[v + 1]):
            return None, True
        seq = [v + 1]
        while seq[-1] != v:
            seq.append(int(pred[seq[-1]]))
        seq = seq[::-1]
        pts = [s_uv] + [rm.nodes_uv[k] for k in seq[1:-1]] + [g_uv]
        return np.array(pts), False

    def _grid_route(self, s_uv, g_uv):
        """Shortest 8-connected path over the traversable cells of the known area (the
        connectivity of `MapAnalysis.labels`), pulled taut; None if none."""
        if self._grid is None:
            self._grid = self._grid_graph()
        idx, ii, jj, mat = self._grid
        j0, _, i0, _ = self.bound
        s_cell = idx[int(s_uv[1]) - j0, int(s_uv[0]) - i0]
        g_cell = idx[int(g_uv[1]) - j0, int(g_uv[0]) - i0]
        if s_cell < 0 or g_cell < 0:
            return None
        dist, pred = csgraph.dijkstra(mat, directed=False, indices=s_cell,
                                      return_predecessors=True)
        if not np.isfinite(dist[g_cell]):
            return None
        seq = [int(g_cell)]
        while seq[-1] != s_cell:
            seq.append(int(pred[seq[-1]]))
        seq = np.array(seq[::-1])
        cells = np.stack([ii[seq] + i0 + 0.5, jj[seq] + j0 + 0.5], axis=1)
        cells[0], cells[-1] = s_uv, g_uv
        return self._pull_taut(self._pull_taut(cells, 48), 48)

    def _grid_graph(self):
        """(cell -> node image, node columns, node rows, symmetric 8-neighbour CSR graph in
        cells) of the traversable cells of the known area, built once per planner."""
        j0, j1, i0, i1 = self.bound
        t = self.analysis.traversable[j0:j1, i0:i1]
        h, w = t.shape
        idx = np.full(t.shape, -1, dtype=np.int64)
        jj, ii = nonzero2(t)
        idx[jj, ii] = np.arange(jj.size)
        rows, cols, wts = [], [], []
        for dj, di in ((0, 1), (1, 0), (1, 1), (1, -1)):
            ilo, ihi = max(0, -di), w - max(0, di)        # cells (j, i) -> (j+dj, i+di)
            ok = t[:h - dj, ilo:ihi] & t[dj:, ilo + di:ihi + di]
            r, c = np.nonzero(ok)
            c = c + ilo
            rows.append(idx[r, c])
            cols.append(idx[r + dj, c + di])
            wts.append(np.full(r.size, math.hypot(dj, di)))
        n = jj.size
        mat = sparse.coo_matrix((np.concatenate(wts), (np.concatenate(rows),
                                                       np.concatenate(cols))),
                                shape=(n, n)).tocsr()
        return idx, ii, jj, mat

    def _pull_taut(self, pts: np.ndarray, look: int) -> np.ndarray:
        """Drop polyline vertices: from each kept vertex jump to the farthest of the next
        `look` vertices in clear line (one batch of segment checks per kept vertex)."""
        out, i, n = [pts[0]], 0, len(pts)
        while i < n - 1:
            ks = np.arange(i + 1, min(n, i + 1 + look))
            ok = self.segments_clear(np.repeat(pts[i][None], ks.size, 0), pts[ks])
            i = int(ks[np.flatnonzero(ok)[-1]]) if ok.any() else i + 1
            out.append(pts[i])
        return np.array(out)

    def _simplify(self, uv: np.ndarray) -> np.ndarray:
        """Drop near-collinear roadmap vertices (shapely simplify), keeping the result only if
        each new segment is still clear."""
        tol = self.params.simplify_tol_m / self.res
        if tol <= 0 or uv.shape[0] < 3:
            return uv
        import shapely

        # merge duplicate points first (zero-length Voronoi edges)
        step = np.hypot(*np.diff(uv, axis=0).T)
        keep = np.concatenate([[True], step > 1e-9])
        uv = uv[keep]
        if uv.shape[0] < 3:
            return uv
        s = np.asarray(shapely.get_coordinates(
            shapely.simplify(shapely.linestrings(uv), tol, preserve_topology=False)))
        if s.shape[0] >= 2 and self.segments_clear(s[:-1], s[1:]).all():
            return s
        return uv

    def _result(self, uv, n_head, n_tail, direct, stages, t0) -> SafePath:
        core = uv[n_head:uv.shape[0] - n_tail]
        length = float(np.hypot(*np.diff(uv, axis=0).T).sum()) * self.res
        stages['path_total_ms'] = ms_since(t0)
        return SafePath(xy=self._xy(uv), length_m=length,
                        min_clearance_m=self.min_clearance(core), direct=direct,
                        stages_ms=stages)


def path_planner(analysis: MapAnalysis, params: PathParams | None = None) -> SafePathPlanner:
    """The cached `SafePathPlanner` of `analysis` (one roadmap per map and parameter set)."""
    params = params or PathParams()
    return cached_for(analysis, ('paths', params), lambda: SafePathPlanner(analysis, params))


def safe_path(analysis: MapAnalysis, start_xy, goal_xy,
              params: PathParams | None = None) -> SafePath:
    """Safe path start -> goal (world m) on `analysis` (see SafePathPlanner.plan)."""
    return path_planner(analysis, params).plan(start_xy, goal_xy)


def move_caster(analysis: MapAnalysis, need=None) -> tuple:
    """(caster, offset_uv, window): a ray caster over the non-traversable cells of a window
    containing `need` (default: the known area; outside the window counts as blocked), for
    exact segment checks of many segments at once; cached per analysis and window. The
    window is `need` snapped to 32-cell blocks also on small maps: its users (the subgoal
    route's corridor) need a small part of the known area, and the caster's cost (faces,
    BVH) follows its window."""
    bound = known_window(analysis) or (0, 0, 0, 0)
    need = bound if need is None else need

    def build(win):
        j0, j1, i0, i1 = win
        return (GridRayCaster(~analysis.traversable[j0:j1, i0:i1]),
                np.array([i0, j0], dtype=float), win)
    return windowed(analysis, 'move', need, bound, build, whole_below=0, block=32)
