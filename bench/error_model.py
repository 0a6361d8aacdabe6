"""CPS error propagation on a symmetric straight traverse: propagated covariance vs Monte Carlo.

Each cycle the two children stand at the middle of the next step, one on each side, so both
the current and the next parent station see them at distance D and theta apart (step
L = 2 D cos(theta / 2)). The children are measured from the current station, the parent moves
one step and resects x, y, yaw (2D) from them. The first parent pose is exact.

The propagated figures come from `ErrorModel` (the localizer's linearisation at the nominal
geometry). The Monte Carlo draws noisy measurements from the spec (seeded) for R runs at once
and runs them through the localizer's batched core (`locate_step`, `resect_step`: the code
`Localizer` runs with a batch of one); a few runs are repeated through `Localizer` itself as a
check. Usage:

    python bench/error_model.py [--distance-m D] [--theta-deg T] [--cycles N] [--runs R] [--seed S]
                                [--mode 2d|3d] [--sweep]

Prints a few lines and, last, one JSON object.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cps_planner.core.error_model import ErrorModel
from cps_planner.core.localizer import (ARCSEC, CpsModel, Localizer, locate_step,
                                        resect_step, wrap_angle)
from cps_planner.core.measurement import make_epoch, TotalStationSpec


def traverse(distance_m: float, theta_rad: float, cycles: int):
    """Nominal geometry: parent stations (N + 1, 3) and per-cycle children (N, 2, 3) [m]."""
    step = 2.0 * distance_m * np.cos(theta_rad / 2.0)
    k = np.arange(cycles + 1)
    stations = np.stack([k * step, np.zeros_like(k, float), np.zeros_like(k, float)], 1)
    half = distance_m * np.sin(theta_rad / 2.0)
    mid = (k[:-1] + 0.5) * step
    children = np.stack([np.stack([mid, np.full_like(mid, half), np.zeros_like(mid)], 1),
                         np.stack([mid, np.full_like(mid, -half), np.zeros_like(mid)], 1)], 1)
    return step, stations, children


def noisy_epoch(model, spec, station, children, rng, runs):
    """Raw (range, azimuth, elevation) with spec noise for `runs` runs: (R, 2, 3) each for the
    measurements and their reported variances. 2D: horizontal distance, elevation 0."""
    pose = np.array([station[0], station[1], station[2], 0.0])
    h_ts, h_m = model.heights
    m3 = CpsModel(2, '3d', h_ts, h_m)
    true, _, _ = m3.observe(pose, children)                       # (2, 3)
    vr, va, ve = spec.variances(true[:, 0])
    sig = np.sqrt(np.stack([vr, va, ve], 1))
    if not model.is3d:
        sig[:, 2] = 0.0
    meas = true[None] + rng.standard_normal((runs, 2, 3)) * sig[None]
    meas[..., 1] = wrap_angle(meas[..., 1])
    vr, va, ve = spec.variances(meas[..., 0])
    return meas, np.stack([vr, va, ve], -1)


def monte_carlo(model, spec, stations, children, runs, seed, n_check=20):
    """Final parent errors (R, n_parent), the runs' own final covariances, chi2 per resection
    and the largest difference between the batched core and `Localizer` on `n_check` runs."""
    rng = np.random.default_rng(seed)
    n = model.n_state
    state = np.full((runs, n), np.nan)
    state[:, :model.n_parent] = 0.0
    cov = np.zeros((runs, n, n))
    raw = []
    chi2 = []
    targets = np.array([0, 1])
    for k in range(children.shape[0]):
        m_loc, v_loc = noisy_epoch(model, spec, stations[k], children[k], rng, runs)
        meas, var = model.model_measurements(m_loc, v_loc)
        state, cov = locate_step(model, state, cov, targets, meas, var)
        m_res, v_res = noisy_epoch(model, spec, stations[k + 1], children[k], rng, runs)
        meas, var = model.model_measurements(m_res, v_res)
        sol = resect_step(model, state, cov, targets, meas, var)
        state, cov = sol.state, sol.cov
        chi2.append(sol.chi2)
        raw.append((m_loc[:n_check], v_loc[:n_check], m_res[:n_check], v_res[:n_check]))
    truth = stations[-1][model.parent_dims[:-1]]
    err = state[:, :model.n_parent].copy()
    err[:, :-1] -= truth
    err[:, -1] = wrap_angle(err[:, -1])
    # the same runs through the validated single-run object
    diff = 0.0
    for r in range(min(n_check, runs)):
        loc = Localizer(2, mode=model.mode, total_station_height_m=model.total_station_height_m,
                        marker_height_m=model.marker_height_m)
        for m_loc, v_loc, m_res, v_res in raw:
            loc.locate_children(make_epoch(targets, m_loc[r], v_loc[r]))
            loc.resect_parent(make_epoch(targets, m_res[r], v_res[r]))
        diff = max(diff, float(np.max(np.abs(loc.state[:model.n_parent]
                                              - state[r, :model.n_parent]))))
    return err, cov[:, :model.n_parent, :model.n_parent], np.array(chi2), diff


def propagated(model, spec, stations, children):
    em = ErrorModel(spec, mode=model.mode, total_station_height_m=model.total_station_height_m,
                    marker_height_m=model.marker_height_m)
    steps = [(children[k], stations[k + 1]) for k in range(children.shape[0])]
    return em.predict([0.0, 0.0, 0.0, 0.0], np.zeros((4, 4)), steps)


def sweep(spec, distance_m, total_m, thetas_deg):
    """Final DRMS at `total_m` travelled (log-log interpolated between cycles) per theta."""
    em = ErrorModel(spec, mode='2d', min_spread_rad=0.0)
    rows = []
    for t in thetas_deg:
        th = np.radians(t)
        step = 2.0 * distance_m * np.cos(th / 2.0)
        n = int(np.ceil(total_m / step)) + 1
        _, st, ch = traverse(distance_m, th, n)
        out = em.predict([0.0, 0.0, 0.0, 0.0], np.zeros((4, 4)),
                         [(ch[k], st[k + 1]) for k in range(n)])
        dist = np.arange(1, n + 1) * step
        drms = np.exp(np.interp(np.log(total_m), np.log(dist),
                                np.log([o.drms_m for o in out])))
        rows.append({'theta_deg': float(t), 'step_m': round(step, 3),
                     'cycles': round(total_m / step, 1),
                     'drms_mm': round(drms * 1e3, 2),
                     'drms_mm_per_m': round(drms * 1e3 / total_m, 4)})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--distance-m', type=float, default=10.0)
    ap.add_argument('--theta-deg', type=float, default=90.0)
    ap.add_argument('--cycles', type=int, default=21)
    ap.add_argument('--runs', type=int, default=4000)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--mode', choices=('2d', '3d'), default='2d')
    ap.add_argument('--sweep', action='store_true', help='theta sweep at equal distance')
    a = ap.parse_args(argv)
    spec = TotalStationSpec()
    model = CpsModel(2, a.mode)
    step, stations, children = traverse(a.distance_m, np.radians(a.theta_deg), a.cycles)
    t0 = time.perf_counter()
    pred = propagated(model, spec, stations, children)
    t_pred = time.perf_counter() - t0
    t0 = time.perf_counter()
    err, covs, chi2, diff = monte_carlo(model, spec, stations, children, a.runs, a.seed)
    t_mc = time.perf_counter() - t0

    yi = model.yaw_index
    final = pred[-1].cov[:model.n_parent, :model.n_parent]
    idx = [0, 1, yi]
    prop_std = np.sqrt(np.diag(final)[idx])
    mc_std = err[:, idx].std(axis=0, ddof=1)
    ratio = mc_std / prop_std - 1.0
    e3 = err[:, idx]
    p3 = covs[:, idx][:, :, idx]
    nees = np.einsum('bi,bi->b', e3, np.linalg.solve(p3, e3[..., None])[..., 0])
    sr = spec.sigma_range(a.distance_m)
    first = pred[0]
    out = {
        'mode': a.mode, 'distance_m': a.distance_m, 'theta_deg': a.theta_deg,
        'step_m': round(step, 4), 'cycles': a.cycles, 'runs': a.runs, 'seed': a.seed,
        'travelled_m': round(step * a.cycles, 2),
        'cycle_sigma_along_mm': round(first.sigma_along_m * 1e3, 4),
        'cycle_sigma_lat_mm': round(first.sigma_lat_m * 1e3, 4),
        'cycle_sigma_yaw_arcsec': round(first.sigma_yaw_rad / ARCSEC, 3),
        'final_drms_mm': round(pred[-1].drms_m * 1e3, 3),
        'final_sigma_x_mm': round(pred[-1].sigma_x_m * 1e3, 3),
        'final_sigma_y_mm': round(pred[-1].sigma_y_m * 1e3, 3),
        'final_sigma_yaw_arcsec': round(pred[-1].sigma_yaw_rad / ARCSEC, 3),
        'mc_final_drms_mm': round(float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))
                                  * 1e3, 3),
        'mc_std_x_mm': round(float(mc_std[0]) * 1e3, 3),
        'mc_std_y_mm': round(float(mc_std[1]) * 1e3, 3),
        'mc_std_yaw_arcsec': round(float(mc_std[2]) / ARCSEC, 3),
        'mc_std_ratio_max': round(float(np.max(np.abs(ratio))), 4),
        'mc_nees_mean': round(float(nees.mean()), 4),
        'mc_chi2_mean': round(float(chi2.mean()), 4),
        'resection_dof': int(2 * model.n_meas - model.n_parent),
        'class_vs_batch_max_diff': diff,
        'predict_s': round(t_pred, 4), 'mc_s': round(t_mc, 3),
    }
    if a.theta_deg == 90.0:     # exact-angle limit: sr / sqrt(2), sr, sr / D
        out['closed_form_theta90'] = {'sigma_along_mm': round(sr / np.sqrt(2) * 1e3, 4),
                                      'sigma_lat_mm': round(sr * 1e3, 4),
                                      'sigma_yaw_arcsec': round(sr / a.distance_m / ARCSEC, 3)}
    if a.sweep:
        out['theta_sweep'] = sweep(spec, a.distance_m, step * a.cycles,
                                   [30, 60, 90, 120, 140, 150, 160, 165, 170, 175])
        out['theta_sweep_centring_1mm'] = sweep(TotalStationSpec(centring_sigma_m=1e-3),
                                                a.distance_m, step * a.cycles,
                                                [60, 90, 120, 130, 140, 150, 160, 170])
        for row in out['theta_sweep']:
            print(f"theta {row['theta_deg']:5.1f} deg  step {row['step_m']:6.2f} m  "
                  f"DRMS {row['drms_mm']:7.1f} mm  ({row['drms_mm_per_m']:.3f} mm/m)")
    print(f"one cycle: along {out['cycle_sigma_along_mm']} mm, lat {out['cycle_sigma_lat_mm']}"
          f" mm, yaw {out['cycle_sigma_yaw_arcsec']} arcsec")
    print(f"after {a.cycles} cycles ({out['travelled_m']} m): DRMS {out['final_drms_mm']} mm "
          f"(MC {out['mc_final_drms_mm']}), yaw {out['final_sigma_yaw_arcsec']} arcsec "
          f"(MC {out['mc_std_yaw_arcsec']}); NEES {out['mc_nees_mean']}")
    print(json.dumps(out))


if __name__ == '__main__':
    main()
