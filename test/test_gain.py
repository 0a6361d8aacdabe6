"""Expected new area S: ray casting with unknown as free, against brute-force line of sight."""
import math

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core.gain import (
    _groups, count_visible, expected_new_cells, GainParams, visible_mask)
from cps_planner.core.maps import analyze
import planning_maps as pm


def _brute_visible(blocked: np.ndarray, origin_ij, range_cells: float, step: float = 0.05):
    """Cells (not blocked) whose centre the segment from the origin cell's centre reaches
    without touching a blocked cell, sampled every `step` cells; within range."""
    h, w = blocked.shape
    ou, ov = origin_ij[0] + 0.5, origin_ij[1] + 0.5
    jj, ii = np.nonzero(~blocked)
    du, dv = ii + 0.5 - ou, jj + 0.5 - ov
    dist = np.hypot(du, dv)
    keep = dist <= range_cells
    ii, jj, du, dv, dist = ii[keep], jj[keep], du[keep], dv[keep], dist[keep]
    out = np.zeros(blocked.shape, bool)
    n_steps = int(math.ceil(range_cells / step)) + 1
    for lo in range(0, ii.size, 2000):
        sl = slice(lo, lo + 2000)
        t = np.linspace(0.0, 1.0, n_steps)[None, :]
        su = ou + du[sl, None] * t
        sv = ov + dv[sl, None] * t
        # only samples up to the target: beyond its length the rows repeat the centre
        bi = np.clip(np.floor(su).astype(int), 0, w - 1)
        bj = np.clip(np.floor(sv).astype(int), 0, h - 1)
        hit = blocked[bj, bi].any(axis=1)
        out[jj[sl][~hit], ii[sl][~hit]] = True
    return out


def _random_map(seed: int, n: int = 120) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocked = np.zeros((n, n), bool)
    for _ in range(30):
        j, i = rng.integers(0, n, 2)
        blocked[j:j + rng.integers(1, 7), i:i + rng.integers(1, 7)] = True
    blocked[60:62, 10:90] = True
    blocked[62:100, 88:90] = True
    return blocked


@pytest.mark.parametrize('seed', range(3))
def test_visibility_agrees_with_brute_force_line_of_sight(seed):
    blocked = _random_map(seed)
    rng = np.random.default_rng(seed)
    free = np.argwhere(~blocked)
    agree = total = 0
    for k in rng.choice(free.shape[0], 3, replace=False):
        j, i = free[k]
        rc = 50.0
        got = visible_mask(blocked, (i, j), rc)
        ref = _brute_visible(blocked, (i, j), rc)
        # compare over the cells S may count: not blocked, within range
        jj, ii = np.mgrid[0:blocked.shape[0], 0:blocked.shape[1]]
        zone = ~blocked & (np.hypot(ii + 0.5 - i - 0.5, jj + 0.5 - j - 0.5) <= rc)
        agree += int((got == ref)[zone].sum())
        total += int(zone.sum())
    assert agree / total >= 0.99


@pytest.mark.parametrize('seed', range(2))
def test_stride_one_count_equals_visible_unknown_cells(seed):
    blocked = _random_map(seed)
    rng = np.random.default_rng(10 + seed)
    unknown = rng.random(blocked.shape) < 0.4
    unknown &= ~blocked
    free = np.argwhere(~blocked)
    cells = free[rng.choice(free.shape[0], 5, replace=False)][:, ::-1]
    counts, ranges, n = count_visible(blocked, unknown, cells, 50.0, stride=1)
    for k, (i, j) in enumerate(cells):
        m = visible_mask(blocked, (i, j), 50.0, n_rays=n)
        assert abs(counts[k] - (m & unknown).sum()) <= 2  # float32 ties at range ends


def _disc_known(radius_m: float):
    truth = pm.open_field()
    d = np.full(truth.shape, -1, np.int8)
    x, y = truth.cell_to_world(np.arange(truth.width), np.arange(truth.height))
    inside = np.hypot(x[None, :] - 25.05, y[:, None] - 25.05) <= radius_m
    d[inside] = 0
    return truth.copy(d)


def test_open_field_gain_is_the_unknown_part_of_the_range_disc():
    known = _disc_known(5.0)
    a = analyze(known, crop=True)
    i, j = a.grid.world_to_cell(25.05, 25.05)
    cells = np.array([[int(i), int(j)]])
    x, y = known.cell_to_world(np.arange(known.width), np.arange(known.height))
    within = np.hypot(x[None, :] - 25.05, y[:, None] - 25.05) <= 20.0
    expected = int((within & (known.data < 0)).sum())
    assert expected == pytest.approx(math.pi * (200 ** 2 - 50 ** 2), rel=0.01)
    s1 = expected_new_cells(a, cells, GainParams(stride=1)).new_cells[0]
    s2 = expected_new_cells(a, cells, GainParams(stride=2)).new_cells[0]
    assert abs(s1 - expected) <= 0.001 * expected
    assert abs(s2 - expected) <= 0.01 * expected


