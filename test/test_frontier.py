"""Borders (known free next to unknown) and K-means candidates in the border band."""
import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from cps_msgs_py.grid import GridMap
from cps_planner.core.frontier import (
    border_cells, find_frontier, FrontierParams, label8, square_band)
from cps_planner.core.maps import analyze, dilate_box
import planning_maps as pm


def _setup(known: GridMap, start_xy):
    a = analyze(known, crop=True)
    i, j = a.grid.world_to_cell(*start_xy)
    return a, a.reachable_from(int(i), int(j))


def _room_known():
    truth = pm.room_with_door()
    return truth, pm.mask_outside(truth, truth.meta['room_box'])


def test_room_border_is_the_door_and_walls_are_red():
    truth, known = _room_known()
    a, reach = _setup(known, truth.meta['start_xy'])
    fr = find_frontier(a, reach, seed=0)
    jj, ii = np.nonzero(fr.border)
    x, y = a.grid.cell_to_world(ii, jj)
    assert ii.size > 0
    # only the door cells: x in the east wall, y in the 1.2 m opening
    assert np.all((x > 12.0) & (x < 12.2)) and np.all((y > 9.4) & (y < 10.6))
    assert fr.n_fragments_kept == 1
    assert fr.border_length_m == pytest.approx(1.2, abs=0.11)
    # walls: the occupied ring cells next to the room's free cells, never border cells
    assert fr.walls.sum() > 4 * 90 and not (fr.walls & fr.border).any()
    # one short fragment: one candidate, inside the room within the band of the door
    assert fr.k == 1 and fr.candidates_ij.shape == (1, 2)
    cx, cy = a.grid.cell_to_world(*fr.candidates_ij[0])
    assert math.hypot(cx - 12.1, cy - 10.0) < 1.5 + 0.1
    assert reach[fr.candidates_ij[0, 1], fr.candidates_ij[0, 0]]


def test_open_field_candidates_in_band_reachable_and_clear():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    a, reach = _setup(known, truth.meta['start_xy'])
    p = FrontierParams()
    fr = find_frontier(a, reach, p, seed=3)
    # border: the ~10 m circle, length about 2 pi 10 m (cells counted along the circle)
    jj, ii = np.nonzero(fr.border)
    x, y = a.grid.cell_to_world(ii, jj)
    r = np.hypot(x - 25.0, y - 25.0)
    assert np.all(np.abs(r - 10.0) < 0.3)
    assert 55.0 < fr.border_length_m < 90.0
    # k rule: clip(max(F, round(B / L0)), 1, k_max)
    assert fr.k == min(p.k_max, max(1, round(fr.clustered_length_m / p.cluster_length_m)))
    assert fr.candidates_ij.shape[0] == fr.k
    tree = cKDTree(np.stack([ii, jj], axis=1))
    for pts in (fr.samples_ij, fr.candidates_ij):
        d, _ = tree.query(pts)
        assert np.all(d < p.band_m / a.resolution)
        assert reach[pts[:, 1], pts[:, 0]].all()
        assert np.all(a.clearance_at(pts[:, 0], pts[:, 1]) >= 0.3)
    # candidates spread around the circle: every 90-degree sector holds some
    cx, cy = a.grid.cell_to_world(fr.candidates_ij[:, 0], fr.candidates_ij[:, 1])
    sector = (np.floor((np.arctan2(cy - 25.0, cx - 25.0) + math.pi) / (math.pi / 2)) % 4)
    assert set(sector.astype(int)) == {0, 1, 2, 3}


def test_samples_are_uniform_over_the_band():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    a, reach = _setup(known, truth.meta['start_xy'])
    fr = find_frontier(a, reach, FrontierParams(n_samples=1600), seed=1)
    x, y = a.grid.cell_to_world(fr.samples_ij[:, 0], fr.samples_ij[:, 1])
    ang = np.arctan2(y - 25.0, x - 25.0)
    counts, _ = np.histogram(ang, bins=8, range=(-math.pi, math.pi))
    assert counts.sum() == 1600
    assert counts.min() > 0.75 * 200 and counts.max() < 1.25 * 200
    # radial: the band is about [10 - 1.5, 10 - 0.3] m (reachable keeps 0.3 m off the
    # unknown); area grows with the radius, so the outer half holds a bit more than half
    r = np.hypot(x - 25.0, y - 25.0)
    lo, hi = r.min(), r.max()
    assert lo > 8.4 and hi < 9.8
    outer = (r > (lo + hi) / 2).mean()
    assert 0.45 < outer < 0.62


