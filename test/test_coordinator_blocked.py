"""The coordinator's blocked sight lines: a child the total station did not measure becomes a
(station, child) pair on /cps/blocked_sight (latched), the whole list each time."""
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray
from rclpy.executors import SingleThreadedExecutor

from cps_msgs_py import qos
from cps_planner.nodes.coordinator_node import CoordinatorNode
from ros_util import ros_domain


def test_unmeasured_children_become_blocked_sight_lines():
    with ros_domain() as dom:
        rclpy.init(domain_id=dom)
        node = CoordinatorNode()
        listener = rclpy.create_node('listener')
        got = []
        listener.create_subscription(PoseArray, '/cps/blocked_sight', got.append, qos.MAP)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        ex.add_node(listener)
        try:
            node.est = {'parent': (1.0, 2.0, 0.0, 5), 'child1': (4.0, 6.0, 0.0, 5),
                        'child2': (7.0, 8.0, 0.0, 5)}
            node.last_paths = {'child2': np.array([[7.0, 8.0, 0.0], [3.0, 9.0, 0.0]]),
                               'parent': np.array([[1.0, 2.0, 0.0], [5.0, 5.0, 0.0]])}
            # measure-points from the known station: where child2 was sent
            node.add_blocked('points', " {'child2': 'blocked by obstacle at 2.1 m'}")
            assert node.blocked == [((1.0, 2.0), (3.0, 9.0))]
            # resection: the station the parent was sent to, child1's known position
            node.add_blocked('resection', " {'child1': 'blocked by obstacle at 1.6 m'}")
            assert node.blocked[1] == ((5.0, 5.0), (4.0, 6.0))
            node.add_blocked('points', ' {}')                # nobody named: nothing sent
            t0 = time.monotonic()
            # latched, depth 1: the latest message holds the whole list
            while not (got and len(got[-1].poses) == 4) and time.monotonic() - t0 < 10:
                ex.spin_once(timeout_sec=0.1)
            assert got and got[-1].header.frame_id == 'map'
            xy = [(q.position.x, q.position.y) for q in got[-1].poses]
            assert xy == [(1.0, 2.0), (3.0, 9.0), (5.0, 5.0), (4.0, 6.0)]
        finally:
            listener.destroy_node()
            node.destroy_node()
            rclpy.shutdown()
