"""planner_node: the parent and child planners composed in one process (one executor).

`ros2 run cps_planner planner_node` starts this; its topics and services are exactly those of
parent_planner_node + child_planner_node run apart (see `planners.py`). Parameters: the
parent planner's under `parent_planner_node:`, the child planner's under `child_planner_node:`
(the node names inside this process), shared ones under `/**`.
"""
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

import faulthandler
import signal

from cps_msgs_py.node_utils import guard_teardown, spin_guarded
from cps_planner.nodes.planners import ChildPlannerNode, ParentPlannerNode


def main(args=None):
    faulthandler.register(signal.SIGUSR1, all_threads=True)    # as every node (node_utils.run)
    rclpy.init(args=args)
    nodes = []
    try:
        nodes = [ParentPlannerNode(), ChildPlannerNode()]
        ex = SingleThreadedExecutor()
        for n in nodes[1:]:
            ex.add_node(n)
        spin_guarded(nodes[0], ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        guard = guard_teardown('planner_node')
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
        guard.cancel()
    return 0


if __name__ == '__main__':
    main()
