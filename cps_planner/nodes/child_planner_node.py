"""child_planner_node: child positions (Eq. 2), subgoals and safe paths. See `planners.py`."""
from cps_msgs_py.node_utils import run
from cps_planner.nodes.planners import ChildPlannerNode


def main(args=None):
    return run(ChildPlannerNode, args)


if __name__ == '__main__':
    main()
