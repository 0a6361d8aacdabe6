"""mapper_node as a real process: scans from the emulated scanner at a published estimate become
the map; a path a robot drove to its end is kept as traversed space; bad clouds, poses and
paths are rejected by name; a SIGKILLed mapper resumes from disk (scans and traversed paths)."""
import math
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid, Path
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import create_cloud
from cps_msgs_py.grid import from_msg
from cps_msgs_py.pose import path_to_msg, pose_to_msg
from ros_util import Client, Nodes, ROOT, ros_domain, wait_for

WORLD = str(ROOT / 'worlds' / 'default_campus.yaml')


def _scans(msg, key='scans'):
    return int({kv.key: kv.value for kv in msg.values}[key])


@pytest.fixture(scope='module')
def mapper(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('mapper')
    with ros_domain() as dom:
        nodes = Nodes(dom, tmp / 'logs')
        nodes.start('world_node', 'cps_sim.nodes.world_node',
                    {'world_file': WORLD, 'sim_rate': 50.0, 'child_names': ['child1', 'child2']})
        nodes.start('laser_scanner_node', 'cps_sim.nodes.laser_scanner_node',
                    {'world_file': WORLD, 'use_sim_time': True})
        m = nodes.start('mapper_node', 'cps_planner.nodes.mapper_node',
                        {'out_dir': str(tmp / 'run'), 'use_sim_time': True,
                         'origin_x': -2.0, 'origin_y': -2.0, 'width': 840, 'height': 640,
                         # child3: a driver only the test plays (world_node has two)
                         'child_names': ['child1', 'child2', 'child3'],
                         'driver_wait_s': 6.0})
        c = Client(dom)
        c.subscribe('/map', OccupancyGrid, qos.MAP)
        c.subscribe('/mapper/status', DiagnosticStatus, qos.STATUS)
        c.subscribe('/mapper/scan_poses', PoseArray, qos.MAP)
        pose_pub = c.publisher('/parent/pose', PoseWithCovarianceStamped, qos.POSE)
        try:
            yield nodes, c, m, pose_pub, tmp
        finally:
            c.close()
            nodes.stop_all(check=True)


def test_scan_becomes_map_at_the_estimate(mapper):
    nodes, c, m, pose_pub, tmp = mapper
    pose_pub.publish(pose_to_msg(22.0, 30.0, 0.0, 0.0, np.eye(6) * 1e-6, 'map', 1))
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    st = c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == 1)
    g = from_msg(c.wait_message(
        '/map', 10, pred=lambda g: g.header.stamp.sec + g.header.stamp.nanosec > 0))
    assert (g.width, g.height) == (840, 640)
    # the start is free, the L-building's south wall (y = 36 m) 6 m north is occupied
    assert g.value_at(22.0, 30.0) == 0
    col = g.value_at(np.full(12, 22.0), 35.5 + np.arange(12) * 0.1)
    assert (col >= 65).any()
    assert len(list((tmp / 'run' / 'scans').glob('*.pcd'))) == 1
    assert st.values
    # the scan's laser pose, for the planner (no target again where a scan was taken)
    poses = c.wait_message('/mapper/scan_poses', 10, pred=lambda m: len(m.poses) == 1)
    assert poses.header.frame_id == 'map'
    q = poses.poses[0].position
    assert (q.x, q.y, q.z) == pytest.approx((22.0, 30.0, 1.0), abs=1e-9)


def test_driven_path_kept_as_traversed_space(mapper):
    """world_node drives child1 along a commanded path; on its 'arrived' the mapper marks
    the cells within 0.4 m of the path (on disk first), shown in the next scan's map."""
    nodes, c, m, pose_pub, tmp = mapper
    c.subscribe('/child1/driver_status', DiagnosticStatus, qos.STATUS)
    c.subscribe('/sim/child1/true_pose', PoseStamped, qos.POSE)
    c.wait_message('/child1/driver_status', 20)
    at = c.wait_message('/sim/child1/true_pose', 20).pose.position
    x0, y0 = at.x, at.y
    pub = c.publisher('/child1/cmd_path', Path, qos.COMMAND)
    c.wait_subscribers(pub, 2)                    # world_node and mapper_node
    xy = np.array([[x0, y0], [x0, y0 - 1.5], [x0 + 1.5, y0 - 1.5]])
    pub.publish(path_to_msg(xy, 'map', stamp=7_000_000_000))
    wait_for(lambda: 'child1 arrived (goal 7000000000)' in m.log_text(), 30, 'arrival kept')
    line = [ln for ln in m.log_text().splitlines() if 'child1 arrived' in ln][-1]
    cells = int(line.split(' cells within')[0].rsplit(' ', 1)[-1])
    # 3 m of path 0.8 m wide plus the end caps, in 0.1 m cells
    assert 250 <= cells <= 330
    assert len(list((tmp / 'run' / 'traversed').glob('path_*.json'))) == 1
    # the driver keeps republishing 'arrived': the path is kept once
    n = len(c.messages('/child1/driver_status'))
    c.wait_message('/child1/driver_status', 10, count=n + 2)
    assert m.log_text().count('child1 arrived') == 1
    # a path with a NaN pose is refused by name (world_node refuses it too)
    bad = path_to_msg(xy, 'map', stamp=8_000_000_000)
    bad.poses[1].pose.position.y = math.nan
    pub.publish(bad)
    wait_for(lambda: 'not kept as traversed space' in m.log_text(), 15, 'bad path logged')
    assert 'poses[1].pose.position.y' in m.log_text()
    n_maps = len(c.messages('/map'))
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    st = c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == 2)
    assert _scans(st, 'traversed_paths') == 1
    g = from_msg(c.wait_message('/map', 10, count=n_maps + 1))
    assert (g.value_at(np.full(10, x0), y0 - np.linspace(0.1, 1.4, 10)) == 0).all()
    assert m.alive()


