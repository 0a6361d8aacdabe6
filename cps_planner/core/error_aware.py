"""Error-aware child placement: the children's positions that minimise the parent's predicted
uncertainty after the next CPS step (instead of Eq. (2)).

For the parent's move P -> T the children are measured from P and then resect T; the
planning error model (`cps_planner.core.error_model.ErrorModel`, the localizer's own
linearisation) predicts the parent's covariance after the resection from the parent's
covariance before the step and the geometry alone. Each placement is scored by

    cost = sqrt(DRMS^2 + (lookahead_m * sigma_yaw)^2)      [m]

the horizontal error after the step plus what the heading error adds to a point
`lookahead_m` away (the children of the next step, the next station), since a heading error
is carried into every later step. Constraints are those of Eq. (2): the AND region
(visible from both stations, total-station working distance, reachable by the child),
`min_separation_m` between children and `min_line_angle_rad` between their lines of sight
from T; the chosen cells are checked with exact line of sight.

Search (vectorised over alternatives, `ErrorModel.predict_batch`): the AND region is thinned
to <= `error_samples` cells (one per block, as for Eq. (2)); every valid pair of samples is
scored at once; further children (N > 2) are added greedily, each the sample that lowers the
cost most with the children already placed; then each child in turn moves to the best
AND cell near its pick (coordinate descent, one round). Children already in the AND region
may stay (as in the paper): the placement with them staying is kept unless moving them
lowers the cost by more than `stay_tolerance` (relative).

With the default total station (2 mm + 2 ppm ranges, 1 arcsec angles) the cost falls as
the children move apart and away from T: far-apart children (angle between their lines of
sight well above 90 deg, wide baseline) fix the heading best, since their positions are
known to a few millimetres radially while the angles are almost exact. No rclpy.
"""
from __future__ import annotations

from functools import lru_cache
import math
import time

import numpy as np

from cps_planner.core.error_model import ErrorModel
from cps_planner.core.visibility import ms_since

REFINE_CANDIDATES = 256      # AND cells scored per child in the refinement (random subset)


def default_model() -> ErrorModel:
    """The planning error model with the project's default total station and heights."""
    return ErrorModel(mode='3d', total_station_height_m=1.2, marker_height_m=0.6)


def prior_from(parent_xy, parent_cov=None) -> tuple[np.ndarray, np.ndarray]:
    """(pose4 (x, y, 0, 0), cov4 (4, 4)) of the parent before a step. parent_cov: None (an
    exact pose), (4, 4) over (x, y, z, yaw) or a ROS (6, 6) (x, y, z, roll, pitch, yaw)."""
    xy = np.asarray(parent_xy, dtype=float).reshape(-1)[:2]
    pose = np.array([xy[0], xy[1], 0.0, 0.0])
    if parent_cov is None:
        return pose, np.zeros((4, 4))
    c = np.asarray(parent_cov, dtype=float)
    if c.shape == (6, 6):
        k = [0, 1, 2, 5]
        c = c[np.ix_(k, k)]
    if c.shape != (4, 4) or not np.all(np.isfinite(c)):
        raise ValueError(f'parent_cov: shape {c.shape}, expected finite (4, 4) or (6, 6)')
    return pose, 0.5 * (c + c.T)


def placement_cost(model: ErrorModel, prior, children_xy, target_xy,
                   lookahead_m: float) -> np.ndarray:
    """(A,) cost [m] of A placements `children_xy` (A, K, 2) for the move to `target_xy`
    from the parent state `prior` (pose4, cov4); inf where the geometry is degenerate."""
    ch = np.asarray(children_xy, dtype=float)
    if ch.shape[0] == 0:
        return np.zeros(0)
    t = np.broadcast_to(np.asarray(target_xy, dtype=float)[:2], (ch.shape[0], 2))
    pred = model.predict_batch(prior[0], prior[1], ch, t)
    return pred.cost(lookahead_m)


def placement_cost_indexed(model: ErrorModel, prior, points_xy, index, target_xy,
                           lookahead_m: float) -> np.ndarray:
    """`placement_cost(model, prior, points_xy[index], target_xy, lookahead_m)`: the A
    placements as rows `index` (A, K) of the distinct positions `points_xy` (U, 2), each
    position's own terms computed once (`ErrorModel.predict_batch_indexed`)."""
    index = np.asarray(index)
    if index.shape[0] == 0:
        return np.zeros(0)
    pred = model.predict_batch_indexed(prior[0], prior[1], points_xy, index,
                                       np.asarray(target_xy, dtype=float)[:2])
    return pred.cost(lookahead_m)


@lru_cache(maxsize=64)
def _pairs(n: int):
    """`np.triu_indices(n, 1)`, read-only, cached per sample count."""
    ia, ib = np.triu_indices(n, 1)
    ia.flags.writeable = False
    ib.flags.writeable = False
    return ia, ib


