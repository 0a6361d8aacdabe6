"""Parent robot target planning (paper Sec. IV-A): candidates by K-means on the border band,
each scored by Eq. (1)

    G = R * (1/P + alpha / L + beta * S)

R: 1 when the candidate is known free, traversable and reachable from the parent, else 0;
P: potential, the inverse of the clearance (1/m), so 1/P is the clearance in metres (with
unknown counted as an obstacle, as for traversability); L: geodesic travel distance (m) from
the parent over reachable traversable cells (`geodesic`), guarded below by `min_travel_m`;
S: expected newly scanned cells (`gain`). Paper weights: alpha = 0.01, beta = 0.001; the
paper's variants alpha = 0 (largest S) and beta = 0 (shortest travel) are plain settings.
With these units beta * S (thousands of cells) dominates, 1/P is O(1) and alpha / L is small
unless alpha is raised: see the report of the parent planner.

Only candidates with R = 1 and S >= `min_gain_cells` may be chosen; when none is left (no
border, no reachable border band, or nothing left to see) the plan says `done=True`. The
cluster count is capped at `frontier.k_max` to bound a cycle's cost; before it says "nothing
left to see" with the cap reached, the planner clusters the band again with up to
`final_k_max` clusters and scores those candidates (a long border late in a campaign has more
fragments than the cap, and one centroid for several fragments may see nothing new). If still
nothing is left to see (and `split_fragments`, the default), each cluster is split by the
border fragments its band points are nearest to, and each piece's point nearest to its mean
(of the points that see their border cell) is scored as well
(`frontier.fragment_candidates`): K-means gives a short fragment's points to a long
neighbour's cluster even below the cap, and without this a campaign can end with a whole
unseen corridor behind one such fragment.
When fewer than `min_candidates` candidates are eligible with the cap reached, the finer
clustering's other candidates are added as *reserve* candidates (`ParentPlan.reserve`),
ranked after the first clustering's: the child half tries them only when none of those can be
reached with the configured CPS constraints, and before it relaxes those constraints
(`CpsPlanner._subgoal_planners`) on the first clustering's candidates.
Candidates within `rescan_radius_m` of a station scanned before (`scanned_xy`) are not
eligible: in a static world a second scan from there sees what the first saw, whatever S
(a 2D estimate) expects - without this a campaign can scan one spot for ever.
Deterministic given `seed`. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.grid import GridMap
from cps_planner.core.frontier import (find_frontier, fragment_candidates, Frontier,
                                       FrontierParams)
from cps_planner.core.gain import expected_new_cells, GainParams, GainResult
from cps_planner.core.geodesic import auto_factor, geodesic, GeodesicField
from cps_planner.core.maps import analyze, MapAnalysis, MapParams


class PlanningError(FieldError):
    """Bad planner input or parameter; the message names the field and its value."""


def _check(name: str, value, lo: float = 0.0, strict: bool = False, integer: bool = False):
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok:
        ok = math.isfinite(float(value)) and (value > lo if strict else value >= lo)
    if ok and integer:
        ok = float(value).is_integer()
    if not ok:
        kind = 'an integer' if integer else 'a finite number'
        raise PlanningError(name, value, f'must be {kind} {">" if strict else ">="} {lo}')


@dataclass(frozen=True)
class ParentParams:
    alpha: float = 0.01             # weight of 1/L, L in metres
    beta: float = 0.001             # weight of S, S in cells
    min_gain_cells: float = 100.0   # a candidate must expect at least this many new cells
    min_travel_m: float = 0.1       # L is clamped to at least this (guards L = 0)
    geodesic_factor: int = 0        # block factor of the travel-distance graph; 0 = auto
    geodesic_max_nodes: int = 20_000  # auto factor: about this many graph nodes at most
    final_k_max: int = 96           # cluster cap of the check before "nothing left to see"
    min_candidates: int = 5         # fewer eligible at the cap: reserve candidates (0: never)
    rescan_radius_m: float = 0.5    # candidates this close to a scan station are not chosen
    split_fragments: bool = True    # before "nothing left to see": a candidate per fragment
    # (L enters Eq. 1 only as alpha / L; accuracy of the coarse factors: geodesic.py)
    map: MapParams = field(default_factory=MapParams)
    frontier: FrontierParams = field(default_factory=FrontierParams)
    gain: GainParams = field(default_factory=GainParams)

    def __post_init__(self):
        _check('alpha', self.alpha)
        _check('beta', self.beta)
        _check('min_gain_cells', self.min_gain_cells)
        _check('min_travel_m', self.min_travel_m, strict=True)
        _check('geodesic_factor', self.geodesic_factor, integer=True)
        _check('geodesic_max_nodes', self.geodesic_max_nodes, lo=1, integer=True)
        _check('final_k_max', self.final_k_max, lo=1, integer=True)
        _check('min_candidates', self.min_candidates, integer=True)
        _check('rescan_radius_m', self.rescan_radius_m)
        if not isinstance(self.split_fragments, (bool, np.bool_)):
            raise PlanningError('split_fragments', self.split_fragments, 'must be a bool')
        m = self.map
        _check('map.robot_radius_m', m.robot_radius_m)
        f = self.frontier
        _check('frontier.band_m', f.band_m, strict=True)
        _check('frontier.min_fragment_m', f.min_fragment_m)
        _check('frontier.cluster_length_m', f.cluster_length_m, strict=True)
        _check('frontier.k_max', f.k_max, lo=1, integer=True)
        _check('frontier.n_samples', f.n_samples, lo=1, integer=True)
        _check('frontier.kmeans_n_init', f.kmeans_n_init, lo=1, integer=True)
        g = self.gain
        _check('gain.range_m', g.range_m, strict=True)
        _check('gain.stride', g.stride, lo=1, integer=True)
        _check('gain.ray_spacing_cells', g.ray_spacing_cells, strict=True)
        if g.n_rays is not None:
            _check('gain.n_rays', g.n_rays, lo=8, integer=True)


@dataclass(frozen=True)
class Candidate:
    """One candidate and its Eq. (1) terms."""

    x_m: float
    y_m: float
    reachable: bool         # R
    clearance_m: float      # 1/P
    travel_m: float         # L (unclamped; inf if unreachable)
    new_cells: float        # S
    score: float            # G
    eligible: bool          # R and S >= min_gain_cells


@dataclass(frozen=True)
class ParentPlan:
    """Result of one parent planning cycle.

    Per-candidate arrays (K,): `candidates_xy` (K, 2) metres in the grid's frame,
    `candidates_ij` (K, 2) cells of `analysis.grid` (a crop of the input grid),
    `reachable` (R), `potential_per_m` (P = 1/clearance), `clearance_m` (1/P), `travel_m`
    (L), `new_cells` (S), `score` (G), `eligible`. `target_index` indexes them.
    `stages_ms`: wall time per stage in milliseconds (plus 'total').
    """

    done: bool
    reason: str
    target_xy: tuple[float, float] | None
    target_index: int | None
    parent_xy: tuple[float, float]
    start_ij: tuple[int, int] | None
    candidates_xy: np.ndarray
    candidates_ij: np.ndarray
    reachable: np.ndarray
    potential_per_m: np.ndarray
    clearance_m: np.ndarray
    travel_m: np.ndarray
    new_cells: np.ndarray
    score: np.ndarray
    eligible: np.ndarray
    analysis: MapAnalysis | None
    frontier: Frontier | None
    geodesic: GeodesicField | None
    gain: GainResult | None
    reachable_mask: np.ndarray | None
    params: ParentParams
    seed: int
    stages_ms: dict = field(default_factory=dict)
    reserve: np.ndarray | None = None   # (K,) bool: from the second, finer clustering

    @property
    def candidates(self) -> tuple[Candidate, ...]:
        return tuple(Candidate(float(x), float(y), bool(r), float(c), float(t), float(s),
                               float(g), bool(e))
                     for (x, y), r, c, t, s, g, e in zip(
                         self.candidates_xy, self.reachable, self.clearance_m, self.travel_m,
                         self.new_cells, self.score, self.eligible))

    @property
    def target(self) -> Candidate | None:
        return None if self.target_index is None else self.candidates[self.target_index]

    def border_xy(self) -> np.ndarray:
        """(M, 2) world centres of the kept border cells (the paper's cyan lines)."""
        return self._cells_xy(None if self.frontier is None else self.frontier.border)

    def walls_xy(self) -> np.ndarray:
        """(M, 2) world centres of wall cells: occupied next to known free (red lines)."""
        return self._cells_xy(None if self.frontier is None else self.frontier.walls)

    def _cells_xy(self, mask) -> np.ndarray:
        if mask is None:
            return np.zeros((0, 2))
        jj, ii = np.nonzero(mask)
        x, y = self.analysis.grid.cell_to_world(ii, jj)
        return np.stack([x, y], axis=1)


class ParentPlanner:
    """Chooses the parent's next scan position (Eq. 1). The constructor only stores
    parameters; `plan` does the work and returns a `ParentPlan`."""

    def __init__(self, params: ParentParams | None = None):
        self.params = params or ParentParams()
        if not isinstance(self.params, ParentParams):
            raise PlanningError('params', type(self.params).__name__, 'must be ParentParams')

    def plan(self, grid: GridMap, parent_xy, seed: int = 0, scanned_xy=None) -> ParentPlan:
        """Plan from the parent at `parent_xy` (x, y metres in the grid's frame) on `grid`;
        `scanned_xy` ((M, 2) m or None): the stations scanned so far. Raises PlanningError
        for a bad pose (NaN, off the grid, in an occupied or unknown cell, no traversable cell
        within reach) or bad arguments."""
        p = self.params
        scanned = self._check_scanned(scanned_xy)
        stages: dict[str, float] = {}
        t_all = time.perf_counter()
        t = t_all

        def lap(name):
            nonlocal t
            now = time.perf_counter()
            stages[name] = stages.get(name, 0.0) + (now - t) * 1e3
            t = now

        if not isinstance(grid, GridMap):
            raise PlanningError('grid', type(grid).__name__, 'must be a GridMap')
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise PlanningError('seed', seed, 'must be an integer >= 0')
        xy = self._check_pose(grid, parent_xy)
        ana = analyze(grid, p.map, crop=True)
        i, j = ana.grid.world_to_cell(xy[0], xy[1])
        start = ana.nearest_traversable(int(i), int(j))
        if start is None:
            raise PlanningError('parent_xy', xy, 'no traversable cell within robot radius '
                                f'{p.map.robot_radius_m} m + one cell: the robot is stuck')
        lap('analyze')
        labels, _ = ana.labels()
        reach = labels == labels[start[1], start[0]]
        lap('reachable')
        fr = find_frontier(ana, reach, p.frontier, int(seed))
        lap('frontier')

        def finish(reason, cands=np.zeros((0, 2), np.int64), **terms):
            k = cands.shape[0]
            zeros = np.zeros(k)
            x, y = ana.grid.cell_to_world(cands[:, 0], cands[:, 1])
            vals = dict(reachable=np.zeros(k, bool), potential_per_m=zeros,
                        clearance_m=zeros, travel_m=np.full(k, np.inf), new_cells=zeros,
                        score=zeros, eligible=np.zeros(k, bool), geodesic=None, gain=None)
            vals.update(terms)
            target = vals.pop('target', None)
            for name in ('geodesic', 'clearance', 'gain', 'score'):  # stages not run: 0 ms
                stages.setdefault(name, 0.0)
            stages['total'] = (time.perf_counter() - t_all) * 1e3
            return ParentPlan(
                done=target is None, reason=reason,
                target_xy=None if target is None else (float(x[target]), float(y[target])),
                target_index=target, parent_xy=xy, start_ij=start,
                candidates_xy=np.stack([x, y], axis=1).reshape(-1, 2), candidates_ij=cands,
                analysis=ana, frontier=fr, reachable_mask=reach, params=p, seed=int(seed),
                stages_ms=stages, **vals)

        if fr.n_fragments_kept == 0:
            return finish('no border between known free and unknown space')
        if fr.empty:
            return finish('no reachable cell near the border')
        cands = fr.candidates_ij
        factor = p.geodesic_factor or auto_factor(int(reach.sum()), p.geodesic_max_nodes)
        if not p.geodesic_factor and factor == 3:
            # factor 4 builds and searches about twice as fast as 3; on the six shared
            # maps its p95 error is <= 2.1 (factor 3: <= 1.3) cells + 1 % of the path
            factor = 4
        geo = geodesic(reach, start, ana.resolution, factor=int(factor))

        def score_all(cands):
            travel = geo.at(cands[:, 0], cands[:, 1])
            lap('geodesic')
            clear = ana.clearance_at(cands[:, 0], cands[:, 1],
                                     window_m=p.frontier.band_m + 4 * ana.resolution)
            r = reach[cands[:, 1], cands[:, 0]] & np.isfinite(travel) & (clear > 0)
            lap('clearance')
            gain = expected_new_cells(ana, cands, p.gain)
            s = gain.new_cells
            lap('gain')
            with np.errstate(divide='ignore'):
                pot = np.where(clear > 0, 1.0 / clear, np.inf)
            ll = np.maximum(travel, p.min_travel_m)
            score = np.where(r, clear + p.alpha / ll + p.beta * s, 0.0)
            eligible = r & (s >= p.min_gain_cells)
            if scanned.shape[0] and p.rescan_radius_m > 0:
                x, y = ana.grid.cell_to_world(cands[:, 0], cands[:, 1])
                d2 = (np.subtract.outer(np.asarray(x, float), scanned[:, 0]) ** 2
                      + np.subtract.outer(np.asarray(y, float), scanned[:, 1]) ** 2)
                eligible &= d2.min(axis=1) > p.rescan_radius_m ** 2
            target = int(np.argmax(np.where(eligible, score, -np.inf))) \
                if eligible.any() else None
            lap('score')
            return dict(reachable=r, potential_per_m=pot, clearance_m=clear, travel_m=travel,
                        new_cells=s, score=score, eligible=eligible, geodesic=geo, gain=gain,
                        target=target)

        terms = score_all(cands)
        finer = fr.k >= p.frontier.k_max and p.final_k_max > p.frontier.k_max
        if terms['target'] is None and finer:
            fr = find_frontier(ana, reach, replace(p.frontier, k_max=p.final_k_max),
                               int(seed))
            lap('frontier_final')
            cands = fr.candidates_ij
            terms = score_all(cands)
        elif finer and int(terms['eligible'].sum()) < p.min_candidates:
            # few eligible targets at the cap: if none of them can be reached with the CPS
            # constraints the campaign would end, while a finer clustering of the same
            # border offers others; they are ranked after the first clustering's (and so
            # tried before the child half relaxes its constraints on those)
            fr2 = find_frontier(ana, reach, replace(p.frontier, k_max=p.final_k_max),
                                int(seed))
            lap('frontier_reserve')
            more = fr2.candidates_ij
            w = ana.grid.width
            more = more[~np.isin(more[:, 1] * w + more[:, 0], cands[:, 1] * w + cands[:, 0])]
            if more.shape[0]:
                extra = score_all(more)
                for key in ('reachable', 'potential_per_m', 'clearance_m', 'travel_m',
                            'new_cells', 'score', 'eligible'):
                    terms[key] = np.concatenate([terms[key], extra[key]])
                terms['reserve'] = np.arange(cands.shape[0] + more.shape[0]) >= cands.shape[0]
                cands = np.concatenate([cands, more])
        if terms['target'] is None and p.split_fragments:
            # nothing left to see from these candidates: before saying so, give every border
            # fragment a candidate of its own (one K-means cluster may span two fragments
            # and its centroid see nothing of one of them)
            more = fragment_candidates(fr)
            w = ana.grid.width
            more = more[~np.isin(more[:, 1] * w + more[:, 0], cands[:, 1] * w + cands[:, 0])]
            lap('frontier_fragments')
            if more.shape[0]:
                extra = score_all(more)
                for key in ('reachable', 'potential_per_m', 'clearance_m', 'travel_m',
                            'new_cells', 'score', 'eligible'):
                    terms[key] = np.concatenate([terms[key], extra[key]])
                if extra['target'] is not None:
                    terms['target'] = cands.shape[0] + extra['target']
                cands = np.concatenate([cands, more])
        target = terms['target']
        reason = '' if target is not None else \
            f'nothing left to see: every candidate expects < {p.min_gain_cells} new cells' + (
                f' or lies within {p.rescan_radius_m} m of a scan station'
                if scanned.shape[0] and p.rescan_radius_m > 0 else '')
        return finish(reason, cands, **terms)

    @staticmethod
    def _check_scanned(scanned_xy) -> np.ndarray:
        if scanned_xy is None:
            return np.zeros((0, 2))
        try:
            a = np.asarray(scanned_xy, dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            raise PlanningError('scanned_xy', scanned_xy, 'must be an (M, 2) array of x, y m')
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise PlanningError(f'scanned_xy[{k}]', a[k].tolist(), 'must be finite')
        return a

    def _check_pose(self, grid: GridMap, parent_xy) -> tuple[float, float]:
        try:
            x, y = (float(v) for v in parent_xy)
        except (TypeError, ValueError):
            raise PlanningError('parent_xy', parent_xy, 'must be a pair of numbers (x, y) m')
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PlanningError('parent_xy', (x, y), 'must be finite')
        i, j = grid.world_to_cell(x, y)
        if not bool(grid.in_bounds(i, j)):
            raise PlanningError('parent_xy', (x, y), f'is off the grid {grid.bounds_xy()}')
        v = int(grid.data[int(j), int(i)])
        m = self.params.map
        if v < 0:
            raise PlanningError('parent_xy', (x, y), 'lies in an unknown cell')
        if v >= m.occupied_thresh:
            raise PlanningError('parent_xy', (x, y), f'lies in an occupied cell (value {v})')
        if v > m.free_thresh:
            raise PlanningError('parent_xy', (x, y), f'lies in a cell that is not free '
                                f'(value {v} > free_thresh {m.free_thresh})')
        return x, y
