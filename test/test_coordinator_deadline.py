"""The coordinator's drive deadline: robots that drive together all get the time of the
longest path (a short path sent last must not cut a long one short)."""
import rclpy

from cps_planner.nodes.coordinator_node import CoordinatorNode
from ros_util import ros_domain


def test_drive_deadline_is_set_by_the_longest_path():
    with ros_domain() as dom:
        rclpy.init(domain_id=dom)
        node = CoordinatorNode()
        try:
            node.set_deadline(5.0)                  # waiting for the path services (wall)
            node.extend_sim_deadline(120.0)         # the long path is sent first
            assert node.deadline[0] == 'sim'
            long_t = node.deadline[1]
            node.extend_sim_deadline(3.0)           # then a short one
            assert node.deadline == ('sim', long_t)
            node.extend_sim_deadline(500.0)         # a longer one still extends it
            assert node.deadline[1] > long_t
            node.set_deadline(5.0)                  # the next action starts afresh
            node.extend_sim_deadline(3.0)
            assert node.deadline[0] == 'sim' and node.deadline[1] < long_t
        finally:
            node.destroy_node()
            rclpy.shutdown()
