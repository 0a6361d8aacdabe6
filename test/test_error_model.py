"""Planning error model: agreement with the localizer, reference values, batch scoring."""
import time

import numpy as np
import pytest

from cps_planner.core.error_model import CpsStep, ErrorModel, ErrorModelError
from cps_planner.core.localizer import ARCSEC, LocalizationError, Localizer, observe
from cps_planner.core.measurement import make_epoch, TotalStationSpec

SPEC = TotalStationSpec()


def reference_steps(distance_m=10.0, theta_rad=np.pi / 2, cycles=21):
    step = 2 * distance_m * np.cos(theta_rad / 2)
    half = distance_m * np.sin(theta_rad / 2)
    return [CpsStep(np.array([[(k + 0.5) * step, half], [(k + 0.5) * step, -half]]),
                    np.array([(k + 1) * step, 0.0])) for k in range(cycles)]


def test_reference_values_2d():
    out = ErrorModel(mode='2d').predict([0, 0, 0, 0], np.zeros((4, 4)), reference_steps())
    assert len(out) == 21
    assert out[0].sigma_along_m * 1e3 == pytest.approx(1.43, rel=0.02)
    assert out[0].sigma_lat_m * 1e3 == pytest.approx(2.02, rel=0.02)
    assert out[0].sigma_yaw_rad / ARCSEC == pytest.approx(41.7, rel=0.02)
    assert out[-1].drms_m * 1e3 == pytest.approx(159.0, rel=0.02)
    assert out[-1].sigma_yaw_rad / ARCSEC == pytest.approx(191.0, rel=0.02)
    assert out[-1].sigma_z_m == 0.0
    # errors only grow along the traverse
    drms = [o.drms_m for o in out]
    assert np.all(np.diff(drms) > 0)


def test_3d_equal_heights_reduces_to_2d():
    steps = reference_steps(cycles=6)
    a = ErrorModel(mode='2d').predict([0, 0, 0, 0], np.zeros((4, 4)), steps)
    b = ErrorModel(mode='3d', total_station_height_m=0.8, marker_height_m=0.8).predict(
        [0, 0, 0, 0], np.zeros((4, 4)), steps)
    i = [0, 1, 3]
    for x, y in zip(a, b):
        np.testing.assert_allclose(y.parent_cov[np.ix_(i, i)], x.parent_cov[np.ix_(i, i)],
                                   rtol=1e-9, atol=1e-18)
        assert y.sigma_z_m > 0


def _random_plan(rng, n_steps, k, mode):
    p = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.0, rng.uniform(-3, 3)])
    steps, pos = [], p[:3].copy()
    for _ in range(n_steps):
        ang = rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, k, endpoint=False) \
            + rng.uniform(-0.4, 0.4, k)
        ch = pos[:2] + rng.uniform(4, 20, (k, 1)) * np.stack([np.cos(ang), np.sin(ang)], 1)
        chz = rng.uniform(-0.5, 0.5, (k, 1)) if mode == '3d' else np.zeros((k, 1))
        nxt = np.r_[ch.mean(0) + rng.uniform(-5, 5, 2),
                    rng.uniform(-0.5, 0.5) if mode == '3d' else 0.0]
        steps.append((np.hstack([ch, chz]), nxt))
        pos = nxt
    return p, steps


@pytest.mark.parametrize('mode', ['2d', '3d'])
@pytest.mark.parametrize('seed', range(4))
def test_predict_matches_localizer_propagation(mode, seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 4))
    p0, steps = _random_plan(rng, 4, k, mode)
    a = rng.normal(size=(4, 4)) * [1e-3, 1e-3, 1e-3, 1e-4]
    cov0 = a @ a.T
    h_ts, h_m = 1.2, 0.6
    em = ErrorModel(mode=mode, total_station_height_m=h_ts, marker_height_m=h_m)
    pred = em.predict(p0, cov0, steps)
    loc = Localizer(k, initial_pose=p0, initial_cov=cov0, mode=mode,
                    total_station_height_m=h_ts, marker_height_m=h_m, min_spread_rad=0.0)
    hh = (h_ts, h_m) if mode == '3d' else (0.0, 0.0)
    pose = p0.copy()
    for (ch, nxt), pr in zip(steps, pred):
        for station in (pose, np.r_[nxt, p0[3]]):
            meas, _, _ = observe(station, ch, *hh)
            var = np.stack(SPEC.variances(meas[:, 0]), 1)
            ep = make_epoch(np.arange(k), meas, var)
            if station is pose:
                loc.locate_children(ep)
            else:
                res = loc.resect_parent(ep)
        pose = np.r_[nxt, p0[3]]
        assert np.allclose([res.pose.x_m, res.pose.y_m], nxt[:2], atol=1e-9)
        np.testing.assert_allclose(pr.cov, loc.covariance, rtol=1e-7, atol=1e-16)
        np.testing.assert_allclose(pr.parent_cov, res.pose.cov, rtol=1e-7, atol=1e-16)


