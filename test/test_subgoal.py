"""Subgoal retrieval with a visibility graph (paper Section IV-C) on hand-made maps."""
import math
import time

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core.maps import analyze
from cps_planner.core.paths import move_caster
from cps_planner.core.subgoal import (
    corner_vertices, plan_subgoals, SubgoalParams)
from cps_planner.core.visibility import (
    components, PlanningError, sight_map, VisibilityParams)
import planning_maps as pm

VIS15 = VisibilityParams(max_range_m=15.0)


@pytest.fixture(scope='module')
def l_map():
    return analyze(pm.l_corridor())


def _check_steps(a, plan, vis):
    """Every step has an AND region and its children are seen from both of its stations."""
    sp = sight_map(a, vis)
    for s in plan.steps:
        cp = s.child_plan
        assert cp.valid and not cp.and_region.is_empty
        kids = s.children_xy
        assert sp.line_of_sight(kids, s.from_xy).all()
        assert sp.line_of_sight(kids, s.parent_xy).all()
        for st in (s.from_xy, s.parent_xy):
            d = np.hypot(*(kids - st).T)
            assert (d >= vis.min_range_m - 1e-9).all() and (d <= vis.max_range_m + 1e-9).all()
    # consecutive steps chain: each starts where the previous one ended
    for s0, s1 in zip(plan.steps[:-1], plan.steps[1:]):
        assert np.array_equal(s0.parent_xy, s1.from_xy)


def test_l_corridor_needs_a_station_near_the_corner(l_map):
    kids = [(2.6, 3.5), (2.6, 2.5)]
    plan = plan_subgoals(l_map, (3.0, 3.0), (25.0, 27.0), kids, visibility=VIS15)
    assert plan.reachable and plan.used_subgoals, plan.reason
    assert len(plan.steps) >= 2
    assert np.allclose(plan.steps[-1].parent_xy, (25.0, 27.0))
    inter = plan.stations_xy[:-1]
    assert (np.hypot(*(inter - (25.0, 3.0)).T) < 2.0).any()
    _check_steps(l_map, plan, VIS15)
    # the visibility-graph path turns at the inner corner and is about the geodesic length
    path = plan.path_xy
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    assert 44.0 < length < 46.5
    assert plan.graph is not None and plan.graph.number_of_edges() >= 2
    for key in ('visibility_graph_ms', 'walk_ms', 'subgoal_total_ms'):
        assert plan.stages_ms[key] >= 0.0


def test_no_subgoal_when_the_target_is_in_view():
    a = analyze(pm.open_field())
    plan = plan_subgoals(a, (20.0, 25.0), (30.0, 25.0), [(19.5, 25.0), (20.5, 25.5)],
                         visibility=VisibilityParams(max_range_m=12.0))
    assert plan.reachable and not plan.used_subgoals and plan.graph is None
    assert len(plan.steps) == 1 and np.allclose(plan.steps[0].parent_xy, (30.0, 25.0))


def test_long_straight_corridor_is_split_between_vertices():
    a = analyze(pm.straight_corridor())
    vis = VisibilityParams(max_range_m=8.0)
    plan = plan_subgoals(a, (2.0, 2.0), (40.0, 2.0), [(1.5, 1.6), (1.5, 2.4)],
                         SubgoalParams(max_step_m=2.0), visibility=vis)
    assert plan.reachable, plan.reason
    # no obstacle corner on the way: every intermediate station is a subdivision point
    assert len(plan.steps) >= 3
    assert not any(s.is_vertex for s in plan.steps[:-1])
    hops = np.hypot(*np.diff(np.vstack([[2.0, 2.0], plan.stations_xy]), axis=0).T)
    assert (hops <= 2 * vis.max_range_m).all()
    _check_steps(a, plan, vis)


