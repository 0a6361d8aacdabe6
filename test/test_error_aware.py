"""Error-aware child placement: lower predicted parent error than Eq. (2), same constraints."""
import math

import numpy as np
import pytest

from cps_planner.core.child import ChildParams, ChildPlanner, plan_children
from cps_planner.core.error_aware import default_model, placement_cost, prior_from
from cps_planner.core.maps import analyze
from cps_planner.core.planner import CpsPlanner, PlannerParams
from cps_planner.core.visibility import PlanningError, VisibilityParams
import planning_maps as pm

P = np.array([20.0, 25.0])
T = np.array([30.0, 25.0])
VIS = VisibilityParams(max_range_m=12.0)
EA = ChildParams(strategy='error_aware')
EQ2 = ChildParams()
NEAR_P = [(19.5, 25.0), (20.5, 25.5)]
MODEL = default_model()


@pytest.fixture(scope='module')
def field():
    return analyze(pm.open_field())


def _cost(plan, prior=None):
    prior = prior if prior is not None else prior_from(plan.parent_xy)
    return float(placement_cost(MODEL, prior, plan.targets_xy[None], plan.target_xy,
                                EA.error_lookahead_m)[0])


def _check_valid(a, plan, vis=VIS, params=EA):
    pm.check_child_plan(a, plan, vis, params.min_separation_m, params.min_line_angle_rad)


def test_error_aware_beats_eq2_on_predicted_error(field):
    ea = plan_children(field, P, T, NEAR_P, EA, VIS)
    eq = plan_children(field, P, T, NEAR_P, EQ2, VIS)
    rnd = plan_children(field, P, T, NEAR_P, ChildParams(strategy='random'), VIS, seed=3)
    _check_valid(field, ea)
    assert _cost(ea) < 0.8 * _cost(eq)
    assert _cost(ea) < _cost(rnd)
    assert ea.stages_ms['error_model_calls'] >= 1


def test_error_aware_spreads_children_wider_than_90_deg(field):
    """Precise angles, 2 mm ranges: a wide baseline fixes the heading best."""
    ea = plan_children(field, P, T, NEAR_P, EA, VIS)
    assert math.degrees(ea.angles_rad[0, 1]) > 100.0
    assert np.hypot(*(ea.targets_xy[0] - ea.targets_xy[1])) > 8.0   # a long baseline


def test_error_aware_is_deterministic_and_seeded(field):
    a1 = plan_children(field, P, T, NEAR_P, EA, VIS, seed=1)
    a2 = plan_children(field, P, T, NEAR_P, EA, VIS, seed=1)
    assert np.array_equal(a1.targets_xy, a2.targets_xy)


def test_children_in_the_region_stay_unless_moving_gains(field):
    good = plan_children(field, P, T, NEAR_P, EA, VIS)
    stay = plan_children(field, P, T, good.targets_xy, EA, VIS)   # already at the optimum
    assert not stay.moved.any()
    assert np.array_equal(stay.targets_xy, good.targets_xy)
    bad = np.array([(27.0, 25.6), (27.0, 24.4)])    # close together: a poor resection
    moved = plan_children(field, P, T, bad, EA, VIS)
    _check_valid(field, moved)
    assert moved.moved.any()
    assert _cost(moved) < _cost(plan_children(field, P, T, bad, EQ2, VIS))


def test_three_and_four_children_are_valid_and_improve(field):
    kids = [(19.2, 25.0), (20.8, 25.0), (20.0, 24.2), (20.0, 25.8)]
    two = plan_children(field, P, T, kids[:2], EA, VIS)
    three = plan_children(field, P, T, kids[:3], EA, VIS)
    four = plan_children(field, P, T, kids, EA, VIS)
    for p in (three, four):
        _check_valid(field, p)
    assert _cost(four) <= _cost(three) * 1.001 <= _cost(two) * 1.002


def test_the_parent_covariance_reaches_the_child_planner(field):
    """A large heading uncertainty before the step makes the resection matter more; the
    planner passes the covariance on (ROS 6x6 accepted)."""
    cp = ChildPlanner(EA, VIS)
    cp.set_prior(P, np.diag([1e-4, 1e-4, 0.0, 0.0, 0.0, 1e-6]))
    assert cp.prior[1].shape == (4, 4) and cp.prior[1][3, 3] == pytest.approx(1e-6)
    plan = cp.plan(field, P, T, NEAR_P)
    _check_valid(field, plan)
    cp.set_prior(None)
    assert cp.prior is None
    with pytest.raises(ValueError, match='parent_cov'):
        cp.set_prior(P, np.eye(3))


def test_cps_planner_plan_team_takes_parent_cov(field):
    pl = CpsPlanner(PlannerParams(child=EA, visibility=VIS))
    cov = np.diag([1e-4, 1e-4, 0.0, 1e-7])
    state, reason, sub, target, rank, steps, paths, st = pl.plan_team(
        field, P, np.array(NEAR_P), np.array([T]), parent_cov=cov)
    assert state == 'planned', reason
    child = pl.subgoal_planner.child_planner
    assert np.allclose(child.prior[1], cov)
    assert steps[0].child_plan.valid


def test_placement_cost_is_inf_for_collinear_children():
    prior = prior_from((0.0, 0.0))
    ch = np.array([[[15.0, 0.0], [20.0, 0.0]], [[12.0, 3.0], [12.0, -3.0]]])
    c = placement_cost(MODEL, prior, ch, (10.0, 0.0), 10.0)
    assert not np.isfinite(c[0]) and np.isfinite(c[1])


@pytest.mark.parametrize('kwargs, name', [({'error_lookahead_m': -1.0}, 'error_lookahead_m'),
                                          ({'error_samples': 1}, 'error_samples'),
                                          ({'stay_tolerance': float('nan')}, 'stay_tolerance')])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError, match=name):
        ChildParams(strategy='error_aware', **kwargs)


@pytest.mark.parametrize('params', [EA, EQ2], ids=['error_aware', 'eq2'])
def test_four_children_in_a_corridor_need_one_spread_pair(params):
    """In a 2 m corridor no four cells are pairwise 20 deg apart seen from both stations 8 m
    apart (willow's corridors stopped a team of four after 11 scans at coverage 0.29). The
    resection needs one such pair; the third and fourth child add their ranges from wherever
    they stand in the AND region."""
    a = analyze(pm.straight_corridor())
    p, t = np.array([8.0, 2.0]), np.array([16.0, 2.0])
    kids = [(2.0, 2.0), (2.5, 1.5), (3.0, 2.5), (3.5, 1.6)]   # beyond 12 m of T: all move
    plan = plan_children(a, p, t, kids, params, VIS)
    _check_valid(a, plan, params=params)
    assert math.degrees(plan.spread_line_angle_rad) >= 20.0 - 1e-6
    assert math.degrees(plan.min_line_angle_rad) < 20.0     # not every pair: the relaxation
    two = plan_children(a, p, t, kids[:2], params, VIS)
    _check_valid(a, two, params=params)                        # a pair alone: both spread
    assert math.degrees(two.min_line_angle_rad) >= 20.0 - 1e-6
