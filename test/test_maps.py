"""Map analysis (masks, traversability, crop, clearance) and geodesic travel distance."""
import math

import networkx as nx
import numpy as np
import pytest
from scipy import ndimage

from cps_msgs_py.grid import GridMap
from cps_planner.core.geodesic import _dist, _ring, auto_factor, geodesic, GeodesicError
from cps_planner.core.maps import analyze, crop_grid, dilate_box, disc_dilation, known_box, \
    MapParams
import planning_maps as pm


def _edt_reference(grid: GridMap, params: MapParams):
    """The distance-transform definition of clearance and traversability."""
    d = grid.data
    unknown = d < 0
    occupied = d >= params.occupied_thresh
    free = (d >= 0) & (d <= params.free_thresh)
    obstacle = occupied | unknown if params.unknown_is_obstacle else occupied
    # beyond the grid is unknown: an obstacle ring outside it when unknown is one
    ring = 1 if params.unknown_is_obstacle else 0
    padded = np.pad(obstacle, ring, constant_values=True)
    if padded.any():
        dist = ndimage.distance_transform_edt(~padded) * grid.resolution
        dist = dist[ring:dist.shape[0] - ring, ring:dist.shape[1] - ring]
        clearance = np.maximum(dist - 0.5 * grid.resolution, 0.0)
    else:
        clearance = np.full(d.shape, np.inf)
    clearance[obstacle] = 0.0
    return clearance, free & (clearance >= params.robot_radius_m)


def _random_partial(seed: int, shape=(90, 110)) -> GridMap:
    rng = np.random.default_rng(seed)
    d = np.zeros(shape, np.int8)
    for _ in range(25):
        j, i = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        d[j:j + rng.integers(1, 9), i:i + rng.integers(1, 9)] = 100
    d[rng.random(shape) < 0.01] = 100
    d[:, :rng.integers(5, 30)] = -1
    d[rng.integers(40, 80):, :] = -1
    d[rng.random(shape) < 0.02] = 50  # uncertain cells: neither free nor occupied
    return GridMap(data=d, resolution=0.1, origin_x=-3.0, origin_y=2.0)


@pytest.mark.parametrize('seed', range(4))
@pytest.mark.parametrize('radius', [0.0, 0.15, 0.3, 0.35, 0.72])
@pytest.mark.parametrize('unknown_is_obstacle', [True, False])
def test_traversable_equals_distance_transform_definition(seed, radius, unknown_is_obstacle):
    g = _random_partial(seed)
    params = MapParams(robot_radius_m=radius, unknown_is_obstacle=unknown_is_obstacle)
    clearance, trav = _edt_reference(g, params)
    a = analyze(g, params)
    assert (a.traversable == trav).all()
    assert np.allclose(a.clearance_m, clearance)
    c = analyze(g, params, crop=True)
    assert (c.traversable == trav[c.box.slices]).all()
    assert c.traversable.sum() == trav.sum()
    known = c.free | c.occupied
    assert np.allclose(c.clearance_m[known], clearance[c.box.slices][known])


@pytest.mark.parametrize('seed', range(3))
def test_clearance_at_is_exact(seed):
    g = _random_partial(seed)
    a = analyze(g, crop=True)
    jj, ii = np.nonzero(a.free)
    pick = np.random.default_rng(seed).choice(ii.size, 60, replace=False)
    got = a.clearance_at(ii[pick], jj[pick], window_m=0.3)  # small: forces window doubling
    assert np.allclose(got, a.clearance_m[jj[pick], ii[pick]])


def test_clearance_at_without_any_obstacle_is_inf():
    g = GridMap(data=np.zeros((20, 30), np.int8), resolution=0.1)
    a = analyze(g, MapParams(unknown_is_obstacle=False))
    assert np.isinf(a.clearance_at([3, 10], [4, 12])).all()


