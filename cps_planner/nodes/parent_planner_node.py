"""parent_planner_node: the parent's next scan position (Eq. 1). See `planners.py`."""
from cps_msgs_py.node_utils import run
from cps_planner.nodes.planners import ParentPlannerNode


def main(args=None):
    return run(ParentPlannerNode, args)


if __name__ == '__main__':
    main()
