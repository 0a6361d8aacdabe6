"""Robot-to-robot visibility and the AND region (paper Section IV-B) on hand-made maps."""
import math

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core.maps import analyze
from cps_planner.core import visibility
from cps_planner.core.raycast2d import GridRayCaster, hit_cells, visible_cells, wall_segments
from cps_planner.core.visibility import (
    and_region, capped_clearance, components, line_of_sight, PlanningError, sight_map,
    visibility_field, VisibilityParams)
import planning_maps as pm


@pytest.fixture(scope='module')
def field_analysis():
    return analyze(pm.open_field())


@pytest.fixture(scope='module')
def room_analysis():
    return analyze(pm.room_with_door())


def test_open_field_and_region_is_the_analytic_lens(field_analysis):
    a = field_analysis
    p, t = np.array([20.0, 25.0]), np.array([30.0, 25.0])
    vis = VisibilityParams(min_range_m=1.3, max_range_m=12.0)
    reg = and_region(a, p, t, vis)
    g = a.grid
    jj, ii = np.mgrid[0:g.height, 0:g.width]
    x, y = g.cell_to_world(ii, jj)
    dp = np.hypot(x - p[0], y - p[1])
    dt = np.hypot(x - t[0], y - t[1])
    lens = (dp <= 12.0) & (dt <= 12.0) & (dp >= 1.3) & (dt >= 1.3) & a.traversable
    diff = reg.mask ^ lens
    # any disagreement must sit on a circle boundary (within one cell)
    res = g.resolution
    near_edge = (np.abs(dp - 12.0) <= res) | (np.abs(dt - 12.0) <= res) | \
        (np.abs(dp - 1.3) <= res) | (np.abs(dt - 1.3) <= res)
    assert not (diff & ~near_edge).any()
    assert diff.sum() <= 0.01 * lens.sum()
    assert reg.count > 10_000
    # the ring inside min_range around both stations is excluded
    assert not reg.mask[g.world_to_cell(20.5, 25.0)[::-1]]
    assert not reg.mask[g.world_to_cell(29.5, 25.0)[::-1]]
    assert reg.mask[g.world_to_cell(25.0, 25.0)[::-1]]


def test_far_apart_stations_give_an_empty_region(field_analysis):
    reg = and_region(field_analysis, (5.0, 25.0), (45.0, 25.0),
                     VisibilityParams(max_range_m=15.0))
    assert reg.is_empty and 'twice max_range_m' in reg.reason


def test_line_of_sight_through_the_door_only(room_analysis):
    a = room_analysis
    inside = np.array([7.0, 10.0])
    ok = line_of_sight(a, inside, [(20.0, 10.0), (20.0, 4.0), (8.0, 14.0), (13.0, 10.0)])
    assert ok.tolist() == [True, False, True, True]


def test_visibility_field_is_a_cone_through_the_door(room_analysis):
    a = room_analysis
    vf = visibility_field(a, (7.0, 10.0), max_range_m=20.0)
    g = a.grid

    def seen(x, y):
        i, j = g.world_to_cell(x, y)
        return bool(vf[j, i])

    assert seen(9.0, 12.0)              # inside the room
    assert seen(18.0, 10.0)             # straight out of the door
    assert not seen(18.0, 16.0)         # outside, behind the north-east wall
    assert not seen(1.0, 10.0)          # behind the west wall
    # every seen cell outside the room lies in the cone through the 1.2 m door
    x0, y0, x1, y1 = g.meta['room_box']
    jj, ii = np.nonzero(vf)
    x, y = g.cell_to_world(ii, jj)
    out = (x > x1) | (x < x0) | (y > y1) | (y < y0)
    slope = np.abs(y[out] - 10.0) / np.maximum(x[out] - 7.0, 1e-9)
    assert out.any() and (x[out] > x1).all()
    assert slope.max() <= 0.75 / 5.0 + 0.03     # half door (0.6 m + a cell) over 5 m


