"""Safe paths along Voronoi edges (paper Section IV-D) on hand-made and shared maps."""
import math

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core import visibility
from cps_planner.core.maps import analyze, MapParams
from cps_planner.core.paths import (
    path_planner, PathError, PathParams, safe_path, SafePathPlanner)
from cps_planner.core.visibility import components, PlanningError
import planning_maps as pm

ROADMAP_ONLY = PathParams(direct_margin_m=None)


def _dense_clearance(a, xy, step_m=0.02):
    """Clearance (m, from the full distance transform) of the cells under a polyline sampled
    every `step_m`."""
    g = a.grid
    out = []
    for p, q in zip(xy[:-1], xy[1:]):
        n = max(2, int(math.ceil(np.hypot(*(q - p)) / step_m)) + 1)
        s = p + (q - p) * np.linspace(0.0, 1.0, n)[:, None]
        i, j = g.world_to_cell(s[:, 0], s[:, 1])
        out.append(a.clearance_m[j, i])
    return np.concatenate(out)


def test_straight_corridor_path_stays_on_the_centre_line():
    a = analyze(pm.straight_corridor())
    p = SafePathPlanner(a, ROADMAP_ONLY).plan((2.0, 1.5), (40.0, 2.5))
    assert not p.direct
    inner = p.xy[1:-1]
    assert inner.shape[0] >= 1
    assert np.abs(inner[:, 1] - 2.0).max() <= a.grid.resolution
    assert (np.diff(p.xy[:, 0]) > 0).all()           # no detour back and forth
    assert p.length_m == pytest.approx(np.hypot(*np.diff(p.xy, axis=0).T).sum())
    assert p.length_m < 38.0 + 1.0


def test_direct_segment_when_clear_with_margin():
    a = analyze(pm.open_field())
    p = safe_path(a, (10.0, 10.0), (30.0, 35.0))
    assert p.direct and p.xy.shape == (2, 2)
    assert p.length_m == pytest.approx(math.hypot(20.0, 25.0))


@pytest.mark.parametrize('maker, start, goal', [
    (pm.l_corridor, (3.0, 3.0), (25.0, 27.0)),
    (pm.room_with_door, (4.0, 13.0), (25.0, 3.0)),
    (pm.straight_corridor, (2.0, 1.5), (40.0, 2.5)),
])
def test_every_segment_keeps_the_robot_radius(maker, start, goal):
    a = analyze(maker())
    p = safe_path(a, start, goal, ROADMAP_ONLY)
    r = a.params.robot_radius_m
    c = _dense_clearance(a, p.xy)
    assert c.min() >= r - 1e-9
    assert p.min_clearance_m >= r - 1e-9
    cap = ROADMAP_ONLY.clearance_report_cap_m
    assert p.min_clearance_m == pytest.approx(min(c.min(), cap), abs=1e-9)


def test_l_corridor_path_turns_the_corner_in_the_middle():
    a = analyze(pm.l_corridor())
    p = safe_path(a, (3.0, 3.0), (25.0, 27.0), ROADMAP_ONLY)
    assert 44.0 < p.length_m < 46.5
    # the horizontal leg runs at y = 3 and the vertical one at x = 25 (corridor middles)
    horiz = p.xy[(p.xy[:, 0] > 4.0) & (p.xy[:, 0] < 23.0)]
    vert = p.xy[(p.xy[:, 1] > 5.0) & (p.xy[:, 1] < 26.0)]
    assert np.all(np.abs(horiz[:, 1] - 3.0) <= 0.1)
    assert np.all(np.abs(vert[:, 0] - 25.0) <= 0.1)


def test_room_path_goes_through_the_door():
    g = pm.room_with_door()
    a = analyze(g)
    p = safe_path(a, (4.0, 13.0), (25.0, 3.0), ROADMAP_ONLY)
    # the polyline crosses the east wall (x = 12.1) inside the door gap y in [9.4, 10.6]
    for s, e in zip(p.xy[:-1], p.xy[1:]):
        if (s[0] - 12.1) * (e[0] - 12.1) < 0:
            y = s[1] + (e[1] - s[1]) * (12.1 - s[0]) / (e[0] - s[0])
            assert 9.4 + 0.3 <= y <= 10.6 - 0.3
            break
    else:
        pytest.fail('path never leaves the room')