def test_beyond_the_grid_is_unknown_space():
    # a grid free to its edges (a map cut off where the recording ended): with unknown an
    # obstacle (the default) the outside is too, so no robot stands with its body off the
    # map; the same band as for an unknown ring around the grid
    g = GridMap(data=np.zeros((20, 30), np.int8), resolution=0.1)
    a = analyze(g, MapParams(robot_radius_m=0.3))
    ringed = GridMap(data=np.pad(g.data, 1, constant_values=-1), resolution=0.1)
    b = analyze(ringed, MapParams(robot_radius_m=0.3))
    assert (a.traversable == b.traversable[1:-1, 1:-1]).all()
    assert np.allclose(a.clearance_m, b.clearance_m[1:-1, 1:-1])
    assert a.traversable[3:-3, 3:-3].all() and not a.traversable[:3].any() \
        and not a.traversable[:, -3:].any()
    assert a.clearance_m[0, 15] == pytest.approx(0.05) and \
        a.clearance_m[10, 15] == pytest.approx(0.95)
    assert a.clearance_at([0, 15], [5, 10]) == pytest.approx([0.05, 0.95])
    free = analyze(g, MapParams(robot_radius_m=0.3, unknown_is_obstacle=False))
    assert free.traversable.all() and np.isinf(free.clearance_m).all()


@pytest.mark.parametrize('ry,rx', [(0, 0), (1, 0), (0, 2), (3, 1), (5, 5), (40, 2)])
def test_dilate_box_matches_maximum_filter(ry, rx):
    m = np.random.default_rng(ry * 7 + rx).random((37, 53)) < 0.03
    ref = ndimage.maximum_filter(m.view(np.uint8), size=(2 * ry + 1, 2 * rx + 1),
                                 mode='constant', cval=0).view(bool)
    assert (dilate_box(m, ry, rx) == ref).all()


@pytest.mark.parametrize('d2', [1, 2, 5, 13, 41])
def test_disc_dilation_matches_disc_structure(d2):
    m = np.zeros((41, 41), bool)
    m[20, 20] = m[3, 5] = True
    r = math.isqrt(d2) + 1
    off = np.arange(-r, r + 1)
    disc = (off[:, None] ** 2 + off[None, :] ** 2) < d2
    ref = ndimage.binary_dilation(m, structure=disc)
    assert (disc_dilation(m, d2) == ref).all()


def test_crop_keeps_world_coordinates_with_yaw():
    d = np.full((50, 60), -1, np.int8)
    d[10:20, 30:45] = 0
    g = GridMap(data=d, resolution=0.2, origin_x=1.0, origin_y=-2.0, origin_yaw=0.7)
    box = known_box(g, margin_cells=2)
    assert (box.i0, box.j0, box.i1, box.j1) == (28, 8, 47, 22)
    sub = crop_grid(g, box)
    x, y = g.cell_to_world(31, 12)
    xs, ys = sub.cell_to_world(31 - box.i0, 12 - box.j0)
    assert math.isclose(x, xs, abs_tol=1e-9) and math.isclose(y, ys, abs_tol=1e-9)
    i, j = sub.world_to_cell(x, y)
    assert (int(i), int(j)) == (3, 4)


def test_crop_of_an_all_unknown_grid_is_empty():
    g = GridMap(data=np.full((10, 10), -1, np.int8), resolution=0.1)
    a = analyze(g, crop=True)
    assert a.grid.shape == (0, 0) and not a.traversable.any()


def test_reachable_from_uses_nearest_traversable_and_labels():
    g = pm.room_with_door()
    a = analyze(g)
    i, j = g.world_to_cell(7.0, 10.0)
    r = a.reachable_from(int(i), int(j))
    assert r.sum() == a.traversable.sum()  # the door joins room and hall
    # a cell right next to the west wall is free but too tight: its neighbour's component
    i2, j2 = g.world_to_cell(2.05, 10.0)
    assert not a.traversable[j2, i2]
    assert (a.reachable_from(int(i2), int(j2)) == r).all()