def test_bad_clouds_and_poses_rejected(mapper):
    nodes, c, m, pose_pub, tmp = mapper
    pub = c.publisher('/parent/laser/points', PointCloud2, qos.SCAN)
    c.wait_subscribers(pub)
    pub.publish(create_cloud(np.zeros((5, 3), np.float32), 'parent/base_link', stamp=11))
    wait_for(lambda: 'frame_id' in m.log_text(), 15, 'wrong frame logged')
    noxyz = create_cloud(np.zeros((5, 2), np.float32), 'parent/laser', stamp=12,
                         fields=['a', 'b'])
    pub.publish(noxyz)
    wait_for(lambda: m.log_text().count('rejected') >= 2, 15, 'cloud without x/y/z logged')
    pub.publish(create_cloud(np.zeros((5, 3), np.float32), 'parent/laser', stamp=0))
    wait_for(lambda: 'header.stamp is 0' in m.log_text(), 15, 'scan stamped 0 logged')
    bad = pose_to_msg(22.0, 30.0, 0.0, 0.0, None, 'map', 5)
    bad.pose.pose.position.x = math.nan
    pose_pub.publish(bad)
    wait_for(lambda: 'parent pose rejected' in m.log_text(), 15, 'NaN pose logged')
    assert m.alive()
    assert _scans(c.messages('/mapper/status')[-1]) == 2


def test_killed_mapper_resumes_every_scan(mapper):
    nodes, c, m, pose_pub, tmp = mapper
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == 3)
    n = len(c.messages('/mapper/status'))
    m.signal(signal.SIGKILL)
    wait_for(lambda: not m.alive(), 10, 'mapper killed')
    m.stop()
    m.start()
    wait_for(lambda: 'resumed with 3 scans' in m.log_text(), 60, 'resume from disk')
    c.wait_message('/mapper/status', 30, count=n + 1)
    last = c.messages('/mapper/status')[-1]
    assert _scans(last) == 3                                  # replayed scans kept once
    assert _scans(last, 'traversed_paths') == 1               # and the traversed path
    assert c.call(Trigger, '/mapper/save').success
    assert (tmp / 'run' / 'model.ply').stat().st_size > 1000
    assert (tmp / 'run' / 'map.yaml').exists()


def _driver_status(goal_id: int, state: str) -> DiagnosticStatus:
    from diagnostic_msgs.msg import KeyValue

    msg = DiagnosticStatus(name='child3', hardware_id='test/child3', message=state)
    msg.values = [KeyValue(key='state', value=state), KeyValue(key='goal_id', value=str(goal_id))]
    return msg


def test_scan_waits_for_the_drivers_of_earlier_goals(mapper):
    """A scan stamped after a commanded goal waits until that goal's driver reports its end,
    so the goal's traversed path is in the map before the scan, whichever topic DDS delivers
    first (the map, and every plan on it, is the same in every run). A scan that has waited
    driver_wait_s for a driver that never reports goes in, with a warning."""
    nodes, c, m, pose_pub, tmp = mapper
    path_pub = c.publisher('/child3/cmd_path', Path, qos.COMMAND)
    st_pub = c.publisher('/child3/driver_status', DiagnosticStatus, qos.STATUS)
    c.wait_subscribers(path_pub)
    c.wait_subscribers(st_pub)
    # the restarted mapper holds no estimate (the topic's last one was the rejected NaN pose)
    pose_pub.publish(pose_to_msg(22.0, 30.0, 0.0, 0.0, np.eye(6) * 1e-6, 'map', 1))
    scans = _scans(c.messages('/mapper/status')[-1])
    xy = np.array([[9.0, 10.0], [12.0, 10.0]])
    path_pub.publish(path_to_msg(xy, 'map', stamp=9_000_000_000))
    wait_for(lambda: 'child3: goal 9000000000 commanded' in m.log_text(), 15, 'goal seen')
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    wait_for(lambda: "goals [('child3', 9000000000)]" in m.log_text(), 30, 'scan held')
    time.sleep(1.0)                                          # well inside driver_wait_s (6 s)
    assert f'scan {scans + 1} merged' not in m.log_text()
    st_pub.publish(_driver_status(9_000_000_000, 'arrived'))
    c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == scans + 1)
    log = m.log_text()
    assert log.index('child3 arrived (goal 9000000000)') < log.index(f'scan {scans + 1} merged')
    # the merged map goes out on /map after the status (DDS may deliver it later): wait for
    # the one with the goal's traversed cells free
    on_path = (np.linspace(9.0, 12.0, 7), np.full(7, 10.0))
    c.wait_message('/map', 30, pred=lambda msg: (from_msg(msg).value_at(*on_path) == 0).all())
    # a goal whose driver never reports: the scan goes in after driver_wait_s (6 s here)
    path_pub.publish(path_to_msg(xy, 'map', stamp=10_000_000_000))
    wait_for(lambda: 'child3: goal 10000000000 commanded' in m.log_text(), 15, 'goal seen')
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == scans + 2)
    assert 'no final driver status for goal 10000000000 within 6.0 s' in m.log_text()
    assert m.alive()
