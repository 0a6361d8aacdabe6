"""Full plan cycles (`CpsPlanner.plan`) on partly revealed real maps, checked against the map
the planner was given: the target expects new area, every safe path keeps the robot radius
from every obstacle and unknown cell, and the first step's children see both parent
stations. Then the parent moves to its target, scans, and the planner plans again."""
from pathlib import Path

import numpy as np
import pytest

from cps_planner.core.maps import analyze
from cps_planner.core.planner import candidate_order, CpsPlanner
from cps_sim.world import load_world, suggest_start, truth_grid
import planning_maps as pm

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_M = 0.01          # spacing of the samples along paths and lines of sight


def _maps():
    out = [pytest.param(ROOT / 'worlds' / 'default_campus.yaml', id='default_campus')]
    out += [pytest.param(p, id=p.stem) for p in pm.shared_map_paths()]
    return out


def _truth(path: Path):
    """(truth grid, start) of a polygon world or a map_server map (unknown as occupied)."""
    if path.parent.name == 'worlds':
        w = load_world(path)
        return w.grid, w.start_xy
    truth = truth_grid(pm.load_map(path))
    return truth, suggest_start(truth)


def _samples(a, b):
    """Points every SAMPLE_M along the segment a -> b, both ends included."""
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / SAMPLE_M)) + 1)
    return a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]


def _cells(grid, pts):
    i, j = grid.world_to_cell(pts[:, 0], pts[:, 1])
    return np.asarray(j), np.asarray(i)


def _check_cycle(known, parent, kids, plan, planner):
    """The cycle's invariants on the current map `known` (no truth used)."""
    assert plan.state == 'planned', plan.reason
    pp = plan.parent
    k = candidate_order(pp, planner.params.parent_rule)[plan.target_rank]
    assert np.allclose(pp.candidates_xy[k], plan.target_xy)
    assert pp.new_cells[k] > 0 and pp.eligible[k]
    radius = planner.params.parent.map.robot_radius_m
    ref = analyze(known, planner.params.parent.map)   # uncropped, exact distance transform
    clear, trav = ref.clearance_m, ref.traversable
    first = plan.steps[0]
    moves = {'parent': (parent, first.parent_xy)}
    moves.update({f'child{c + 1}': (kids[c], first.children_xy[c]) for c in range(len(kids))})
    for name, path in plan.paths.items():
        start, goal = moves[name]
        xy = path.xy
        assert np.allclose(xy[0], start) and np.allclose(xy[-1], goal), name
        segs = list(zip(xy[:-1], xy[1:]))
        # a robot parked closer than its radius to a wall first escapes to the nearest
        # traversable cell: that leg (and its mirror at the goal) is not held to the radius
        if not trav[_cells(known, xy[:1])][0]:
            segs = segs[1:]
        if not trav[_cells(known, xy[-1:])][0]:
            segs = segs[:-1]
        assert segs, name
        pts = np.concatenate([_samples(a, b) for a, b in segs])
        assert clear[_cells(known, pts)].min() >= radius - 1e-9, name
        assert path.min_clearance_m >= radius - 1e-9
    # the first step's children see the current and the next parent station (unknown and
    # occupied cells block sight), within the total station's working distance
    vis = planner.params.visibility
    free = (known.data >= 0) & (known.data <= planner.params.parent.map.free_thresh)
    for c in first.children_xy:
        for station in (first.from_xy, first.parent_xy):
            assert free[_cells(known, _samples(c, station))].all()
            d = np.hypot(*(c - station))            # float ties at the ends only
            assert vis.min_range_m - 1e-6 <= d <= vis.max_range_m + 1e-6


