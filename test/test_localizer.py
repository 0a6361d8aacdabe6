"""CPS localizer core: Jacobians, Gauss-Newton resection, error propagation, validation."""
import numpy as np
import pytest

from cps_planner.core.localizer import (ARCSEC, CpsModel, LocalizationError, Localizer,
                                        locate_step, observe, place, resect_step, wrap_angle)
from cps_planner.core.measurement import make_epoch, measurement_dtype, TotalStationSpec

SPEC = TotalStationSpec()


def exact_epoch(pose4, children3, targets=None, h_ts=1.2, h_m=0.6, spec=SPEC):
    """Noise-free epoch from a true parent pose to true child positions."""
    children3 = np.atleast_2d(children3)
    meas, _, _ = observe(np.asarray(pose4, float), children3, h_ts, h_m)
    var = np.stack(spec.variances(meas[:, 0]), 1)
    targets = np.arange(len(children3)) if targets is None else targets
    return make_epoch(targets, meas, var)


def traverse(distance_m=10.0, theta_rad=np.pi / 2, cycles=21):
    step = 2 * distance_m * np.cos(theta_rad / 2)
    half = distance_m * np.sin(theta_rad / 2)
    for k in range(cycles):
        mid = (k + 0.5) * step
        yield (np.array([k * step, 0, 0, 0.0]), np.array([[mid, half, 0], [mid, -half, 0.0]]),
               np.array([(k + 1) * step, 0, 0, 0.0]))


def run_reference(mode='2d', h_ts=1.2, h_m=0.6, cycles=21):
    loc = Localizer(2, mode=mode, total_station_height_m=h_ts, marker_height_m=h_m)
    hh = (h_ts, h_m) if mode == '3d' else (0.0, 0.0)
    first = None
    for p0, ch, p1 in traverse(cycles=cycles):
        loc.locate_children(exact_epoch(p0, ch, h_ts=hh[0], h_m=hh[1]))
        res = loc.resect_parent(exact_epoch(p1, ch, h_ts=hh[0], h_m=hh[1]))
        first = res if first is None else first
    return loc, first, res


# -- measurement model ------------------------------------------------------------------------
def _num_jac(f, x, h=1e-6):
    return np.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)], -1)


@pytest.mark.parametrize('seed', range(5))
def test_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    p = np.r_[rng.uniform(-20, 20, 2), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)]
    c = np.r_[p[:2] + rng.uniform(3, 15) * np.array([np.cos(t := rng.uniform(0, 6)),
                                                     np.sin(t)]), rng.uniform(-1, 1)]
    meas, jp, jc = observe(p, c)
    np.testing.assert_allclose(jp, _num_jac(lambda x: observe(x, c)[0], p), atol=1e-7)
    np.testing.assert_allclose(jc, _num_jac(lambda x: observe(p, x)[0], c), atol=1e-7)
    child, kp, km = place(p, meas)
    np.testing.assert_allclose(child, c, atol=1e-12)
    np.testing.assert_allclose(kp, _num_jac(lambda x: place(x, meas)[0], p), atol=1e-6)
    np.testing.assert_allclose(km, _num_jac(lambda x: place(p, x)[0], meas), atol=1e-6)


def test_make_epoch_uses_contract_dtype():
    ep = make_epoch([1], [[10.0, 0.1, 0.0]], [[1e-6, 1e-11, 1e-11]])
    assert ep.dtype == measurement_dtype()
    assert ep['target'][0] == 1 and ep['range'][0] == 10.0


# -- reference values ---------------------------------------------------------------------------
def test_reference_one_cycle_and_21_cycles_2d():
    loc, first, last = run_reference('2d')
    c = first.pose.cov
    assert np.sqrt(c[0, 0]) * 1e3 == pytest.approx(1.43, rel=0.02)     # along
    assert np.sqrt(c[1, 1]) * 1e3 == pytest.approx(2.02, rel=0.02)     # lateral
    assert np.sqrt(c[3, 3]) / ARCSEC == pytest.approx(41.7, rel=0.02)
    # closed form for theta = 90 deg in the limit of exact angles: sr/sqrt2, sr, sr/D
    sr = SPEC.sigma_range(10.0)
    assert np.sqrt(c[0, 0]) == pytest.approx(sr / np.sqrt(2), rel=1e-3)
    assert np.sqrt(c[3, 3]) == pytest.approx(sr / 10.0, rel=1e-3)
    c = last.pose.cov
    assert np.sqrt(c[0, 0] + c[1, 1]) * 1e3 == pytest.approx(159.0, rel=0.02)
    assert np.sqrt(c[3, 3]) / ARCSEC == pytest.approx(191.0, rel=0.02)
    assert last.pose.x_m == pytest.approx(21 * 10 * np.sqrt(2), abs=1e-9)
    # yaw is a random walk of independent per-cycle increments
    assert np.sqrt(c[3, 3]) == pytest.approx(np.sqrt(first.pose.cov[3, 3] * 21), rel=1e-6)


