"""CPS localizer: joint estimate of the parent pose and the child positions, full covariance.

Team state (3D mode): [parent x, y, z, yaw; child_0 x, y, z; child_1 x, y, z; ...] in `map`
(m, rad), with one joint covariance, so parent-child and child-child correlations are kept.
2D mode: [parent x, y, yaw; child_k x, y] (z is not estimated; see `CpsModel`).

Measurement model: the parent's total station is levelled, at `total_station_height_m` above
the parent's base (x, y, z); azimuth is counter-clockwise from the parent's heading (yaw);
each child's marker is `marker_height_m` above the child's base. One measurement is
(range = slope distance [m], azimuth [rad], elevation [rad]) with independent noises whose
variances the epoch carries (see `cps_planner.core.measurement.TotalStationSpec`), floored
at `MIN_VAR` (a reported 0 would make the estimate singular).

The two CPS operations:
- `locate_children`: the parent stands; each measured child's new position is
  c = f(parent, measurement). Linearised propagation through d f / d parent and d f / d meas
  gives the children's covariance, their cross-covariance with the parent, with each other
  (same station) and with every other state element.
- `resect_parent`: the children stand; the parent's new pose comes from measurements to >= 2
  located children by Gauss-Newton generalised least squares. The weight is the inverse of
  R + G P_cc G^T (measurement noise plus the children's joint uncertainty seen through the
  observation Jacobian G), i.e. the best linear estimate given what is known about the
  children. The covariance is propagated through the estimator w.r.t. both the measurements
  and the children's state: dp = K dm - K G dc, K = (H^T W H)^-1 H^T W, so the new parent
  covariance is (H^T W H)^-1 and its cross-covariance with any state element s is
  -K G cov(c, s). A chi-square of the residuals (dof = measurements - unknowns) is reported.

The numerical core (`observe`, `place`, `locate_step`, `resect_step`, `resection_update`) is
vectorised over a leading batch axis (B runs / alternatives); `Localizer` is the validated,
single-run object on top (B = 1). The planning error model and the Monte Carlo bench use the
same core. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from cps_msgs_py.topics import MEASUREMENT_FIELDS

ARCSEC = np.pi / (180.0 * 3600.0)
FIELDS = tuple(name for name, _ in MEASUREMENT_FIELDS)
PARENT = 'parent'
UNOBSERVED_VAR = 1.0e6    # rad² / m², default variance of components that are not estimated
# the least variance an epoch's measurement is given (range m², azimuth and elevation rad²):
# a driver that reports 0 (an exact or an unknown variance) would make the normal equations
# singular; 0.01 mm and 0.02 arcsec are far below any total station's noise
MIN_VAR = np.array([1.0e-5 ** 2, 1.0e-7 ** 2, 1.0e-7 ** 2])


class LocalizationError(ValueError):
    """Invalid measurements, unknown or never-located children, or degenerate geometry."""


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return np.remainder(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi


# -- measurement model (always evaluated in 3D; 2D is a slice of it) ---------------------------
def _observe_meas(parent4, child3, total_station_height_m, marker_height_m):
    """`observe`'s measurement alone, and its intermediate terms (dx, dy, dz, rho², rho, r²,
    r) for the Jacobians."""
    p = np.asarray(parent4, dtype=float)
    c = np.asarray(child3, dtype=float)
    dx = c[..., 0] - p[..., 0]
    dy = c[..., 1] - p[..., 1]
    dz = c[..., 2] + marker_height_m - p[..., 2] - total_station_height_m
    rho2 = dx * dx + dy * dy
    rho = np.sqrt(rho2)
    r2 = rho2 + dz * dz
    r = np.sqrt(r2)
    meas = np.stack([r, wrap_angle(np.arctan2(dy, dx) - p[..., 3]), np.arctan2(dz, rho)], -1)
    return meas, (dx, dy, dz, rho2, rho, r2, r)


def observe(parent4, child3, total_station_height_m=1.2, marker_height_m=0.6):
    """Predicted measurement from parents to children, and its Jacobians.

    parent4 (..., 4) x, y, z, yaw of the parent base [m, rad]; child3 (..., 3) child base
    [m] (broadcast against parent4). Returns meas (..., 3) range [m], azimuth [rad, wrapped],
    elevation [rad]; j_parent (..., 3, 4) = d meas / d parent; j_child (..., 3, 3).
    """
    meas, (dx, dy, dz, rho2, rho, r2, r) = _observe_meas(parent4, child3,
                                                         total_station_height_m,
                                                         marker_height_m)
    jd = np.zeros(meas.shape + (3,))
    jd[..., 0, 0], jd[..., 0, 1], jd[..., 0, 2] = dx / r, dy / r, dz / r
    jd[..., 1, 0], jd[..., 1, 1] = -dy / rho2, dx / rho2
    jd[..., 2, 0] = -dz * dx / (r2 * rho)
    jd[..., 2, 1] = -dz * dy / (r2 * rho)
    jd[..., 2, 2] = rho / r2
    j_parent = np.zeros(meas.shape + (4,))
    j_parent[..., :3] = -jd
    j_parent[..., 1, 3] = -1.0
    return meas, j_parent, jd


def place(parent4, meas3, total_station_height_m=1.2, marker_height_m=0.6):
    """Child base position from the parent pose and a measurement, and its Jacobians.

    parent4 (..., 4) [m, rad]; meas3 (..., 3) range, azimuth, elevation [m, rad]. Returns
    child (..., 3) [m]; j_parent (..., 3, 4) = d child / d parent; j_meas (..., 3, 3).
    """
    p = np.asarray(parent4, dtype=float)
    m = np.asarray(meas3, dtype=float)
    r, e = m[..., 0], m[..., 2]
    phi = p[..., 3] + m[..., 1]
    ce, se, cp, sp = np.cos(e), np.sin(e), np.cos(phi), np.sin(phi)
    hx, hy = r * ce * cp, r * ce * sp
    child = np.stack([p[..., 0] + hx, p[..., 1] + hy,
                      p[..., 2] + total_station_height_m - marker_height_m + r * se], -1)
    shape = child.shape + (4,)
    j_parent = np.zeros(shape)
    j_parent[..., 0, 0] = j_parent[..., 1, 1] = j_parent[..., 2, 2] = 1.0
    j_parent[..., 0, 3], j_parent[..., 1, 3] = -hy, hx
    j_meas = np.zeros(child.shape + (3,))
    j_meas[..., 0, 0], j_meas[..., 1, 0], j_meas[..., 2, 0] = ce * cp, ce * sp, se
    j_meas[..., 0, 1], j_meas[..., 1, 1] = -hy, hx
    j_meas[..., 0, 2], j_meas[..., 1, 2], j_meas[..., 2, 2] = -r * se * cp, -r * se * sp, r * ce
    return child, j_parent, j_meas


@dataclass(frozen=True)
class CpsModel:
    """State layout and sensor geometry.

    mode '3d': parent (x, y, z, yaw), child (x, y, z), measurement (range, azimuth,
    elevation). mode '2d': parent (x, y, yaw), child (x, y), measurement (horizontal
    distance, azimuth); heights are ignored and a 3D measurement is reduced by
    s = r cos(e), var_s = cos²(e) var_r + r² sin²(e) var_e. With equal sensor heights on flat
    ground the 3D model's (x, y, yaw) part equals the 2D model exactly.
    """

    n_children: int
    mode: str = '3d'
    total_station_height_m: float = 1.2
    marker_height_m: float = 0.6

    def __post_init__(self):
        if self.mode not in ('2d', '3d'):
            raise LocalizationError(f"mode={self.mode!r}: must be '2d' or '3d'")
        if int(self.n_children) != self.n_children or self.n_children < 1:
            raise LocalizationError(f'n_children={self.n_children!r}: must be an int >= 1')
        for name in ('total_station_height_m', 'marker_height_m'):
            if not np.isfinite(getattr(self, name)):
                raise LocalizationError(f'{name}={getattr(self, name)!r}: must be finite')

    @property
    def is3d(self) -> bool:
        return self.mode == '3d'

    @property
    def n_parent(self) -> int:
        return 4 if self.is3d else 3

    @property
    def n_child(self) -> int:
        return 3 if self.is3d else 2

    @property
    def n_meas(self) -> int:
        return 3 if self.is3d else 2

    @property
    def n_state(self) -> int:
        return self.n_parent + self.n_children * self.n_child

    @property
    def yaw_index(self) -> int:
        return self.n_parent - 1

    @property
    def heights(self) -> tuple[float, float]:
        if self.is3d:
            return self.total_station_height_m, self.marker_height_m
        return 0.0, 0.0

    # index maps into the 3D quantities
    @property
    def parent_dims(self):
        return np.array([0, 1, 2, 3] if self.is3d else [0, 1, 3])

    @property
    def child_dims(self):
        return np.arange(self.n_child)

    @property
    def meas_dims(self):
        return np.arange(self.n_meas)

    def parent_slice(self) -> slice:
        return slice(0, self.n_parent)

    def child_index(self, k: int) -> np.ndarray:
        start = self.n_parent + k * self.n_child
        return np.arange(start, start + self.n_child)

    def children_index(self, targets) -> np.ndarray:
        """State indices of the stacked children `targets` (M,) -> (M * n_child,)."""
        t = np.asarray(targets, dtype=int)
        return (self.n_parent + t[:, None] * self.n_child + self.child_dims[None, :]).ravel()

    def parent4(self, parent):
        """(..., n_parent) -> (..., 4); z = 0 in 2D."""
        p = np.asarray(parent, dtype=float)
        if self.is3d:
            return p
        out = np.zeros(p.shape[:-1] + (4,))
        out[..., [0, 1, 3]] = p
        return out

    def child3(self, child):
        c = np.asarray(child, dtype=float)
        if self.is3d:
            return c
        out = np.zeros(c.shape[:-1] + (3,))
        out[..., :2] = c
        return out

    def meas3(self, meas):
        m = np.asarray(meas, dtype=float)
        if self.is3d:
            return m
        out = np.zeros(m.shape[:-1] + (3,))
        out[..., :2] = m
        return out

    def model_measurements(self, rae, var_rae):
        """(..., 3) range/azimuth/elevation and their variances -> the model's measurement
        and variance arrays (..., n_meas)."""
        m = np.asarray(rae, dtype=float)
        v = np.asarray(var_rae, dtype=float)
        if self.is3d:
            return m.copy(), v.copy()
        r, e = m[..., 0], m[..., 2]
        ce, se = np.cos(e), np.sin(e)
        meas = np.stack([r * ce, m[..., 1]], -1)
        var = np.stack([ce * ce * v[..., 0] + (r * se) ** 2 * v[..., 2], v[..., 1]], -1)
        return meas, var

    def observe(self, parent, child):
        """Model-space observe: parent (..., n_parent), child (..., n_child) -> meas
        (..., n_meas), d meas / d parent (..., n_meas, n_parent), d meas / d child."""
        h_ts, h_m = self.heights
        meas, jp, jc = observe(self.parent4(parent), self.child3(child), h_ts, h_m)
        md = self.meas_dims
        return (meas[..., md], jp[..., md, :][..., self.parent_dims],
                jc[..., md, :][..., self.child_dims])

    def observe_meas(self, parent, child):
        """The measurement of `observe` alone (no Jacobians): (..., n_meas)."""
        h_ts, h_m = self.heights
        meas, _ = _observe_meas(self.parent4(parent), self.child3(child), h_ts, h_m)
        return meas[..., self.meas_dims]

    def place(self, parent, meas):
        """Model-space place: parent (..., n_parent), meas (..., n_meas) -> child
        (..., n_child), d child / d parent, d child / d meas."""
        h_ts, h_m = self.heights
        child, jp, jm = place(self.parent4(parent), self.meas3(meas), h_ts, h_m)
        cd = self.child_dims
        return (child[..., cd], jp[..., cd, :][..., self.parent_dims],
                jm[..., cd, :][..., self.meas_dims])


# -- batched core --------------------------------------------------------------------------------
def _sym(a):
    out = a + np.swapaxes(a, -1, -2)
    out *= 0.5              # in place: the same products as 0.5 * (...), without a copy
    return out


def locate_parts(model: CpsModel, parent, meas, var):
    """The per-child part of `locate_step`: parent (B, 1, n_parent) (or (B, M, n_parent)),
    meas, var (B, M, n_meas) -> (children (B, M, n_child), d child / d parent
    (B, M, n_child, n_parent), their measurement noise Q blocks (B, M, n_child, n_child))."""
    child, jp, jm = model.place(parent, meas)                       # (B, M, nc, ...)
    blocks = np.einsum('bmij,bmj,bmkj->bmik', jm, var, jm)          # (B, M, nc, nc)
    return child, jp, blocks


def locate_step(model: CpsModel, state, cov, targets, meas, var, placed=None):
    """Children located from the standing parent, batched.

    state (B, n), cov (B, n, n); targets (M,) distinct child indices; meas, var (B, M,
    n_meas) model-space measurements and variances. Returns the new (state, cov): the
    measured children replaced by f(parent, meas), covariance by linearised propagation
    (cov' = F cov F^T + Q). placed: `locate_parts` of these measurements when already
    computed (then meas and var are not used), e.g. once per distinct child of many
    alternatives and gathered.
    """
    targets = np.asarray(targets, dtype=int)
    b, n = state.shape
    ps = model.parent_slice()
    if placed is None:
        placed = locate_parts(model, state[:, None, ps], meas, var)
    child, jp, blocks = placed
    rows = model.children_index(targets)
    mc = rows.size
    new_state = state.copy()
    new_state[:, rows] = child.reshape(b, mc)
    f = np.broadcast_to(np.eye(n), (b, n, n)).copy()
    f[:, rows, :] = 0.0
    f[:, rows[:, None], np.arange(model.n_parent)[None, :]] = jp.reshape(b, mc, model.n_parent)
    q = np.zeros((b, n, n))
    nc = model.n_child
    for j in range(targets.size):
        idx = rows[j * nc:(j + 1) * nc]
        q[:, idx[:, None], idx[None, :]] = blocks[:, j]
    new_cov = _sym(f @ cov @ np.swapaxes(f, 1, 2) + q)
    return new_state, new_cov


@dataclass(frozen=True)
class ResectionTerms:
    """Linearisation of the resection at a parent pose (batched, B leading)."""

    residual: np.ndarray        # (B, M * n_meas) measured - predicted, azimuth wrapped
    h: np.ndarray               # (B, M * n_meas, n_parent) d meas / d parent
    g_sel: np.ndarray           # (B, M * n_meas, n) d meas / d state (children columns)
    r_eff: np.ndarray           # (B, M * n_meas, M * n_meas) R + G P_cc G^T
    wh: np.ndarray              # (B, M * n_meas, n_parent) W H
    wv: np.ndarray              # (B, M * n_meas) W v
    normal: np.ndarray          # (B, n_parent, n_parent) H^T W H


def resection_terms(model: CpsModel, state, cov, targets, parent, meas, var,
                    observed=None) -> ResectionTerms:
    """Gauss-Newton terms for the resection at `parent` (B, n_parent); targets (M,) may
    repeat (the repeated child's uncertainty is then fully correlated, as it should be).
    observed: `model.observe(parent, children)` of the state's children when already
    computed ((B, M, ...) each)."""
    targets = np.asarray(targets, dtype=int)
    b, n = state.shape
    m, nm, nc = targets.size, model.n_meas, model.n_child
    cols = model.children_index(targets)                            # (M * nc,)
    if observed is None:
        observed = model.observe(parent[:, None, :], state[:, cols].reshape(b, m, nc))
    pred, hp, gc = observed
    v = np.asarray(meas, dtype=float) - pred
    v[..., 1] = wrap_angle(v[..., 1])
    h = hp.reshape(b, m * nm, model.n_parent)
    g_sel = np.zeros((b, m * nm, n))
    for j in range(m):      # scatter-add: a repeated child adds into the same columns
        g_sel[:, j * nm:(j + 1) * nm, cols[j * nc:(j + 1) * nc]] += gc[:, j]
    r_eff = g_sel @ cov @ np.swapaxes(g_sel, 1, 2)
    diag = np.arange(m * nm)
    r_eff[:, diag, diag] += np.asarray(var, dtype=float).reshape(b, m * nm)
    r_eff = _sym(r_eff)
    v = v.reshape(b, m * nm)
    sol = np.linalg.solve(r_eff, np.concatenate([h, v[..., None]], axis=2))
    wh, wv = sol[..., :-1], sol[..., -1]
    normal = _sym(np.swapaxes(h, 1, 2) @ wh)
    return ResectionTerms(v, h, g_sel, r_eff, wh, wv, normal)


def resection_update(model: CpsModel, state, cov, terms: ResectionTerms, parent, var):
    """New (state, cov, chi2) once the parent pose `parent` (B, n_parent) is the resection
    solution: parent rows of F are -K G (on the children's columns), Q_pp = K R K^T."""
    b, n = state.shape
    ps = model.parent_slice()
    try:
        n_inv = np.linalg.inv(terms.normal)
    except np.linalg.LinAlgError:     # exactly singular somewhere in the batch (planning use)
        n_inv = np.linalg.pinv(terms.normal)
    k = n_inv @ np.swapaxes(terms.wh, 1, 2)                         # (B, np, M * nm)
    f = np.broadcast_to(np.eye(n), (b, n, n)).copy()
    f[:, ps, :] = -(k @ terms.g_sel)
    q = np.zeros((b, n, n))
    q[:, ps, ps] = np.einsum('bij,bj,bkj->bik', k, np.asarray(var).reshape(b, -1), k)
    new_state = state.copy()
    new_state[:, ps] = parent
    new_cov = _sym(f @ cov @ np.swapaxes(f, 1, 2) + q)
    chi2 = np.einsum('bi,bi->b', terms.residual, terms.wv)
    return new_state, new_cov, chi2


def resection_start(model: CpsModel, state, targets, meas):
    """Closed-form start: the 2D rigid fit (yaw, x, y) of the measured horizontal vectors
    onto the children's estimated positions; z (3D) from the mean of the elevations."""
    targets = np.asarray(targets, dtype=int)
    b = state.shape[0]
    child = state[:, model.children_index(targets)].reshape(b, targets.size, model.n_child)
    m3 = model.meas3(meas)
    s = m3[..., 0] * np.cos(m3[..., 2])
    q = np.stack([s * np.cos(m3[..., 1]), s * np.sin(m3[..., 1])], -1)
    w = child[..., :2]
    qc = q - q.mean(axis=1, keepdims=True)
    wc = w - w.mean(axis=1, keepdims=True)
    yaw = np.arctan2(np.sum(qc[..., 0] * wc[..., 1] - qc[..., 1] * wc[..., 0], axis=1),
                     np.sum(qc[..., 0] * wc[..., 0] + qc[..., 1] * wc[..., 1], axis=1))
    cy, sy = np.cos(yaw), np.sin(yaw)
    qm, wm = q.mean(axis=1), w.mean(axis=1)
    x = wm[:, 0] - (cy * qm[:, 0] - sy * qm[:, 1])
    y = wm[:, 1] - (sy * qm[:, 0] + cy * qm[:, 1])
    if not model.is3d:
        return np.stack([x, y, yaw], -1)
    h_ts, h_m = model.heights
    z = np.mean(child[..., 2] + h_m - m3[..., 0] * np.sin(m3[..., 2]), axis=1) - h_ts
    return np.stack([x, y, z, yaw], -1)


@dataclass(frozen=True)
class ResectionSolution:
    state: np.ndarray           # (B, n)
    cov: np.ndarray             # (B, n, n)
    chi2: np.ndarray            # (B,)
    dof: int
    iterations: int
    residual: np.ndarray        # (B, M * n_meas)
    last_step_m: float          # largest position update of the last iteration


def check_spread(model: CpsModel, meas, min_spread_rad: float):
    """LocalizationError when the horizontal directions to all measured children lie on one
    line through the station (within `min_spread_rad`, either side)."""
    if min_spread_rad <= 0.0:
        return
    az = np.asarray(meas, dtype=float)[..., 1]                     # (B, M)
    sin_dev = np.abs(np.sin(az - az[..., :1]))
    spread = np.arcsin(np.clip(sin_dev.max(axis=-1), 0.0, 1.0))
    worst = float(spread.min())
    if worst < min_spread_rad:
        raise LocalizationError(
            f'azimuth: degenerate geometry, the children are collinear with the parent '
            f'(largest angular deviation from one line through the station '
            f'{np.degrees(worst):.4f} deg < min_spread_rad={min_spread_rad:.4g} rad): the '
            f'pose across that line is not determined by the ranges')


def resect_step(model: CpsModel, state, cov, targets, meas, var, start=None,
                tol_m: float = 1e-10, max_iter: int = 50,
                min_spread_rad: float = np.radians(1.0),
                max_condition: float = 1e12) -> ResectionSolution:
    """Parent pose by Gauss-Newton GLS from measurements to located children, batched.

    state (B, n), cov (B, n, n); targets (M,) child indices (>= 2 distinct, located); meas,
    var (B, M, n_meas). start (B, n_parent) or None (closed-form rigid fit). Iterates until
    every run's position step is below `tol_m` [m] (yaw step below tol_m / 1000 m; both
    relaxed to float rounding for coordinates far from the origin).
    """
    targets = np.asarray(targets, dtype=int)
    meas = np.asarray(meas, dtype=float)
    var = np.asarray(var, dtype=float)
    check_spread(model, meas, min_spread_rad)
    p = resection_start(model, state, targets, meas) if start is None else np.array(start)
    yi = model.yaw_index
    pos = [i for i in range(model.n_parent) if i != yi]
    step_m = np.inf
    for it in range(1, max_iter + 1):
        terms = resection_terms(model, state, cov, targets, p, meas, var)
        if it == 1:
            _check_condition(model, state, targets, terms.normal, max_condition)
        dp = np.linalg.solve(terms.normal,
                             np.einsum('bij,bi->bj', terms.h, terms.wv)[..., None])[..., 0]
        p = p + dp
        p[:, yi] = wrap_angle(p[:, yi])
        step_m = float(np.max(np.abs(dp[:, pos])))
        step_rad = float(np.max(np.abs(dp[:, yi])))
        # far from the origin float rounding alone is ~eps * |x|: do not ask for less
        tol_eff = max(tol_m, 16.0 * np.finfo(float).eps * float(np.max(np.abs(p[:, pos]))))
        if step_m < tol_eff and step_rad < tol_eff * 1e-3:
            break
    else:
        raise LocalizationError(
            f'resection: Gauss-Newton did not converge in max_iter={max_iter} iterations '
            f'(last step {step_m:.3g} m)')
    terms = resection_terms(model, state, cov, targets, p, meas, var)
    new_state, new_cov, chi2 = resection_update(model, state, cov, terms, p, var)
    dof = targets.size * model.n_meas - model.n_parent
    return ResectionSolution(new_state, new_cov, chi2, dof, it, terms.residual, step_m)


def _check_condition(model, state, targets, normal, max_condition):
    """Condition number of H^T W H with yaw scaled to metres at the mean child distance."""
    b = state.shape[0]
    child = state[:, model.children_index(targets)].reshape(b, targets.size, model.n_child)
    d = np.linalg.norm(child[..., :2] - child[..., :2].mean(axis=1, keepdims=True), axis=-1)
    scale = np.ones((b, model.n_parent))
    scale[:, model.yaw_index] = 1.0 / np.maximum(d.mean(axis=1), 1e-3)
    ns = normal * scale[:, :, None] * scale[:, None, :]
    cond = np.linalg.cond(ns)
    if not np.all(np.isfinite(cond)) or float(np.max(cond)) > max_condition:
        raise LocalizationError(
            f'resection: degenerate geometry, the normal matrix is singular or ill-conditioned '
            f'(condition {float(np.max(cond)):.3g} > max_condition={max_condition:.3g})')


# -- results -------------------------------------------------------------------------------------
def _ro(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PoseEstimate:
    """Parent pose in `map`; cov (4, 4) over (x, y, z, yaw) [m², m rad, rad²]. In 2D mode z is
    held fixed (not estimated): its row and column are zero."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    cov: np.ndarray


@dataclass(frozen=True)
class PositionEstimate:
    """Child base position in `map`; cov (3, 3) over (x, y, z) [m²] (2D: z row/col zero)."""

    x_m: float
    y_m: float
    z_m: float
    cov: np.ndarray


@dataclass(frozen=True)
class LocateResult:
    targets: tuple[int, ...]
    positions: tuple[PositionEstimate, ...]
    parent: PoseEstimate


@dataclass(frozen=True)
class ResectionResult:
    """Resection outcome. chi2 = v^T (R + G P_cc G^T)^-1 v at the solution, `dof` degrees of
    freedom; `p_value` its upper-tail probability, `chi2_ok` = p_value >= chi2_alpha."""

    pose: PoseEstimate
    targets: tuple[int, ...]
    chi2: float
    dof: int
    p_value: float
    chi2_ok: bool
    iterations: int
    residuals: np.ndarray       # (M, n_meas): m and rad, measured - predicted


# -- validated single-run localizer --------------------------------------------------------------
class Localizer:
    """Joint CPS estimator of one parent and `n_children` children.

    initial_pose: parent (x, y, z, yaw) [m, rad], known. initial_cov: its covariance, (4, 4)
    over (x, y, z, yaw) or (n_parent, n_parent) of the mode; default zeros (exact). Children
    start unknown (state NaN) until `locate_children` measures them.
    """

    def __init__(self, n_children: int, initial_pose=(0.0, 0.0, 0.0, 0.0), initial_cov=None,
                 mode: str = '3d', total_station_height_m: float = 1.2,
                 marker_height_m: float = 0.6, min_spread_rad: float = np.radians(1.0),
                 chi2_alpha: float = 1e-3, tol_m: float = 1e-10, max_iter: int = 50,
                 unobserved_var: float = UNOBSERVED_VAR):
        self.model = CpsModel(n_children, mode, total_station_height_m, marker_height_m)
        self.min_spread_rad = float(min_spread_rad)
        self.chi2_alpha = float(chi2_alpha)
        self.tol_m = float(tol_m)
        self.max_iter = int(max_iter)
        self.unobserved_var = float(unobserved_var)
        pose = np.asarray(initial_pose, dtype=float)
        if pose.shape != (4,) or not np.all(np.isfinite(pose)):
            raise LocalizationError(
                f'initial_pose={initial_pose!r}: must be 4 finite numbers (x, y, z, yaw)')
        m = self.model
        self.z_fixed_m_ = float(pose[2])
        self.state_ = np.full((1, m.n_state), np.nan)
        self.state_[0, m.parent_slice()] = pose[m.parent_dims]
        self.state_[0, m.yaw_index] = wrap_angle(pose[3])
        self.cov_ = np.zeros((1, m.n_state, m.n_state))
        self.cov_[0, :m.n_parent, :m.n_parent] = self._initial_cov(initial_cov)
        self.located_ = np.zeros(n_children, dtype=bool)

    def _initial_cov(self, initial_cov):
        m = self.model
        if initial_cov is None:
            return np.zeros((m.n_parent, m.n_parent))
        c = np.asarray(initial_cov, dtype=float)
        if c.shape == (4, 4) and not m.is3d:
            c = c[np.ix_(m.parent_dims, m.parent_dims)]
        if c.shape != (m.n_parent, m.n_parent) or not np.all(np.isfinite(c)):
            raise LocalizationError(
                f'initial_cov shape={c.shape}: must be finite (4, 4) or '
                f'({m.n_parent}, {m.n_parent})')
        if not np.allclose(c, c.T, rtol=1e-9, atol=1e-15):
            raise LocalizationError('initial_cov: must be symmetric')
        if np.linalg.eigvalsh(c).min() < -1e-12 * max(1.0, np.abs(c).max()):
            raise LocalizationError('initial_cov: must be positive semi-definite')
        return 0.5 * (c + c.T)

    # accessors
    @property
    def state(self) -> np.ndarray:
        """Copy of the team state (n,): parent then children, NaN for unlocated children."""
        return self.state_[0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the joint covariance (n, n), same order as `state`."""
        return self.cov_[0].copy()

    @property
    def located(self) -> tuple[bool, ...]:
        return tuple(bool(v) for v in self.located_)

    def parent_pose(self) -> PoseEstimate:
        m = self.model
        s, c = self.state_[0], self.cov_[0]
        cov4 = np.zeros((4, 4))
        pd = m.parent_dims
        cov4[np.ix_(pd, pd)] = c[:m.n_parent, :m.n_parent]
        z = s[2] if m.is3d else self.z_fixed_m_
        return PoseEstimate(float(s[0]), float(s[1]), float(z), float(s[m.yaw_index]),
                            _ro(cov4))

    def child_position(self, k: int) -> PositionEstimate:
        self._check_target(k, 'k')
        if not self.located_[k]:
            raise LocalizationError(f'k={k}: child {k} was never located')
        m = self.model
        idx = m.child_index(k)
        s = self.state_[0, idx]
        cov3 = np.zeros((3, 3))
        cov3[:m.n_child, :m.n_child] = self.cov_[0][np.ix_(idx, idx)]
        z = s[2] if m.is3d else self.z_fixed_m_
        return PositionEstimate(float(s[0]), float(s[1]), float(z), _ro(cov3))

    def cov6(self, robot) -> np.ndarray:
        """ROS 6x6 pose covariance (x, y, z, roll, pitch, yaw), row-major as
        geometry_msgs/PoseWithCovariance wants it (reshape(-1) for the message).

        robot: 'parent' or a child index. Components that are not estimated get
        `unobserved_var` (default 1e6): roll and pitch of every base (the total station
        levels itself, the base tilt is never observed) and a child's yaw (a marker has no
        heading). In 2D mode z is held fixed by assumption: variance 0.
        """
        out = np.zeros((6, 6))
        if isinstance(robot, str):
            if robot != PARENT:
                raise LocalizationError(f"robot={robot!r}: must be 'parent' or a child index")
            c4 = self.parent_pose().cov
            idx = np.array([0, 1, 2, 5])
            out[np.ix_(idx, idx)] = c4
            out[3, 3] = out[4, 4] = self.unobserved_var
        else:
            c3 = self.child_position(robot).cov
            out[:3, :3] = c3
            out[3, 3] = out[4, 4] = out[5, 5] = self.unobserved_var
        return out

    # validation
    def _check_target(self, k, field='target'):
        try:
            ok = not isinstance(k, (bool, np.bool_)) and int(k) == k
        except (TypeError, ValueError):
            ok = False
        if not ok or not 0 <= k < self.model.n_children:
            raise LocalizationError(
                f'{field}={k!r}: unknown child index (n_children={self.model.n_children})')

    def _parse(self, epoch):
        cols = {}
        for name in FIELDS:
            try:
                cols[name] = np.atleast_1d(np.asarray(epoch[name]))
            except (KeyError, ValueError, IndexError, TypeError):
                raise LocalizationError(f'epoch: missing field {name!r}') from None
        n = cols['target'].shape[0]
        if n == 0:
            raise LocalizationError('epoch: no measurements (length 0)')
        for name, col in cols.items():
            if col.shape != (n,):
                raise LocalizationError(f'{name}: shape {col.shape}, expected ({n},)')
        tgt = cols['target']
        for i, t in enumerate(tgt):
            self._check_target(t.item(), f'target[{i}]')
        rae = np.stack([cols['range'], cols['azimuth'], cols['elevation']], 1).astype(float)
        var = np.stack([cols['var_range'], cols['var_azimuth'],
                        cols['var_elevation']], 1).astype(float)
        for i in range(n):
            r = rae[i, 0]
            if not np.isfinite(r) or r <= 0.0:
                raise LocalizationError(f'range[{i}]={r!r}: must be finite and > 0 m')
            for j, name in ((1, 'azimuth'), (2, 'elevation')):
                if not np.isfinite(rae[i, j]):
                    raise LocalizationError(f'{name}[{i}]={rae[i, j]!r}: must be finite')
            if abs(rae[i, 2]) >= np.pi / 2:
                raise LocalizationError(
                    f'elevation[{i}]={rae[i, 2]!r}: must be within (-pi/2, pi/2)')
            for j, name in enumerate(('var_range', 'var_azimuth', 'var_elevation')):
                if not np.isfinite(var[i, j]) or var[i, j] < 0.0:
                    raise LocalizationError(f'{name}[{i}]={var[i, j]!r}: must be finite, >= 0')
            if r * np.cos(rae[i, 2]) < 1e-6:
                raise LocalizationError(
                    f'range[{i}]={r!r} with elevation {rae[i, 2]!r}: horizontal distance is '
                    f'zero, azimuth undefined')
        return tgt.astype(int), rae, np.maximum(var, MIN_VAR)

    # the two CPS operations
    def locate_children(self, epoch) -> LocateResult:
        """The parent stands at its estimated pose; every measured child gets a new position.
        `epoch`: structured array (or mapping of columns) with MEASUREMENT_FIELDS."""
        tgt, rae, var = self._parse(epoch)
        uniq, counts = np.unique(tgt, return_counts=True)
        if np.any(counts > 1):
            k = int(uniq[np.argmax(counts > 1)])
            raise LocalizationError(
                f'target={k}: measured {int(counts.max())} times in one locate epoch '
                f'(average the repeated measurements first)')
        meas, mvar = self.model.model_measurements(rae, var)
        try:
            self.state_, self.cov_ = locate_step(self.model, self.state_, self.cov_, tgt,
                                                 meas[None], mvar[None])
        except np.linalg.LinAlgError as e:
            raise LocalizationError(f'epoch: degenerate locate geometry ({e})') from None
        self.located_[tgt] = True
        return LocateResult(tuple(int(t) for t in tgt),
                            tuple(self.child_position(int(t)) for t in tgt), self.parent_pose())

    def resect_parent(self, epoch, start=None) -> ResectionResult:
        """The parent has moved, the children stand: new parent pose from measurements to
        >= 2 located children. start: optional (x, y, z, yaw) first guess (default: closed
        form). Raises LocalizationError on invalid input or degenerate geometry."""
        tgt, rae, var = self._parse(epoch)
        for i, t in enumerate(tgt):
            if not self.located_[t]:
                raise LocalizationError(f'target[{i}]={int(t)}: child {int(t)} was never located')
        n_usable = np.unique(tgt).size
        if n_usable < 2:
            raise LocalizationError(
                f'target: {n_usable} usable child(ren) {sorted(set(tgt.tolist()))}, a '
                f'resection needs >= 2')
        m = self.model
        meas, mvar = m.model_measurements(rae, var)
        p0 = None
        if start is not None:
            s = np.asarray(start, dtype=float)
            if s.shape != (4,) or not np.all(np.isfinite(s)):
                raise LocalizationError(f'start={start!r}: must be 4 finite numbers')
            p0 = s[m.parent_dims][None]
        try:
            sol = resect_step(m, self.state_, self.cov_, tgt, meas[None], mvar[None],
                              start=p0, tol_m=self.tol_m, max_iter=self.max_iter,
                              min_spread_rad=self.min_spread_rad)
        except np.linalg.LinAlgError as e:
            raise LocalizationError(f'epoch: degenerate resection geometry ({e})') from None
        self.state_, self.cov_ = sol.state, sol.cov
        chi2 = float(sol.chi2[0])
        p_value = float(stats.chi2.sf(chi2, sol.dof)) if sol.dof > 0 else 1.0
        return ResectionResult(self.parent_pose(), tuple(int(t) for t in tgt), chi2, sol.dof,
                               p_value, bool(p_value >= self.chi2_alpha), sol.iterations,
                               _ro(sol.residual[0].reshape(tgt.size, m.n_meas)))