# -- geodesic ---------------------------------------------------------------------------------
def _trav(grid: GridMap):
    a = analyze(grid)
    i, j = grid.world_to_cell(*grid.meta['start_xy'])
    return a.reachable_from(int(i), int(j)), (int(i), int(j))


def test_fine_geodesic_matches_networkx():
    m = np.random.default_rng(3).random((30, 40)) > 0.3
    j, i = np.argwhere(m)[0]
    graph = nx.Graph()
    for a, b in np.argwhere(m):
        for da, db, w in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
            if 0 <= a + da < 30 and 0 <= b + db < 40 and m[a + da, b + db]:
                graph.add_edge((a, b), (a + da, b + db), weight=w)
    ref = nx.single_source_dijkstra_path_length(graph, (j, i))
    f1 = geodesic(m, (i, j), 0.5, factor=1)
    lay = f1.layer()
    got = np.array([lay[a, b] for a, b in ref])
    assert np.allclose(got, 0.5 * np.array(list(ref.values())))
    assert np.isfinite(lay).sum() == len(ref)


def test_straight_corridor_distance_is_the_length():
    g = pm.straight_corridor()
    t, s = _trav(g)
    for f in (1, 2):
        geo = geodesic(t, s, g.resolution, factor=f)
        i, j = g.world_to_cell(38.0, 2.0)
        assert geo.at(i, j)[0] == pytest.approx(36.0, abs=0.11)


def test_l_corridor_distance_follows_the_corridor():
    g = pm.l_corridor()
    t, s = _trav(g)
    i, j = g.world_to_cell(25.0, 27.0)
    straight = math.hypot(25.0 - 3.0, 27.0 - 3.0)
    fine = geodesic(t, s, g.resolution, factor=1).at(i, j)[0]
    coarse = geodesic(t, s, g.resolution, factor=2).at(i, j)[0]
    # 8-connected shortest path hugging the inner corner at (24.35, 3.65), robot radius
    # 0.3 m: about 21.3 m along the leg plus 23.3 m up, a little shortened diagonally
    assert 42.0 < fine < 46.0
    assert fine > straight + 9.0
    assert abs(coarse - fine) <= 0.1 * (1 + fine / 10.0)


def _accuracy(truth: GridMap, start_frac: float, factor: int):
    a = analyze(truth)
    jj, ii = np.nonzero(a.traversable)
    s = (ii[int(len(ii) * start_frac)], jj[int(len(jj) * start_frac)])
    t = a.reachable_from(*s)
    j2, i2 = np.nonzero(t)
    fine = geodesic(t, s, truth.resolution, factor=1)
    coarse = geodesic(t, s, truth.resolution, factor=factor)
    rng = np.random.default_rng(0)
    q = rng.choice(i2.size, min(400, i2.size), replace=False)
    lf = fine.at(i2[q], j2[q])
    lc = coarse.at(i2[q], j2[q])
    # error in units of "one cell plus one cell per 10 m of path"
    return np.abs(lc - lf) / (truth.resolution * (1.0 + lf / 10.0)), fine, coarse


@pytest.mark.parametrize('path', pm.shared_map_paths(), ids=lambda p: p.stem)
def test_coarse_geodesic_within_one_cell_per_10_m(path):
    truth = pm.load_map(path)
    for frac in (0.5, 0.2):
        err, fine, coarse = _accuracy(truth, frac, 2)
        # measured: p99 <= 1.2, max <= 2.2 (the worst cells sit in one-cell-wide
        # diagonal passages); most cells are well inside one cell per 10 m
        assert np.percentile(err, 95) <= 1.0
        assert err.max() <= 2.5
        assert (fine.reachable() == coarse.reachable()).all()


def test_shared_maps_present_or_skip():
    if not pm.shared_map_paths():
        pytest.skip('../shared/maps is absent')


