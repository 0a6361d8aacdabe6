"""Child placement by Eq. (2) of the paper: angle, distance, staying children, N > 2."""
import math

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core.child import (
    angles_between, ChildParams, pair_scores, plan_children)
from cps_planner.core.maps import analyze
from cps_planner.core.visibility import PlanningError, VisibilityParams
import planning_maps as pm

P = np.array([20.0, 25.0])
T = np.array([30.0, 25.0])
VIS = VisibilityParams(max_range_m=12.0)
ANGLE = ChildParams(alpha_c=10.0, beta_c=0.01)       # condition (c): alpha_c >> beta_c
DIST = ChildParams(alpha_c=0.01, beta_c=10.0)        # condition (d): alpha_c << beta_c
NEAR_P = [(19.5, 25.0), (20.5, 25.5)]                # inside min_range of P: must move


@pytest.fixture(scope='module')
def field():
    return analyze(pm.open_field())


def _check_valid(a, plan, vis=VIS, min_sep=1.0):
    pm.check_child_plan(a, plan, vis, min_sep)


def test_angle_dominant_pair_is_at_right_angles(field):
    plan = plan_children(field, P, T, NEAR_P, ANGLE, VIS)
    _check_valid(field, plan)
    assert plan.moved.all()
    assert abs(math.degrees(plan.angles_rad[0, 1]) - 90.0) < 1.5
    assert plan.stages_ms['child_total_ms'] > 0 and 'and_region_ms' in plan.stages_ms
    assert plan.samples_xy.shape[0] <= ANGLE.max_samples


def test_distance_dominant_pair_sits_at_d_target(field):
    plan = plan_children(field, P, T, NEAR_P, DIST, VIS)
    _check_valid(field, plan)
    assert np.abs(plan.dist_m - DIST.d_target_m).max() < 0.1


def test_scored_placement_beats_random_on_angle(field):
    """Condition (c) against condition (a) of the paper's simulations."""
    c = plan_children(field, P, T, NEAR_P, ANGLE, VIS)
    rnd = [plan_children(field, P, T, NEAR_P, ChildParams(strategy='random'), VIS, seed=s)
           for s in range(6)]
    err = [abs(x.angles_rad[0, 1] - math.pi / 2) for x in rnd]
    assert abs(c.angles_rad[0, 1] - math.pi / 2) < min(err)
    assert all(x.valid for x in rnd)
    # equal weights (condition (b)) still gives a valid placement
    _check_valid(field, plan_children(field, P, T, NEAR_P, ChildParams(), VIS))


def test_a_child_inside_the_and_region_stays(field):
    kids = np.array([(27.0, 28.0), (19.5, 25.0)])
    plan = plan_children(field, P, T, kids, ANGLE, VIS)
    _check_valid(field, plan)
    assert plan.moved.tolist() == [False, True]
    assert np.array_equal(plan.targets_xy[0], kids[0])
    assert abs(math.degrees(plan.angles_rad[0, 1]) - 90.0) < 2.0
    both = plan_children(field, P, T, [(27.0, 28.0), (27.0, 22.0)], ANGLE, VIS)
    assert both.valid and not both.moved.any()
    off = plan_children(field, P, T, kids, ChildParams(alpha_c=10.0, beta_c=0.01,
                                                       keep_inside=False), VIS)
    assert off.moved.all()


def test_four_children_all_valid_and_spread(field):
    kids = [(19.2, 25.0), (20.8, 25.0), (20.0, 24.2), (20.0, 25.8)]
    plan = plan_children(field, P, T, kids, ANGLE, VIS)
    _check_valid(field, plan)
    assert len({tuple(q) for q in plan.targets_xy.round(3)}) == 4
    # the pair at 90 deg, then the widest spread of lines of sight: 45 deg apart mod 180
    assert abs(math.degrees(plan.angles_rad[0, 1]) - 90.0) < 2.0
    assert math.degrees(plan.min_line_angle_rad) > 40.0


def test_random_strategy_is_seeded_and_valid(field):
    rnd = ChildParams(strategy='random')
    a1 = plan_children(field, P, T, NEAR_P, rnd, VIS, seed=5)
    a2 = plan_children(field, P, T, NEAR_P, rnd, VIS, seed=5)
    b = plan_children(field, P, T, NEAR_P, rnd, VIS, seed=6)
    _check_valid(field, a1)
    _check_valid(field, b)
    assert np.array_equal(a1.targets_xy, a2.targets_xy)
    assert not np.array_equal(a1.targets_xy, b.targets_xy)


def test_score_strategy_is_deterministic(field):
    a1 = plan_children(field, P, T, NEAR_P, ANGLE, VIS, seed=1)
    a2 = plan_children(field, P, T, NEAR_P, ANGLE, VIS, seed=1)
    assert np.array_equal(a1.targets_xy, a2.targets_xy)