def test_unreachable_goal_names_the_goal():
    d = np.zeros((100, 200), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[:, 100:103] = 100
    a = analyze(GridMap(data=d, resolution=0.1))
    with pytest.raises(PathError) as e:
        safe_path(a, (3.0, 5.0), (15.0, 5.0))
    assert e.value.field == 'goal_xy' and '15.0' in str(e.value)
    with pytest.raises(PathError, match='goal_xy'):
        safe_path(a, (3.0, 5.0), (10.15, 5.0))           # inside the wall
    assert issubclass(PathError, PlanningError)


def test_robot_parked_near_a_wall_escapes_first():
    a = analyze(pm.straight_corridor())
    start = (5.0, 1.2)                      # 0.15 m from the wall: closer than the radius
    p = safe_path(a, start, (30.0, 2.0))
    assert np.allclose(p.xy[0], start)
    i, j = a.grid.world_to_cell(p.xy[1, 0], p.xy[1, 1])
    assert a.traversable[j, i]
    assert p.min_clearance_m >= a.params.robot_radius_m - 1e-9


def test_roadmap_is_cached_and_is_a_networkx_graph():
    a = analyze(pm.room_with_door())
    sp = path_planner(a)
    assert path_planner(a) is sp
    safe_path(a, (4.0, 13.0), (25.0, 3.0), ROADMAP_ONLY)
    g = path_planner(a, ROADMAP_ONLY).roadmap_.graph
    assert g.number_of_nodes() > 10 and g.number_of_edges() > 10
    w = np.array([d for _, _, d in g.edges(data='weight')])
    assert (w > 0).all() and w.max() <= ROADMAP_ONLY.max_edge_m + 1e-9
    xy = np.array([d for _, d in g.nodes(data='xy')])
    i, j = a.grid.world_to_cell(xy[:, 0], xy[:, 1])
    assert a.traversable[j, i].all()


@pytest.mark.parametrize('kwargs, name', [
    (dict(boundary_spacing_m=0.0), 'boundary_spacing_m'),
    (dict(direct_margin_m=-0.1), 'direct_margin_m'),
    (dict(connect_k=0), 'connect_k'),
])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError) as e:
        PathParams(**kwargs)
    assert e.value.field == name


@pytest.mark.parametrize('yaml_path', pm.shared_map_paths()[:6] or [None])
def test_shared_maps_paths_are_safe(yaml_path):
    if yaml_path is None:
        pytest.skip('shared maps not available')
    truth = pm.load_map(yaml_path)
    a = analyze(truth)
    comps = components(a)
    lab = comps.labels
    big = np.argmax(np.bincount(lab.ravel())[1:]) + 1
    jj, ii = np.nonzero(lab == big)
    rng = np.random.default_rng(7)
    sel = rng.choice(jj.size, 8, replace=False)
    xy = np.array(a.grid.cell_to_world(ii[sel], jj[sel])).T
    r = a.params.robot_radius_m
    for s, g in zip(xy[0::2], xy[1::2]):
        p = safe_path(a, s, g, ROADMAP_ONLY)
        assert np.allclose(p.xy[0], s) and np.allclose(p.xy[-1], g)
        assert _dense_clearance(a, p.xy).min() >= r - 1e-9


def test_grid_fallback_passes_a_diagonal_pinch():
    d = np.full((60, 60), 100, np.int8)
    d[10:31, 10:31] = 0
    d[31:51, 31:51] = 0                     # two rooms touching at one cell corner
    a = analyze(GridMap(data=d, resolution=0.1), MapParams(robot_radius_m=0.0))
    sp = SafePathPlanner(a)
    s, g = np.array([12.0, 26.0]), np.array([47.0, 33.0])     # cell coordinates
    uv = sp._grid_route(s, g)
    assert np.allclose(uv[0], s) and np.allclose(uv[-1], g)
    assert sp.segments_clear(uv[:-1], uv[1:]).all()
    # through the shared corner (31, 31): a vertex in one of the two pinch cells
    assert (np.abs(uv - 31.0).max(axis=1) < 0.6).any()
    # the public query finds a route too, and every cell under it is traversable
    p = safe_path(a, (1.2, 2.6), (4.7, 3.3), ROADMAP_ONLY)
    i, j = a.grid.world_to_cell(p.xy[:, 0], p.xy[:, 1])
    assert a.traversable[j, i].all() and p.length_m < 4.5
    d[31, 31] = 100                         # no pinch: two components
    b = analyze(GridMap(data=d, resolution=0.1), MapParams(robot_radius_m=0.0))
    assert SafePathPlanner(b)._grid_route(s, g) is None


def test_windowed_roadmaps_on_big_maps(monkeypatch):
    monkeypatch.setattr(visibility, 'WHOLE_BELOW_CELLS', 0)
    a = analyze(pm.l_corridor())
    sp = SafePathPlanner(a, PathParams(direct_margin_m=None, window_margin_m=2.0))
    p = sp.plan((3.0, 3.0), (25.0, 27.0))
    assert 44.0 < p.length_m < 46.5
    assert _dense_clearance(a, p.xy).min() >= a.params.robot_radius_m - 1e-9
    short = sp.plan((3.0, 3.0), (8.0, 3.5))
    assert short.length_m < 6.0
