"""Laser-scanner emulator on known meshes: hits on the surfaces, return counts, range cut."""
import math

import numpy as np
import open3d as o3d
import pytest

from cps_sim.laser import LaserScanner, LaserScannerSpec, SCAN_DTYPE
from cps_sim.robots import SimParamError

SIGMA = 0.005


def ground(half):
    g = o3d.geometry.TriangleMesh()
    g.vertices = o3d.utility.Vector3dVector(
        [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    g.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    return g


def box_room(w=10.0, h=8.0, wall_h=10.0, t=0.2):
    """Closed room, interior x in [-w/2, w/2], y in [-h/2, h/2], walls `wall_h` high, on a
    ground plane."""
    m = ground(50.0)
    for sx, sy, x0, y0 in [(w + 2 * t, t, -w / 2 - t, h / 2), (w + 2 * t, t, -w / 2 - t,
                                                                  -h / 2 - t),
                           (t, h, w / 2, -h / 2), (t, h, -w / 2 - t, -h / 2)]:
        b = o3d.geometry.TriangleMesh.create_box(sx, sy, wall_h)
        b.translate((x0, y0, 0.0))
        m += b
    return m


def scene_of(mesh):
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return s


@pytest.fixture(scope='module')
def room():
    return scene_of(box_room())


@pytest.fixture(scope='module')
def open_field():
    return scene_of(ground(200.0))


def dist_to_mesh(scene, xyz):
    return scene.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()


def test_room_noise_free_hits_lie_on_surfaces(room):
    spec = LaserScannerSpec(range_sigma_m=0.0)
    ls = LaserScanner(room, spec, seed=0)
    pose = (0.0, 0.0, 0.0)
    pts = ls.scan(pose)
    assert pts.dtype == SCAN_DTYPE
    # a closed room whose farthest wall point is < 20 m away: every ray returns
    assert pts.shape == (3600 * 64,)
    st = ls.last_stats_
    assert (st.n_returns, st.n_no_return, st.n_too_close) == (3600 * 64, 0, 0)
    xyz = ls.to_map(pts, pose)
    assert dist_to_mesh(room, xyz).max() < 1e-3
    # ground returns below the laser, wall returns around it
    on_ground = np.abs(xyz[:, 2]) < 1e-3
    assert on_ground.sum() > 0.3 * len(xyz)
    wall = xyz[~on_ground]
    assert ((np.abs(wall[:, 0]) > 4.999) | (np.abs(wall[:, 1]) > 3.999)).all()
    assert 0.0 <= pts['intensity'].min() and pts['intensity'].max() <= 1.0


def test_room_noisy_hits_within_three_sigma(room):
    pose = (1.0, -0.5, 0.4)
    clean = LaserScanner(room, LaserScannerSpec(range_sigma_m=0.0)).scan(pose)
    ls = LaserScanner(room, LaserScannerSpec(range_sigma_m=SIGMA), seed=3)
    pts = ls.scan(pose)
    assert len(pts) == len(clean) == 3600 * 64
    r = np.linalg.norm(np.stack([pts['x'], pts['y'], pts['z']], 1).astype(float), axis=1)
    r0 = np.linalg.norm(np.stack([clean['x'], clean['y'], clean['z']], 1).astype(float),
                        axis=1)
    err = r - r0
    assert np.std(err) == pytest.approx(SIGMA, rel=0.05)
    assert abs(np.mean(err)) < 4 * SIGMA / math.sqrt(len(err))
    d = dist_to_mesh(room, ls.to_map(pts, pose))
    assert np.mean(d < 3 * SIGMA + 1e-3) > 0.995      # 99.73 % for a Gaussian
    assert d.max() < 6 * SIGMA + 1e-3


def test_forward_axis_follows_the_heading(room):
    spec = LaserScannerSpec(n_azimuth=4, n_elevation=3, range_sigma_m=0.0)
    ls = LaserScanner(room, spec)
    pose = (1.0, 0.5, math.pi / 2)             # facing +y: the wall y = 4 is 3.5 m ahead
    pts = ls.scan(pose)
    pts = pts.reshape(3, 4)                    # rings by elevation, azimuth 0, 90, 180, 270
    mid = pts[1]
    assert (mid['x'][0], mid['y'][0], mid['z'][0]) == pytest.approx((3.5, 0.0, 0.0), abs=1e-5)
    assert (mid['x'][1], mid['y'][1]) == pytest.approx((0.0, 6.0), abs=1e-5)    # left: x=-5
    assert mid['x'][2] == pytest.approx(-4.5, abs=1e-5)                          # behind: y=-4
    assert mid['y'][3] == pytest.approx(-4.0, abs=1e-5)                          # right: x=5
    low = pts[0]                                # -30 deg: the ground 1 m below
    assert low['z'] == pytest.approx(-1.0, abs=1e-5)
    assert low['x'][0] == pytest.approx(1.0 / math.tan(math.radians(30.0)), abs=1e-5)
    # normal incidence on the wall ahead: intensity 1 - 0.5 * 3.5 / 20
    assert mid['intensity'][0] == pytest.approx(1.0 - 0.5 * 3.5 / 20.0, abs=1e-5)
    assert low['intensity'][0] == pytest.approx(0.5 * (1.0 - 0.5 * 2.0 / 20.0), abs=1e-5)


@pytest.mark.parametrize('sigma', [0.0, SIGMA])
def test_open_field_only_ground_within_range(open_field, sigma):
    spec = LaserScannerSpec(range_sigma_m=sigma)
    ls = LaserScanner(open_field, spec, seed=1)
    pts = ls.scan((3.0, 4.0, 1.0))
    r = np.linalg.norm(np.stack([pts['x'], pts['y'], pts['z']], 1), axis=1)
    assert r.max() <= spec.max_range_m
    el = spec.elevations_rad()
    # a ground return at elevation e < 0 lies 1 m / sin(-e) away: within 20 m when
    # sin(-e) >= 1/20; the nearest rings are far from that limit (17.2 m and 24.1 m)
    rows = int(np.sum((el < 0) & (np.sin(-np.minimum(el, -1e-9)) >= 1.0 / 20.0)))
    assert len(pts) == rows * spec.n_azimuth
    assert ls.last_stats_.n_no_return == spec.n_rays - len(pts)
    assert np.abs(pts['z'] + 1.0).max() <= 6 * sigma + 1e-5


def test_min_range_drops_near_hits(room):
    spec = LaserScannerSpec(n_azimuth=360, n_elevation=8, min_range_m=4.5, range_sigma_m=0.0)
    ls = LaserScanner(room, spec)
    pts = ls.scan((0.0, 0.0, 0.0))
    r = np.linalg.norm(np.stack([pts['x'], pts['y'], pts['z']], 1), axis=1)
    assert r.min() >= 4.5
    st = ls.last_stats_
    assert st.n_too_close > 0 and st.n_returns + st.n_too_close + st.n_no_return == st.n_rays


def test_seeded_scans_repeat(room):
    a = LaserScanner(room, seed=9).scan((0.5, 0.5, 0.1))
    b = LaserScanner(room, seed=9).scan((0.5, 0.5, 0.1))
    c = LaserScanner(room, seed=10).scan((0.5, 0.5, 0.1))
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()


def test_world_like_inputs_and_bad_specs():
    ls = LaserScanner(box_room(), LaserScannerSpec(n_azimuth=8, n_elevation=2))
    assert len(ls.scan((0.0, 0.0, 0.0))) == 16
    with pytest.raises(SimParamError, match='n_azimuth'):
        LaserScannerSpec(n_azimuth=0)
    with pytest.raises(SimParamError, match='elevation_max_rad'):
        LaserScannerSpec(elevation_min_rad=0.5, elevation_max_rad=0.1)
    with pytest.raises(SimParamError, match='range_sigma_m'):
        LaserScannerSpec(range_sigma_m=-1.0)
    with pytest.raises(SimParamError, match='pose'):
        ls.scan((0.0, np.nan, 0.0))
