"""The resection constraint on child placement: seen from the target station the children's
lines of sight are at least `min_line_angle_rad` apart (a campaign once stalled on a pair
0.2 deg apart that the localizer rightly refused)."""
import math

import numpy as np

from cps_planner.core.child import ChildParams, plan_children
from cps_planner.core.maps import analyze, MapParams
from planning_maps import open_field, straight_corridor


def _line_angles(plan):
    a = plan.angles_rad[np.triu_indices(plan.angles_rad.shape[0], 1)]
    return np.minimum(a, np.pi - a)


def test_open_field_pair_respects_min_line_angle():
    g = open_field()
    ana = analyze(g, MapParams())
    kids = np.array([[24.0, 25.0], [24.0, 26.0]])       # near each other, off the axis
    for min_deg in (20.0, 60.0):
        plan = plan_children(ana, (20.0, 25.0), (32.0, 25.0), kids,
                             ChildParams(min_line_angle_rad=math.radians(min_deg)), seed=2)
        assert plan.valid, plan.reason
        assert _line_angles(plan).min() >= math.radians(min_deg) - 1e-9


def test_corridor_axis_gives_no_resectable_pair():
    """In a 2 m corridor, children 10-20 m ahead of T are within ~6 deg of one line: invalid
    (the subgoal planner then looks for other stations), never a collinear pair."""
    g = straight_corridor()
    ana = analyze(g, MapParams())
    y = 2.0
    kids = np.array([[8.0, y - 0.5], [9.0, y + 0.5]])
    plan = plan_children(ana, (5.0, y), (30.0, y), kids, ChildParams(), seed=1)
    if plan.valid:
        assert _line_angles(plan).min() >= math.radians(20.0) - 1e-9
    else:
        assert 'angle' in plan.reason or 'AND' in plan.reason
    loose = plan_children(ana, (5.0, y), (30.0, y), kids,
                          ChildParams(min_line_angle_rad=0.0), seed=1)
    assert loose.valid     # without the constraint a (poor) pair exists