def test_sealed_room_target_is_unreachable_fast():
    d = np.zeros((200, 300), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[80:121, 200:241] = 100
    d[85:116, 205:236] = 0                          # a sealed room
    a = analyze(GridMap(data=d, resolution=0.1))
    t0 = time.perf_counter()
    plan = plan_subgoals(a, (5.0, 10.0), (22.0, 10.0), [(4.0, 9.0), (4.0, 11.0)],
                         visibility=VisibilityParams(max_range_m=8.0))
    assert time.perf_counter() - t0 < 5.0
    assert not plan.reachable and 'not reachable' in plan.reason and plan.steps == ()


def test_no_station_ahead_ends_with_a_reason_not_a_loop(l_map):
    # a range window too narrow for any AND region (1.3 m .. 1.4 m of both stations 5 m apart)
    vis = VisibilityParams(min_range_m=1.3, max_range_m=1.4)
    t0 = time.perf_counter()
    plan = plan_subgoals(l_map, (3.0, 3.0), (25.0, 27.0), [(3.5, 3.0), (4.0, 3.0)],
                         SubgoalParams(max_step_m=5.0), visibility=vis)
    assert time.perf_counter() - t0 < 20.0
    assert not plan.reachable and 'no station ahead' in plan.reason
    assert plan.stats['stations_tried'] <= plan.stats['stations'] ** 2


def test_visibility_graph_edges_are_collision_free(l_map):
    plan = plan_subgoals(l_map, (3.0, 3.0), (25.0, 27.0), [(2.6, 3.5), (2.6, 2.5)],
                         visibility=VIS15)
    g = plan.graph
    caster, off, _ = move_caster(l_map)
    # vertices in cell coordinates from the path (start, corners, goal) are all traversable
    pts = np.array([l_map.grid.world_to_cell_float(*q) for q in plan.path_xy])
    assert caster.segments_clear(pts[:-1] - off, pts[1:] - off).all()
    assert all(w > 0 for _, _, w in g.edges(data='weight'))


def test_corners_sit_in_free_cells_of_the_component(l_map):
    comps = components(l_map)
    lab = comps.label_at(l_map, (3.0, 3.0))
    v, q = corner_vertices(l_map, lab, 3.0, 400)
    assert v.shape[0] >= 1 and set(np.abs(q).ravel().tolist()) == {1.0}
    i, j = np.floor(v).astype(int).T
    assert l_map.traversable[j, i].all()
    # the inner corner of the L (obstacle corner at (24, 4) grown by the radius) is there
    xy = np.array(l_map.grid.cell_to_world(i, j)).T
    assert (np.hypot(*(xy - (24.0, 4.0)).T) < 0.8).any()


@pytest.mark.parametrize('kwargs, name', [
    (dict(max_step_m=0.0), 'max_step_m'),
    (dict(cluster_m=math.nan), 'cluster_m'),
    (dict(max_vertices=0), 'max_vertices'),
])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError) as e:
        SubgoalParams(**kwargs)
    assert e.value.field == name


def test_bad_input_names_the_field(l_map):
    with pytest.raises(PlanningError, match='children_xy'):
        plan_subgoals(l_map, (3.0, 3.0), (25.0, 27.0), [(3.5, 3.0)])
    with pytest.raises(PlanningError, match='target_xy'):
        plan_subgoals(l_map, (3.0, 3.0), ('a', 27.0), [(3.5, 3.0), (4.0, 3.0)])


@pytest.mark.parametrize('name', ['small_house', 'nav2_warehouse'])
def test_shared_maps_far_target_ends_with_valid_steps_or_a_reason(name):
    paths = [q for q in pm.shared_map_paths() if q.stem == name]
    if not paths:
        pytest.skip('shared maps not available')
    a = analyze(pm.load_map(paths[0]))
    lab, _ = a.labels()
    big = np.argmax(np.bincount(lab.ravel())[1:]) + 1
    jj, ii = np.nonzero(lab == big)
    xy = np.array(a.grid.cell_to_world(ii, jj)).T
    far = np.argmax(np.hypot(*(xy - xy[0]).T))
    p, t = xy[0], xy[far]
    vis = VisibilityParams(max_range_m=10.0)
    kids = xy[np.argsort(np.hypot(*(xy - p).T))[[40, 80]]]
    t0 = time.perf_counter()
    plan = plan_subgoals(a, p, t, kids, visibility=vis)
    assert time.perf_counter() - t0 < 20.0
    if plan.reachable:
        assert np.allclose(plan.steps[-1].parent_xy, t)
    else:
        assert plan.reason
    _check_steps(a, plan, vis)
    # the visibility-graph path is collision free
    caster, off, _ = move_caster(a)
    uv = np.array([a.grid.world_to_cell_float(*q) for q in plan.path_xy])
    assert caster.segments_clear(uv[:-1] - off, uv[1:] - off).all()