def test_predict_batch_matches_predict_and_flags_degenerate():
    rng = np.random.default_rng(5)
    em = ErrorModel(mode='3d')
    p0 = np.array([0.0, 0.0, 0.0, 0.4])
    cov0 = np.diag([1e-6, 1e-6, 1e-6, 1e-9])
    n_alt = 40
    ch = np.stack([rng.uniform(2, 15, (n_alt, 2)), rng.uniform(-15, -2, (n_alt, 2))], 1)
    ch[..., 0] = rng.uniform(-10, 10, (n_alt, 2))
    nxt = rng.uniform(-10, 10, (n_alt, 2))
    # alternative 3: children collinear with the next station; alternative 7: child on it
    ch[3] = [[0.0, 5.0], [0.0, 10.0]]
    nxt[3] = [0.0, -5.0]
    nxt[7] = ch[7, 0]
    b = em.predict_batch(p0, cov0, ch, nxt)
    d = ch - nxt[:, None, :]
    az = np.arctan2(d[..., 1], d[..., 0])
    spread = np.degrees(np.arcsin(np.abs(np.sin(az[:, 1] - az[:, 0]))))
    expected = (spread >= 1.0) & (np.linalg.norm(d, axis=-1).min(axis=1) > 1e-3)
    assert not b.valid[3] and not b.valid[7]
    np.testing.assert_array_equal(b.valid, expected)
    assert b.valid.sum() >= n_alt - 4
    assert np.isinf(b.drms_m[3]) and np.isinf(b.cost(10.0)[7])
    for a in (0, 11, 25):
        one = em.predict(p0, cov0, [(ch[a], nxt[a])])[0]
        np.testing.assert_allclose(b.parent_cov[a], one.parent_cov, rtol=1e-9, atol=1e-18)
        assert b.drms_m[a] == pytest.approx(one.drms_m, rel=1e-9)
    with pytest.raises(LocalizationError, match=r'steps\[0\].*collinear'):
        em.predict(p0, cov0, [(ch[3], nxt[3])])
    with pytest.raises(LocalizationError, match=r'steps\[0\]'):
        em.predict(p0, cov0, [(ch[7], nxt[7])])