@pytest.mark.parametrize('factor', [3, 4, 5])
def test_labelled_blocks_keep_topology(factor):
    # two rooms separated by a thin diagonal wall (8-connected moves cannot cross it)
    n = 60
    m = np.ones((n, n), bool)
    jj, ii = np.mgrid[0:n, 0:n]
    m[np.abs(ii + jj - n) <= 1] = False
    m[0, :] = m[:, 0] = False
    fine = geodesic(m, (5, 5), 0.1, factor=1)
    coarse = geodesic(m, (5, 5), 0.1, factor=factor)
    assert (fine.reachable() == coarse.reachable()).all()
    assert not coarse.reachable()[50, 50]
    q = np.argwhere(fine.reachable())[::37]
    lf = fine.at(q[:, 1], q[:, 0])
    lc = coarse.at(q[:, 1], q[:, 0])
    assert np.all(np.abs(lc - lf) <= 0.1 * factor * (2 + lf / 2.0))


def _at_per_cell(geo, i, j):
    """GeodesicField.at written cell by cell (the reference of the vectorised one)."""
    nodes = geo.node_at(i, j)
    out = np.full(i.shape, np.inf)
    sn = int(geo.node_at(int(geo.start_uv[0]), int(geo.start_uv[1]))[0])
    near_start = set(_ring(geo.graph, sn, geo.rings).tolist())
    res = geo.resolution_m
    for k in np.flatnonzero(nodes >= 0):
        cand = _ring(geo.graph, nodes[k], geo.rings)
        pu, pv = i[k] + 0.5, j[k] + 0.5
        seg = _dist(geo.node_uv[cand, 0] - pu, geo.node_uv[cand, 1] - pv, geo.metric)
        best = float(np.min(geo.dist_m[cand] + seg * res))
        if nodes[k] in near_start:
            best = min(best, float(_dist(pu - geo.start_uv[0], pv - geo.start_uv[1],
                                         geo.metric)) * res)
        out[k] = best
    return out


@pytest.mark.parametrize('factor', [1, 2, 4])
@pytest.mark.parametrize('metric', ['octile', 'euclidean'])
def test_geodesic_at_equals_per_cell_reference(factor, metric):
    """The vectorised `at` gives the per-cell loop's distances bit for bit (cells on and off
    the mask, repeated cells, the start's own neighbourhood)."""
    g = pm.room_with_door()
    t, s = _trav(g)
    geo = geodesic(t, s, g.resolution, factor=factor, metric=metric)
    rng = np.random.default_rng(factor)
    jj, ii = np.nonzero(t)
    k = rng.choice(jj.size, 2000)
    i = np.concatenate([ii[k], rng.integers(-2, t.shape[1] + 2, 300), [s[0]] * 3])
    j = np.concatenate([jj[k], rng.integers(-2, t.shape[0] + 2, 300), [s[1]] * 3])
    ref = _at_per_cell(geo, i, j)
    assert np.array_equal(geo.at(i, j), ref)
    assert np.isfinite(ref).sum() > 1000


def test_auto_factor():
    assert auto_factor(10, 60_000) == 2
    assert auto_factor(240_000, 60_000) == 2
    assert auto_factor(240_001, 60_000) == 3
    assert auto_factor(6_000_000, 120_000) == 8


def test_geodesic_bad_input():
    m = np.ones((5, 5), bool)
    with pytest.raises(GeodesicError, match='start_ij'):
        geodesic(m, (7, 1), 0.1)
    m[1, 1] = False
    with pytest.raises(GeodesicError, match='start_ij'):
        geodesic(m, (1, 1), 0.1)
    with pytest.raises(GeodesicError, match='factor'):
        geodesic(m, (0, 0), 0.1, factor=0)
    with pytest.raises(GeodesicError, match='resolution_m'):
        geodesic(m, (0, 0), float('nan'))
    with pytest.raises(GeodesicError, match='metric'):
        geodesic(m, (0, 0), 0.1, metric='manhattan')
