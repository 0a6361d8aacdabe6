"""Target positions of the child robots (paper Section IV-B, Eq. (2)).

For the parent's move P -> T the children must stand in the AND region (visible from P and
from T, within the total station's working distance, reachable). Each child placement is
scored with Eq. (2) of the paper, evaluated for a pair of children at once:

    Gc(a, b) = (1/P(a) + 1/P(b)) / 2 + alpha_c / |theta(a, b) - theta_t|
               + beta_c * (1/|D(a) - D_t| + 1/|D(b) - D_t|) / 2

where 1/P is the clearance (m, capped at `clearance_cap_m`), theta(a, b) the angle between
the two children seen from T (theta_t = 90 deg), D the distance of a child from T (m). The
per-child terms (clearance and distance) are *averaged* over the pair, so a pair's score is
on the same scale as one child's; each division is guarded as 1 / max(|x|, eps) (so a term
is capped at 1/eps). For N > 2 children the group score is the mean of Gc over all pairs.

Search: the AND region is thinned to <= `max_samples` representative cells (one seeded random
cell per square block of cells, the block size grown until few enough remain); all pairs
of samples are scored as one matrix and the best pair is taken, then refined by coordinate
ascent over the AND cells near each pick (angle and distance terms for all of them, the
exact clearance for the 32 best: the capped clearance term adds at most clearance_cap_m / 2).
A child already inside the AND region stays where it is (paper) and the others are scored
against it. Children keep `min_separation_m` apart, and every chosen cell is re-checked with
exact line of sight to both stations.

N > 2 (CPS-VIII flew four): the first two children form the Eq. (2) pair; each further child
is added greedily maximising its own clearance and distance terms + alpha_c x the smallest
angle (rad) between its line of sight from T and those of the children already placed,
taken modulo 180 deg (a child opposite another adds no new direction for the total
station's fix). For four children this gives lines of sight 45 deg apart (modulo 180 deg),
the evenly spread set; `ChildPlan.score` stays the mean of Eq. (2) over all pairs.

Strategies: 'score' (the above), 'random' (uniformly random valid cells, seeded: condition
(a) of the paper's simulations) and 'error_aware' (the placement with the lowest predicted
parent error after the step, `cps_planner.core.error_aware`; it needs the parent's
covariance: `ChildPlanner.set_prior`); conditions (b)-(d) are weight settings of
alpha_c/beta_c.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from cps_planner.core.maps import MapAnalysis
from cps_planner.core.visibility import (
    _and_region, AndRegion, capped_clearance, check_blocked_lines, check_xy, check_xy_array,
    components, ms_since, pair_window, PlanningError, sight_map, SightMap, VisibilityParams,
    window_contains)

STRATEGIES = ('score', 'random', 'error_aware')


@dataclass(frozen=True)
class ChildParams:
    """Weights and limits of the child placement (Eq. (2)).

    alpha_c, beta_c: weights of the angle and distance terms (-). d_target_m: D_t (m).
    theta_target_rad: theta_t (rad). eps_angle_rad / eps_dist_m: guards of the divisions.
    clearance_cap_m: cap of the clearance term 1/P (m). min_separation_m: least distance
    between two children (m). max_samples: AND cells scored as a pair matrix.
    refine_rounds: coordinate-ascent rounds of the pair over the AND cells near each pick.
    strategy: 'score' or 'random'. keep_inside: a child already in the AND region stays.
    region_stride: the AND region is searched on the lattice of every region_stride-th row
    and column (plus the children's own cells): 1 is every cell; 2 (0.2 m at 0.1 m/cell)
    costs a quarter and moves a pick by at most a cell.
    blocked_radius_m: round a sight line the total station found blocked (`set_blocked`),
    the AND cells this close to it, from its child's position outwards, are left out (m).
    """

    alpha_c: float = 1.0
    beta_c: float = 1.0
    d_target_m: float = 3.0
    theta_target_rad: float = math.pi / 2.0
    eps_angle_rad: float = math.radians(1.0)
    eps_dist_m: float = 0.05
    clearance_cap_m: float = 1.0
    min_separation_m: float = 1.0
    max_samples: int = 150
    refine_rounds: int = 1
    strategy: str = 'score'
    keep_inside: bool = True
    region_stride: int = 2
    min_line_angle_rad: float = math.radians(20.0)   # hard: lines of sight from T apart
    error_lookahead_m: float = 10.0   # error_aware: heading error weighed at this distance
    error_samples: int = 60           # error_aware: AND cells scored as pairs
    stay_tolerance: float = 0.1       # error_aware: children stay unless moving gains more
    blocked_radius_m: float = 0.5     # a sight line found blocked rules out this much round it

    def __post_init__(self):
        for name in ('alpha_c', 'beta_c', 'd_target_m', 'clearance_cap_m',
                     'min_separation_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise PlanningError(name, v, 'must be a finite number >= 0')
        for name in ('eps_angle_rad', 'eps_dist_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise PlanningError(name, v, 'must be a finite number > 0')
        if not (0.0 <= self.min_line_angle_rad < math.pi / 2):
            raise PlanningError('min_line_angle_rad', self.min_line_angle_rad,
                                'must be in [0, pi/2)')
        if not (0.0 <= self.theta_target_rad <= math.pi):
            raise PlanningError('theta_target_rad', self.theta_target_rad,
                                'must be in [0, pi]')
        if not isinstance(self.max_samples, int) or self.max_samples < 2:
            raise PlanningError('max_samples', self.max_samples, 'must be an int >= 2')
        if not isinstance(self.region_stride, int) or self.region_stride < 1:
            raise PlanningError('region_stride', self.region_stride, 'must be an int >= 1')
        if not isinstance(self.refine_rounds, int) or self.refine_rounds < 0:
            raise PlanningError('refine_rounds', self.refine_rounds, 'must be an int >= 0')
        for name in ('error_lookahead_m', 'stay_tolerance', 'blocked_radius_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise PlanningError(name, v, 'must be a finite number >= 0')
        if not isinstance(self.error_samples, int) or self.error_samples < 2:
            raise PlanningError('error_samples', self.error_samples, 'must be an int >= 2')
        if self.strategy not in STRATEGIES:
            raise PlanningError('strategy', self.strategy, f'must be one of {STRATEGIES}')


@dataclass(frozen=True)
class ChildPlan:
    """Child targets for one parent move.

    targets_xy: (N, 2) world metres (NaN rows for children that could not be placed).
    moved: (N,) bool, False for a child that stays (already in the AND region).
    valid: every child has a target. reason: why not, else ''.
    score: mean over pairs of Eq. (2) (for N = 2 Eq. (2) itself); nan when invalid.
    angles_rad: (N, N) angles between children seen from the target station.
    dist_m: (N,) distances of the targets from the target station.
    and_region: the AND region used. samples_xy: (M, 2) sampled AND cells.
    stages_ms: time per stage.
    """

    targets_xy: np.ndarray
    moved: np.ndarray
    valid: bool
    reason: str
    score: float
    angles_rad: np.ndarray
    dist_m: np.ndarray
    and_region: AndRegion
    samples_xy: np.ndarray
    parent_xy: np.ndarray
    target_xy: np.ndarray
    stages_ms: dict = field(default_factory=dict)

    @property
    def min_angle_rad(self) -> float:
        """Smallest angle between two children seen from the target station."""
        n = self.angles_rad.shape[0]
        if n < 2 or not self.valid:
            return float('nan')
        iu = np.triu_indices(n, 1)
        return float(self.angles_rad[iu].min())

    @property
    def min_line_angle_rad(self) -> float:
        """Smallest angle between two children's lines of sight from T, modulo pi."""
        n = self.angles_rad.shape[0]
        if n < 2 or not self.valid:
            return float('nan')
        a = self.angles_rad[np.triu_indices(n, 1)]
        return float(np.minimum(a, np.pi - a).min())

    @property
    def spread_line_angle_rad(self) -> float:
        """The resection's spread: over the pairs of children, the largest of the smaller of
        their two line-of-sight angles (modulo pi) seen from the target and the current
        station. A valid plan has it >= min_line_angle_rad; with two children it is the
        pair's."""
        n = self.targets_xy.shape[0]
        if n < 2 or not self.valid:
            return float('nan')
        iu = np.triu_indices(n, 1)
        lines = []
        for station in (self.target_xy, self.parent_xy):
            a = angles_between(self.targets_xy, np.asarray(station, float))[iu]
            lines.append(np.minimum(a, np.pi - a))
        return float(np.minimum(*lines).max())


# -- Eq. (2) ---------------------------------------------------------------------------------
def child_terms(clearance_m, dist_m, params: ChildParams) -> np.ndarray:
    """Per-child part of Eq. (2): capped clearance (1/P) + beta_c / |D - D_t| (guarded)."""
    c = np.minimum(np.asarray(clearance_m, float), params.clearance_cap_m)
    dd = np.maximum(np.abs(np.asarray(dist_m, float) - params.d_target_m), params.eps_dist_m)
    return c + params.beta_c / dd


def pair_scores(term_a, bearing_a, term_b, bearing_b, params: ChildParams) -> np.ndarray:
    """(A, B) Gc of every pair (a, b): mean of the per-child terms + alpha_c / |theta -
    theta_t| (guarded), theta the angle between the bearings (rad) seen from T."""
    th = bearing_gap(np.asarray(bearing_a)[:, None], np.asarray(bearing_b)[None, :])
    da = np.maximum(np.abs(th - params.theta_target_rad), params.eps_angle_rad)
    return 0.5 * (np.asarray(term_a)[:, None] + np.asarray(term_b)[None, :]) \
        + params.alpha_c / da


def bearing_gap(a, b) -> np.ndarray:
    """Unsigned angle (rad, [0, pi]) between bearings `a` and `b` (broadcast)."""
    d = np.abs(a - b) % (2.0 * np.pi)
    return np.minimum(d, 2.0 * np.pi - d)


def angles_between(xy, t_xy) -> np.ndarray:
    """(N, N) angles (rad, [0, pi]) between the points `xy` seen from `t_xy`."""
    b = np.arctan2(xy[:, 1] - t_xy[1], xy[:, 0] - t_xy[0])
    return bearing_gap(b[:, None], b[None, :])


# -- sampling --------------------------------------------------------------------------------
def block_samples(region: AndRegion, key: np.ndarray, max_samples: int) -> np.ndarray:
    """Indices into the region's cells: one cell per square block (the one with the largest
    `key`), the block size grown until at most `max_samples` blocks are occupied."""
    k = region.count
    if k <= max_samples:
        return np.arange(k)
    j0, j1, i0, i1 = region.window
    r = region.rows - j0
    c = region.cols - i0
    s = max(1, int(math.ceil(region.stride * math.sqrt(k / max_samples))))
    while True:
        nbc = (i1 - i0) // s + 1
        ids = (r // s) * nbc + c // s
        nb = ((j1 - j0) // s + 1) * nbc
        occ = np.bincount(ids, minlength=nb) > 0
        if int(occ.sum()) <= max_samples:
            break
        s = int(math.ceil(s * 1.2))
    best = np.full(nb, -np.inf)
    np.maximum.at(best, ids, key)
    return np.flatnonzero(key == best[ids])


# -- the planner -----------------------------------------------------------------------------
class ChildPlanner:
    """Eq. (2) child placement; the constructor only stores parameters."""

    def __init__(self, params: ChildParams | None = None,
                 visibility: VisibilityParams | None = None, seed: int = 0):
        self.params = params or ChildParams()
        self.visibility = visibility or VisibilityParams()
        self.seed = seed
        self.prior = None          # error_aware: (pose4, cov4) of the parent before a step
        self.error_model = None
        self.blocked = np.zeros((0, 2, 2))   # sight lines the total station found blocked

    def set_blocked(self, lines=None):
        """Sight lines the total station found blocked: (M, 2, 2), each (station xy, child
        xy) in m, or None for none. From a station within `blocked_radius_m` of such a
        station, the AND region leaves out the cells round the line from its child's
        position outwards (`visibility.blocked_by_lines`), so that a placement that failed
        is not planned again from the same inputs."""
        self.blocked = check_blocked_lines('blocked_lines', lines)

    def set_prior(self, parent_xy=None, parent_cov=None):
        """The parent's estimate before the next step, for 'error_aware': `parent_cov`
        (4, 4) over (x, y, z, yaw) or ROS (6, 6) [m², rad²]; None resets (each step is then
        scored from an exact pose at its own station)."""
        from cps_planner.core.error_aware import prior_from

        self.prior = None if parent_xy is None else prior_from(parent_xy, parent_cov)

    def plan(self, analysis: MapAnalysis, parent_xy, target_xy, children_xy,
             sight: SightMap | None = None) -> ChildPlan:
        """Targets for the children at `children_xy` ((N, 2) m, N >= 2) when the parent moves
        from `parent_xy` to `target_xy` (m). Never raises for geometry (an impossible
        placement is an invalid plan with a reason); raises PlanningError for bad input.
        `sight`: a SightMap to use (its window must cover both stations' ranges), e.g. one
        shared by the stations of a subgoal walk; by default a cached one is taken."""
        t0 = time.perf_counter()
        p = check_xy('parent_xy', parent_xy)
        t = check_xy('target_xy', target_xy)
        kids = check_xy_array('children_xy', children_xy, min_rows=2)
        g = analysis.grid
        for name, q in [('parent_xy', p), ('target_xy', t)] + [
                (f'children_xy[{k}]', kids[k]) for k in range(kids.shape[0])]:
            i, j = g.world_to_cell(q[0], q[1])
            if not g.in_bounds(int(i), int(j)):
                raise PlanningError(name, q.tolist(), 'lies outside the grid')
        need = pair_window(analysis, [p, t], self.visibility)
        if sight is None or not window_contains(sight.window, need):
            sight = sight_map(analysis, self.visibility, need)
        comps = components(analysis)
        stages = {}
        t1 = time.perf_counter()
        kid_labels = np.array([comps.label_at(analysis, q) for q in kids])
        stages['child_labels_ms'] = ms_since(t1)
        region = _and_region(sight, comps, p, t, self.visibility,
                             sorted(set(kid_labels.tolist()) - {0}), self.params.region_stride,
                             kids if self.params.keep_inside else None, self.blocked,
                             self.params.blocked_radius_m)
        stages.update(region.stages_ms)
        search = _Search(analysis, sight, region, p, t, kids, kid_labels, self.params,
                         self.visibility, np.random.default_rng(self.seed), stages)
        if self.params.strategy == 'error_aware':
            from cps_planner.core.error_aware import default_model, prior_from

            if self.error_model is None:
                self.error_model = default_model()
            prior = self.prior
            if prior is not None:      # the covariance is the parent's, at this station
                prior = prior_from(p, prior[1])
            search.error_model, search.prior = self.error_model, prior
        out = search.run()
        stages['child_total_ms'] = ms_since(t0)
        return out


def plan_children(analysis: MapAnalysis, parent_xy, target_xy, children_xy,
                  params: ChildParams | None = None,
                  visibility: VisibilityParams | None = None, seed: int = 0) -> ChildPlan:
    """Functional form of `ChildPlanner(params, visibility, seed).plan(...)`."""
    return ChildPlanner(params, visibility, seed).plan(analysis, parent_xy, target_xy,
                                                       children_xy)


class _Search:
    """One child placement: the sequential part (staying children, the Eq. (2) pair, greedy
    additions, refinement) over vectorised scoring."""

    def __init__(self, analysis, sight, region, p, t, kids, kid_labels, params, vis, rng,
                 stages):
        self.a = analysis
        self.sight = sight
        self.region = region
        self.p, self.t = p, t
        self.kids = kids
        self.kid_labels = kid_labels
        self.params = params
        self.vis = vis
        self.rng = rng
        self.stages = stages
        self.n = kids.shape[0]
        self.res = analysis.grid.resolution

    # -- helpers --------------------------------------------------------------------------------
    def _bearing(self, xy):
        return np.arctan2(xy[:, 1] - self.t[1], xy[:, 0] - self.t[0])

    def _bearing_p(self, xy):
        """Bearings from the current station P: the children must be spread seen from P
        too, so that a parent that fails to be located at T can drive back and be located
        at P again by a resection (a CPS step is undone only that way)."""
        return np.arctan2(xy[:, 1] - self.p[1], xy[:, 0] - self.p[0])

    def _terms(self, xy, clearance):
        d = np.hypot(xy[:, 0] - self.t[0], xy[:, 1] - self.t[1])
        return child_terms(clearance, d, self.params)

    def _clearance_at(self, xy):
        i, j = self.a.grid.world_to_cell(xy[:, 0], xy[:, 1])
        return capped_clearance(self.a, j, i, self.params.clearance_cap_m)

    def _pair_fn(self, partner_xy):
        """Eq. (2) of a candidate with the child at `partner_xy`; clearance weight 1/2."""
        q = partner_xy[None]
        pt, pb = self._terms(q, self._clearance_at(q)), self._bearing(q)

        def score(xy, clear):
            return pair_scores(self._terms(xy, clear), self._bearing(xy), pt, pb,
                               self.params)[:, 0]
        return score, 0.5

    def _spread_fn(self, others_xy):
        """Score of a further child (N > 2): its own clearance and distance terms + alpha_c x
        the smallest angle between its line of sight from T and the others' (mod pi, rad)."""
        ob = self._bearing(others_xy)

        def score(xy, clear):
            gap = bearing_gap(self._bearing(xy)[:, None], ob[None, :])
            line = np.minimum(gap, np.pi - gap).min(axis=1)
            return self._terms(xy, clear) + self.params.alpha_c * line
        return score, 1.0

    def _line_ok(self, xy, placed_xy) -> np.ndarray:
        """(K,) bool: adding `xy` to the placed children leaves a pair of them whose lines of
        sight are at least min_line_angle_rad apart (modulo pi) seen from T and from P; a
        resection needs children spread in angle. With one placed child that is `xy` spread
        from it; when the placed ones hold such a pair already, any `xy` (a third or fourth
        child adds ranges and directions in any direction, and the corridors of an office
        seldom hold N children spread pairwise)."""
        if len(placed_xy) == 0 or self.params.min_line_angle_rad <= 0:
            return np.ones(xy.shape[0], dtype=bool)
        q = np.asarray(placed_xy).reshape(-1, 2)
        if q.shape[0] >= 2 and self._spread(q, q).any():
            return np.ones(xy.shape[0], dtype=bool)
        return self._spread(xy, q).any(axis=1)

    def _spread(self, a, b) -> np.ndarray:
        """(len(a), len(b)) bool: lines of sight to a[i] and b[j] at least min_line_angle_rad
        apart (modulo pi), seen from T and from P."""
        ok = np.ones((a.shape[0], b.shape[0]), dtype=bool)
        for bearing in (self._bearing, self._bearing_p):
            gap = bearing_gap(bearing(a)[:, None], bearing(b)[None, :])
            ok &= np.minimum(gap, np.pi - gap) >= self.params.min_line_angle_rad
        return ok

    def _clear_of(self, xy, placed_xy) -> np.ndarray:
        """(K,) bool: `xy` keeps min_separation_m from every placed child."""
        if len(placed_xy) == 0:
            return np.ones(xy.shape[0], dtype=bool)
        q = np.asarray(placed_xy).reshape(-1, 2)
        d2 = ((xy[:, None, :] - q[None, :, :]) ** 2).sum(-1)
        return (d2 >= self.params.min_separation_m ** 2).all(axis=1)

    def _sees_both(self, xy) -> np.ndarray:
        """Exact line of sight from both stations to the points `xy` (K, 2)."""
        if xy.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        m = len(xy)
        both = self.sight.line_of_sight(np.concatenate([xy, xy]),
                                        np.concatenate([np.repeat(self.p[None], m, 0),
                                                        np.repeat(self.t[None], m, 0)]))
        return both[:m] & both[m:]

    def _invalid(self, reason, targets=None, moved=None, samples=None):
        targets = np.full((self.n, 2), np.nan) if targets is None else targets
        moved = np.zeros(self.n, bool) if moved is None else moved
        return ChildPlan(targets_xy=targets, moved=moved, valid=False, reason=reason,
                         score=float('nan'), angles_rad=np.full((self.n, self.n), np.nan),
                         dist_m=np.full(self.n, np.nan), and_region=self.region,
                         samples_xy=np.zeros((0, 2)) if samples is None else samples,
                         parent_xy=self.p, target_xy=self.t, stages_ms=self.stages)

    def _fixed(self) -> np.ndarray:
        """(N,) bool: children that already stand in the AND region and stay."""
        reg = self.region
        fixed = np.zeros(self.n, dtype=bool)
        if not self.params.keep_inside or reg.is_empty:
            return fixed
        i, j = self.a.grid.world_to_cell(self.kids[:, 0], self.kids[:, 1])
        for k in range(self.n):
            fixed[k] = bool(np.any((reg.rows == j[k]) & (reg.cols == i[k])))
        if fixed.any():
            q = self.kids[fixed]
            dp = np.hypot(*(q - self.p).T)
            dt = np.hypot(*(q - self.t).T)
            lo, hi = self.vis.min_range_m, self.vis.max_range_m
            ok = (dp >= lo) & (dp <= hi) & (dt >= lo) & (dt <= hi) & self._sees_both(q)
            fixed[np.flatnonzero(fixed)[~ok]] = False
        # children that stay must also be spread in angle seen from T: keep the first
        for k in np.flatnonzero(fixed)[1:]:
            prev = self.kids[np.flatnonzero(fixed[:k])]
            if not self._line_ok(self.kids[k][None], prev)[0]:
                fixed[k] = False
        return fixed

    # -- the search -----------------------------------------------------------------------------
    def run(self) -> ChildPlan:
        reg = self.region
        st = self.stages
        if reg.is_empty:
            return self._invalid(f'no AND region: {reg.reason}')
        t0 = time.perf_counter()
        fixed = self._fixed()
        st['fixed_ms'] = ms_since(t0)
        targets = np.full((self.n, 2), np.nan)
        targets[fixed] = self.kids[fixed]
        free = [int(k) for k in np.flatnonzero(~fixed)]
        if not free and self.params.strategy != 'error_aware':   # error_aware may move them
            return self._finish(targets, fixed, np.zeros((0, 2)))
        for k in free:
            if self.kid_labels[k] == 0:
                return self._invalid(f'child {k} at {self.kids[k].round(2).tolist()} stands '
                                     'in no traversable component', targets, ~fixed)
            if not reg.for_label(int(self.kid_labels[k])).any():
                return self._invalid(f'child {k} can reach no cell of the AND region',
                                     targets, ~fixed)
        t0 = time.perf_counter()
        if self.params.strategy == 'random':
            out = self._random(targets, fixed, free)
            st['random_ms'] = ms_since(t0)
            return out
        if self.params.strategy == 'error_aware':
            from cps_planner.core.error_aware import place_children

            return place_children(self, targets, fixed, free,
                                  getattr(self, 'error_model', None),
                                  getattr(self, 'prior', None))
        idx = block_samples(reg, self.rng.random(reg.count), self.params.max_samples)
        sxy = reg.xy_of(idx)
        ok = self._sees_both(sxy)
        idx, sxy = idx[ok], sxy[ok]
        s_clear = capped_clearance(self.a, reg.rows[idx], reg.cols[idx],
                                   self.params.clearance_cap_m)
        s_lab = reg.labels[idx]
        st['samples_ms'] = ms_since(t0)
        if idx.size == 0:
            return self._invalid('no sampled AND cell has exact line of sight to both '
                                 'stations', targets, ~fixed)
        block_m = math.sqrt(reg.count / max(1, idx.size)) * reg.stride * self.res
        rad = block_m + self.res
        t0 = time.perf_counter()
        placed = [int(k) for k in np.flatnonzero(fixed)]
        todo = list(free)
        t_ref = 0.0
        if not placed:                       # the best pair of samples, as one matrix
            a_k, b_k = todo[0], todo[1]
            allow_a = s_lab == self.kid_labels[a_k]
            allow_b = s_lab == self.kid_labels[b_k]
            s_term, s_bear = self._terms(sxy, s_clear), self._bearing(sxy)
            m = pair_scores(s_term, s_bear, s_term, s_bear, self.params)
            d2 = ((sxy[:, None, :] - sxy[None, :, :]) ** 2).sum(-1)
            m[~(allow_a[:, None] & allow_b[None, :])] = -np.inf
            m[d2 < self.params.min_separation_m ** 2] = -np.inf
            for bear in (s_bear, self._bearing_p(sxy)):
                gap = bearing_gap(bear[:, None], bear[None, :])
                m[np.minimum(gap, np.pi - gap) < self.params.min_line_angle_rad] = -np.inf
            np.fill_diagonal(m, -np.inf)
            flat = int(np.argmax(m))
            if not np.isfinite(m.flat[flat]):
                return self._invalid('no pair of AND cells keeps min_separation_m apart, '
                                     'min_line_angle_rad apart in angle and is reachable by '
                                     'both children', targets, ~fixed, sxy)
            ia, ib = divmod(flat, m.shape[1])
            if allow_a[ib] and allow_b[ia]:   # both orientations valid: the shorter travel
                keep = np.hypot(*(sxy[ia] - self.kids[a_k])) + \
                    np.hypot(*(sxy[ib] - self.kids[b_k]))
                swap = np.hypot(*(sxy[ib] - self.kids[a_k])) + \
                    np.hypot(*(sxy[ia] - self.kids[b_k]))
                if swap < keep:
                    ia, ib = ib, ia
            targets[a_k], targets[b_k] = sxy[ia], sxy[ib]
            placed += [a_k, b_k]
            todo = todo[2:]
            t1 = time.perf_counter()
            for _ in range(self.params.refine_rounds):
                moved = self._refine(targets, a_k, *self._pair_fn(targets[b_k]), rad,
                                     [targets[b_k]])
                moved |= self._refine(targets, b_k, *self._pair_fn(targets[a_k]), rad,
                                      [targets[a_k]])
                if not moved:
                    break
            t_ref += ms_since(t1)
        elif len(placed) == 1:              # pair with the child that stays
            k, f = todo.pop(0), placed[0]
            out = self._place(targets, k, *self._pair_fn(targets[f]), sxy, s_clear, s_lab,
                              [targets[f]])
            if out is not None:
                return self._invalid(out, targets, ~fixed, sxy)
            placed.append(k)
            t1 = time.perf_counter()
            self._refine(targets, k, *self._pair_fn(targets[f]), rad, [targets[f]])
            t_ref += ms_since(t1)
        for k in todo:                       # N > 2: greedy, widest line-of-sight spread
            others = targets[placed]
            out = self._place(targets, k, *self._spread_fn(others), sxy, s_clear, s_lab,
                              others)
            if out is not None:
                return self._invalid(out, targets, ~fixed, sxy)
            t1 = time.perf_counter()
            self._refine(targets, k, *self._spread_fn(others), rad, others)
            t_ref += ms_since(t1)
            placed.append(k)
        st['refine_ms'] = t_ref
        st['pair_matrix_ms'] = ms_since(t0) - t_ref
        return self._finish(targets, fixed, sxy)

    def _place(self, targets, k, score_fn, _w, sxy, s_clear, s_lab, others):
        """Put child k on the best sample for `score_fn`; a reason string if none fits."""
        sc = score_fn(sxy, s_clear)
        sc[s_lab != self.kid_labels[k]] = -np.inf
        sc[~self._clear_of(sxy, others)] = -np.inf
        sc[~self._line_ok(sxy, others)] = -np.inf
        ix = int(np.argmax(sc))
        if not np.isfinite(sc[ix]):
            return (f'no AND cell for child {k} keeps min_separation_m and '
                    'min_line_angle_rad from the others')
        targets[k] = sxy[ix]
        return None

    def _refine(self, targets, k, score_fn, clear_weight, radius_m, others) -> bool:
        """Move child k to the best AND cell within `radius_m` of its target (a square) for
        `score_fn`, the others fixed. The capped clearance adds at most clear_weight * cap:
        the score without it is computed for every candidate and the exact clearance only
        for the 32 best. True when the child moved."""
        reg = self.region
        pr = self.params
        rad = max(1, int(math.ceil(radius_m / self.res)))
        i, j = self.a.grid.world_to_cell(targets[k, 0], targets[k, 1])
        cand = reg.near(int(j), int(i), rad)
        cand = cand[reg.labels[cand] == self.kid_labels[k]]
        c_xy = reg.xy_of(cand)
        keep = self._clear_of(c_xy, others) & self._line_ok(c_xy, others)
        cand, c_xy = cand[keep], c_xy[keep]
        if cand.size == 0:
            return False
        rest = score_fn(c_xy, np.zeros(cand.size))
        top = np.argsort(-rest)[:32]
        c_clear = capped_clearance(self.a, reg.rows[cand[top]], reg.cols[cand[top]],
                                   pr.clearance_cap_m)
        sc = rest[top] + clear_weight * c_clear
        cur = float(score_fn(targets[k][None], self._clearance_at(targets[k][None]))[0])
        order = np.argsort(-sc)[:8]
        order = order[sc[order] > cur + 1e-9]
        if order.size == 0:
            return False
        pick_xy = c_xy[top[order]]
        ok = np.flatnonzero(self._sees_both(pick_xy))
        if ok.size == 0:
            return False
        targets[k] = pick_xy[ok[0]]
        return True

    def _random(self, targets, fixed, free):
        """Uniformly random valid cells (seeded), children in index order."""
        reg = self.region
        p_xy = [self.kids[k] for k in np.flatnonzero(fixed)]
        for k in free:
            allow = np.flatnonzero(reg.for_label(int(self.kid_labels[k])))
            axy = reg.xy_of(allow)
            allow = allow[self._clear_of(axy, p_xy) & self._line_ok(axy, p_xy)]
            if allow.size == 0:
                return self._invalid(f'no AND cell for child {k} keeps min_separation_m from '
                                     'the others', targets, ~fixed)
            pick = self.rng.choice(allow, size=min(16, allow.size), replace=False)
            pick_xy = reg.xy_of(pick)
            ok = np.flatnonzero(self._sees_both(pick_xy))
            if ok.size == 0:
                return self._invalid(f'no random AND cell for child {k} has exact line of '
                                     'sight to both stations', targets, ~fixed)
            targets[k] = pick_xy[ok[0]]
            p_xy.append(targets[k])
        return self._finish(targets, fixed, np.zeros((0, 2)))

    def _finish(self, targets, fixed, samples):
        iu = np.triu_indices(self.n, 1)
        lines = []
        for station in (self.t, self.p):
            ang = angles_between(targets, station)[iu]
            lines.append(np.minimum(ang, np.pi - ang))
        spread = np.minimum(*lines)          # per pair: the smaller of its two line angles
        if spread.max() < self.params.min_line_angle_rad - 1e-9:
            return self._invalid('children too close in angle: no two of them are '
                                 f'min_line_angle_rad apart seen from both stations (best '
                                 f'pair {np.degrees(spread.max()):.1f} deg)', targets, ~fixed,
                                 samples)
        d = np.hypot(targets[:, 0] - self.t[0], targets[:, 1] - self.t[1])
        term = self._terms(targets, self._clearance_at(targets))
        bear = self._bearing(targets)
        m = pair_scores(term, bear, term, bear, self.params)
        return ChildPlan(targets_xy=targets, moved=~fixed, valid=True, reason='',
                         score=float(m[iu].mean()), angles_rad=angles_between(targets, self.t),
                         dist_m=d, and_region=self.region, samples_xy=samples,
                         parent_xy=self.p, target_xy=self.t, stages_ms=self.stages)