def test_3d_with_equal_heights_matches_2d():
    loc2, f2, l2 = run_reference('2d', cycles=4)
    loc3, f3, l3 = run_reference('3d', h_ts=1.0, h_m=1.0, cycles=4)
    i2, i3 = [0, 1, 3], [0, 1, 3]
    for a, b in ((f2, f3), (l2, l3)):
        np.testing.assert_allclose(b.pose.cov[np.ix_(i3, i3)], a.pose.cov[np.ix_(i2, i2)],
                                   rtol=1e-9, atol=1e-18)
    # children blocks too (x, y of each child)
    idx3 = [0, 1, 3, 4, 5, 7, 8]
    np.testing.assert_allclose(loc3.covariance[np.ix_(idx3, idx3)], loc2.covariance,
                               rtol=1e-9, atol=1e-18)
    # noisy horizontal measurements (elevation exactly 0): same estimates
    rng = np.random.default_rng(3)
    a = Localizer(2, mode='2d')
    b = Localizer(2, mode='3d', total_station_height_m=1.0, marker_height_m=1.0)
    for p0, ch, p1 in traverse(cycles=3):
        for station, fn in ((p0, 'locate_children'), (p1, 'resect_parent')):
            ep = exact_epoch(station, ch, h_ts=0, h_m=0)
            ep['range'] += rng.normal(0, 2e-3, 2)
            ep['azimuth'] += rng.normal(0, ARCSEC, 2)
            getattr(a, fn)(ep)
            getattr(b, fn)(ep)
    np.testing.assert_allclose(b.state[[0, 1, 3]], a.state[:3], atol=1e-11)
    assert b.state[2] == pytest.approx(0.0, abs=1e-12)


def test_3d_default_heights_close_to_2d():
    """With the marker 0.6 m below the instrument the 1" elevations add a little horizontal
    information: the accumulated figures stay within 1 % of the 2D ones."""
    _, f2, l2 = run_reference('2d')
    _, f3, l3 = run_reference('3d')
    d2 = np.sqrt(l2.pose.cov[0, 0] + l2.pose.cov[1, 1])
    d3 = np.sqrt(l3.pose.cov[0, 0] + l3.pose.cov[1, 1])
    assert d3 == pytest.approx(d2, rel=0.01)
    assert l3.pose.cov[2, 2] > 0.0          # z is estimated in 3D


# -- Gauss-Newton -------------------------------------------------------------------------------
@pytest.mark.parametrize('mode', ['2d', '3d'])
@pytest.mark.parametrize('seed', range(12))
def test_gauss_newton_recovers_true_pose(mode, seed):
    rng = np.random.default_rng(100 + seed)
    k = int(rng.integers(2, 5))
    h_ts, h_m = (rng.uniform(0.5, 2.0), rng.uniform(0.2, 1.5)) if mode == '3d' else (0, 0)
    p0 = np.r_[rng.uniform(-50, 50, 2), rng.uniform(-2, 2) if mode == '3d' else 0.0,
               rng.uniform(-np.pi, np.pi)]
    # children around the old station, the new station within 20 m of them
    ang = rng.uniform(0, 2 * np.pi) + np.sort(rng.uniform(0, 2 * np.pi, k))
    ch = p0[:2] + rng.uniform(3, 25, (k, 1)) * np.stack([np.cos(ang), np.sin(ang)], 1)
    chz = rng.uniform(-1, 1, (k, 1)) if mode == '3d' else np.zeros((k, 1))
    ch = np.hstack([ch, chz])
    p1 = np.r_[ch[:, :2].mean(0) + rng.uniform(-8, 8, 2),
               rng.uniform(-2, 2) if mode == '3d' else 0.0, rng.uniform(-np.pi, np.pi)]
    loc = Localizer(k, initial_pose=p0, mode=mode, total_station_height_m=h_ts,
                    marker_height_m=h_m)
    hh = (h_ts, h_m) if mode == '3d' else (0.0, 0.0)
    loc.locate_children(exact_epoch(p0, ch, h_ts=hh[0], h_m=hh[1]))
    for j in range(k):
        pos = loc.child_position(j)
        assert np.allclose([pos.x_m, pos.y_m], ch[j, :2], atol=1e-9)
    res = loc.resect_parent(exact_epoch(p1, ch, h_ts=hh[0], h_m=hh[1]))
    pose = res.pose
    assert np.hypot(pose.x_m - p1[0], pose.y_m - p1[1]) < 1e-9
    assert abs(pose.z_m - p1[2]) < 1e-9
    assert abs(wrap_angle(pose.yaw_rad - p1[3])) < 1e-11
    assert res.chi2 < 1e-6 and res.chi2_ok


