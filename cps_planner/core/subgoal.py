"""Subgoal retrieval with a visibility graph (paper Section IV-C).

When no AND region (or no valid child placement) exists between the parent's current station
P and its target T, the parent goes there in several moves. Steps (paper, 1-8):

1. Plan the children for P -> T; if that works, one step is enough.
2. Otherwise build the visibility graph and take its shortest path P -> T.
3.-7. From the station the parent is at, walk back from the goal along the path, one station
   at a time, until a station has an AND region with a valid child placement (Eq. (2)).
8. Move there (the children to their planned cells) and repeat until T is reached.

The visibility graph: obstacles are the cells that are not traversable (occupied or unknown
cells grown by the robot radius through the clearance field - the same as buffering the
obstacle polygons by the radius). Its vertices are the convex corners of those obstacles
(a 2x2 cell window with exactly one blocked cell), placed at the centre of the free cell
diagonally opposite the blocked one, thinned to one per `cluster_m` square, plus start and
goal; an edge joins two vertices whose straight segment stays in traversable cells (exact,
checked for all candidate edges at once with the Open3D grid ray caster over the
non-traversable mask). Only edges tangent to the obstacle corners at both ends are tested
(an edge that cuts into a corner is never on a shortest path). A whole office floor has
thousands of such corners, so the graph is limited to the corners within `corridor_m` of a
feasible route - the safe Voronoi-roadmap path P -> T (paths.py) pulled taut - whose own
vertices join the graph too: it always connects P and T when they are connected at all, and
its shortest path (networkx A*, Euclidean heuristic) is the shortest in that corridor.

If the path's vertices alone give no AND region from the current station, stations every
<= `max_step_m` along the path's edges are tried too. Every accepted step moves strictly
forward along the path, so the loop ends after at most (number of stations) steps; when no
station ahead works the result is "unreachable" with the reason.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from cps_planner.core.child import ChildParams, ChildPlan, ChildPlanner
from cps_planner.core.maps import MapAnalysis, nonzero2
from cps_planner.core.paths import move_caster, path_planner, PathError
from cps_planner.core.visibility import (
    check_xy, check_xy_array, components, known_window, ms_since, pair_window, PlanningError,
    sight_map, VisibilityParams, window_around)


@dataclass(frozen=True)
class SubgoalParams:
    """max_step_m: spacing of the extra stations along the path's edges (m).
    cluster_m: obstacle corners closer than this are merged into one vertex (m).
    max_vertices: the cluster size grows until at most this many corners remain.
    max_steps: hard bound on the number of moves (a safety net; progress is guaranteed).
    corridor_m: obstacle corners within this distance of the feasible route (the Voronoi
    roadmap's path P -> T pulled taut) are the graph's vertices (m)."""

    max_step_m: float = 3.0
    cluster_m: float = 0.3
    max_vertices: int = 400
    max_steps: int = 100
    corridor_m: float = 2.0

    def __post_init__(self):
        for name in ('max_step_m', 'cluster_m', 'corridor_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise PlanningError(name, v, 'must be a finite number > 0')
        for name in ('max_vertices', 'max_steps'):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise PlanningError(name, v, 'must be an int >= 1')


@dataclass(frozen=True)
class PlanStep:
    """One parent move: from_xy -> parent_xy (m), children to children_xy (N, 2) (m);
    leg_xy: the visibility-graph polyline of the move; arc_m: the station's distance along
    the whole path; is_vertex: the station is a path vertex (not a subdivision point)."""

    from_xy: np.ndarray
    parent_xy: np.ndarray
    children_xy: np.ndarray
    child_plan: ChildPlan
    leg_xy: np.ndarray
    arc_m: float
    is_vertex: bool


@dataclass(frozen=True)
class SubgoalPlan:
    """steps: the moves reaching the target (empty when unreachable). path_xy: (K, 2) the
    visibility-graph shortest path (just [P, T] when no subgoal was needed). graph: the
    networkx visibility graph (None when not built). reachable: the target is reached.
    reason: why not, else ''. used_subgoals: more than one move or a graph was needed.
    stages_ms: time per stage. stats: counts (graph vertices/edges, stations tried)."""

    steps: tuple
    path_xy: np.ndarray
    graph: object
    reachable: bool
    reason: str
    used_subgoals: bool
    stages_ms: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    @property
    def stations_xy(self) -> np.ndarray:
        """(S, 2) the parent stations of the steps, target last."""
        return np.array([s.parent_xy for s in self.steps]).reshape(-1, 2)


# -- the visibility graph --------------------------------------------------------------------
@dataclass
class VisibilityGraph:
    """Vertices (V, 2) in full-grid cell coordinates (start V-2, goal V-1), the blocked
    quadrant sign (V, 2) of each corner (0 for start/goal), and the networkx graph."""

    vertices_uv: np.ndarray
    quadrant: np.ndarray
    graph: object
    tangent_only: bool
    n_tested: int
    window: tuple = (0, 0, 0, 0)


def corner_vertices(analysis: MapAnalysis, label: int, cluster_cells: float,
                    max_vertices: int, window=None, near=None):
    """Convex corners of the non-traversable cells bordering component `label` inside
    `window` ((j0, j1, i0, i1), default the whole grid; outside it counts as blocked),
    optionally only those for which `near(vertices_uv) -> bool mask` holds, thinned to one
    per `cluster_cells` square (grown until at most `max_vertices` remain):
    (vertices_uv (V, 2) at free-cell centres, quadrant (V, 2) of the blocked cell)."""
    comps = components(analysis)
    cj0, _, ci0, _ = comps.window
    h, w = comps.labels.shape
    j0, j1, i0, i1 = window if window is not None else (cj0, cj0 + h, ci0, ci0 + w)
    sub = comps.labels[j0 - cj0:j1 - cj0, i0 - ci0:i1 - ci0]
    lab = np.pad(sub == label, 1, constant_values=False)
    a, b = lab[:-1, :-1], lab[:-1, 1:]        # cells (j, i), (j, i+1) of each 2x2 window
    c, d = lab[1:, :-1], lab[1:, 1:]          # cells (j+1, i), (j+1, i+1)
    cnt = a.astype(np.int8) + b + c + d
    jj, ii = nonzero2(cnt == 3)
    if jj.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    # blocked quadrant relative to the shared corner at padded (u, v) = (ii, jj)
    su = np.where(~a[jj, ii] | ~c[jj, ii], -1.0, 1.0)
    sv = np.where(~a[jj, ii] | ~b[jj, ii], -1.0, 1.0)
    corner = np.stack([ii + i0 - 1.0, jj + j0 - 1.0], axis=1) + 1.0   # unpadded, full grid
    quad = np.stack([su, sv], axis=1)
    verts = corner - 0.5 * quad                  # centre of the opposite (free) cell
    if near is not None:
        keep = near(verts)
        verts, quad = verts[keep], quad[keep]
        if verts.shape[0] == 0:
            return verts, quad
    size = max(1.0, cluster_cells)
    while True:
        key = np.floor(verts / size).astype(np.int64)
        key = key[:, 0] * 1_000_003 + key[:, 1]
        _, first = np.unique(key, return_index=True)
        if first.size <= max_vertices:
            break
        size *= 1.5
    first.sort()
    return verts[first], quad[first]


def _dist_to_polyline(pts: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(K,) distance from each point (K, 2) to the polyline `line` (M, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    l2 = np.maximum((ab ** 2).sum(axis=1), 1e-12)
    t = np.clip(((pts[:, None, :] - a[None]) * ab[None]).sum(-1) / l2[None], 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    return np.sqrt(((pts[:, None, :] - q) ** 2).sum(-1)).min(axis=1)


def build_visibility_graph(analysis: MapAnalysis, route_uv: np.ndarray, label: int,
                           params: SubgoalParams, tangent_only: bool = True):
    """The visibility graph over the obstacle corners of component `label` within
    `corridor_m` of the feasible route `route_uv` (start first, goal last), plus the route's
    own vertices (consecutive ones see each other, so the graph always connects start and
    goal). Edges: straight segments through traversable cells only, tested all at once with
    the ray caster; with `tangent_only`, edges that cut into a corner at an end are skipped
    (never on a shortest path)."""
    import networkx as nx

    res = analysis.grid.resolution
    corridor = params.corridor_m / res
    win = window_around(route_uv, corridor + 2, known_window(analysis) or (0, 0, 0, 0))
    caster, off, _ = move_caster(analysis, win)     # every tested segment lies in `win`
    verts, quad = corner_vertices(
        analysis, label, params.cluster_m / res, params.max_vertices, win,
        near=lambda v: _dist_to_polyline(v, route_uv) <= corridor)
    inner = route_uv[1:-1]
    verts = np.concatenate([verts, inner, route_uv[[0, -1]]])
    quad = np.concatenate([quad, np.zeros((inner.shape[0] + 2, 2))])
    n = verts.shape[0]
    iu, ju = np.triu_indices(n, 1)
    d = verts[ju] - verts[iu]
    if tangent_only:
        ta = (d[:, 0] * quad[iu, 0]) * (d[:, 1] * quad[iu, 1]) <= 0
        tb = (d[:, 0] * quad[ju, 0]) * (d[:, 1] * quad[ju, 1]) <= 0
        keep = ta & tb
        iu, ju, d = iu[keep], ju[keep], d[keep]
    ok = caster.segments_clear(verts[iu] - off, verts[ju] - off) if iu.size else \
        np.zeros(0, bool)
    # the route's own legs are feasible by construction (same caster as the taut pull)
    length = np.hypot(d[ok, 0], d[ok, 1]) * res
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_weighted_edges_from(zip(iu[ok].tolist(), ju[ok].tolist(), length.tolist()))
    return VisibilityGraph(vertices_uv=verts, quadrant=quad, graph=g,
                           tangent_only=tangent_only, n_tested=int(iu.size), window=win)


def _stations(path_uv: np.ndarray, max_step_cells: float):
    """Path vertices plus subdivision points every <= max_step along each edge:
    (points (S, 2), arc length (S,) cells, is_vertex (S,))."""
    pts, arc, isv = [path_uv[0]], [0.0], [True]
    s = 0.0
    for a, b in zip(path_uv[:-1], path_uv[1:]):
        length = float(np.hypot(*(b - a)))
        n = max(1, int(math.ceil(length / max_step_cells)))
        f = np.arange(1, n + 1) / n
        pts.extend(a + (b - a) * f[:, None])
        arc.extend(s + length * f)
        isv.extend([False] * (n - 1) + [True])
        s += length
    return np.array(pts), np.array(arc), np.array(isv)


# -- the planner -----------------------------------------------------------------------------
class SubgoalPlanner:
    """Parent/child move sequence P -> T (paper Section IV-C); constructor stores params."""

    def __init__(self, params: SubgoalParams | None = None,
                 child: ChildParams | None = None,
                 visibility: VisibilityParams | None = None, seed: int = 0):
        self.params = params or SubgoalParams()
        self.child_planner = ChildPlanner(child, visibility, seed)

    def plan(self, analysis: MapAnalysis, parent_xy, target_xy, children_xy) -> SubgoalPlan:
        """The move sequence for the parent at `parent_xy` to reach `target_xy` with the
        children at `children_xy` ((N, 2), m)."""
        t0 = time.perf_counter()
        stages = {}
        stats = {}
        p = check_xy('parent_xy', parent_xy)
        t = check_xy('target_xy', target_xy)
        kids = check_xy_array('children_xy', children_xy, min_rows=2)
        cp = self.child_planner.plan(analysis, p, t, kids)
        stages['direct_children_ms'] = cp.stages_ms.get('child_total_ms', ms_since(t0))
        if cp.valid:
            step = PlanStep(from_xy=p, parent_xy=t, children_xy=cp.targets_xy, child_plan=cp,
                            leg_xy=np.array([p, t]), arc_m=float(np.hypot(*(t - p))),
                            is_vertex=True)
            stages['subgoal_total_ms'] = ms_since(t0)
            return SubgoalPlan(steps=(step,), path_xy=np.array([p, t]), graph=None,
                               reachable=True, reason='', used_subgoals=False,
                               stages_ms=stages, stats=stats)
        # step 2: the visibility graph and its shortest path
        g = analysis.grid
        comps = components(analysis)
        lp = comps.label_at(analysis, p)
        lt = comps.label_at(analysis, t)

        def fail(reason, path=None, graph=None):
            stages['subgoal_total_ms'] = ms_since(t0)
            return SubgoalPlan(steps=(), path_xy=np.zeros((0, 2)) if path is None else path,
                               graph=graph, reachable=False, reason=reason,
                               used_subgoals=True, stages_ms=stages, stats=stats)

        if lp == 0:
            return fail(f'parent_xy {p.tolist()} is not in traversable space')
        if lt != lp:
            return fail(f'target_xy {t.tolist()} is not reachable from parent_xy '
                        f'{p.tolist()} through traversable space')
        t1 = time.perf_counter()
        s_uv = _anchor_uv(analysis, p)
        g_uv = _anchor_uv(analysis, t)
        path_uv, vg = self._shortest(analysis, s_uv, g_uv, lp, stages, stats)
        stages['visibility_graph_ms'] = ms_since(t1)
        if path_uv is None:
            return fail('no safe route from parent_xy to target_xy (Voronoi roadmap and '
                        'grid) for the visibility graph')
        path_xy = _uv_to_xy(g, path_uv)
        path_xy[0], path_xy[-1] = p, t
        # steps 3-8: walk back from the goal
        t1 = time.perf_counter()
        st_xy, st_arc, st_v = _stations(path_xy, self.params.max_step_m)
        vis = self.child_planner.visibility
        sight = sight_map(analysis, vis, pair_window(analysis, st_xy, vis))
        steps = []
        cur = 0
        cur_kids = kids
        tries = 0
        reason = ''
        while cur < len(st_xy) - 1:
            if len(steps) >= self.params.max_steps:
                reason = f'more than max_steps = {self.params.max_steps} moves needed'
                break
            ahead = np.arange(len(st_xy) - 1, cur, -1)
            order = list(ahead[st_v[ahead]]) + list(ahead[~st_v[ahead]])
            found = None
            for k in order:
                if cur == 0 and k == len(st_xy) - 1:
                    continue        # P -> T with the children where they are: failed above
                tries += 1
                plan = self.child_planner.plan(analysis, st_xy[cur], st_xy[k], cur_kids, sight)
                if plan.valid:
                    found = (k, plan)
                    break
            if found is None:
                reason = (f'no station ahead of {st_xy[cur].round(2).tolist()} (at '
                          f'{st_arc[cur]:.1f} m of {st_arc[-1]:.1f} m along the path) has an '
                          'AND region with a valid child placement')
                break
            k, plan = found
            leg = np.concatenate([[st_xy[cur]], st_xy[cur + 1:k + 1][st_v[cur + 1:k + 1]],
                                  [st_xy[k]]])
            leg = leg[np.concatenate([[True], np.any(np.diff(leg, axis=0) != 0, axis=1)])]
            steps.append(PlanStep(from_xy=st_xy[cur], parent_xy=st_xy[k],
                                  children_xy=plan.targets_xy, child_plan=plan, leg_xy=leg,
                                  arc_m=float(st_arc[k]), is_vertex=bool(st_v[k])))
            cur, cur_kids = k, plan.targets_xy
        stages['walk_ms'] = ms_since(t1)
        stats['stations'] = int(len(st_xy))
        stats['stations_tried'] = tries
        stages['subgoal_total_ms'] = ms_since(t0)
        return SubgoalPlan(steps=tuple(steps), path_xy=path_xy, graph=vg.graph,
                           reachable=not reason, reason=reason, used_subgoals=True,
                           stages_ms=stages, stats=stats)

    def _shortest(self, analysis, s_uv, g_uv, label, stages, stats):
        """Shortest visibility-graph path (uv) and the graph, None when not even the
        safe-path roadmap connects P and T. A feasible route first (the Voronoi roadmap's
        path, pulled taut), then the visibility graph over the corners around it."""
        import networkx as nx

        res = analysis.grid.resolution
        t1 = time.perf_counter()
        route = self._taut_roadmap_path(analysis, s_uv, g_uv, self.params.corridor_m / res)
        stages['vg_route_ms'] = ms_since(t1)
        if route is None:
            return None, None
        stats['vg_route_vertices'] = int(route.shape[0])
        vg = None
        for tangent in (True, False):
            t1 = time.perf_counter()
            vg = build_visibility_graph(analysis, route, label, self.params, tangent)
            stages['vg_build_ms'] = stages.get('vg_build_ms', 0.0) + ms_since(t1)
            stats['vg_vertices'] = int(vg.vertices_uv.shape[0])
            stats['vg_edges_tested'] = vg.n_tested
            stats['vg_edges'] = int(vg.graph.number_of_edges())
            n = vg.vertices_uv.shape[0]
            verts = vg.vertices_uv
            nx.set_node_attributes(vg.graph, dict(enumerate(
                map(tuple, _uv_to_xy(analysis.grid, verts).tolist()))), 'xy')

            def h(a, b):
                return float(np.hypot(*(verts[a] - verts[b]))) * res

            t1 = time.perf_counter()
            try:
                seq = nx.astar_path(vg.graph, n - 2, n - 1, heuristic=h, weight='weight')
            except nx.NetworkXNoPath:
                stages['vg_search_ms'] = stages.get('vg_search_ms', 0.0) + ms_since(t1)
                continue
            stages['vg_search_ms'] = stages.get('vg_search_ms', 0.0) + ms_since(t1)
            return verts[seq], vg
        # the caster disagreed with the route's own legs (a leg through a lattice point of a
        # diagonal pinch): the route itself is the visibility path
        return route, vg

    @staticmethod
    def _taut_roadmap_path(analysis, s_uv, g_uv, margin_cells: float = 0.0):
        """The safe roadmap path from s to g (cell coordinates) pulled taut: from each vertex
        jump to the farthest later one in straight traversable line of sight (one batch of
        rays per vertex kept). None when the roadmap has no route either. The segment
        caster covers the path's bounding box grown by `margin_cells` (the visibility
        graph's corridor reuses it)."""
        g = analysis.grid
        xy = _uv_to_xy(g, np.array([s_uv, g_uv]))
        try:
            uv = path_planner(analysis).route_uv(xy[0], xy[1])
        except PathError:
            return None
        need = window_around(uv, margin_cells + 2, known_window(analysis) or (0, 0, 0, 0))
        caster, off, _ = move_caster(analysis, need)
        out = [uv[0]]
        i, n = 0, uv.shape[0]
        while i < n - 1:
            js = np.arange(i + 1, n)
            ok = caster.segments_clear(np.repeat(uv[i][None] - off, js.size, 0), uv[js] - off)
            i = int(js[np.flatnonzero(ok)[-1]]) if ok.any() else i + 1
            out.append(uv[i])
        return np.array(out)


def plan_subgoals(analysis: MapAnalysis, parent_xy, target_xy, children_xy,
                  params: SubgoalParams | None = None, child: ChildParams | None = None,
                  visibility: VisibilityParams | None = None, seed: int = 0) -> SubgoalPlan:
    """Functional form of `SubgoalPlanner(params, child, visibility, seed).plan(...)`."""
    return SubgoalPlanner(params, child, visibility, seed).plan(analysis, parent_xy,
                                                                target_xy, children_xy)


def _anchor_uv(analysis: MapAnalysis, xy) -> np.ndarray:
    """Cell coordinates of `xy`, or of the nearest traversable cell centre when its own cell
    is not traversable."""
    g = analysis.grid
    u, v = g.world_to_cell_float(xy[0], xy[1])
    i, j = int(math.floor(u)), int(math.floor(v))
    if g.in_bounds(i, j) and analysis.traversable[j, i]:
        return np.array([float(u), float(v)])
    cell = analysis.nearest_traversable(i, j)
    return np.array([cell[0] + 0.5, cell[1] + 0.5])


def _uv_to_xy(grid, uv) -> np.ndarray:
    x, y = grid.cell_to_world(uv[:, 0] - 0.5, uv[:, 1] - 0.5)
    return np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