def test_and_region_through_the_door(room_analysis):
    a = room_analysis
    p, t = (7.0, 10.0), (20.0, 10.0)
    reg = and_region(a, p, t, VisibilityParams(max_range_m=20.0), reach_from_xy=[p])
    assert not reg.is_empty
    xy = reg.xy
    # cells both inside the room and outside it, all with exact line of sight to both
    assert (xy[:, 0] < 12.0).any() and (xy[:, 0] > 12.2).any()
    sp = sight_map(a)
    assert sp.line_of_sight(xy, np.array(p)).all()
    assert sp.line_of_sight(xy, np.array(t)).all()
    # the door cells themselves are in it, the room's corners are not
    assert reg.mask[a.grid.world_to_cell(12.1, 10.0)[::-1]]
    assert not reg.mask[a.grid.world_to_cell(3.0, 14.0)[::-1]]


def test_unknown_blocks_sight_unless_relaxed():
    truth = pm.open_field()
    d = truth.data.copy()
    d[200:300, 240:260] = -1           # an unseen strip between the two points
    a = analyze(truth.copy(d))
    a_, b_ = (20.0, 25.0), (30.0, 25.0)
    assert not line_of_sight(a, a_, b_)[0]
    assert line_of_sight(a, a_, b_, unknown_blocks_sight=False)[0]


def test_reach_filter_keeps_the_robots_component():
    d = np.zeros((100, 200), np.int8)
    d[:, 100] = 100                       # a wall splitting the map, with no gap
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    g = GridMap(data=d, resolution=0.1)
    a = analyze(g)
    vis = VisibilityParams(unknown_blocks_sight=False, max_range_m=20.0)
    # sight is blocked by the wall: the region is all on one side anyway
    reg = and_region(a, (3.0, 5.0), (7.0, 5.0), vis, reach_from_xy=[(15.0, 5.0)])
    assert reg.is_empty
    reg = and_region(a, (3.0, 5.0), (7.0, 5.0), vis, reach_from_xy=[(2.0, 2.0)])
    assert not reg.is_empty and (reg.xy[:, 0] < 10.0).all()
    assert components(a).count == 2


def test_merged_faces_cast_like_the_shared_caster():
    rng = np.random.default_rng(3)
    blocked = rng.random((80, 120)) < 0.08
    blocked[40:42, 10:100] = True
    # off-centre origins: no ray runs exactly through a lattice point where two blocked
    # cells touch diagonally (there either answer is right)
    o = np.argwhere(~blocked)[rng.integers(0, 1000, 6)][:, ::-1] + rng.uniform(0.2, 0.8,
                                                                            (6, 2))
    r1 = GridRayCaster(blocked, merge_faces=False).cast_fans(o, 720, 60.0)
    r2 = GridRayCaster(blocked).cast_fans(o, 720, 60.0)
    assert np.abs(r1 - r2).max() < 1e-3
    n_unit = (blocked[:, 1:] != blocked[:, :-1]).sum() + (blocked[1:] != blocked[:-1]).sum()
    assert GridRayCaster(blocked, merge_faces=False).n_triangles > 2 * n_unit
    assert GridRayCaster(blocked).n_triangles < 0.8 * 2 * (
        (blocked[:, 1:] != blocked[:, :-1]).sum() + (blocked[1:] != blocked[:-1]).sum())


def test_capped_clearance_matches_the_distance_transform(room_analysis):
    a = analyze(pm.room_with_door())            # fresh: no full clearance layer yet
    rng = np.random.default_rng(0)
    jj, ii = np.nonzero(a.free)
    sel = rng.integers(0, jj.size, 300)
    c = capped_clearance(a, jj[sel], ii[sel], 1.0)
    assert 'clearance_m' not in a.__dict__
    ref = np.minimum(a.clearance_m[jj[sel], ii[sel]], 1.0)
    assert np.allclose(c, ref)


def test_sight_map_is_cached_per_analysis(field_analysis):
    assert sight_map(field_analysis) is sight_map(field_analysis)
    other = analyze(pm.open_field())
    assert sight_map(other) is not sight_map(field_analysis)


@pytest.mark.parametrize('kwargs, name', [
    (dict(min_range_m=-1.0), 'min_range_m'),
    (dict(max_range_m=1.0), 'max_range_m'),
    (dict(max_range_m=math.inf), 'max_range_m'),
    (dict(ray_spacing_cells=0.0), 'ray_spacing_cells'),
])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError) as e:
        VisibilityParams(**kwargs)
    assert e.value.field == name and name in str(e.value)