def test_gauss_newton_from_given_start():
    loc = Localizer(2, mode='3d')
    ch = np.array([[5.0, 6.0, 0.0], [7.0, -4.0, 0.3]])
    loc.locate_children(exact_epoch([0, 0, 0, 0.2], ch))
    loc2 = Localizer(2, initial_pose=(0, 0, 0, 0.2), mode='3d')
    loc2.locate_children(exact_epoch([0, 0, 0, 0.2], ch))
    p1 = np.array([12.0, 1.0, 0.1, -0.7])
    res = loc2.resect_parent(exact_epoch(p1, ch), start=p1 + [0.5, -0.4, 0.2, 0.1])
    assert np.allclose([res.pose.x_m, res.pose.y_m, res.pose.z_m], p1[:3], atol=1e-9)


def test_gauss_newton_far_from_origin():
    p0 = np.array([6.0e5, 4.0e5, 50.0, 1.0])
    ch = p0[:3] + np.array([[8.0, 6.0, 0.0], [9.0, -7.0, 0.5]])
    loc = Localizer(2, initial_pose=p0, mode='3d')
    loc.locate_children(exact_epoch(p0, ch))
    p1 = p0 + [14.0, 1.0, 0.2, -0.3]
    pose = loc.resect_parent(exact_epoch(p1, ch)).pose
    assert np.hypot(pose.x_m - p1[0], pose.y_m - p1[1]) < 1e-9


