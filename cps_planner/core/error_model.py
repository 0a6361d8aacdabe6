"""Planning error model: predicted CPS covariance along a planned sequence of steps.

One CPS step: the children stand at planned positions and are measured from the current
parent station, then the parent moves to the next station and resects itself from them. The
model evaluates the localizer's own linearisation (`cps_planner.core.localizer`:
`locate_step`, `resection_terms`, `resection_update`) at the planned geometry, with the
noise variances of a `TotalStationSpec` at the planned distances and no noise samples: the
predicted covariance is exactly what the localizer would report for noise-free measurements of
that geometry.

Every step re-measures all its children, so the joint covariance after a step depends only on
the parent's covariance before it; `predict` chains steps through the parent block.
`predict_batch` scores many alternatives (A leading axis) at once for a planner (a few hundred
in a few milliseconds): it needs the parent block alone, which it computes in closed form
(the resection's information from each child, plus the prior carried rigidly to the next
station; the same covariance as the localizer's algebra, see `_resected_parent_cov`). No
rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cps_planner.core.localizer import (check_spread, CpsModel, LocalizationError, locate_step,
                                        resection_terms, resection_update)
from cps_planner.core.measurement import TotalStationSpec


class ErrorModelError(ValueError):
    """Invalid planned geometry or covariance."""


@dataclass(frozen=True)
class CpsStep:
    """One planned CPS step: `children` (K, 2 or 3) child base positions [m] (z = 0 ground
    when only x, y are given), then the parent drives to `next_parent` (2 or 3,) [m]."""

    children: np.ndarray
    next_parent: np.ndarray


@dataclass(frozen=True)
class StepPrediction:
    """Predicted uncertainty after one step. `cov` is the joint covariance over
    [parent (x, y, [z,] yaw), the step's children (x, y, [z])]; `parent_cov` (4, 4) over
    (x, y, z, yaw) (2D: z row/col zero). Along/lateral are w.r.t. the step's direction."""

    cov: np.ndarray
    parent_cov: np.ndarray
    sigma_x_m: float
    sigma_y_m: float
    sigma_z_m: float
    sigma_yaw_rad: float
    sigma_along_m: float
    sigma_lat_m: float
    drms_m: float


@dataclass(frozen=True)
class BatchPrediction:
    """Predicted parent uncertainty of A alternatives after their last step.
    parent_cov (A, n_parent, n_parent) in the model's layout; `valid` False where the
    geometry is degenerate (then the sigmas are inf)."""

    parent_cov: np.ndarray
    drms_m: np.ndarray
    sigma_yaw_rad: np.ndarray
    valid: np.ndarray

    def cost(self, lookahead_m: float = 0.0) -> np.ndarray:
        """sqrt(DRMS² + (lookahead · sigma_yaw)²) [m]: the horizontal error after driving
        `lookahead_m` further on the current heading error (inf where invalid)."""
        return np.sqrt(self.drms_m ** 2 + (lookahead_m * self.sigma_yaw_rad) ** 2)


class ErrorModel:
    """Covariance prediction for planned CPS steps.

    spec: noise model; mode '2d' or '3d' (as `CpsModel`); heights as the localizer's.
    min_spread_rad: alternatives whose children are collinear with the resecting station
    are flagged invalid (predict raises, predict_batch marks them).
    """

    def __init__(self, spec: TotalStationSpec | None = None, mode: str = '3d',
                 total_station_height_m: float = 1.2, marker_height_m: float = 0.6,
                 min_spread_rad: float = np.radians(1.0)):
        self.spec = TotalStationSpec() if spec is None else spec
        self.mode = mode
        self.total_station_height_m = float(total_station_height_m)
        self.marker_height_m = float(marker_height_m)
        self.min_spread_rad = float(min_spread_rad)
        CpsModel(1, mode, total_station_height_m, marker_height_m)  # validates mode / heights

    def _model(self, k: int) -> CpsModel:
        return CpsModel(k, self.mode, self.total_station_height_m, self.marker_height_m)

    def _variances(self, model: CpsModel, meas):
        vr, va, ve = self.spec.variances(meas[..., 0])
        if model.is3d:
            return np.stack([vr, va, ve], -1)
        return np.stack([vr, va], -1)

    @staticmethod
    def _xyz(a, name, lead):
        a = np.asarray(a, dtype=float)
        if a.shape[-1] not in (2, 3) or a.ndim != lead + 1 or not np.all(np.isfinite(a)):
            raise ErrorModelError(
                f'{name}: shape {a.shape}, expected finite (..., 2 or 3) with {lead + 1} dims')
        if a.shape[-1] == 2:
            a = np.concatenate([a, np.zeros(a.shape[:-1] + (1,))], -1)
        return a

    def _parent_state(self, model, pose, cov, n_alt):
        pose = np.asarray(pose, dtype=float)
        if pose.shape[-1] != 4 or not np.all(np.isfinite(pose)):
            raise ErrorModelError(f'parent_pose: shape {pose.shape}, expected finite (..., 4)')
        pose = np.broadcast_to(pose, (n_alt, 4))
        c = np.asarray(cov, dtype=float)
        if c.shape[-2:] == (4, 4) and not model.is3d:
            c = c[..., model.parent_dims[:, None], model.parent_dims[None, :]]
        npar = model.n_parent
        if c.shape[-2:] != (npar, npar) or not np.all(np.isfinite(c)):
            raise ErrorModelError(
                f'parent_cov: shape {c.shape}, expected finite (..., 4, 4) or '
                f'(..., {npar}, {npar})')
        return pose[:, model.parent_dims], np.broadcast_to(c, (n_alt, npar, npar))

    def _step(self, model, parent, parent_cov, children, nxt):
        """One batched step. parent (A, n_parent), parent_cov (A, np, np), children (A, K, 3),
        nxt (A, 3) -> (cov after the resection, valid (A,), measurements from nxt)."""
        n_alt, k = children.shape[:2]
        state = np.full((n_alt, model.n_state), np.nan)
        state[:, :model.n_parent] = parent
        cov = np.zeros((n_alt, model.n_state, model.n_state))
        cov[:, :model.n_parent, :model.n_parent] = parent_cov
        ch = children[..., model.child_dims]
        targets = np.arange(k)
        nxt_p = _pose_from(model, nxt, parent)
        valid = np.ones(n_alt, dtype=bool)
        for station in (parent, nxt_p):
            d = np.hypot(ch[..., 0] - station[:, None, 0], ch[..., 1] - station[:, None, 1])
            valid &= np.all(d > 1e-3, axis=1)
        with np.errstate(all='ignore'):
            meas0 = model.observe_meas(parent[:, None, :], ch)
            state, cov = locate_step(model, state, cov, targets, meas0,
                                     self._variances(model, meas0))
            meas1 = model.observe_meas(nxt_p[:, None, :], ch)
            var1 = self._variances(model, meas1)
            valid &= self._spread_ok(meas1)
            terms = resection_terms(model, state, cov, targets, nxt_p, meas1, var1)
            _, cov, _ = resection_update(model, state, cov, terms, nxt_p, var1)
        valid &= np.all(np.isfinite(cov), axis=(1, 2))
        return cov, valid, meas1

    def _step_parent(self, model, parent, parent_cov, children, nxt):
        """The parent block of `_step`'s covariance (and its `valid`), in closed form: each
        child's own terms (`_child_information`), summed over the children, then
        `_resected_parent_cov`. parent (A, n_parent), parent_cov (A, np, np), children
        (A, K, 3), nxt (A, 3) -> ((A, np, np), valid (A,))."""
        ch = children[..., model.child_dims]
        nxt_p = _pose_from(model, nxt, parent)
        valid = np.ones(ch.shape[0], dtype=bool)
        for station in (parent, nxt_p):
            d = np.hypot(ch[..., 0] - station[:, None, 0], ch[..., 1] - station[:, None, 1])
            valid &= np.all(d > 1e-3, axis=1)
        with np.errstate(all='ignore'):
            meas0 = model.observe_meas(parent[:, None, :], ch)
            meas1 = model.observe_meas(nxt_p[:, None, :], ch)
            valid &= self._spread_ok(meas1)
            info = _child_information(model, ch, parent[:, None, :], meas0,
                                      self._variances(model, meas0), nxt_p[:, None, :],
                                      meas1, self._variances(model, meas1))
            m = _transfer(model, parent, nxt_p)
            pcov = _resected_parent_cov([info[:, j] for j in range(ch.shape[1])],
                                        _mm(_mm(m, parent_cov), _t(m)))
        valid &= np.all(np.isfinite(pcov), axis=(1, 2))
        return pcov, valid

    def _step_indexed(self, model, parent, parent_cov, points, index, nxt):
        """`_step_parent` of A alternatives whose children are the rows `index` (A, K) of the
        distinct positions `points` (U, 3), all from one parent pose and to one next station
        `nxt` (3,) (parent (A, n_parent) equal rows): each child's own terms (its
        measurements, location, their Jacobians, noise and information) once per distinct
        position, then gathered; the same numbers as `_step_parent` on `points[index]`
        (every array operation there is per alternative and per child until the sum over
        the children, done in the same order here). The two stations' measurement terms are
        computed stacked on a leading axis (current station, next station): one array
        operation for both, element by element the same numbers."""
        n_alt, k = index.shape
        nxt_p = _pose_from(model, np.broadcast_to(nxt, (n_alt, 3)), parent)
        stations = np.concatenate([parent[:1], nxt_p[:1]])[:, None, :]   # (2, 1, n_parent)
        ch = points[None][..., model.child_dims]       # (1, U, n_child)
        d = np.hypot(ch[..., 0] - stations[..., 0], ch[..., 1] - stations[..., 1])
        ok_u = (d[0] > 1e-3) & (d[1] > 1e-3)
        valid = np.all(ok_u[index], axis=1)
        with np.errstate(all='ignore'):
            meas = model.observe_meas(stations, ch)    # (2, U, n_meas)
            info = _child_information_stacked(model, ch[0], stations, meas,
                                              self._variances(model, meas))
            valid &= self._spread_ok(meas[1][index])
            m = _transfer(model, stations[0], stations[1])
            pcov = _resected_parent_cov([info[index[:, j]] for j in range(k)],
                                        _mm(_mm(m, parent_cov[:1]), _t(m)))
        valid &= np.all(np.isfinite(pcov), axis=(1, 2))
        return pcov, valid

    def _spread_ok(self, meas):
        """(A,) True where the directions from the resecting station to the children are not
        all on one line through it (`check_spread` of the localizer, per alternative)."""
        az = meas[..., 1]
        sin_dev = np.nan_to_num(np.abs(np.sin(az - az[..., :1])))
        return np.arcsin(np.clip(sin_dev.max(axis=-1), 0.0, 1.0)) >= self.min_spread_rad

    def predict(self, initial_parent_pose, initial_cov, steps) -> list[StepPrediction]:
        """Predicted covariance after each step.

        initial_parent_pose (x, y, z, yaw) [m, rad]; initial_cov (4, 4) or the mode's
        (n_parent, n_parent); steps: CpsStep or (children, next_parent) pairs. Raises
        LocalizationError naming the step on degenerate geometry.
        """
        pose = np.asarray(initial_parent_pose, dtype=float)
        parent, pcov = self._parent_state(self._model(1), pose, initial_cov, 1)
        out = []
        prev_xy = pose[:2]
        for i, st in enumerate(steps):
            children, nxt = (st.children, st.next_parent) if isinstance(st, CpsStep) else st
            ch = self._xyz(children, f'steps[{i}].children', 1)[None]
            nx = self._xyz(nxt, f'steps[{i}].next_parent', 0)[None]
            if ch.shape[1] < 2:
                raise ErrorModelError(f'steps[{i}].children: {ch.shape[1]} child(ren), need >= 2')
            model = self._model(ch.shape[1])
            jcov, valid, meas1 = self._step(model, parent, pcov, ch, nx)
            if not valid[0]:
                try:
                    check_spread(model, meas1, self.min_spread_rad)
                except LocalizationError as exc:
                    raise LocalizationError(f'steps[{i}]: {exc}') from None
                raise LocalizationError(
                    f'steps[{i}]: degenerate geometry (a child stands on a station)')
            pcov = jcov[:, :model.n_parent, :model.n_parent]
            parent = _pose_from(model, nx, parent)
            out.append(self._summary(model, jcov[0], prev_xy, nx[0]))
            prev_xy = nx[0, :2]
        return out

    def _summary(self, model, jcov, prev_xy, nxt):
        """StepPrediction from the joint covariance; along/lateral w.r.t. prev_xy -> nxt."""
        npar = model.n_parent
        pc = jcov[:npar, :npar]
        c4 = np.zeros((4, 4))
        pd = model.parent_dims
        c4[np.ix_(pd, pd)] = pc
        direction = np.asarray(nxt[:2]) - np.asarray(prev_xy)
        nrm = np.hypot(*direction)
        u = direction / nrm if nrm > 0 else np.array([1.0, 0.0])
        along = float(u @ c4[:2, :2] @ u)
        lat_u = np.array([-u[1], u[0]])
        lat = float(lat_u @ c4[:2, :2] @ lat_u)
        jc = jcov.copy()
        jc.setflags(write=False)
        c4.setflags(write=False)
        sd = np.sqrt(np.maximum(np.diag(c4), 0.0))
        return StepPrediction(jc, c4, float(sd[0]), float(sd[1]), float(sd[2]), float(sd[3]),
                              float(np.sqrt(max(along, 0.0))), float(np.sqrt(max(lat, 0.0))),
                              float(np.hypot(sd[0], sd[1])))

    def predict_batch(self, parent_pose, parent_cov, children, next_parent) -> BatchPrediction:
        """Score A alternatives at once.

        parent_pose (4,) or (A, 4) (x, y, z, yaw); parent_cov (4, 4) / (n_parent, n_parent),
        or with a leading A; children (A, K, d) for one step or (A, S, K, d) for S steps
        (d = 2 or 3, z = 0 when 2); next_parent (A, d) or (A, S, d). Returns the parent's
        predicted covariance after the last step of each alternative.
        """
        ch = np.asarray(children, dtype=float)
        nx = np.asarray(next_parent, dtype=float)
        if ch.ndim == 3:
            ch, nx = ch[:, None], nx[:, None]
        ch = self._xyz(ch, 'children', 3)
        nx = self._xyz(nx, 'next_parent', 2)
        n_alt, n_steps, k = ch.shape[:3]
        if nx.shape[:2] != (n_alt, n_steps):
            raise ErrorModelError(
                f'next_parent: shape {nx.shape[:2]}, expected ({n_alt}, {n_steps}, ...)')
        if k < 2:
            raise ErrorModelError(f'children: {k} per step, need >= 2')
        model = self._model(k)
        parent, pcov = self._parent_state(model, parent_pose, parent_cov, n_alt)
        valid = np.ones(n_alt, dtype=bool)
        for s in range(n_steps):
            pcov, ok = self._step_parent(model, parent, pcov, ch[:, s], nx[:, s])
            valid &= ok
            parent = _pose_from(model, nx[:, s], parent)
        return self._batch_result(model, pcov, valid)

    def predict_batch_indexed(self, parent_pose, parent_cov, points, index,
                              next_parent) -> BatchPrediction:
        """`predict_batch(parent_pose, parent_cov, points[index], next_parent)` for one
        step from one parent pose (4,) to one next station (d,) of A alternatives given as
        rows `index` (A, K) of the distinct child positions `points` (U, d): the same
        numbers, each child's own terms computed once per distinct position (all pairs of
        U samples: U instead of 2 A)."""
        pts = self._xyz(points, 'points', 1)
        nx = self._xyz(next_parent, 'next_parent', 0)
        index = np.asarray(index)
        if index.ndim != 2 or index.dtype.kind not in 'iu' or (index.size and (
                index.min() < 0 or index.max() >= pts.shape[0])):
            raise ErrorModelError(f'index: shape {index.shape}, expected (A, K) rows of points')
        n_alt, k = index.shape
        if k < 2:
            raise ErrorModelError(f'children: {k} per step, need >= 2')
        if np.ndim(parent_pose) != 1:
            raise ErrorModelError('parent_pose: one pose (4,) for every alternative')
        model = self._model(k)
        parent, pcov = self._parent_state(model, parent_pose, parent_cov, n_alt)
        if n_alt == 0:
            return self._batch_result(model, pcov, np.ones(0, dtype=bool))
        pcov, valid = self._step_indexed(model, parent, pcov, pts, index, nx)
        return self._batch_result(model, pcov, valid)

    @staticmethod
    def _batch_result(model, pcov, valid) -> BatchPrediction:
        yi = model.yaw_index
        drms = np.sqrt(np.maximum(pcov[:, 0, 0] + pcov[:, 1, 1], 0.0))
        syaw = np.sqrt(np.maximum(pcov[:, yi, yi], 0.0))
        drms = np.where(valid, drms, np.inf)
        syaw = np.where(valid, syaw, np.inf)
        return BatchPrediction(pcov, drms, syaw, valid)


def _pose_from(model: CpsModel, nxt3, parent):
    """Next parent in the model's layout from (A, 3) positions, yaw kept from `parent`."""
    pose4 = np.concatenate([np.broadcast_to(nxt3, parent.shape[:1] + (3,)), parent[:, -1:]], -1)
    return pose4[:, model.parent_dims]


# -- the parent block after a step, in closed form ----------------------------------------------
# The localizer's step (`locate_step`, then `resection_terms` / `resection_update`) gives the
# parent block of the joint covariance as K r_eff K^T = N^-1, with N = H^T r_eff^-1 H the
# resection's normal matrix, r_eff = D + U P U^T, D = R + G Q G^T (block diagonal over the
# children: each child's measurement noise R_k from the next station and its location noise
# Q_k from the current one), U = G J_p and P the parent's covariance before the step. Moving
# the parent pose rigidly moves the children it locates and the next station together and
# leaves the measurements from there unchanged: U = -H M, M the rigid transfer of a parent pose
# error to the next station (identity, plus the yaw error times the lever arm). For
# r_eff = D + H (M P M^T) H^T, N^-1 = (H^T D^-1 H)^-1 + M P M^T (the generalised
# least-squares identity): two positive semidefinite terms, no cancellation. H^T D^-1 H is a
# sum over the children; with H_k = -G_k L_k (L_k = [I | l_k], l_k the lever arm of a yaw
# error at the child) each term is L_k^T S_k^-1 L_k, S_k = G_k^-1 R_k G_k^-T + Q_k the
# child's position covariance (its location from the current station plus the next
# station's measurement of it, G_k^-1 being that station's placement Jacobian): one
# (n_parent)^2 term per child, computed once per distinct child position. The matrices are at
# most 4 x 4 and written out element by element (`_mm`, `_sym_inverse`, `_cholesky`,
# `_solve_lower`): an alternative's numbers do not depend on the batch it is scored in (a
# BLAS kernel may take another code path for another layout), which the error-aware search's
# cache of scored placements relies on.
def _t(a):
    return np.swapaxes(a, -1, -2)


def _mm(a, b):
    """a @ b for stacks of small matrices ((..., n, k) @ (..., k, m), broadcast), as k
    multiply-adds in a fixed order."""
    out = a[..., :, :1] * b[..., :1, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j:j + 1] * b[..., j:j + 1, :]
    return out


def _sym_inverse(a):
    """Inverses of symmetric (..., n, n), n = 2 or 3, from their cofactors (inf or nan
    where singular)."""
    n = a.shape[-1]
    out = np.empty(a.shape)
    if n == 2:
        p, q, r = a[..., 0, 0], a[..., 0, 1], a[..., 1, 1]
        det = p * r - q * q
        out[..., 0, 0], out[..., 1, 1] = r / det, p / det
        out[..., 0, 1] = out[..., 1, 0] = -q / det
        return out
    p, q, r = a[..., 0, 0], a[..., 0, 1], a[..., 0, 2]
    s, t, u = a[..., 1, 1], a[..., 1, 2], a[..., 2, 2]
    c00, c01, c02 = s * u - t * t, r * t - q * u, q * t - r * s
    det = p * c00 + q * c01 + r * c02
    out[..., 0, 0], out[..., 1, 1], out[..., 2, 2] = \
        c00 / det, (p * u - r * r) / det, (p * s - q * q) / det
    out[..., 0, 1] = out[..., 1, 0] = c01 / det
    out[..., 0, 2] = out[..., 2, 0] = c02 / det
    out[..., 1, 2] = out[..., 2, 1] = (q * r - p * t) / det
    return out


def _cholesky(a):
    """Lower Cholesky factors of symmetric positive definite (..., n, n) (the lower
    triangle is read); nan where a matrix is not positive definite."""
    n = a.shape[-1]
    low = np.zeros(a.shape)
    for j in range(n):
        d = a[..., j, j]
        for k in range(j):
            d = d - low[..., j, k] * low[..., j, k]
        low[..., j, j] = np.sqrt(d)
        if j + 1 < n:
            v = a[..., j + 1:, j]
            for k in range(j):
                v = v - low[..., j + 1:, k] * low[..., j, k, None]
            low[..., j + 1:, j] = v / low[..., j, j, None]
    return low


def _solve_lower(low, b):
    """low^-1 b for lower triangular (..., n, n) and (..., n, m) (forward substitution)."""
    x = np.zeros(np.broadcast_shapes(low.shape[:-2], b.shape[:-2]) + b.shape[-2:])
    for i in range(low.shape[-1]):
        v = b[..., i, :]
        for k in range(i):
            v = v - low[..., i, k, None] * x[..., k, :]
        x[..., i, :] = v / low[..., i, i, None]
    return x


def _child_information(model: CpsModel, child, station0, meas0, var0, station1, meas1, var1):
    """L^T S^-1 L ((..., n_parent, n_parent), leading axes as the inputs) of each child at
    `child` (..., n_child): S its position covariance from the placement Jacobians at the
    current station `station0` (measurements `meas0`, variances `var0`) and the next one
    `station1` (`meas1`, `var1`), L = [I | lever arm of a yaw error at the next station]."""
    j0 = model.place(station0, meas0)[2]             # d child / d meas (..., nc, nm)
    j1 = model.place(station1, meas1)[2]
    return _information(model, child, station1, _mm(j0 * var0[..., None, :], _t(j0)),
                        _mm(j1 * var1[..., None, :], _t(j1)))


def _child_information_stacked(model: CpsModel, child, stations, meas, var):
    """`_child_information` with both stations stacked on a leading axis: `stations`
    (2, ..., n_parent) current then next, `meas` and `var` (2, ..., n_meas) their
    measurements of the children at `child` (..., n_child) and variances; every operation
    before the sum of the two stations' terms runs once on both (the same numbers)."""
    j = model.place(stations, meas)[2]               # (2, ..., nc, nm)
    s = _mm(j * var[..., None, :], _t(j))
    return _information(model, child, stations[1], s[0], s[1])


def _information(model: CpsModel, child, station1, s0, s1):
    """L^T S^-1 L of `_child_information` from the two stations' terms J R J^T `s0`, `s1`
    ((..., nc, nc)) of the child at `child`, the next station at `station1`."""
    inv = _sym_inverse(s0 + s1)
    nc, yi = model.n_child, model.yaw_index
    lever = np.zeros(inv.shape[:-1])
    lever[..., 0] = station1[..., 1] - child[..., 1]
    lever[..., 1] = child[..., 0] - station1[..., 0]
    arm = (inv * lever[..., None, :]).sum(-1)       # S^-1 l
    out = np.empty(inv.shape[:-2] + (nc + 1, nc + 1))
    out[..., :nc, :nc] = inv
    out[..., :nc, yi] = out[..., yi, :nc] = arm
    out[..., yi, yi] = (lever * arm).sum(-1)
    return out


def _transfer(model: CpsModel, parent, nxt_p):
    """(..., n_parent, n_parent) M: the next station's pose error from a rigid parent pose
    error (translation as is, the yaw error times the lever arm to the next station)."""
    n, yi = model.n_parent, model.yaw_index
    m = np.zeros(np.broadcast_shapes(parent.shape, nxt_p.shape) + (n,))
    m[..., np.arange(n), np.arange(n)] = 1.0
    m[..., 0, yi] = -(nxt_p[..., 1] - parent[..., 1])
    m[..., 1, yi] = nxt_p[..., 0] - parent[..., 0]
    return m


def _resected_parent_cov(information, carried):
    """(A, n, n) parent covariance after the resection: the inverse of the children's
    summed `_child_information` terms (a list of (A, n, n), summed in order) plus the
    carried prior M P M^T ((A, n, n) or broadcastable)."""
    normal = sum(information[1:], information[0])
    inv_low = _solve_lower(_cholesky(normal), np.eye(normal.shape[-1]))
    return _mm(_t(inv_low), inv_low) + carried