def test_bad_points_name_the_field(field_analysis):
    with pytest.raises(PlanningError, match='parent_xy'):
        and_region(field_analysis, (math.nan, 1.0), (20.0, 20.0))
    with pytest.raises(PlanningError, match='target_xy'):
        and_region(field_analysis, (20.0, 20.0), (500.0, 20.0))
    with pytest.raises(PlanningError, match='target_xy'):
        and_region(field_analysis, (20.0, 20.0), (1.0, 2.0, 3.0))
    assert isinstance(PlanningError('x', 1, 'r'), ValueError)


def test_merged_segments_cover_every_unit_wall_edge():
    rng = np.random.default_rng(5)
    blocked = rng.random((60, 90)) < 0.2
    seg = wall_segments(blocked)
    b = np.pad(blocked, 1, constant_values=True)
    n_unit = (b[1:-1, :-1] != b[1:-1, 1:]).sum() + (b[:-1, 1:-1] != b[1:, 1:-1]).sum()
    length = np.abs(seg[:, 2] - seg[:, 0]).sum() + np.abs(seg[:, 3] - seg[:, 1]).sum()
    assert length == n_unit
    assert ((seg[:, 0] == seg[:, 2]) | (seg[:, 1] == seg[:, 3])).all()   # axis-aligned


def test_windowed_sight_gives_the_same_region(monkeypatch):
    a = analyze(pm.room_with_door())
    vis = VisibilityParams(max_range_m=8.0)
    whole = and_region(a, (7.0, 10.0), (14.0, 10.0), vis)
    monkeypatch.setattr(visibility, 'WHOLE_BELOW_CELLS', 0)     # force query windows
    b = analyze(pm.room_with_door())
    win = and_region(b, (7.0, 10.0), (14.0, 10.0), vis)
    assert sight_map(b, vis, win.window).window != sight_map(b, vis).window
    assert np.array_equal(whole.mask, win.mask)


def test_visible_cells_include_the_cell_each_ray_hits_at_any_slant():
    rng = np.random.default_rng(7)
    blocked = rng.random((90, 110)) < 0.05
    blocked[20:70, 80] = True                      # a long wall, met at many slants
    o = (30.37, 44.61)
    blocked[44, 30] = False
    n, rc = 1500, 70.0
    r = GridRayCaster(blocked).cast_fans([o], n, rc)[0]
    seen = visible_cells(blocked.shape, o, r, rc, include_hit=True).mask(blocked.shape)
    centres = visible_cells(blocked.shape, o, r, rc, include_hit=False).mask(blocked.shape)
    hj, hi = hit_cells(blocked.shape, o, r, rc)
    assert hj.size > 0.5 * n and blocked[hj, hi].all()   # every hit cell is a wall cell
    assert seen[hj, hi].all()
    hit = np.zeros_like(seen)
    hit[hj, hi] = True
    assert np.array_equal(seen, centres | hit)
    assert not (centres & blocked).any()
    # a lone long wall met at slants up to 45 degrees: each of its 50 cells is seen
    wall = np.zeros((90, 110), bool)
    wall[20:70, 80] = True
    r = GridRayCaster(wall).cast_fans([o], n, rc)[0]
    seen = visible_cells(wall.shape, o, r, rc, include_hit=True).mask(wall.shape)
    assert seen[20:70, 80].all() and (seen & wall).sum() == 50


