"""Simulated team: path following, collisions, driver states, sim time."""
import math
import time

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_sim.robots import Robot, SimClock, SimParamError, Team

RES = 0.1


def room_grid(wall_x_m=None, size_m=20.0):
    """size x size m free room with a one-cell border; optional wall across x = wall_x_m
    (three cells thick, whole height)."""
    n = int(round(size_m / RES))
    d = np.zeros((n, n), dtype=np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    if wall_x_m is not None:
        i = int(wall_x_m / RES)
        d[:, i - 1:i + 2] = 100
    return GridMap(data=d, resolution=RES)


def team(grid, starts, **kw):
    names = ['parent'] + [f'child{k}' for k in range(1, len(starts))]
    flying = kw.pop('flying', ())
    robots = [Robot(nm, x, y, yaw, flying=nm in flying) for nm, (x, y, yaw) in
              zip(names, starts)]
    return Team(grid, robots, **kw)


FAR_CHILDREN = [(18.0, 18.0, 0.0), (18.0, 15.0, 0.0)]


def test_l_path_arrives_with_travel_distance():
    t = team(room_grid(), [(2.0, 2.0, 0.0)] + FAR_CHILDREN)
    p = t.parent
    p.follow([[2.0, 2.0], [8.0, 2.0], [8.0, 7.0]], goal_id='g1')
    assert p.state == 'moving'
    changed = t.step(3.0)                       # 3 m along the first leg, still moving
    assert changed == []
    assert p.x == pytest.approx(5.0) and p.y == pytest.approx(2.0)
    assert p.travel_m == pytest.approx(3.0)
    used = t.run_until_settled(dt_s=0.1)
    assert p.state == 'arrived' and p.goal_id == 'g1' and p.reason == ''
    assert (p.x, p.y) == pytest.approx((8.0, 7.0))
    assert p.travel_m == pytest.approx(11.0, abs=1e-9)
    assert p.yaw == pytest.approx(math.pi / 2)
    # 11 m at 1 m/s plus a 90 degree turn at 1 rad/s
    assert 3.0 + used == pytest.approx(11.0 + math.pi / 2, abs=0.11)
    assert t.travel_m() == {'parent': pytest.approx(11.0), 'child1': 0.0, 'child2': 0.0}
    assert [c.state for c in t.children] == ['idle', 'idle']


@pytest.mark.parametrize('cut', [0.0, 4e-10, 9e-10])
def test_where_a_robot_stops_does_not_depend_on_the_ticks(cut):
    """A drive cut so that one tick ends within 1e-9 m of a waypoint (or 1e-9 rad of the
    final heading) ends on it exactly, as an uncut drive does: the truth (and all that is
    measured of it) is the same however the wall clock ticks."""
    for final_yaw in (1.0, None):
        ends = []
        for steps in ([100.0], [6.0 - cut, 100.0], [6.0 - cut, 5.0 - cut, 100.0],
                      [0.7, 1.3, 2.9, 0.1, 100.0]):
            t = team(room_grid(), [(2.0, 2.0, 0.0)] + FAR_CHILDREN)
            p = t.parent
            p.follow([[2.0, 2.0], [8.3, 2.1], [8.1, 7.7]], goal_id='g', final_yaw=final_yaw)
            for dt in steps:
                t.step(dt)
            assert p.state == 'arrived'
            ends.append((p.x, p.y, p.yaw))
        assert ends[0][:2] == (8.1, 7.7)
        assert ends[0][2] == (1.0 if final_yaw else math.atan2(7.7 - 2.1, 8.1 - 8.3))
        assert all(e == ends[0] for e in ends)              # bit for bit


def test_final_yaw_and_status_values():
    t = team(room_grid(), [(2.0, 2.0, 0.0)] + FAR_CHILDREN)
    t.parent.follow([[4.0, 2.0]], goal_id='7', final_yaw=-math.pi / 2)
    changed = t.step(10.0)
    assert [s.name for s in changed] == ['parent']
    s = changed[0]
    assert s.state == 'arrived' and s.yaw_rad == pytest.approx(-math.pi / 2)
    assert s.values()['state'] == 'arrived' and s.values()['goal_id'] == '7'
    assert t.parent.rotation_rad == pytest.approx(math.pi / 2)


def test_path_through_wall_fails_with_reason():
    t = team(room_grid(wall_x_m=10.0), [(5.0, 5.0, 0.0)] + FAR_CHILDREN)
    p = t.parent
    p.follow([[15.0, 5.0]], goal_id='through')
    t.run_until_settled(dt_s=0.5)
    assert p.state == 'failed' and p.goal_id == 'through'
    assert 'parent' in p.reason and 'obstacle' in p.reason
    assert f'({p.x:.2f}, {p.y:.2f})' in p.reason
    wall_face = 9.9                              # occupied cells span x in [9.9, 10.2)
    tol = 0.5 * RES                              # the clearance field is exact to half a cell
    assert wall_face - 0.3 - 0.1 <= p.x <= wall_face - 0.3 + tol + 1e-9
    assert p.travel_m == pytest.approx(p.x - 5.0)
    # a failed robot stays put and accepts a new command
    t.step(1.0)
    assert p.state == 'failed'
    p.follow([[5.0, 5.0]])
    t.run_until_settled()
    assert p.state == 'arrived' and p.reason == ''


def test_leaving_the_map_fails():
    g = GridMap(data=np.zeros((50, 50), dtype=np.int8), resolution=RES)
    t = team(g, [(2.5, 2.5, 0.0), (1.0, 1.0, 0.0), (4.0, 4.0, 0.0)], robot_collisions=False)
    t.parent.follow([[2.5, 8.0]])
    t.run_until_settled()
    assert t.parent.state == 'failed' and 'leaves the map' in t.parent.reason
    assert t.parent.y < 5.0


@pytest.mark.parametrize('collide', [True, False])
def test_robot_robot_collision_optional(collide):
    starts = [(5.0, 5.0, 0.0), (10.0, 5.0, 0.0), (18.0, 18.0, 0.0)]
    t = team(room_grid(), starts, robot_collisions=collide)
    t.parent.follow([[15.0, 5.0]])
    t.run_until_settled()
    if collide:
        assert t.parent.state == 'failed' and 'child1' in t.parent.reason
        assert t.parent.x == pytest.approx(10.0 - 0.6, abs=0.06)
        assert t.parent.x <= 10.0 - 0.6 + 1e-9
    else:
        assert t.parent.state == 'arrived'


def test_flying_child_crosses_wall_and_keeps_marker_height():
    t = team(room_grid(wall_x_m=10.0), [(5.0, 5.0, 0.0), (5.0, 8.0, 0.0), (5.0, 12.0, 0.0)],
             flying=('child1',))
    c1, c2 = t.children
    c1.follow([[15.0, 8.0]])
    c2.follow([[15.0, 12.0]])
    t.run_until_settled()
    assert c1.state == 'arrived' and c2.state == 'failed'
    assert t.markers()[0] == pytest.approx((15.0, 8.0, c1.flight_height_m))
    assert t.markers()[1][2] == pytest.approx(0.6)


def test_start_too_close_may_back_off_but_not_approach():
    t = team(room_grid(wall_x_m=10.0), [(9.75, 5.0, 0.0)] + FAR_CHILDREN)  # 0.15 m off
    t.parent.follow([[9.8, 5.0]])
    t.run_until_settled()
    assert t.parent.state == 'failed'
    t.parent.follow([[7.0, 5.0]])
    t.run_until_settled()
    assert t.parent.state == 'arrived'


def test_spawn_places_children_apart_and_free():
    g = room_grid()
    t = Team.spawn(g, (10.0, 10.0), n_children=3, start_yaw=0.5, spacing_m=2.0)
    assert t.names == ['parent', 'child1', 'child2', 'child3']
    xy = np.array([[r.x, r.y] for r in t.robots])
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    assert (d[np.triu_indices(4, 1)] >= 0.7).all()
    assert d[0, 1:] == pytest.approx(2.0)
    # the first child is to the parent's left
    assert np.arctan2(*(xy[1] - xy[0])[::-1]) == pytest.approx(0.5 + math.pi / 2)
    with pytest.raises(SimParamError, match='n_children'):
        Team.spawn(g, (10.0, 10.0), n_children=1)
    with pytest.raises(SimParamError, match='start_xy'):
        Team.spawn(g, (0.05, 10.0))


def _sees(g, a, b) -> bool:
    s = np.linspace(0.0, 1.0, 200)[:, None]
    pts = np.asarray(a, float) + s * (np.asarray(b, float) - np.asarray(a, float))
    return bool((g.value_at(pts[:, 0], pts[:, 1]) == 0).all())


def test_spawn_puts_children_where_the_parent_sees_them():
    """Two parallel 1.6 m corridors behind a 0.2 m wall (as in an office or a maze): the
    parent's left on the 2 m ring lies in the other corridor, where the total station could
    not measure the child (a campaign failed at once: 'a child was never located'). The
    spots it sees come first; in a corridor with no room beside it, a wider ring."""
    d = np.full((60, 100), 100, np.int8)
    d[10:26, 10:90] = 0                               # corridor A: y 1.0-2.6
    d[28:44, 10:90] = 0                               # corridor B: y 2.8-4.4
    g = GridMap(data=d, resolution=0.1)
    t = Team.spawn(g, (5.0, 1.8), n_children=2, start_yaw=0.0, spacing_m=2.0)
    for c in t.children:
        assert 1.0 < c.y < 2.6 and _sees(g, (5.0, 1.8), (c.x, c.y)), (c.x, c.y)
    assert abs(t.children[0].x - 5.0) == pytest.approx(2.0)
    # a dead end: the corridor holds one spot 2 m away; the second child goes farther out
    # (2.5 m is too close to the first; 3 m)
    t = Team.spawn(g, (1.8, 1.8), n_children=2, start_yaw=0.0, spacing_m=2.0)
    r = sorted(np.hypot(c.x - 1.8, c.y - 1.8) for c in t.children)
    assert r[0] == pytest.approx(2.0) and r[1] == pytest.approx(3.0)
    assert all(_sees(g, (1.8, 1.8), (c.x, c.y)) for c in t.children)


def test_bad_inputs_name_the_field():
    t = team(room_grid(), [(2.0, 2.0, 0.0)] + FAR_CHILDREN)
    with pytest.raises(SimParamError, match='path_xy'):
        t.parent.follow([1.0, 2.0])
    with pytest.raises(SimParamError, match='path_xy'):
        t.parent.follow([[1.0, np.nan]])
    with pytest.raises(SimParamError, match='speed_mps'):
        Robot('r', 0, 0, speed_mps=0.0)
    with pytest.raises(SimParamError, match='robot name'):
        t.robot('nobody')
    with pytest.raises(SimParamError, match='robots'):
        Team(room_grid(), [Robot('parent', 1, 1), Robot('child1', 3, 3)])
    with pytest.raises(SimParamError, match='dt_s'):
        t.step(-1.0)


def test_sim_clock_runs_at_rate():
    clock = SimClock(rate=25.0, start_s=100.0)
    a = time.monotonic()
    s0 = clock.now_s()
    b = time.monotonic()
    x = 0.0
    while time.monotonic() - b < 0.05:          # busy work, not a sleep
        x += 1.0
    c = time.monotonic()
    s1 = clock.now_s()
    d = time.monotonic()
    assert 25.0 * (c - b) <= s1 - s0 <= 25.0 * (d - a)
    assert s0 >= 100.0 and clock.now_ns() >= int(s1 * 1e9)
    clock.pause()
    frozen = clock.now_s()
    assert clock.now_s() == frozen and not clock.running
    clock.advance(2.5)
    assert clock.now_s() == pytest.approx(frozen + 2.5)
    clock.set_rate(50.0)
    assert clock.now_s() == pytest.approx(frozen + 2.5) and clock.rate == 50.0
    clock.resume()
    assert clock.now_s() >= frozen + 2.5
    assert clock.wall_period_s(5.0) == pytest.approx(0.1)
    with pytest.raises(SimParamError, match='rate'):
        SimClock(rate=0.0)


def test_team_from_world_node_parameters():
    """The team world_node (and the fast engine) spawns from its parameter table: NaN start
    means the world's own start."""
    from types import SimpleNamespace

    from cps_sim.nodes.world_node import PARAMS

    grid = GridMap(data=np.zeros((100, 120), np.int8), resolution=0.1)
    p = SimpleNamespace(**{q.name: q.default for q in PARAMS})
    p.parent_name, p.child_names = 'boss', ['a', 'b', 'c']
    p.start_x = p.start_y = float('nan')
    team = Team.from_params(grid, p, (6.0, 5.0))
    assert team.names == ['boss', 'a', 'b', 'c']
    assert team.parent.pose[:2] == pytest.approx((6.0, 5.0))
    assert team.parent.radius_m == pytest.approx(p.robot_radius_m)
    p.start_x, p.start_y = 3.0, 4.0
    assert Team.from_params(grid, p, (6.0, 5.0)).parent.pose[:2] == pytest.approx((3.0, 4.0))
