"""Total-station emulator: noise statistics, line of sight, range limits, geometry."""
import math

import numpy as np
import open3d as o3d
import pytest

from cps_msgs_py.topics import MEASUREMENT_FIELDS
from cps_planner.core.measurement import ARCSEC, TotalStationSpec
from cps_sim.robots import SimParamError
from cps_sim.total_station import MEASUREMENT_DTYPE, TotalStation

H_INST = 1.2
H_MARK = 0.6


def ground(half=5000.0):
    g = o3d.geometry.TriangleMesh()
    g.vertices = o3d.utility.Vector3dVector(
        [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    g.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    return g


def ground_and_wall():
    """Ground plane plus a wall 3 m high, x in [5, 5.3], y in [-2, 2]."""
    m = ground()
    b = o3d.geometry.TriangleMesh.create_box(0.3, 4.0, 3.0)
    b.translate((5.0, -2.0, 0.0))
    return m + b


def true_rae(c, yaw, xyz):
    v = np.asarray(xyz, float) - np.asarray(c, float)
    h = np.hypot(v[:, 0], v[:, 1])
    az = (np.arctan2(v[:, 1], v[:, 0]) - yaw + np.pi) % (2 * np.pi) - np.pi
    return np.linalg.norm(v, axis=1), az, np.arctan2(v[:, 2], h)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def ring_targets(n, dist_m, pose, seed=0):
    """n markers at slant range `dist_m` from the instrument, all directions around, marker
    height above or below the instrument."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(-0.3, 0.3, n)
    c = np.array([pose[0], pose[1], H_INST])
    xyz = c + dist_m * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                 np.sin(el)], axis=1)
    xyz[:, 2] = np.maximum(xyz[:, 2], 0.1)       # keep markers above the ground
    return {k: tuple(p) for k, p in enumerate(xyz)}, xyz


@pytest.mark.parametrize('dist_m', [20.0, 400.0])
def test_noise_statistics_match_spec(dist_m):
    spec = TotalStationSpec()
    pose = (3.0, -4.0, 0.7)
    targets, xyz = ring_targets(10_000, dist_m, pose)
    ts = TotalStation(ground(), spec, seed=42)
    ep = ts.measure(pose, targets)
    assert ep.rejected == {} and ep.points.shape == (10_000,)
    r, az, el = true_rae((pose[0], pose[1], H_INST), pose[2], xyz)
    p = ep.points
    assert (p['target'] == np.arange(10_000)).all()
    n = len(p)
    for err, sigma in ((p['range'] - r, spec.sigma_range(r)),
                       (wrap(p['azimuth'] - az), spec.sigma_azimuth_rad),
                       (p['elevation'] - el, spec.sigma_elevation_rad)):
        s = float(np.mean(sigma))
        assert np.std(err) == pytest.approx(s, rel=0.05)
        assert abs(np.mean(err)) < 4.0 * s / math.sqrt(n)
        # normalised errors too (the range sigma varies slightly with distance)
        assert np.std(err / sigma) == pytest.approx(1.0, rel=0.05)
    var_r, var_a, var_e = spec.variances(p['range'])
    assert np.allclose(p['var_range'], var_r) and np.allclose(p['var_azimuth'], var_a)
    assert np.allclose(p['var_elevation'], var_e)
    assert p['var_azimuth'][0] == pytest.approx(ARCSEC ** 2)


def test_centring_noise_adds_to_range_spread():
    spec = TotalStationSpec(centring_sigma_m=0.003)
    pose = (0.0, 0.0, 0.0)
    targets, xyz = ring_targets(10_000, 50.0, pose, seed=3)
    p = TotalStation(None, spec, seed=7).measure(pose, targets).points
    r, az, _ = true_rae((0, 0, H_INST), 0.0, xyz)
    expect = math.sqrt(float(spec.sigma_range(50.0)) ** 2 + 0.003 ** 2)
    assert np.std(p['range'] - r) == pytest.approx(expect, rel=0.05)
    expect_az = math.sqrt(ARCSEC ** 2 + (0.003 / 50.0) ** 2)
    assert np.std(wrap(p['azimuth'] - az)) == pytest.approx(expect_az, rel=0.05)
    assert p['var_range'] == pytest.approx(expect ** 2, rel=1e-2)


def test_seeded_determinism():
    pose = (1.0, 1.0, 0.2)
    targets = {0: (10.0, 3.0), 1: (-4.0, 7.0), 2: (30.0, -20.0, 2.0)}
    a = TotalStation(ground(), seed=5).measure(pose, targets).points
    b = TotalStation(ground(), seed=5).measure(pose, targets).points
    c = TotalStation(ground(), seed=6).measure(pose, targets).points
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a['range'], c['range'])


@pytest.mark.parametrize('yaw', [0.0, 0.9, -2.8])
def test_geometry_left_and_above(yaw):
    x0, y0 = 2.0, -1.0
    left = yaw + math.pi / 2
    targets = {
        # 10 m to the left of the heading, 1 m above the instrument
        0: (x0 + 10 * math.cos(left), y0 + 10 * math.sin(left), H_INST + 1.0),
        # 5 m straight ahead at marker height (below the instrument)
        1: (x0 + 5 * math.cos(yaw), y0 + 5 * math.sin(yaw)),
        # 8 m behind
        2: (x0 - 8 * math.cos(yaw), y0 - 8 * math.sin(yaw), H_INST),
    }
    ts = TotalStation(ground(), instrument_height_m=H_INST, marker_height_m=H_MARK,
                      add_noise=False)
    p = ts.measure((x0, y0, yaw), targets).points
    assert p['range'] == pytest.approx([math.sqrt(101.0), math.hypot(5.0, H_INST - H_MARK),
                                        8.0])
    assert p['azimuth'][:2] == pytest.approx([math.pi / 2, 0.0], abs=1e-12)
    assert abs(abs(p['azimuth'][2]) - math.pi) < 1e-12
    assert p['elevation'] == pytest.approx(
        [math.atan2(1.0, 10.0), -math.atan2(H_INST - H_MARK, 5.0), 0.0], abs=1e-12)
    # back to the map frame
    ep = ts.measure((x0, y0, yaw), targets)
    local = ep.xyz()
    c, s = math.cos(yaw), math.sin(yaw)
    world = np.stack([x0 + c * local[:, 0] - s * local[:, 1],
                      y0 + s * local[:, 0] + c * local[:, 1], H_INST + local[:, 2]], axis=1)
    expect = [targets[0], (*targets[1], H_MARK), targets[2]]
    assert world == pytest.approx(np.array(expect), abs=1e-9)


def test_blocked_line_of_sight_gives_reason():
    ts = TotalStation(ground_and_wall(), seed=1)
    targets = {0: (10.0, 0.0), 1: (10.0, 6.0), 2: (10.0, 0.0, 8.0)}
    ep = ts.measure((0.0, 0.0, 0.0), targets)
    assert ep.targets == [1, 2]                 # 2 is seen over the 3 m wall
    assert set(ep.rejected) == {0}
    # the ray from (0, 0, 1.2) to (10, 0, 0.6) meets the wall face x = 5 at ~5.0 m
    assert ep.rejected[0] == 'blocked by obstacle at 5.0 m'


def test_ground_does_not_block_far_marker():
    ts = TotalStation(ground(), seed=1)
    ep = ts.measure((0.0, 0.0, 0.0), {0: (2500.0, 0.0), 1: (0.0, -1500.0)})
    assert ep.targets == [0, 1] and ep.rejected == {}


def test_out_of_range_gives_none():
    ts = TotalStation(ground(), seed=1)
    ep = ts.measure((0.0, 0.0, 0.0), {0: (0.5, 0.0), 1: (3100.0, 0.0), 2: (1.3, 0.0)})
    assert ep.targets == [2]
    assert ep.rejected[0] == 'out of range 0.8 m < 1.3 m'
    assert ep.rejected[1] == 'out of range 3100.0 m > 3000.0 m'
    assert ep.points.dtype == MEASUREMENT_DTYPE
    assert ep.points.dtype.names == tuple(f for f, _ in MEASUREMENT_FIELDS)


def test_empty_and_bad_targets():
    ts = TotalStation(None, seed=1)
    ep = ts.measure((0.0, 0.0, 0.0), {})
    assert ep.points.shape == (0,) and ep.rejected == {}
    with pytest.raises(SimParamError, match='targets'):
        ts.measure((0.0, 0.0, 0.0), [(1.0, 2.0)])
    with pytest.raises(SimParamError, match=r'targets\[3\]'):
        ts.measure((0.0, 0.0, 0.0), {3: (1.0, np.nan)})
    with pytest.raises(SimParamError, match='parent_pose'):
        ts.measure((0.0, np.inf, 0.0), {0: (5.0, 0.0)})
    with pytest.raises(SimParamError, match='scene_or_world'):
        TotalStation('not a scene')
