"""The pure pieces of the CPS cycle the coordinator and the fast engine share: the way back
of a robot that was not located again, and the recovery after a failed action."""
import numpy as np
import pytest

from cps_planner.core.cps_cycle import Drive, Measure, plan_outcome, recovery_actions, retrace


def test_retrace_starts_at_the_foot_of_the_odometry_and_ends_at_the_start():
    xy = np.array([[0.0, 0.0, 0.1], [4.0, 0.0, 0.2], [4.0, 3.0, 0.3]])
    back = retrace(xy, (4.2, 1.0))                   # beside the second leg
    assert back[0, :2] == pytest.approx([4.0, 1.0])
    assert back[1:, :2] == pytest.approx(xy[1::-1, :2])
    assert back[0, 2] == pytest.approx(0.2)          # extra columns of the leg's start kept
    assert retrace(xy[:, :2], (-1.0, 0.0))[0] == pytest.approx([0.0, 0.0])   # before the start


def test_recovery_returns_children_first_then_the_parent():
    fix = {'parent': (1.0, 2.0, 0.0), 'child1': (3.0, 4.0, 0.0), 'child2': (5.0, 6.0, 0.0)}
    acts = recovery_actions({'child2', 'parent'}, fix)
    assert acts == [Drive({'child2': (5.0, 6.0, 0.0)}, -2), Measure('points', -1),
                    Drive({'parent': (1.0, 2.0, 0.0)}, -2), Measure('resection', -1)]
    assert recovery_actions({'child1'}, fix) == [Drive({'child1': (3.0, 4.0, 0.0)}, -2),
                                                 Measure('points', -1)]
    # a robot never located has nowhere to return to; nobody stale: nothing to do
    assert recovery_actions({'child3'}, fix) == []
    assert recovery_actions(set(), fix) == []


def test_plan_outcome_unreachable_ends_only_with_everyone_located():
    assert plan_outcome('planned', '', set()) == ('run', '')
    assert plan_outcome('done', 'nothing left to see', {'child1'}) == \
        ('finish', 'planner done: nothing left to see')
    what, why = plan_outcome('unreachable', 'no station ahead', set())
    assert what == 'finish' and 'nothing left to scan is reachable: no station ahead' in why
    # a robot not located since it moved is brought back first: the answer may change
    assert plan_outcome('unreachable', 'no station ahead', {'parent'}) == \
        ('fail', 'planner: unreachable: no station ahead')
    assert plan_outcome('error', 'bad grid', set()) == ('fail', 'planner: error: bad grid')