def test_predict_batch_multi_step_equals_chained_predict():
    rng = np.random.default_rng(9)
    em = ErrorModel(mode='2d')
    p0, steps = _random_plan(rng, 3, 2, '2d')
    ch = np.stack([s[0] for s in steps])[None]
    nx = np.stack([s[1] for s in steps])[None]
    b = em.predict_batch(p0, np.zeros((4, 4)), ch, nx)
    last = em.predict(p0, np.zeros((4, 4)), steps)[-1]
    np.testing.assert_allclose(b.parent_cov[0], last.parent_cov[np.ix_([0, 1, 3], [0, 1, 3])],
                               rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize('mode', ['2d', '3d'])
def test_predict_batch_indexed_equals_predict_batch_exactly(mode):
    """Placements given as rows of distinct positions: the same numbers, bit for bit."""
    rng = np.random.default_rng(4)
    em = ErrorModel(mode=mode)
    pts = rng.uniform(-15, 15, (40, 2))
    pts[3] = pts[7]                             # repeated positions are fine
    target = np.array([2.0, -1.0])
    for k, cov in ((2, np.zeros((4, 4))), (3, np.diag([1e-6, 2e-6, 1e-6, 1e-9]))):
        idx = np.stack([rng.choice(40, k, replace=False) for _ in range(150)])
        a = em.predict_batch([1.0, 0.5, 0.0, 0.2], cov, pts[idx],
                             np.broadcast_to(target, (150, 2)))
        b = em.predict_batch_indexed([1.0, 0.5, 0.0, 0.2], cov, pts, idx, target)
        for x, y in ((a.parent_cov, b.parent_cov), (a.drms_m, b.drms_m),
                     (a.sigma_yaw_rad, b.sigma_yaw_rad), (a.valid, b.valid)):
            assert np.array_equal(x, y)
    with pytest.raises(ErrorModelError, match='index'):
        em.predict_batch_indexed([0, 0, 0, 0], np.zeros((4, 4)), pts, [[0, 40]], target)


@pytest.mark.parametrize('mode', ['2d', '3d'])
@pytest.mark.parametrize('prior', ['exact', 'diagonal', 'correlated', 'large'])
def test_batch_closed_form_equals_localizer_algebra(mode, prior):
    """predict_batch's closed-form parent block (the children's information plus the prior
    carried rigidly) against the localizer's full joint-covariance algebra (`_step`), over
    random geometry and priors up to metres: equal to 1e-9 (relative)."""
    rng = np.random.default_rng(len(mode) * 10 + len(prior))
    em = ErrorModel(mode=mode)
    cov = {'exact': np.zeros((4, 4)), 'diagonal': np.diag([1e-6, 2e-6, 1e-6, 1e-9]),
           'large': np.diag([1.0, 0.5, 0.2, 1e-3])}.get(prior)
    if cov is None:
        a = rng.normal(size=(4, 4)) * 3e-3
        cov = a @ a.T
    p0 = np.array([1.0, -2.0, 0.0, 0.7])
    for k in (2, 3, 4):
        ch = rng.uniform(-20, 20, (200, k, 2))
        nxt = rng.uniform(-8, 8, (200, 2))
        b = em.predict_batch(p0, cov, ch, nxt)
        model = em._model(k)
        parent, pcov = em._parent_state(model, p0, cov, 200)
        jcov, valid, _ = em._step(model, parent, pcov, em._xyz(ch, 'c', 2),
                                  em._xyz(nxt, 'n', 1))
        ref = jcov[:, :model.n_parent, :model.n_parent]
        np.testing.assert_array_equal(b.valid, valid)
        scale = np.sqrt(np.einsum('aii,ajj->aij', ref, ref))[valid]
        assert np.abs(b.parent_cov[valid] - ref[valid]).max() <= 1e-9 * scale.max()
        assert np.all(np.abs(b.parent_cov[valid] - ref[valid]) <= 1e-9 * scale)


def test_batch_scores_do_not_depend_on_the_batch():
    """One alternative scored alone gives its row of a large batch bit for bit (the
    error-aware search reuses batch scores for single placements)."""
    rng = np.random.default_rng(2)
    em = ErrorModel(mode='3d')
    cov = np.diag([1e-6, 1e-6, 1e-6, 1e-9])
    ch = rng.uniform(-20, 20, (300, 2, 2))
    nxt = np.broadcast_to(np.array([3.0, 1.0]), (300, 2))
    b = em.predict_batch([0.0, 0.0, 0.0, 0.1], cov, ch, nxt)
    for a in (0, 17, 299):
        one = em.predict_batch([0.0, 0.0, 0.0, 0.1], cov, ch[a:a + 1], nxt[a:a + 1])
        assert np.array_equal(one.parent_cov[0], b.parent_cov[a])
        assert one.cost(10.0)[0] == b.cost(10.0)[a]


def test_scores_prefer_right_angle_over_narrow_pair():
    """The error-aware child choice: at D = 10 m, 90 deg apart beats 20 deg apart."""
    em = ErrorModel(mode='2d')
    ch, nx = [], []
    for theta in np.radians([20.0, 90.0]):
        step = 2 * 10 * np.cos(theta / 2)
        half = 10 * np.sin(theta / 2)
        ch.append([[step / 2, half], [step / 2, -half]])
        nx.append([step, 0.0])
    b = em.predict_batch([0, 0, 0, 0], np.zeros((4, 4)), np.array(ch), np.array(nx))
    assert b.sigma_yaw_rad[1] < b.sigma_yaw_rad[0]
    assert b.cost(100.0)[1] < b.cost(100.0)[0]
    assert np.all(b.cost(100.0) >= b.drms_m)


def test_batch_of_300_alternatives_is_fast():
    rng = np.random.default_rng(2)
    em = ErrorModel(mode='3d')
    ch = rng.uniform(-15, 15, (300, 2, 2))
    nx = rng.uniform(-15, 15, (300, 2))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        b = em.predict_batch([0, 0, 0, 0], np.diag([1e-6, 1e-6, 1e-6, 1e-9]), ch, nx)
        best = min(best, time.perf_counter() - t0)
    assert b.parent_cov.shape == (300, 4, 4)
    assert best < 0.05, f'{best * 1e3:.1f} ms for 300 alternatives'


def test_validation_names_fields():
    em = ErrorModel(mode='2d')
    with pytest.raises(ErrorModelError, match=r'steps\[0\].children'):
        em.predict([0, 0, 0, 0], np.zeros((4, 4)), [(np.zeros((2, 4)), [1.0, 0.0])])
    with pytest.raises(ErrorModelError, match=r'steps\[0\].children.*need >= 2'):
        em.predict([0, 0, 0, 0], np.zeros((4, 4)), [(np.ones((1, 2)), [1.0, 0.0])])
    with pytest.raises(ErrorModelError, match='parent_pose'):
        em.predict([0, 0, 0], np.zeros((4, 4)), reference_steps(cycles=1))
    with pytest.raises(ErrorModelError, match='parent_cov'):
        em.predict_batch([0, 0, 0, 0], np.zeros((2, 2)), np.ones((3, 2, 2)), np.ones((3, 2)))
    with pytest.raises(ErrorModelError, match='next_parent'):
        em.predict_batch([0, 0, 0, 0], np.zeros((4, 4)), np.ones((3, 2, 2)), np.ones((4, 2)))
    with pytest.raises(LocalizationError, match='mode'):
        ErrorModel(mode='xy')