def test_small_fragments_are_ignored():
    truth = pm.open_field()
    d = truth.data.copy()
    d[240:242, 240:243] = -1          # a 2 x 3 unknown pocket: border of ~10 cells
    known = truth.copy(d)
    a, reach = _setup(known, (20.0, 20.0))
    assert find_frontier(a, reach, FrontierParams(min_fragment_m=2.0)).empty
    fr = find_frontier(a, reach, FrontierParams(min_fragment_m=0.5))
    assert fr.n_fragments_kept == 1 and not fr.empty
    border, walls, labels, length, keep = border_cells(a, 2.0)
    assert not border.any() and labels.max() == 1 and length[1] == pytest.approx(1.0)


def test_fully_known_map_has_no_border():
    truth = pm.l_corridor()
    a, reach = _setup(truth, truth.meta['start_xy'])
    fr = find_frontier(a, reach)
    assert fr.empty and fr.n_fragments_kept == 0 and not fr.border.any()
    assert fr.walls.any()


def test_unreachable_border_gives_no_candidates():
    truth, known = _room_known()
    # close the door with a wall: the border (outside) cannot be reached from inside
    d = known.data.copy()
    i0, j0 = known.world_to_cell(12.05, 9.45)
    i1, j1 = known.world_to_cell(12.15, 10.55)
    d[j0:j1 + 1, i0:i1 + 1] = 100
    i2, j2 = known.world_to_cell(14.0, 9.5)
    d[j2:j2 + 6, i2:i2 + 6] = 0       # a known free patch 2 m outside, next to unknown
    known2 = known.copy(d)
    a, reach = _setup(known2, truth.meta['start_xy'])
    fr = find_frontier(a, reach, FrontierParams(min_fragment_m=0.0))
    assert fr.n_fragments_kept >= 1 and fr.empty


def test_two_distant_fragments_never_share_a_centroid():
    truth = pm.straight_corridor()
    # known: the middle 10 m of the corridor; two short borders 10 m apart
    known = pm.mask_outside(truth, (15.0, 0.0, 25.0, 4.0))
    a, reach = _setup(known, (20.0, 2.0))
    fr = find_frontier(a, reach, FrontierParams(cluster_length_m=100.0), seed=0)
    assert fr.k == 2
    x, _ = a.grid.cell_to_world(fr.candidates_ij[:, 0], fr.candidates_ij[:, 1])
    assert sorted(np.round(x).astype(int).tolist())[0] < 17 and max(x) > 23


def test_deterministic_given_seed():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    a, reach = _setup(known, truth.meta['start_xy'])
    f1 = find_frontier(a, reach, seed=7)
    f2 = find_frontier(a, reach, seed=7)
    assert (f1.candidates_ij == f2.candidates_ij).all()
    assert (f1.samples_ij == f2.samples_ij).all()


@pytest.mark.parametrize('seed, density', [(0, 0.05), (1, 0.3), (2, 0.6)])
def test_sparse_labels_equal_ndimage_labels(seed, density):
    m = np.random.default_rng(seed).random((70, 93)) < density
    m[:, -1] |= m[:, 0]              # components touching both side edges must not wrap
    ref, n_ref = ndimage.label(m, structure=np.ones((3, 3), bool))
    got, n = label8(m)
    assert n == n_ref and np.array_equal(got, ref)
    assert label8(np.zeros((4, 5), bool))[1] == 0


@pytest.mark.parametrize('seed, r', [(0, 1), (1, 4), (2, 15)])
def test_square_band_equals_the_dense_box_dilation(seed, r):
    m = np.random.default_rng(seed).random((120, 157)) < 0.004
    m[0, 0] = m[-1, -1] = m[60, 0] = True             # edges and corners clip the band
    got = square_band(np.flatnonzero(m), m.shape, r)
    assert np.array_equal(got, np.flatnonzero(dilate_box(m, r, r)))


def test_sparse_band_gives_the_same_candidates(monkeypatch):
    from cps_planner.core import frontier

    truth = pm.room_with_door()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    a, reach = _setup(known, truth.meta['start_xy'])
    dense = find_frontier(a, reach, seed=4)
    monkeypatch.setattr(frontier, 'SPARSE_BAND_ABOVE_CELLS', 0)
    sparse = find_frontier(a, reach, seed=4)
    assert dense.candidates_ij.shape[0] > 0
    assert np.array_equal(dense.samples_ij, sparse.samples_ij)
    assert np.array_equal(dense.candidates_ij, sparse.candidates_ij)