# -- propagation --------------------------------------------------------------------------------
def test_locate_propagates_parent_uncertainty_and_correlations():
    p_cov = np.diag([1e-4, 4e-4, 1e-6, 1e-8])
    p_cov[0, 3] = p_cov[3, 0] = 5e-7
    loc = Localizer(2, initial_pose=(1.0, 2.0, 0.0, 0.3), initial_cov=p_cov, mode='3d')
    ch = np.array([[8.0, 9.0, 0.0], [9.0, -5.0, 0.2]])
    ep = exact_epoch([1.0, 2.0, 0.0, 0.3], ch)
    loc.locate_children(ep)
    meas = np.stack([ep['range'], ep['azimuth'], ep['elevation']], 1)
    pose = np.array([1.0, 2.0, 0.0, 0.3])
    jp = [_num_jac(lambda x, m=m: place(x, m)[0], pose) for m in meas]
    cov = loc.covariance
    np.testing.assert_allclose(cov[4:7, :4], jp[0] @ p_cov, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(cov[4:7, 7:10], jp[0] @ p_cov @ jp[1].T, rtol=1e-6, atol=1e-14)
    assert np.allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > -1e-15


def _mc(mode, runs, cycles, seed):
    """Monte Carlo of the reference traverse through the batched core."""
    model = CpsModel(2, mode)
    h_ts, h_m = model.heights
    rng = np.random.default_rng(seed)
    state = np.full((runs, model.n_state), np.nan)
    state[:, :model.n_parent] = 0.0
    cov = np.zeros((runs, model.n_state, model.n_state))
    chi2 = []
    for p0, ch, p1 in traverse(cycles=cycles):
        for station, fn in ((p0, 'locate'), (p1, 'resect')):
            true, _, _ = observe(station, ch, h_ts, h_m)
            sig = np.sqrt(np.stack(SPEC.variances(true[:, 0]), 1))
            if mode == '2d':
                sig[:, 2] = 0.0
            m = true + rng.standard_normal((runs, 2, 3)) * sig
            var = np.stack(SPEC.variances(m[..., 0]), -1)
            meas, mvar = model.model_measurements(m, var)
            if fn == 'locate':
                state, cov = locate_step(model, state, cov, [0, 1], meas, mvar)
            else:
                sol = resect_step(model, state, cov, [0, 1], meas, mvar)
                state, cov = sol.state, sol.cov
                chi2.append(sol.chi2)
    truth = p1[model.parent_dims]
    err = state[:, :model.n_parent] - truth
    err[:, -1] = wrap_angle(err[:, -1])
    return model, err, cov[:, :model.n_parent, :model.n_parent], np.array(chi2)


@pytest.mark.parametrize('mode', ['2d', '3d'])
def test_monte_carlo_agrees_with_propagated_covariance(mode):
    model, err, covs, chi2 = _mc(mode, runs=1500, cycles=5, seed=7)
    prop = covs.mean(axis=0)
    idx = [0, 1, model.yaw_index]
    ratio = err[:, idx].std(axis=0, ddof=1) / np.sqrt(np.diag(prop)[idx])
    assert np.all(np.abs(ratio - 1.0) < 0.08), ratio
    e = err[:, idx]
    p = covs[:, idx][:, :, idx]
    nees = np.einsum('bi,bi->b', e, np.linalg.solve(p, e[..., None])[..., 0])
    assert abs(nees.mean() - 3.0) < 0.3
    dof = 2 * model.n_meas - model.n_parent
    assert abs(chi2.mean() - dof) < 0.15 * dof + 0.1


def test_chi2_flags_a_gross_range_error():
    loc = Localizer(2, mode='2d')
    ch = np.array([[7.07, 7.07, 0.0], [7.07, -7.07, 0.0]])
    loc.locate_children(exact_epoch([0, 0, 0, 0], ch, h_ts=0, h_m=0))
    ep = exact_epoch([14.14, 0, 0, 0], ch, h_ts=0, h_m=0)
    ep['range'][0] += 0.05
    res = loc.resect_parent(ep)
    assert res.dof == 1 and res.chi2 > 20 and not res.chi2_ok
    assert res.residuals.shape == (2, 2)


def test_resection_uses_repeated_measurements_of_one_child():
    loc = Localizer(2, mode='2d')
    ch = np.array([[7.0, 7.0, 0.0], [7.0, -7.0, 0.0]])
    loc.locate_children(exact_epoch([0, 0, 0, 0], ch, h_ts=0, h_m=0))
    ep = exact_epoch([14, 0, 0, 0], ch[[0, 1, 0]], targets=[0, 1, 0], h_ts=0, h_m=0)
    res = loc.resect_parent(ep)
    assert res.dof == 3 and abs(res.pose.x_m - 14.0) < 1e-9


def test_cov6_layout():
    loc = Localizer(2, initial_cov=np.diag([1e-4, 2e-4, 3e-4, 4e-8]), mode='3d',
                    unobserved_var=99.0)
    c = loc.cov6('parent')
    assert c.shape == (6, 6) and np.allclose(c, c.T)
    assert c[5, 5] == 4e-8 and c[2, 2] == 3e-4 and c[3, 3] == c[4, 4] == 99.0
    loc.locate_children(exact_epoch([0, 0, 0, 0], [[5, 5, 0], [5, -5, 0]]))
    cc = loc.cov6(1)
    assert cc[5, 5] == 99.0 and cc[0, 0] > 0
    l2 = Localizer(2, mode='2d', initial_cov=np.diag([1e-4, 2e-4, 4e-8]))
    assert l2.cov6('parent')[2, 2] == 0.0 and l2.cov6('parent')[5, 5] == 4e-8
    with pytest.raises(LocalizationError, match='robot'):
        loc.cov6('nobody')


# -- validation ---------------------------------------------------------------------------------
def _located():
    loc = Localizer(3, mode='3d')
    loc.locate_children(exact_epoch([0, 0, 0, 0], [[5, 5, 0], [5, -5, 0]]))
    return loc


@pytest.mark.parametrize('field,value', [('range', np.nan), ('range', -1.0), ('range', 0.0),
                                         ('var_range', -1e-6), ('var_azimuth', -1.0),
                                         ('var_elevation', -1.0), ('azimuth', np.inf),
                                         ('elevation', 2.0), ('elevation', np.nan)])
@pytest.mark.parametrize('op', ['locate_children', 'resect_parent'])
def test_invalid_values_name_their_field(field, value, op):
    loc = _located()
    ep = exact_epoch([10, 0, 0, 0], [[5, 5, 0], [5, -5, 0]])
    ep[field][1] = value
    with pytest.raises(LocalizationError, match=rf'{field}\[1\]'):
        getattr(loc, op)(ep)


def test_unknown_target_missing_field_and_empty_epoch():
    loc = _located()
    ep = exact_epoch([10, 0, 0, 0], [[5, 5, 0], [5, -5, 0]], targets=[0, 7])
    with pytest.raises(LocalizationError, match=r'target\[1\]=7'):
        loc.resect_parent(ep)
    with pytest.raises(LocalizationError, match="'var_range'"):
        loc.locate_children({k: ep[k] for k in ep.dtype.names if k != 'var_range'})
    with pytest.raises(LocalizationError, match='epoch'):
        loc.locate_children(ep[:0])
    cols = {k: ep[k] for k in ep.dtype.names}
    cols['target'] = np.array([0.0, 0.5])
    with pytest.raises(LocalizationError, match=r'target\[1\]=0.5'):
        loc.locate_children(cols)


def test_never_located_child_and_too_few_children():
    loc = _located()
    ep = exact_epoch([10, 0, 0, 0], [[5, 5, 0], [5, -5, 0]], targets=[0, 2])
    with pytest.raises(LocalizationError, match=r'target\[1\]=2.*never located'):
        loc.resect_parent(ep)
    with pytest.raises(LocalizationError, match='k=2'):
        loc.child_position(2)
    ep = exact_epoch([10, 0, 0, 0], [[5, 5, 0], [5, 5, 0]], targets=[0, 0])
    with pytest.raises(LocalizationError, match='target.*>= 2'):
        loc.resect_parent(ep)


def test_duplicate_target_in_locate_epoch():
    loc = _located()
    ep = exact_epoch([0, 0, 0, 0], [[5, 5, 0], [5, 5, 0]], targets=[1, 1])
    with pytest.raises(LocalizationError, match='target=1'):
        loc.locate_children(ep)


@pytest.mark.parametrize('station', [[25, 0, 0, 0.1], [0, 0, 0, 0.1]])
def test_collinear_children_are_degenerate(station):
    """Both children on one line through the new station: same side or either side."""
    loc = Localizer(2, mode='2d')
    ch = np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    loc.locate_children(exact_epoch([0, 5, 0, 0], ch, h_ts=0, h_m=0))
    with pytest.raises(LocalizationError, match='collinear'):
        loc.resect_parent(exact_epoch(station, ch, h_ts=0, h_m=0))


def test_constructor_validation():
    with pytest.raises(LocalizationError, match='mode'):
        Localizer(2, mode='4d')
    with pytest.raises(LocalizationError, match='initial_pose'):
        Localizer(2, initial_pose=(0, 0, 0))
    with pytest.raises(LocalizationError, match='initial_cov'):
        Localizer(2, initial_cov=-np.eye(4))
    with pytest.raises(LocalizationError, match='n_children'):
        Localizer(0)


@pytest.mark.parametrize('mode', ['2d', '3d'])
def test_zero_variances_are_floored_not_singular(mode):
    """A driver reporting variance 0 (exact or unknown) gets MIN_VAR: the epochs are used,
    the poses exact, the covariance tiny but positive (before: LinAlgError, singular)."""
    from cps_planner.core.localizer import MIN_VAR

    loc = Localizer(2, mode=mode)
    hh = (1.2, 0.6) if mode == '3d' else (0.0, 0.0)

    def zero(ep):
        for f in ('var_range', 'var_azimuth', 'var_elevation'):
            ep[f] = 0.0
        return ep

    for p0, ch, p1 in traverse(cycles=3):
        loc.locate_children(zero(exact_epoch(p0, ch, h_ts=hh[0], h_m=hh[1])))
        res = loc.resect_parent(zero(exact_epoch(p1, ch, h_ts=hh[0], h_m=hh[1])))
        assert abs(res.pose.x_m - p1[0]) < 1e-6 and abs(res.pose.y_m - p1[1]) < 1e-6
    cov = res.pose.cov
    assert MIN_VAR[0] / 10 < cov[0, 0] < (1e-4) ** 2     # positive, below (0.1 mm)²