def _campaign(path, cycles, until_done=False):
    truth, start = _truth(path)
    known = pm.reveal(truth, start)
    parent, kids = np.asarray(start, float), pm.place_children(known, start)
    planner = CpsPlanner(seed=1)
    for it in range(cycles):
        plan = planner.plan(known, parent, kids)
        if until_done and plan.state == 'done':
            return it
        _check_cycle(known, parent, kids, plan, planner)
        parent = np.asarray(plan.target_xy, float)
        kids = np.asarray(plan.steps[-1].children_xy, float)
        before = int((known.data >= 0).sum())
        known = pm.reveal(truth, parent, known=known)
        assert int((known.data >= 0).sum()) > before
    return cycles


@pytest.mark.parametrize('path', _maps())
def test_plan_cycles_on_real_maps(path):
    assert _campaign(path, cycles=5) == 5


def test_small_map_until_done():
    paths = [p for p in pm.shared_map_paths() if p.stem == 'small_house']
    if not paths:
        pytest.skip('../shared/maps is absent')
    n = _campaign(paths[0], cycles=30, until_done=True)
    assert 1 <= n < 30, 'not done after 30 cycles'


def test_deterministic_given_a_seed():
    truth, start = _truth(ROOT / 'worlds' / 'default_campus.yaml')
    known = pm.reveal(truth, start)
    kids = pm.place_children(known, start)
    a = CpsPlanner(seed=3).plan(known, start, kids)
    b = CpsPlanner(seed=3).plan(known, start, kids)
    assert a.state == b.state == 'planned'
    assert a.target_xy == b.target_xy and a.target_rank == b.target_rank
    assert len(a.steps) == len(b.steps)
    for sa, sb in zip(a.steps, b.steps):
        assert np.array_equal(sa.parent_xy, sb.parent_xy)
        assert np.array_equal(sa.children_xy, sb.children_xy)
    assert sorted(a.paths) == sorted(b.paths)
    for name in a.paths:
        assert np.array_equal(a.paths[name].xy, b.paths[name].xy)


def test_parent_in_a_doorway_gets_out_by_the_last_resort_sight():
    """A recorded state (willow_office, seed 1, scan 128; the map's 11 m x 16 m around the
    parent): the parent stands in a door whose jambs the map has narrowed. The 1-cell sight
    margin leaves it no AND region with any station toward the target even with the children
    5 deg apart, and the campaign ended there. The last resort (sight lines closer to walls)
    gets it out, and its first step's children see both stations on the map."""
    import math
    from dataclasses import replace

    from cps_planner.core.subgoal import SubgoalPlanner
    from cps_msgs_py.grid import GridMap
    from cps_planner.core.visibility import sight_map

    rec = np.load(Path(__file__).parent / 'data' / 'willow_doorway.npz')
    g = GridMap(data=rec['data'].astype(np.int8), resolution=0.1,
                origin_x=float(rec['origin'][0]), origin_y=float(rec['origin'][1]))
    pl = CpsPlanner()
    ana = pl.analyze(g)
    p, kids, target = rec['parent'], rec['children'], rec['target']
    five = SubgoalPlanner(pl.params.subgoal,
                          replace(pl.params.child, min_line_angle_rad=math.radians(5.0)),
                          pl.params.visibility)
    assert pl.params.visibility.sight_margin_cells == 1
    assert not five.plan(ana, p, target, kids).reachable
    state, reason, sub, tgt, rank, steps, paths, _ = pl.plan_team(ana, p, kids, target[None])
    assert state == 'planned', reason
    assert np.allclose(steps[-1].parent_xy, target) and paths
    first = steps[0]
    sight0 = sight_map(ana, replace(pl.params.visibility, sight_margin_cells=0))
    for st in (first.from_xy, first.parent_xy):
        assert sight0.line_of_sight(np.repeat(st[None], len(kids), 0), first.children_xy).all()



