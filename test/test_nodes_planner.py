"""planner_node alone over real DDS: fed a map and poses by the test, it publishes a parent
target and child targets that agree with the core's answer; bad input is rejected by name."""
import math
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid, Path
from nav_msgs.srv import GetPlan
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from cps_msgs_py import qos
from cps_msgs_py.grid import from_msg, to_msg
from cps_msgs_py.pose import path_from_msg, pose_from_msg, pose_stamped, pose_to_msg
from cps_planner.fast_campaign import build_cps_planner
from cps_planner.nodes.planners import CHILD, PARENT
from cps_sim.world import load_world
from ros_util import Client, Nodes, ROOT, ros_domain, wait_for

sys.path.insert(0, str(ROOT / 'test'))
from planning_maps import reveal  # noqa: E402

WORLD = ROOT / 'worlds' / 'default_campus.yaml'
KIDS = np.array([[22.0, 32.0], [22.0, 28.0]])
MAP_STAMP = 5_000_000_000


def _vals(m):
    return {kv.key: kv.value for kv in m.values}


@pytest.fixture(scope='module')
def planner(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('planner')
    world = load_world(str(WORLD))
    grid = reveal(world.grid, world.start_xy, 20.0)
    grid.stamp_ns = MAP_STAMP
    with ros_domain() as dom:
        nodes = Nodes(dom, tmp)
        proc = nodes.start('planner_node', 'cps_planner.nodes.planner_node',
                           params_files=[ROOT / 'config' / 'cps.yaml'],
                           params={'use_sim_time': False,
                                   'child_names': ['child1', 'child2']})
        c = Client(dom)
        for t, cls, q in (('/planner/parent_target', PoseStamped, qos.PLAN),
                          ('/planner/subgoals', Path, qos.PLAN),
                          ('/planner/child1/target', PoseStamped, qos.PLAN),
                          ('/planner/child2/target', PoseStamped, qos.PLAN),
                          ('/planner/child1/targets', Path, qos.PLAN),
                          ('/planner/parent/path', Path, qos.PLAN),
                          ('/planner/status', DiagnosticStatus, qos.STATUS),
                          ('/planner/timings', DiagnosticArray, qos.STATUS),
                          ('/planner/candidates', MarkerArray, qos.MARKERS)):
            c.subscribe(t, cls, q)
        map_pub = c.publisher('/map', OccupancyGrid, qos.MAP)
        pose_pubs = {r: c.publisher(f'/{r}/pose', PoseWithCovarianceStamped, qos.POSE)
                     for r in ('parent', 'child1', 'child2')}
        pose_pubs['parent'].publish(pose_to_msg(*world.start_xy, 0.0, 0.0, None, 'map', 1))
        for k, r in enumerate(('child1', 'child2')):
            pose_pubs[r].publish(pose_to_msg(*KIDS[k], 0.0, 0.0, None, 'map', 1))
        map_pub.publish(to_msg(grid))
        try:
            yield nodes, c, proc, grid, world, map_pub, pose_pubs
        finally:
            c.close()
            nodes.stop_all(check=True)


def _pose_array(xys, frame='map', stamp_ns=0):
    """A PoseArray of the points `xys` (x, y) in `frame`."""
    from geometry_msgs.msg import Pose, PoseArray
    from cps_msgs_py.pose import ns_to_stamp

    msg = PoseArray()
    msg.header.frame_id = frame
    msg.header.stamp = ns_to_stamp(stamp_ns)
    for x, y in xys:
        q = Pose()
        q.position.x, q.position.y, q.orientation.w = float(x), float(y), 1.0
        msg.poses.append(q)
    return msg


def _core_planner():
    """The core planner as planner_node builds it from config/cps.yaml (its defaults)."""
    from types import SimpleNamespace

    def ns(table):
        return SimpleNamespace(**{p.name.replace('.', '_'): p.default for p in table})
    return build_cps_planner(ns(PARENT), ns(CHILD))


def test_plan_agrees_with_core(planner):
    nodes, c, proc, grid, world, *_ = planner
    st = c.wait_message('/planner/status', 60, pred=lambda m: _vals(m)['state'] == 'planned')
    v = _vals(st)
    assert int(v['map_stamp_ns']) == MAP_STAMP
    # the grid as the node receives it: serialised, the OccupancyGrid's resolution is float32
    from rclpy.serialization import deserialize_message, serialize_message
    wire = deserialize_message(serialize_message(to_msg(grid)), OccupancyGrid)
    core = _core_planner().plan(from_msg(wire), world.start_xy, KIDS)
    assert core.state == 'planned'
    tgt = pose_from_msg(c.wait_message('/planner/parent_target', 10))
    best = core.parent.target_xy
    assert (tgt.x_m, tgt.y_m) == pytest.approx(best, abs=1e-6)
    sub = path_from_msg(c.wait_message('/planner/subgoals', 10))
    assert sub[-1, :2] == pytest.approx(core.target_xy, abs=1e-6)
    assert len(sub) == len(core.steps)
    for k, name in enumerate(('child1', 'child2')):
        t = pose_from_msg(c.wait_message(f'/planner/{name}/target', 10))
        assert (t.x_m, t.y_m) == pytest.approx(tuple(core.steps[0].children_xy[k]), abs=1e-6)
    path = path_from_msg(c.wait_message('/planner/parent/path', 10))
    assert path[0, :2] == pytest.approx(world.start_xy, abs=1e-6)
    assert path[-1, :2] == pytest.approx(core.steps[0].parent_xy, abs=1e-6)
    timing = c.wait_message('/planner/timings', 10)
    assert any(kv.key == 'total_ms' for s in timing.status for kv in s.values)
    assert c.wait_message('/planner/candidates', 10).markers


def test_get_plan_and_replan(planner):
    nodes, c, proc, grid, world, *_ = planner
    req = GetPlan.Request()
    req.start = pose_stamped(*world.start_xy, 0.0, 0.0, 'map', 0)
    req.goal = pose_stamped(world.start_xy[0] + 8.0, world.start_xy[1], 0.0, 0.0, 'map', 0)
    res = c.call(GetPlan, '/planner/get_plan', req)
    xy = path_from_msg(res.plan)
    assert len(xy) >= 2 and xy[-1, 0] == pytest.approx(world.start_xy[0] + 8.0, abs=1e-6)
    n = len(c.messages('/planner/status'))
    assert c.call(Trigger, '/planner/replan').success
    c.wait_message('/planner/status', 30, count=n + 1)
    # an unreachable goal (inside a building) gives an empty plan and a logged reason
    req.goal = pose_stamped(10.0, 45.0, 0.0, 0.0, 'map', 0)
    assert len(c.call(GetPlan, '/planner/get_plan', req).plan.poses) == 0
    wait_for(lambda: 'no safe path' in proc.log_text(), 10, 'unreachable goal logged')


def test_bad_inputs_are_rejected_and_node_keeps_planning(planner):
    nodes, c, proc, grid, world, map_pub, pose_pubs = planner
    bad = to_msg(grid)
    bad.data = bad.data[:-7]
    map_pub.publish(bad)
    wait_for(lambda: 'map rejected' in proc.log_text() and "'data'" in proc.log_text(), 15,
             'wrong data length logged')
    framed = to_msg(grid)
    framed.header.frame_id = 'odom'
    map_pub.publish(framed)
    wait_for(lambda: "'odom'" in proc.log_text(), 15, 'wrong map frame logged')
    nan = pose_to_msg(1.0, 2.0, 0.0, 0.0, None, 'map', 2)
    nan.pose.pose.position.y = float('nan')
    pose_pubs['child1'].publish(nan)
    wait_for(lambda: 'pose of child1 rejected' in proc.log_text(), 15, 'NaN pose logged')
    odom = pose_to_msg(1.0, 2.0, 0.0, 0.0, None, 'odom', 3)
    pose_pubs['parent'].publish(odom)
    wait_for(lambda: 'pose of parent rejected' in proc.log_text(), 15, 'wrong frame logged')
    assert proc.alive()
    # the last good map is still planned on
    n = len(c.messages('/planner/status'))
    assert c.call(Trigger, '/planner/replan').success
    st = c.wait_message('/planner/status', 30, count=n + 1)
    assert _vals(st)['state'] == 'planned'


def test_scanned_stations_are_not_chosen_again(planner):
    """The mapper's /mapper/scan_poses: a station scanned before is no target; bad arrays
    are rejected by name and the last good one is kept."""
    nodes, c, proc, grid, world, *_ = planner
    from geometry_msgs.msg import PoseArray
    first = pose_from_msg(c.wait_message('/planner/parent_target', 10))
    pub = c.publisher('/mapper/scan_poses', PoseArray, qos.MAP)
    c.wait_subscribers(pub)
    poses = _pose_array
    scanned = [world.start_xy, (first.x_m, first.y_m)]
    pub.publish(poses(scanned))
    wait_for(lambda: 'scan poses: 2 station(s)' in proc.log_text(), 15, 'scan poses taken')
    n = len(c.messages('/planner/parent_target'))
    assert c.call(Trigger, '/planner/replan').success
    tgt = pose_from_msg(c.wait_message('/planner/parent_target', 30, count=n + 1))
    assert math.hypot(tgt.x_m - first.x_m, tgt.y_m - first.y_m) > 0.5
    from rclpy.serialization import deserialize_message, serialize_message
    wire = from_msg(deserialize_message(serialize_message(to_msg(grid)), OccupancyGrid))
    pp, _ = _core_planner().plan_parent(wire, world.start_xy, np.array(scanned))
    assert (tgt.x_m, tgt.y_m) == pytest.approx(pp.target_xy, abs=1e-6)
    pub.publish(poses([(1.0, float('nan'))]))
    wait_for(lambda: 'poses[0].position' in proc.log_text(), 15, 'NaN scan pose logged')
    pub.publish(poses([(1.0, 2.0)], frame='odom'))
    wait_for(lambda: "scan poses rejected: header.frame_id 'odom'" in proc.log_text(), 15,
             'wrong frame logged')
    n = len(c.messages('/planner/parent_target'))
    assert c.call(Trigger, '/planner/replan').success
    again = pose_from_msg(c.wait_message('/planner/parent_target', 30, count=n + 1))
    assert (again.x_m, again.y_m) == pytest.approx((tgt.x_m, tgt.y_m), abs=1e-6)
    assert proc.alive()


def test_a_map_newer_than_its_scan_poses_waits_for_them(planner):
    """The mapper sends /mapper/scan_poses and /map for each merged scan, stamped alike, and
    DDS may deliver the map first: a plan on it then knew one station fewer and could pick
    the station just scanned again (a maze campaign over DDS did, the in-process engine did
    not). Poses stamped before the map make the planner wait; those of the map release it."""
    nodes, c, proc, grid, world, *_ = planner
    from geometry_msgs.msg import PoseArray
    first = pose_from_msg(c.wait_message('/planner/parent_target', 10))
    pub = c.publisher('/mapper/scan_poses', PoseArray, qos.MAP)
    c.wait_subscribers(pub)
    scanned = [world.start_xy, (first.x_m, first.y_m)]
    pub.publish(_pose_array(scanned[:1], stamp_ns=MAP_STAMP - 1))
    wait_for(lambda: 'scan poses: 1 station(s)' in proc.log_text(), 15, 'older poses taken')
    n = len(c.messages('/planner/parent_target'))
    res = c.call(Trigger, '/planner/replan')
    assert res.success and 'waiting for them' in res.message, res.message
    assert 'parent plan deferred' in proc.log_text()
    time.sleep(1.0)
    assert len(c.messages('/planner/parent_target')) == n     # nothing planned meanwhile
    pub.publish(_pose_array(scanned, stamp_ns=MAP_STAMP))
    tgt = pose_from_msg(c.wait_message('/planner/parent_target', 30, count=n + 1))
    assert math.hypot(tgt.x_m - first.x_m, tgt.y_m - first.y_m) > 0.5
    pub.publish(_pose_array([]))          # stamp 0: not tied to a map (the other tests)
    wait_for(lambda: 'scan poses: 0 station(s)' in proc.log_text(), 15, 'poses cleared')


def test_blocked_sight_lines_move_the_children(planner):
    """The coordinator's /cps/blocked_sight: a child the total station did not see from a
    station is not placed there again (as the core with the same lines); malformed arrays
    are rejected by name and the last good one is kept."""
    nodes, c, proc, grid, world, *_ = planner
    from geometry_msgs.msg import PoseArray
    from cps_planner.core.visibility import blocked_by_lines
    poses = _pose_array

    def replan():
        n = {k: len(c.messages(f'/planner/{k}/target')) for k in ('child1', 'child2')}
        assert c.call(Trigger, '/planner/replan').success
        return np.array([[(m := pose_from_msg(c.wait_message(f'/planner/{k}/target', 30,
                                                                count=n[k] + 1))).x_m, m.y_m]
                         for k in ('child1', 'child2')])
    scan_pub = c.publisher('/mapper/scan_poses', PoseArray, qos.MAP)
    pub = c.publisher('/cps/blocked_sight', PoseArray, qos.MAP)
    c.wait_subscribers(scan_pub)
    c.wait_subscribers(pub)
    scan_pub.publish(poses([]))
    wait_for(lambda: 'scan poses: 0 station(s)' in proc.log_text(), 15, 'scan poses cleared')
    first = replan()
    line = np.array([[world.start_xy, first[0]]])
    pub.publish(poses(line.reshape(-1, 2)))
    wait_for(lambda: 'blocked sight lines: 1;' in proc.log_text(), 15, 'blocked lines taken')
    kids = replan()
    assert not blocked_by_lines(kids, np.asarray(world.start_xy), np.asarray(world.start_xy),
                                line, 0.5).any()
    assert np.hypot(*(kids[0] - first[0])) > 0.5
    from rclpy.serialization import deserialize_message, serialize_message
    wire = from_msg(deserialize_message(serialize_message(to_msg(grid)), OccupancyGrid))
    core = _core_planner().plan(wire, world.start_xy, KIDS, blocked_lines=line)
    assert kids == pytest.approx(core.steps[0].children_xy, abs=1e-6)
    for bad, text in ((poses([*line.reshape(-1, 2), (1.0, 1.0)]), '3 poses, expected pairs'),
                      (poses([(1.0, float('nan')), (2.0, 2.0)]), 'poses[0]'),
                      (poses(line.reshape(-1, 2), frame='odom'), "header.frame_id 'odom'")):
        pub.publish(bad)
        wait_for(lambda: 'blocked sight lines rejected' in proc.log_text() and
                 text in proc.log_text(), 15, text)
    assert replan() == pytest.approx(kids, abs=1e-6)
    assert proc.alive()