class _ErrorAwareSearch:
    """One error-aware placement over the state of a child `_Search` (region, sight, rng)."""

    def __init__(self, search, model: ErrorModel | None, prior):
        self.s = search
        self.pr = search.params
        self.model = model or default_model()
        self.prior = prior if prior is not None else prior_from(search.p)
        self.calls = 0
        self._fixed_set: set = set()
        self._known: dict = {}      # placement (bytes of its (K, 2) array) -> cost

    def cost(self, children_xy) -> np.ndarray:
        if children_xy.shape[0] == 1:
            # one placement already scored in a batch (the refinement's current or chosen
            # one): the model scores every alternative of a batch on its own (per-alternative
            # array operations only, the small matrices written out element by element), so
            # its row is this placement's cost, bit for bit.
            hit = self._known.get(np.ascontiguousarray(children_xy[0]).tobytes())
            if hit is not None:
                return np.array([hit])
        self.calls += 1
        return placement_cost(self.model, self.prior, children_xy, self.s.t,
                              self.pr.error_lookahead_m)

    def cost_indexed(self, points_xy, index) -> np.ndarray:
        """`cost(points_xy[index])`, each distinct position's own terms computed once."""
        self.calls += 1
        return placement_cost_indexed(self.model, self.prior, points_xy, index, self.s.t,
                                      self.pr.error_lookahead_m)

    def _remember(self, placement, cost: float):
        self._known[np.ascontiguousarray(placement).tobytes()] = float(cost)

    # -- building blocks ----------------------------------------------------------------------
    def _valid_for(self, k, xy, lab, placed_xy) -> np.ndarray:
        s = self.s
        return (lab == s.kid_labels[k]) & s._clear_of(xy, placed_xy) & \
            s._line_ok(xy, placed_xy)

    def _best_pair(self, targets, a_k, b_k, sxy, s_lab, others_xy):
        """Put children a_k, b_k on the best pair of samples (with `others_xy` placed);
        False when no pair fits."""
        s = self.s
        ia, ib = _pairs(sxy.shape[0])
        ok = ia >= 0
        if len(others_xy):
            ok_each = s._clear_of(sxy, others_xy) & s._line_ok(sxy, others_xy)
            ok &= ok_each[ia] & ok_each[ib]
        d2 = ((sxy[ia] - sxy[ib]) ** 2).sum(-1)
        ok &= d2 >= self.pr.min_separation_m ** 2
        for bearing in (s._bearing, s._bearing_p):     # spread seen from T and from P
            b = bearing(sxy)                               # per sample, then per pair
            ba, bb = b[ia], b[ib]
            gap = np.abs(ba - bb) % (2 * np.pi)
            gap = np.minimum(gap, 2 * np.pi - gap)
            ok &= np.minimum(gap, np.pi - gap) >= self.pr.min_line_angle_rad
        la, lb = s_lab == s.kid_labels[a_k], s_lab == s.kid_labels[b_k]
        fwd = la[ia] & lb[ib]
        rev = la[ib] & lb[ia]
        ok &= fwd | rev
        ia, ib, fwd, rev = ia[ok], ib[ok], fwd[ok], rev[ok]
        if ia.size == 0:
            return False
        rest = np.asarray(others_xy, dtype=float).reshape(-1, 2)
        # the placements (sxy[ia], sxy[ib], rest...) as rows of the samples and the rest
        n = sxy.shape[0]
        index = np.concatenate([ia[:, None], ib[:, None], np.broadcast_to(
            np.arange(n, n + rest.shape[0])[None], (ia.size, rest.shape[0]))], 1)
        c = self.cost_indexed(np.concatenate([sxy, rest]), index)
        m = int(np.argmin(c))
        if not np.isfinite(c[m]):
            return False
        x, y = sxy[ia[m]], sxy[ib[m]]
        if fwd[m] and rev[m]:              # both orientations valid: the shorter travel
            keep = np.hypot(*(x - s.kids[a_k])) + np.hypot(*(y - s.kids[b_k]))
            swap = np.hypot(*(y - s.kids[a_k])) + np.hypot(*(x - s.kids[b_k]))
            if swap < keep:
                x, y = y, x
        elif not fwd[m]:
            x, y = y, x
        targets[a_k], targets[b_k] = x, y
        return True

    def _best_one(self, targets, k, placed, sxy, s_lab) -> bool:
        """Put child k on the sample that gives the lowest cost with `placed` children."""
        others = targets[placed]
        ok = self._valid_for(k, sxy, s_lab, others)
        if not ok.any():
            return False
        cand = sxy[ok]
        r = others.shape[0]             # placements (others..., cand[j]) as rows of both
        index = np.concatenate([np.broadcast_to(np.arange(r)[None], (cand.shape[0], r)),
                                np.arange(r, r + cand.shape[0])[:, None]], 1)
        c = self.cost_indexed(np.concatenate([others, cand]), index)
        m = int(np.argmin(c))
        if not np.isfinite(c[m]):
            return False
        targets[k] = cand[m]
        return True

    def _refine(self, targets, k, radius_m) -> bool:
        """Move child k to the best AND cell within `radius_m` (square) of its target, the
        others fixed; True when it moved."""
        s = self.s
        reg = s.region
        others_idx = [q for q in range(s.n) if q != k]
        others = targets[others_idx]
        rad = max(1, int(math.ceil(radius_m / s.res)))
        i, j = s.a.grid.world_to_cell(targets[k, 0], targets[k, 1])
        cand = reg.near(int(j), int(i), rad)
        if cand.size == 0:
            return False
        if cand.size > REFINE_CANDIDATES:
            cand = s.rng.choice(cand, REFINE_CANDIDATES, replace=False)
        c_xy = reg.xy_of(cand)
        ok = self._valid_for(k, c_xy, reg.labels[cand], others)
        c_xy = c_xy[ok]
        if c_xy.shape[0] == 0:
            return False
        # placements: the current one, then child k on each candidate (rows of both)
        n = targets.shape[0]
        index = np.repeat(np.arange(n)[None], c_xy.shape[0] + 1, 0)
        index[1:, k] = np.arange(n, n + c_xy.shape[0])
        c = self.cost_indexed(np.concatenate([targets, c_xy]), index)
        self._remember(targets, c[0])
        order = np.argsort(c[1:])[:8]
        order = order[c[1:][order] < c[0] * (1.0 - 1e-6)]
        if order.size == 0:
            return False
        pick = c_xy[order]
        sees = np.flatnonzero(s._sees_both(pick))
        if sees.size == 0:
            return False
        targets[k] = pick[sees[0]]
        self._remember(targets, c[1 + order[sees[0]]])
        return True

    def _complete(self, targets, placed, todo, sxy, s_lab, radius_m):
        """Place `todo` given `placed` (pair first when nothing is placed), refine the moved
        ones; (targets, cost) or None when no valid placement exists."""
        targets = targets.copy()
        placed, todo = list(placed), list(todo)
        if not placed:
            if not self._best_pair(targets, todo[0], todo[1], sxy, s_lab, np.zeros((0, 2))):
                return None
            placed += todo[:2]
            todo = todo[2:]
        moved = [k for k in range(self.s.n) if k not in self._fixed_set]
        for k in todo:
            if not self._best_one(targets, k, placed, sxy, s_lab):
                return None
            placed.append(k)
        for _ in range(max(1, self.pr.refine_rounds)):
            if not any([self._refine(targets, k, radius_m) for k in moved]):
                break
        c = float(self.cost(targets[None])[0])
        return (targets, c) if math.isfinite(c) else None

    # -- the search -----------------------------------------------------------------------------
    def run(self, targets, fixed, free):
        from cps_planner.core.child import block_samples   # child imports this module

        s = self.s
        st = s.stages
        t0 = time.perf_counter()
        reg = s.region
        idx = block_samples(reg, s.rng.random(reg.count), self.pr.error_samples)
        sxy = reg.xy_of(idx)
        ok = s._sees_both(sxy)
        idx, sxy = idx[ok], sxy[ok]
        s_lab = reg.labels[idx]
        st['samples_ms'] = ms_since(t0)
        if idx.size == 0:
            return s._invalid('no sampled AND cell has exact line of sight to both stations',
                              targets, ~fixed)
        block_m = math.sqrt(reg.count / max(1, idx.size)) * reg.stride * s.res
        radius_m = block_m + s.res
        t0 = time.perf_counter()
        options = []
        self._fixed_set = set()
        if fixed.any():                     # the children in the AND region stay
            self._fixed_set = {int(k) for k in np.flatnonzero(fixed)}
            if free:
                r = self._complete(targets, sorted(self._fixed_set), free, sxy, s_lab,
                                   radius_m)
            else:
                c = float(self.cost(targets[None])[0])
                r = (targets.copy(), c) if math.isfinite(c) else None
            if r is not None:
                options.append((r[1] / (1.0 + self.pr.stay_tolerance), r[0], fixed))
        self._fixed_set = set()
        allt = np.full_like(targets, np.nan)
        r = self._complete(allt, [], list(range(s.n)), sxy, s_lab, radius_m)
        if r is not None:
            options.append((r[1], r[0], np.zeros(s.n, dtype=bool)))
        st['error_aware_ms'] = ms_since(t0)
        st['error_model_calls'] = float(self.calls)
        if not options:
            return s._invalid('no placement of the children in the AND region keeps '
                              'min_separation_m and min_line_angle_rad apart with a valid '
                              'resection geometry', targets, ~fixed, sxy)
        _, best, kept = min(options, key=lambda o: o[0])
        return s._finish(best, kept, sxy)


def place_children(search, targets, fixed, free, model: ErrorModel | None = None,
                   prior=None):
    """Error-aware targets for a child `_Search` (`cps_planner.core.child`): returns its
    ChildPlan. prior: (pose4, cov4) of the parent before the step (None: exact at P)."""
    return _ErrorAwareSearch(search, model, prior).run(targets, fixed, free)