def test_parent_in_a_small_room_gets_out_with_the_children_closer():
    """A recorded state (willow_office over DDS with exact poses, the last of 266 scans; the
    map's 9 m x 13 m around the parent): the parent stands in a small cluttered room 2.5 m
    from the gap it came in by. No cell that both it and a station on the way out see lies
    1.5 m (1.3 m + the 0.2 m margin) from both, whatever the spread and the sight margin, and
    the campaign ended there at coverage 0.981. The last resort lets the children stand
    from 1.4 m (`ts_range_margin_last_m` 0.1) and gets it out."""
    from types import SimpleNamespace

    from cps_msgs_py.grid import GridMap
    from cps_planner.core.planner import PlannerParams
    from cps_planner.core.visibility import VisibilityParams
    from cps_planner.nodes.planners import build_planner, CHILD

    rec = np.load(Path(__file__).parent / 'data' / 'willow_small_room.npz')
    g = GridMap(data=rec['data'].astype(np.int8), resolution=0.1,
                origin_x=float(rec['origin'][0]), origin_y=float(rec['origin'][1]))
    p, kids, target = rec['parent'], rec['children'], rec['target']
    vis = VisibilityParams(min_range_m=1.5, max_range_m=29.8)
    off = CpsPlanner(PlannerParams(visibility=vis))
    state, reason, *_ = off.plan_team(off.analyze(g), p, kids, target[None])
    assert state == 'unreachable' and 'has an AND region' in reason, reason
    assert 'from the stations' not in reason
    # the child planner node's defaults: 1.3 m + 0.2 m, and 1.3 m + 0.1 m as the last resort
    ns = SimpleNamespace(**{q.name: q.default for q in CHILD})
    pl = build_planner(ns, child=True)
    assert pl.params.visibility.min_range_m == pytest.approx(1.5)
    assert pl.params.close_min_range_m == pytest.approx(1.4)
    state, reason, sub, tgt, rank, steps, paths, _ = pl.plan_team(pl.analyze(g), p, kids,
                                                                  target[None])
    assert state == 'planned', reason
    assert np.allclose(steps[-1].parent_xy, target) and paths
    for st in steps:
        for station in (st.from_xy, st.parent_xy):
            d = np.hypot(*(st.children_xy - station).T)
            assert (d >= 1.4 - 1e-6).all(), (st, d)
    first = steps[0]
    d = np.hypot(*(np.r_[first.children_xy - first.from_xy,
                         first.children_xy - first.parent_xy]).T)
    assert d.min() < 1.5                       # the closer children were what it needed
    # with the last resort off (margin_last >= margin) the node's planner has none
    ns.ts_range_margin_last_m = 0.2
    assert build_planner(ns, child=True).params.close_min_range_m == 0.0


def _room_behind_a_narrow_door():
    """A 4 m x 3 m room whose 0.7 m door (x 1.5-2.2, in the wall at y 3.0-3.1) the map draws
    as a scan over cell-edge walls does: a cell narrower on each side (5 cells) and the wall
    a cell thick on the room side; beyond it 1.6 m of corridor seen up to x = 6 m, unknown
    further east. Grid 12 m x 6 m at 0.1 m."""
    from cps_msgs_py.grid import GridMap

    d = np.full((60, 120), -1, np.int8)
    d[0:31, 0:42] = 100
    d[1:30, 1:41] = 0
    d[30, 15:22] = 0
    d[30, 15] = d[30, 21] = 100
    d[29, 1:15] = d[29, 22:41] = 100
    d[31:47, 0:60] = 0
    d[31:47, 0] = 100
    d[47, 0:60] = 100
    return GridMap(data=d, resolution=0.1)


