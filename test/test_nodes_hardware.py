"""Hardware-side nodes as real processes over real DDS: world, total station, laser scanner."""
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import read_points
from cps_msgs_py.measurements import measurements_from_msg
from cps_msgs_py.pose import path_to_msg, pose_from_msg
from ros_util import Client, Nodes, ROOT, ros_domain

WORLD = str(ROOT / 'worlds' / 'default_campus.yaml')


def _values(msg):
    return {kv.key: kv.value for kv in msg.values}


@pytest.fixture(scope='module')
def hardware(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp('hw_logs')
    with ros_domain() as dom:
        nodes = Nodes(dom, log_dir)
        team = ['child1', 'child2']
        common = {'world_file': WORLD, 'use_sim_time': True, 'child_names': team}
        nodes.start('world_node', 'cps_sim.nodes.world_node',
                    {'world_file': WORLD, 'sim_rate': 50.0, 'child_names': team})
        nodes.start('total_station_node', 'cps_sim.nodes.total_station_node', common)
        nodes.start('laser_scanner_node', 'cps_sim.nodes.laser_scanner_node', common)
        client = Client(dom)
        try:
            yield nodes, client
        finally:
            client.close()
            nodes.stop_all(check=True)


def test_world_publishes_truth_and_moves_a_child(hardware):
    nodes, c = hardware
    for r in ('parent', 'child1', 'child2'):
        c.subscribe(f'/sim/{r}/true_pose', PoseStamped, qos.POSE)
        c.subscribe(f'/{r}/driver_status', DiagnosticStatus, qos.STATUS)
    m = c.wait_message('/sim/parent/true_pose', 30)
    p = pose_from_msg(m, expected_frame='map')
    assert (p.x_m, p.y_m) == pytest.approx((22.0, 30.0))
    ch = pose_from_msg(c.wait_message('/sim/child1/true_pose', 10))
    pub = c.publisher('/child1/cmd_path', Path, qos.COMMAND)
    c.wait_subscribers(pub)
    goal = np.array([[ch.x_m, ch.y_m], [ch.x_m, ch.y_m + 3.0]])
    msg = path_to_msg(goal, stamp=123_000_000_000)
    pub.publish(msg)
    st = c.wait_message('/child1/driver_status', 30,
                        pred=lambda m: _values(m).get('state') == 'arrived'
                        and _values(m).get('goal_id') == '123000000000')
    v = _values(st)
    assert float(v['travel_m']) == pytest.approx(3.0, abs=0.05)
    end = pose_from_msg(c.wait_message(
        '/sim/child1/true_pose', 10, pred=lambda m: abs(m.pose.position.y - (ch.y_m + 3)) < 1e-3))
    assert end.x_m == pytest.approx(ch.x_m, abs=1e-6)


def test_bad_path_is_rejected_and_world_keeps_running(hardware):
    nodes, c = hardware
    c.subscribe('/child2/driver_status', DiagnosticStatus, qos.STATUS)
    pub = c.publisher('/child2/cmd_path', Path, qos.COMMAND)
    c.wait_subscribers(pub)
    bad = path_to_msg(np.array([[1.0, 1.0], [2.0, 2.0]]), frame_id='odom', stamp=7)
    pub.publish(bad)
    st = c.wait_message('/child2/driver_status', 20,
                        pred=lambda m: _values(m).get('goal_id') == '7')
    assert _values(st)['state'] == 'failed'
    assert 'frame' in _values(st)['reason']
    assert nodes.procs[0].alive()
    assert 'rejected cmd_path' in nodes.procs[0].log_text()


def test_total_station_measures_children(hardware):
    nodes, c = hardware
    c.subscribe('/parent/total_station/points', PointCloud2, qos.MEASUREMENT)
    res = c.call_until(Trigger, '/parent/total_station/measure_points')
    assert res.success, res.message
    msg = c.wait_message('/parent/total_station/points', 10)
    assert msg.header.frame_id == 'parent/total_station'
    m = measurements_from_msg(msg)
    assert sorted(m['target'].tolist()) == [0, 1]
    assert np.all((m['range'] > 1.3) & (m['range'] < 10))


def test_laser_scan_published(hardware):
    nodes, c = hardware
    c.subscribe('/parent/laser/points', PointCloud2, qos.SCAN)
    res = c.call_until(Trigger, '/parent/laser/trigger')
    assert res.success, res.message
    msg = c.wait_message('/parent/laser/points', 20)
    pts = read_points(msg)
    assert msg.header.frame_id == 'parent/laser'
    assert pts.shape[0] > 50_000
    r = np.sqrt(pts['x'].astype(float) ** 2 + pts['y'] ** 2 + pts['z'] ** 2)
    assert r.max() <= 20.1


def test_emulators_reject_bad_truth_and_keep_working(hardware):
    """A NaN truth pose (as a broken simulator might send) is logged by name and ignored."""
    nodes, c = hardware
    pub = c.publisher('/sim/parent/true_pose', PoseStamped, qos.POSE)
    c.wait_subscribers(pub, n=2)
    bad = PoseStamped()
    bad.header.frame_id = 'map'
    bad.pose.position.x = float('nan')
    bad.pose.orientation.w = 1.0
    ts, laser = nodes.procs[1], nodes.procs[2]
    from ros_util import wait_for
    # The world republishes the parent's truth every status period and a POSE reader keeps one
    # sample: a node busy (a scan) when the NaN arrives may find the world's next pose in its
    # queue instead, so the NaN is sent again until both nodes have taken and rejected it.
    last = [0.0]

    def rejected():
        if time.monotonic() - last[0] > 0.5:
            pub.publish(bad)
            last[0] = time.monotonic()
        return ('true pose of parent rejected' in ts.log_text()
                and 'true pose of parent rejected' in laser.log_text())
    wait_for(rejected, 15, 'NaN truth logged')
    assert ts.alive() and laser.alive()
    assert c.call(Trigger, '/parent/laser/trigger').success


def test_emulators_refuse_to_stamp_before_the_clock(tmp_path):
    """With use_sim_time and no /clock yet their clock reads 0: a scan or an epoch stamped 0
    could never be paired with a pose (the mapper would hold it for ever), so the laser and
    the total station refuse, by name, until the first /clock arrives."""
    from rosgraph_msgs.msg import Clock

    from ros_util import wait_for

    with ros_domain() as dom:
        nodes = Nodes(dom, tmp_path / 'logs')
        common = {'world_file': WORLD, 'use_sim_time': True,
                  'child_names': ['child1', 'child2']}
        nodes.start('total_station_node', 'cps_sim.nodes.total_station_node', common)
        nodes.start('laser_scanner_node', 'cps_sim.nodes.laser_scanner_node', common)
        c = Client(dom)
        try:
            pubs = {}
            for r, (x, y) in {'parent': (22.0, 30.0), 'child1': (24.0, 30.0),
                              'child2': (22.0, 32.0)}.items():
                pubs[r] = c.publisher(f'/sim/{r}/true_pose', PoseStamped, qos.POSE)
                m = PoseStamped()
                m.header.frame_id = 'map'
                m.pose.position.x, m.pose.position.y = x, y
                m.pose.orientation.w = 1.0
                pubs[r].publish(m)                          # latched: no world_node here
            for srv in ('/parent/laser/trigger', '/parent/total_station/measure_points'):
                res = wait_for(lambda: (lambda r: r if 'no clock yet' in r.message else None)(
                    c.call(Trigger, srv)), 30, f'{srv} refusing for the clock')
                assert not res.success and 'use_sim_time' in res.message
            clock = c.publisher('/clock', Clock, qos.CLOCK)
            msg = Clock()
            msg.clock.sec = 5

            def scans():
                clock.publish(msg)
                return c.call(Trigger, '/parent/laser/trigger').success
            wait_for(scans, 30, 'a scan once /clock arrived')
            assert 'scan refused: no clock yet' in nodes.procs[1].log_text()
        finally:
            c.close()
            nodes.stop_all(check=True)


def test_coordinator_rejects_bad_poses(tmp_path):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from cps_msgs_py.pose import pose_to_msg
    from ros_util import wait_for
    with ros_domain() as dom:
        nodes = Nodes(dom, tmp_path)
        coord = nodes.start('coordinator_node', 'cps_planner.nodes.coordinator_node')
        c = Client(dom)
        try:
            c.subscribe('/cps/state', DiagnosticStatus, qos.STATUS)
            c.wait_message('/cps/state', 30)
            pub = c.publisher('/parent/pose', PoseWithCovarianceStamped, qos.POSE)
            c.wait_subscribers(pub)
            nan = pose_to_msg(1.0, 2.0, 0.0, 0.0, None, 'map', 1)
            nan.pose.pose.position.x = float('nan')
            pub.publish(nan)   # POSE keeps one message: wait for each before the next
            wait_for(lambda: 'pose of parent rejected' in coord.log_text(), 15, 'NaN logged')
            pub.publish(pose_to_msg(1.0, 2.0, 0.0, 0.0, None, 'odom', 2))
            wait_for(lambda: coord.log_text().count('pose of parent rejected') >= 2, 15,
                     'NaN pose and wrong frame logged')
            assert coord.alive()
        finally:
            c.close()
            nodes.stop_all(check=True)
