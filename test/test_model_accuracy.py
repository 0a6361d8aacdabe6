"""Model accuracy of scans placed by CPS-localised poses (bench/model_accuracy.py, pure cores).

The traverse simulation lives in the bench script; it is loaded here by path. Scans use a
reduced laser (1200 x 32 rays) to keep the file fast; the figures are the same to < 0.1 mm
as with the full 3600 x 64 scan (checked with the bench).
"""
from dataclasses import replace
import importlib.util
import json
import math
from pathlib import Path
import sys

import numpy as np
import pytest

from cps_planner.core.measurement import TotalStationSpec
from cps_sim.laser import LaserScannerSpec

ROOT = Path(__file__).resolve().parents[1]
N_STATIONS = 6
LASER = LaserScannerSpec(n_azimuth=1200, n_elevation=32)


def _load_bench():
    name = 'bench_model_accuracy'
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / 'bench' / 'model_accuracy.py')
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod            # dataclasses look their module up while decorating
    spec.loader.exec_module(mod)
    return mod


ma = _load_bench()


@pytest.fixture(scope='module')
def world():
    return ma.load_world(ma.WORLD_PATH)


@pytest.fixture(scope='module')
def nominal(world):
    trav = ma.simulate_traverse(world, N_STATIONS, seed=0, laser_spec=LASER)
    return trav, ma.evaluate(trav, world.scene())


def test_rms_within_bound(nominal):
    trav, rep = nominal
    assert len(trav.stations) == N_STATIONS
    assert trav.mapper.stats().n_scans == N_STATIONS
    assert rep.n_points > 50_000 and rep.n_ground_excluded > 0
    # the start pose is exact: its points are off by the range noise only
    assert rep.stations[0].rms_m <= trav.range_sigma_m
    # the later stations carry a real pose error, so the figure is not trivially small
    assert rep.rms_m > 1.5 * rep.stations[0].rms_m
    assert rep.median_m <= rep.p95_m <= rep.max_m
    assert rep.rms_m <= rep.bound_m
    assert rep.bound_m == pytest.approx(2.0 * rep.predicted_sigma_m + trav.range_sigma_m)
    assert rep.rms_all_points_m <= rep.bound_all_points_m
    assert rep.centroid_rms_m is not None and rep.n_centroids > 1000


def test_parent_error_within_4_sigma(nominal):
    trav, _ = nominal
    assert np.all(trav.stations[0].error() == 0.0)
    for st in trav.stations[1:]:
        e = st.error()
        sd = np.sqrt(np.diag(st.cov))
        assert np.all(np.abs(e) <= 4.0 * sd), (st.index, e, sd)
        assert st.mahalanobis() <= 4.0, st.index
    # and the error is real (the localizer does not return the truth)
    assert math.hypot(*trav.stations[-1].error()[:2]) > 1e-3


def test_exaggerated_noise_grows_and_stays_within_bound(world, nominal):
    _, rep0 = nominal
    spec = ma.total_station_spec(angle_sigma_arcsec=60.0)
    trav = ma.simulate_traverse(world, N_STATIONS, seed=0, spec=spec, laser_spec=LASER,
                                use_mapper=False)
    rep = ma.evaluate(trav, world.scene())
    assert rep.predicted_sigma_m > rep0.predicted_sigma_m
    assert rep.rms_m > 1.3 * rep0.rms_m
    assert rep.rms_m <= rep.bound_m
    assert max(st.mahalanobis() for st in trav.stations) <= 4.0


def test_wrong_pose_exceeds_bound(world, nominal):
    trav, _ = nominal
    short = replace(trav, stations=trav.stations[:4], mapper=None)
    ok = ma.evaluate(short, world.scene())
    assert ok.rms_m <= ok.bound_m
    wrong = ma.evaluate(short, world.scene(), (0.05, 0.0, 0.0, math.radians(0.5)))
    assert wrong.bound_m == pytest.approx(ok.bound_m)
    assert wrong.rms_m > 1.2 * wrong.bound_m
    # the same offset is caught at each of those stations on its own
    for fig in wrong.stations[1:]:
        assert fig.rms_m > fig.bound_m, fig
    # a vertical error (laser height 10 cm off) slides along walls: the ground catches it
    low = ma.evaluate(short, world.scene(), (0.0, 0.0, -0.1, 0.0))
    assert low.rms_all_points_m > low.bound_all_points_m
    # a yaw applied the wrong way round
    flipped = [replace(st, est_pose=st.est_pose[:3] + (-st.est_pose[3],))
               for st in short.stations]
    bad = ma.evaluate(replace(short, stations=tuple(flipped)), world.scene())
    assert bad.rms_m > 10.0 * bad.bound_m


def test_overconfident_localizer_fails_both_checks(world):
    # true noise has 5 mm marker centring; the localizer is told the nominal variances
    trav = ma.simulate_traverse(world, 4, seed=0, spec=ma.total_station_spec(0.005),
                                laser_spec=LASER, use_mapper=False,
                                reported_spec=TotalStationSpec())
    rep = ma.evaluate(trav, world.scene())
    assert rep.rms_m > rep.bound_m
    assert max(st.mahalanobis() for st in trav.stations) > 4.0


def test_bad_arguments(world):
    with pytest.raises(ma.TraverseError, match='n_stations'):
        ma.simulate_traverse(world, 1, laser_spec=LASER)
    with pytest.raises(ma.TraverseError, match='centring_sigma_m'):
        ma.total_station_spec(-0.001)
    with pytest.raises(ma.TraverseError, match='angle_sigma_arcsec'):
        ma.total_station_spec(0.0, 0.0)


def test_bench_last_line_json(capsys):
    out = ma.main(['--stations', '3', '--n-azimuth', '360', '--n-elevation', '16',
                   '--wrong-stations', '3'])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    doc = json.loads(last)
    assert doc == json.loads(json.dumps(out))
    for key in ('rms_m', 'bound_m', 'final_parent_error_m', 'predicted_sigma_m'):
        assert math.isfinite(doc[key])
    assert doc['stations'] == 3 and doc['within_bound']