def test_narrow_clearance_is_the_last_resort_through_a_door_drawn_narrow():
    from cps_planner.core.parent import PlanningError
    from cps_planner.core.paths import PathError
    from cps_planner.core.planner import PlannerParams

    g = _room_behind_a_narrow_door()
    parent, kids = (2.0, 1.5), np.array([[1.0, 1.0], [3.0, 1.0]])
    # 0.3 m needs 7 free cells: the room is all the parent can reach, and it is seen
    off = CpsPlanner(PlannerParams(narrow_radius_m=0.0)).plan(g, parent, kids)
    assert off.state == 'done'
    pl = CpsPlanner(PlannerParams(narrow_radius_m=0.25))
    cp = pl.plan(g, parent, kids)
    assert cp.state == 'planned', cp.reason
    assert cp.target_xy[1] > 3.1 and cp.parent.params.map.robot_radius_m == 0.25
    assert 'narrow_ms' in cp.stages_ms
    ref = analyze(g, replace_radius(pl, 0.25))
    for name, sp in cp.paths.items():
        assert sp.min_clearance_m >= 0.25 - 1e-9, name
        i, j = g.world_to_cell(sp.xy[:, 0], sp.xy[:, 1])
        assert ref.free[j, i].all(), name
    # as the two planner nodes do it: each its own CpsPlanner, the child half from the
    # configured analysis and the parent half's ranked candidates
    pp, ranked = CpsPlanner(PlannerParams(narrow_radius_m=0.25)).plan_parent(g, parent)
    child_node = CpsPlanner(PlannerParams(narrow_radius_m=0.25))
    state, _, _, target, _, steps, paths, _ = child_node.plan_team(
        child_node.analyze(g), pp.parent_xy, kids, ranked)
    assert state == 'planned' and np.allclose(target, cp.target_xy)
    assert np.allclose(steps[0].children_xy, cp.steps[0].children_xy)
    # the get_plan service: the configured clearance first, then the narrow one
    sp = child_node.safe_path(child_node.analyze(g), parent, cp.target_xy)
    assert sp.min_clearance_m >= 0.25 - 1e-9
    with pytest.raises(PathError):
        CpsPlanner(PlannerParams(narrow_radius_m=0.0)).safe_path(g, parent, cp.target_xy)
    # only while the parent's pose is known to narrow_max_sigma_m (0.05 m): the narrow
    # clearance leaves 0.05 m over the 0.2 m footprint
    cov = np.diag([0.01 ** 2, 0.01 ** 2, 1e-6, 1e-6])
    assert pl.plan(g, parent, kids, parent_cov=cov).state == 'planned'
    cov = np.diag([0.08 ** 2, 0.03 ** 2, 1e-6, 1e-6])
    assert pl.plan(g, parent, kids, parent_cov=cov).state == 'done'
    # a parent the narrow clearance left in the doorway is stuck with 0.3 m: it is planned
    # out with the narrow clearance whatever its sigma (stopping there could only fail)
    d = g.data.copy()
    d[31:47, 20:60] = 100                    # the corridor east of x = 2 m a wall now:
    d[31:36, 20:60] = 0                      # a 0.5 m passage at y 3.1-3.6 leads on
    d[31:47, 60:80] = 0                      # to a hall seen up to x = 8 m
    tight = g.copy(d)
    inside = (4.05, 3.35)
    with pytest.raises(PlanningError, match='stuck'):
        CpsPlanner(PlannerParams(narrow_radius_m=0.0)).plan(tight, inside, kids)
    cp = pl.plan(tight, inside, kids, parent_cov=cov)
    assert cp.state == 'planned', cp.reason
    fresh = CpsPlanner(PlannerParams(narrow_radius_m=0.25))
    state, reason = fresh.plan_team(fresh.analyze(tight), inside, kids, cp.stations_xy[-1:],
                                    parent_cov=cov)[:2]
    assert state == 'planned', reason


def replace_radius(planner, r):
    from dataclasses import replace

    return replace(planner.params.parent.map, robot_radius_m=r)


