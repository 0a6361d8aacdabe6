"""mapper_node as a real process: scans from the emulated scanner at a published estimate become
the map; bad clouds and poses are rejected by name; a SIGKILLed mapper resumes from disk."""
import math
import signal

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import create_cloud
from cps_msgs_py.grid import from_msg
from cps_msgs_py.pose import pose_to_msg
from ros_util import Client, Nodes, ROOT, ros_domain, wait_for

WORLD = str(ROOT / 'worlds' / 'default_campus.yaml')


def _scans(msg):
    return int({kv.key: kv.value for kv in msg.values}['scans'])


@pytest.fixture(scope='module')
def mapper(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('mapper')
    with ros_domain() as dom:
        nodes = Nodes(dom, tmp / 'logs')
        nodes.start('world_node', 'cps_sim.nodes.world_node',
                    {'world_file': WORLD, 'sim_rate': 50.0})
        nodes.start('laser_scanner_node', 'cps_sim.nodes.laser_scanner_node',
                    {'world_file': WORLD, 'use_sim_time': True})
        m = nodes.start('mapper_node', 'cps_planner.nodes.mapper_node',
                        {'out_dir': str(tmp / 'run'), 'use_sim_time': True,
                         'origin_x': -2.0, 'origin_y': -2.0, 'width': 840, 'height': 640})
        c = Client(dom)
        c.subscribe('/map', OccupancyGrid, qos.MAP)
        c.subscribe('/mapper/status', DiagnosticStatus, qos.STATUS)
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
    bad = pose_to_msg(22.0, 30.0, 0.0, 0.0, None, 'map', 5)
    bad.pose.pose.position.x = math.nan
    pose_pub.publish(bad)
    wait_for(lambda: 'parent pose rejected' in m.log_text(), 15, 'NaN pose logged')
    assert m.alive()
    assert _scans(c.messages('/mapper/status')[-1]) == 1


def test_killed_mapper_resumes_every_scan(mapper):
    nodes, c, m, pose_pub, tmp = mapper
    assert c.call_until(Trigger, '/parent/laser/trigger').success
    c.wait_message('/mapper/status', 30, pred=lambda s: _scans(s) == 2)
    n = len(c.messages('/mapper/status'))
    m.signal(signal.SIGKILL)
    wait_for(lambda: not m.alive(), 10, 'mapper killed')
    m.stop()
    m.start()
    wait_for(lambda: 'resumed with 2 scans' in m.log_text(), 60, 'resume from disk')
    c.wait_message('/mapper/status', 30, count=n + 1)
    assert _scans(c.messages('/mapper/status')[-1]) == 2     # replayed scans kept once
    assert c.call(Trigger, '/mapper/save').success
    assert (tmp / 'run' / 'model.ply').stat().st_size > 1000
    assert (tmp / 'run' / 'map.yaml').exists()