def test_strided_region_is_the_full_region_on_the_lattice_plus_included_cells():
    a = analyze(pm.room_with_door())
    vis = VisibilityParams(max_range_m=12.0)
    p, t = np.array([7.0, 10.0]), np.array([16.0, 10.0])
    full = and_region(a, p, t, vis)
    jj, ii = np.nonzero(full.mask & ((np.arange(a.grid.height)[:, None] % 2 == 1) |
                                     (np.arange(a.grid.width)[None, :] % 2 == 1)))
    x0, y0 = a.grid.cell_to_world(ii[len(ii) // 2], jj[len(jj) // 2])
    kids = np.array([[x0, y0], [20.0, 4.0]])           # one in the region, off the lattice
    sight = sight_map(a, vis)
    comps = components(a)
    reg = visibility._and_region(sight, comps, p, t, vis, None, 2, kids)
    assert reg.stride == 2
    lattice = full.mask & (np.arange(a.grid.height)[:, None] % 2 == 0) & \
        (np.arange(a.grid.width)[None, :] % 2 == 0)
    i, j = a.grid.world_to_cell(kids[0, 0], kids[0, 1])
    assert full.mask[j, i] and (i % 2 or j % 2)
    lattice[j, i] = True
    assert np.array_equal(reg.mask, lattice) and reg.count == lattice.sum()
    assert 0.2 * full.count < reg.count < 0.3 * full.count


def test_visible_points_equal_the_two_ray_rule(room_analysis):
    """`visible_points` (one bracket range per ray step) gives the two-ray test it replaces
    (within the free range of both rays bracketing the bearing) bit for bit, for float32
    and float64 distances, from origins in the room and in the door."""
    a = room_analysis
    sight = sight_map(a, VisibilityParams(max_range_m=12.0))
    rng = np.random.default_rng(3)
    h, w = a.free.shape
    pts = rng.uniform([0, 0], [w, h], (20000, 2)).astype(np.float32)
    pts[:50] = pts[:50].round()                  # points on lattice lines and corners
    for xy in ([7.0, 10.0], [12.1, 10.0], [20.0, 12.5]):
        o = sight.xy_to_uv(xy)[0]
        r = sight.fan(xy, 12.0)
        n = r.size
        du, dv = pts[:, 0] - np.float32(o[0]), pts[:, 1] - np.float32(o[1])
        ang = np.arctan2(dv, du) * np.float32(n / (2 * np.pi))
        lo = np.floor(ang).astype(np.int64)
        for d in (np.hypot(du, dv), np.hypot(du.astype(float), dv.astype(float))):
            ref = (d <= r[lo]) & (d <= r[lo + 1])
            assert np.array_equal(sight.visible_points(xy, 12.0, pts, d), ref)
            assert 0 < ref.sum() < ref.size


def _disc_cells_reference(sight, comps, xy, max_range_m, min_range_m, st):
    """`SightMap.disc_cells` written on the per-cell arrays (the reference)."""
    uv = sight.xy_to_uv(xy)[0]
    res = sight.grid.resolution
    rc, rmin = max_range_m / res, min_range_m / res
    cw = comps.window
    j0, j1, i0, i1 = visibility._disc_window(sight.window, uv, rc)
    j0, j1, i0, i1 = max(j0, cw[0]), min(j1, cw[1]), max(i0, cw[2]), min(i1, cw[3])
    lr = np.arange(j0 + (-j0) % st, j1, st)
    lc = np.arange(i0 + (-i0) % st, i1, st)
    lab = comps.labels[lr[0] - cw[0]:j1 - cw[0]:st, lc[0] - cw[2]:i1 - cw[2]:st]
    with np.errstate(invalid='ignore'):
        half = np.sqrt(rc * rc - (lr + 0.5 - uv[1]) ** 2)
    ok = (lab > 0) & (lc[None, :] + 0.5 >= uv[0] - half[:, None]) & \
        (lc[None, :] + 0.5 <= uv[0] + half[:, None])
    rr, cc = np.nonzero(ok)
    rows, cols, labels = lr[rr], lc[cc], lab[rr, cc]
    d = np.hypot(cols + 0.5 - uv[0], rows + 0.5 - uv[1])
    keep = (d >= rmin) & (d <= rc)
    rows, cols, labels, d = rows[keep], cols[keep], labels[keep], d[keep]
    pts = np.stack([cols, rows], axis=1).astype(np.float32) + np.float32(0.5)
    vis = sight.visible_points(xy, max_range_m, pts, d.astype(np.float32))
    return rows[vis], cols[vis], labels[vis], pts[vis], (rows, cols, labels)


@pytest.mark.parametrize('stride', [1, 2, 3])
def test_disc_cells_equal_the_per_cell_reference(room_analysis, stride):
    a = room_analysis
    sight = sight_map(a, VisibilityParams(max_range_m=12.0))
    comps = components(a)
    for xy in ([7.0, 10.0], [12.1, 10.0], [20.0, 12.5], [28.3, 1.7]):
        got = sight.disc_cells(comps, xy, 12.0, 1.3, stride)
        ref = _disc_cells_reference(sight, comps, xy, 12.0, 1.3, stride)
        for x, y in zip(got[:4] + got[4], ref[:4] + ref[4]):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        assert got[0].size > 100