def test_a_trapped_parent_retreats_to_where_it_sees_every_child():
    """A recorded state (willow_office, in-process engine, 3 children, seed 1, the last of
    232 scans; 12 m x 20 m of its map round the parent): the parent stands in a room off a
    corridor, the children in the corridor. No station on the way to any candidate has an
    AND region with a valid placement of three children, and the campaign ended there at
    coverage 0.951. With `retreat_tries` the parent moves, the children staying, to the most
    open cell that sees them all, and from there a candidate is reachable."""
    from types import SimpleNamespace

    from cps_msgs_py.grid import GridMap
    from cps_planner.core.visibility import line_of_sight
    from cps_planner.nodes.planners import build_planner, CHILD

    rec = np.load(Path(__file__).parent / 'data' / 'willow_trapped.npz')
    g = GridMap(data=rec['data'].astype(np.int8), resolution=0.1,
                origin_x=float(rec['origin'][0]), origin_y=float(rec['origin'][1]))
    p, kids, ranked = rec['parent'], rec['children'], rec['ranked']
    ns = SimpleNamespace(**{q.name: q.default for q in CHILD})
    assert ns.retreat_tries > 0                      # on by default
    # (the closer children of the last tier get it out too, see the next test)
    ns.retreat_tries, ns.min_separation_last_m = 0, 0.0
    off = build_planner(ns, child=True)
    state, reason, *_ = off.plan_team(off.analyze(g), p, kids, ranked)
    assert state == 'unreachable' and 'at 0.0 m' in reason, reason
    ns.retreat_tries = 8
    pl = build_planner(ns, child=True)
    ana = pl.analyze(g)
    state, reason, sub, tgt, rank, steps, paths, stages = pl.plan_team(ana, p, kids, ranked)
    assert state == 'planned' and rank == -1 and stages['retreat'] == 1.0, reason
    (step,) = steps
    q = np.asarray(step.parent_xy)
    assert np.hypot(*(q - p)) >= pl.params.retreat_radius_m
    assert np.allclose(step.children_xy, kids)                 # the children stay
    assert set(paths) == {'parent'}
    assert line_of_sight(ana, np.repeat(q[None], len(kids), 0), kids).all()
    d = np.hypot(*(kids - q).T)
    assert (d >= pl.params.visibility.min_range_m - 1e-9).all()
    # asked again from the same state (a node plans on each input): the same retreat
    again = pl.plan_team(ana, p, kids, ranked)
    assert again[4] == -1 and np.allclose(again[5][0].parent_xy, q)
    # from where it retreated to, a candidate is reachable
    state2, reason2, _, _, rank2, *_ = pl.plan_team(ana, q, kids, ranked)
    assert state2 == 'planned' and rank2 >= 0, reason2
    # stuck again there (here: with only the candidates it could not reach): no second
    # retreat from a retreat's end, so a campaign cannot go back and forth
    moved = kids + np.array([0.0, 0.2])
    assert pl._retreat(ana, q, moved, None, None, None) is None


def test_the_last_tier_lets_three_children_stand_closer_to_each_other():
    """The same recorded state: with the children down to `min_separation_last_m` (0.6 m)
    apart, the first step out of the room has a placement, and some pair in it stands
    closer than `min_separation_m` (1 m) but none closer than 0.6 m."""
    from types import SimpleNamespace

    from cps_msgs_py.grid import GridMap
    from cps_planner.nodes.planners import build_planner, CHILD

    rec = np.load(Path(__file__).parent / 'data' / 'willow_trapped.npz')
    g = GridMap(data=rec['data'].astype(np.int8), resolution=0.1,
                origin_x=float(rec['origin'][0]), origin_y=float(rec['origin'][1]))
    p, kids, ranked = rec['parent'], rec['children'], rec['ranked']
    ns = SimpleNamespace(**{q.name: q.default for q in CHILD})
    ns.retreat_tries = 0
    assert ns.min_separation_last_m == pytest.approx(0.6) and ns.min_separation_m == 1.0
    pl = build_planner(ns, child=True)
    state, reason, sub, tgt, rank, steps, paths, _ = pl.plan_team(pl.analyze(g), p, kids,
                                                                  ranked)
    assert state == 'planned' and rank >= 0, reason
    sep = min(np.hypot(*(st.children_xy[a] - st.children_xy[b]))
              for st in steps for a in range(3) for b in range(a + 1, 3))
    assert 0.6 - 1e-6 <= sep < 1.0, sep