def test_walls_block_and_known_cells_do_not_count():
    truth = pm.room_with_door()
    known_room = pm.mask_outside(truth, truth.meta['room_box'])
    a = analyze(known_room, crop=True)
    # in the room, far from the door's line of sight: sees nothing unknown
    i, j = a.grid.world_to_cell(11.7, 14.5)  # next to the east wall, north of the door
    s_corner = expected_new_cells(a, [[int(i), int(j)]]).new_cells[0]
    # facing the door: sees a wedge of the hall
    i2, j2 = a.grid.world_to_cell(10.0, 10.0)
    s_door = expected_new_cells(a, [[int(i2), int(j2)]]).new_cells[0]
    assert s_corner == 0
    assert s_door > 2000
    # the fully known truth: nothing left to see anywhere
    t = analyze(truth, crop=True)
    assert expected_new_cells(t, [[int(i2), int(j2)]]).new_cells[0] == 0


def test_grid_edge_stops_rays_and_crop_does_not_change_s():
    known = _disc_known(3.0)
    d = known.data.copy()
    d[:, :230] = -1   # keep a known strip near the centre only
    known = known.copy(d)
    full = analyze(known, crop=False)
    crop = analyze(known, crop=True)
    for xy in ((24.0, 24.5), (25.5, 26.0)):
        i, j = known.world_to_cell(*xy)
        ic, jc = crop.grid.world_to_cell(*xy)
        s_full = expected_new_cells(full, [[int(i), int(j)]], GainParams(stride=1)).new_cells
        s_crop = expected_new_cells(crop, [[int(ic), int(jc)]], GainParams(stride=1))
        assert s_full[0] == s_crop.new_cells[0]
    # a candidate 2 m from the grid's west edge: the disc is cut by the edge
    g = GridMap(data=np.full((300, 300), -1, np.int8), resolution=0.1)
    g.data[140:160, 15:25] = 0
    a = analyze(g, crop=True)
    i, j = a.grid.world_to_cell(2.05, 15.05)
    s = expected_new_cells(a, [[int(i), int(j)]], GainParams(stride=1)).new_cells[0]
    x, y = g.cell_to_world(np.arange(300), np.arange(300))
    within = np.hypot(x[None, :] - 2.05, y[:, None] - 15.05) <= 20.0
    assert abs(s - (within & (g.data < 0)).sum()) <= 5


@pytest.mark.parametrize('path', pm.shared_map_paths()[:3], ids=lambda p: p.stem)
def test_stride_two_close_to_exact_on_real_maps(path):
    truth = pm.load_map(path)
    a0 = analyze(truth)
    jj, ii = np.nonzero(a0.traversable)
    c = np.argmin((ii - truth.width / 2) ** 2 + (jj - truth.height / 2) ** 2)
    xy = truth.cell_to_world(ii[c], jj[c])
    known = pm.reveal(truth, xy)
    a = analyze(known, crop=True)
    free = np.argwhere(a.traversable)
    cells = free[np.random.default_rng(0).choice(free.shape[0], 12, replace=False)][:, ::-1]
    s1 = expected_new_cells(a, cells, GainParams(stride=1)).new_cells
    s2 = expected_new_cells(a, cells, GainParams(stride=2)).new_cells
    big = s1 > 2000
    assert big.any()
    assert np.all(np.abs(s2[big] - s1[big]) <= 0.03 * s1[big])
    assert np.all(np.abs(s2 - s1) <= 0.03 * s1 + 60)


def test_far_apart_candidates_get_their_own_windows_and_the_same_s():
    # a 150 m x 150 m grid, known only in two rooms far apart with a few walls
    d = np.full((1500, 1500), -1, np.int8)
    d[100:300, 100:300] = 0
    d[1200:1400, 1150:1350] = 0
    d[150:250, 200] = 100
    d[1300, 1200:1300] = 100
    a = analyze(GridMap(data=d, resolution=0.1), crop=True)
    cells = np.array([[1, 1], [50, 60], [1080, 1120], [1100, 1130]]) + [60, 60]
    cells = cells - [a.box.i0, a.box.j0]
    src = cells + [a.box.i0, a.box.j0]
    groups = _groups(src, 203, d.shape)
    assert sorted(map(sorted, (g.tolist() for g in groups))) == [[0, 1], [2, 3]]
    together = expected_new_cells(a, cells).new_cells
    alone = [expected_new_cells(a, cells[k:k + 1]).new_cells[0] for k in range(4)]
    assert np.array_equal(together, alone) and (together > 0).all()