def test_separation_is_kept_in_a_narrow_corridor():
    a = analyze(pm.straight_corridor())
    vis = VisibilityParams(max_range_m=10.0)
    plan = plan_children(a, (5.0, 2.0), (12.0, 2.0), [(4.5, 2.0), (5.5, 2.0)],
                         ChildParams(min_separation_m=2.5), vis)
    _check_valid(a, plan, vis, min_sep=2.5)
    # in a corridor seen end-on the children cannot be at 90 deg: still a valid plan
    assert abs(math.degrees(plan.angles_rad[0, 1]) - 90.0) > 45.0


def test_no_and_region_is_an_invalid_plan_with_a_reason():
    a = analyze(pm.l_corridor())
    plan = plan_children(a, (3.0, 3.0), (25.0, 27.0), [(3.5, 3.0), (4.0, 3.0)],
                         visibility=VisibilityParams(max_range_m=15.0))
    assert not plan.valid and 'no AND region' in plan.reason
    assert np.isnan(plan.targets_xy).all() and math.isnan(plan.score)


def test_a_child_that_cannot_reach_the_region_is_named():
    d = np.zeros((100, 200), np.int8)
    d[:, 100:103] = 100
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    a = analyze(GridMap(data=d, resolution=0.1))
    plan = plan_children(a, (3.0, 5.0), (7.0, 5.0), [(4.0, 2.0), (15.0, 5.0)],
                         visibility=VisibilityParams(max_range_m=8.0))
    assert not plan.valid and 'child 1' in plan.reason


def test_pair_score_peaks_at_theta_target():
    th = np.radians(np.arange(0, 181, 5))
    s = pair_scores(np.zeros(1), np.zeros(1), np.zeros(th.size), th,
                    ChildParams(alpha_c=1.0)).ravel()
    assert th[np.argmax(s)] == pytest.approx(math.pi / 2)
    assert np.isfinite(s).all() and s.max() == pytest.approx(1.0 / math.radians(1.0))
    xy = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ang = angles_between(xy, np.zeros(2))
    assert np.allclose(np.degrees(ang[0]), [0.0, 90.0, 180.0])


@pytest.mark.parametrize('kwargs, name', [
    (dict(alpha_c=-1.0), 'alpha_c'),
    (dict(eps_angle_rad=0.0), 'eps_angle_rad'),
    (dict(strategy='greedy'), 'strategy'),
    (dict(max_samples=1), 'max_samples'),
    (dict(theta_target_rad=4.0), 'theta_target_rad'),
])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError) as e:
        ChildParams(**kwargs)
    assert e.value.field == name


def test_bad_children_name_the_field(field):
    with pytest.raises(PlanningError, match='children_xy'):
        plan_children(field, P, T, [(19.5, 25.0)])
    with pytest.raises(PlanningError, match=r'children_xy\[1\]'):
        plan_children(field, P, T, [(19.5, 25.0), (99.0, 25.0)])
    with pytest.raises(PlanningError, match='children_xy'):
        plan_children(field, P, T, [(19.5, math.nan), (20.0, 25.0)])


def test_a_blocked_sight_line_is_not_planned_again(field):
    """The total station at P did not see child 0 where it was sent: that placement, and the
    cells behind it along the line from P, are left out; a line from elsewhere changes
    nothing; a child standing there does not stay."""
    from cps_planner.core.child import ChildPlanner
    from cps_planner.core.visibility import blocked_by_lines

    cp = ChildPlanner(ANGLE, VIS)
    first = cp.plan(field, P, T, NEAR_P)
    assert first.valid
    c0 = first.targets_xy[0]
    line = np.array([[P, c0]])
    cp.set_blocked(line)
    again = cp.plan(field, P, T, NEAR_P)
    _check_valid(field, again)
    gone = blocked_by_lines(again.and_region.xy, P, T, line, ANGLE.blocked_radius_m)
    assert not gone.any() and again.and_region.count < first.and_region.count
    assert again.and_region.stages_ms['blocked_cells'] > 0
    assert np.hypot(*(again.targets_xy - c0).T).min() > ANGLE.blocked_radius_m
    # a line whose station is neither P nor T does not apply
    cp.set_blocked(np.array([[P + [0.0, 8.0], c0]]))
    assert np.allclose(cp.plan(field, P, T, NEAR_P).targets_xy, first.targets_xy)
    # a child that stands on the blocked line moves: it did not answer from there
    cp.set_blocked(line)
    stay = cp.plan(field, P, T, np.array([c0, NEAR_P[1]]))
    assert stay.valid and stay.moved[0]
    # the ray's own geometry: behind C along S -> C out, not in front of it
    pts = np.array([P + 0.5 * (c0 - P), c0, c0 + 2.0 * (c0 - P) / np.hypot(*(c0 - P))])
    assert blocked_by_lines(pts, P, T, line, 0.5).tolist() == [False, True, True]
    cp.set_blocked(None)
    assert cp.blocked.shape == (0, 2, 2)


@pytest.mark.parametrize('lines,name', [(np.zeros((1, 2)), 'blocked_lines'),
                                        (np.array([[[0.0, np.nan], [1.0, 1.0]]]),
                                         r'blocked_lines\[0\]')])
def test_bad_blocked_lines_name_the_field(lines, name):
    from cps_planner.core.child import ChildPlanner

    with pytest.raises(PlanningError, match=name):
        ChildPlanner().set_blocked(lines)
