"""The command-line strategies do what their names say (issue #6): parent strategies pick by
gain / travel / nearest border, child strategies map to the paper's conditions (a)-(d) and
ours, and both CLIs offer them all."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.campaign import PARENT_STRATEGIES
from cps_planner.core.planner import candidate_order
from cps_planner.nodes.planners import (build_planner, CHILD, CHILD_STRATEGIES, PARENT,
                                        PARENT_RULE)
import planning_maps as pm


def _ns(table, **over):
    vals = {p.name.replace('.', '_'): p.default for p in table}
    vals.update(over)
    return SimpleNamespace(**vals)


def _parent(strategy):
    kw = {k: v for k, v in PARENT_STRATEGIES[strategy].items() if k != 'rule'}
    return build_planner(_ns(PARENT, parent_strategy=strategy, **kw), child=False)


def _two_frontiers():
    """Corridor y in [9, 11] m across 60 m; known for x in [4, 14] m, robot at x = 6 m:
    a near west border with little behind it, a far east border with 46 m behind it."""
    d = np.full((200, 600), 100, np.int8)
    d[90:110, 10:590] = 0
    truth = GridMap(data=d, resolution=0.1)
    return pm.mask_outside(truth, (4.0, 8.0, 14.0, 12.0)), (6.0, 10.0)


@pytest.fixture(scope='module')
def targets():
    grid, start = _two_frontiers()
    out = {}
    for s in PARENT_STRATEGIES:
        pp, ranked = _parent(s).plan_parent(grid, start)
        assert not pp.done and len(ranked)
        out[s] = (pp, ranked[0])
    return out


def test_the_strategy_tables_agree():
    assert set(PARENT_STRATEGIES) == set(PARENT_RULE) == {
        'paper', 'max_gain', 'min_travel', 'nearest_frontier'}
    assert set(CHILD_STRATEGIES) == {'eq2', 'random', 'angle_only', 'distance_only',
                                     'error_aware'}
    assert PARENT_STRATEGIES['paper'] == {'alpha': 0.01, 'beta': 0.001, 'rule': 'eq1'}
    assert PARENT_STRATEGIES['max_gain']['alpha'] == 0.0
    assert PARENT_STRATEGIES['min_travel']['beta'] == 0.0
    assert PARENT_RULE['nearest_frontier'] == 'nearest_frontier'


def test_gain_strategies_go_far_travel_strategies_go_near(targets):
    far = {s: t[0] > 10.0 for s, (_, t) in targets.items()}
    assert far == {'paper': True, 'max_gain': True, 'min_travel': False,
                   'nearest_frontier': False}


def test_each_parent_strategy_maximises_its_own_criterion(targets):
    for s, (pp, t) in targets.items():
        el = np.flatnonzero(pp.eligible)
        k = int(np.argmin(np.hypot(*(pp.candidates_xy[el] - t).T)))
        pick = el[k]
        if s == 'nearest_frontier':
            assert pp.travel_m[pick] == pytest.approx(pp.travel_m[el].min())
        if s == 'min_travel':           # 1/L outweighs the clearance: within 1 m of the least
            assert pp.travel_m[pick] <= pp.travel_m[el].min() + 1.0
        if s in ('max_gain', 'paper'):
            assert pp.new_cells[pick] >= 0.9 * pp.new_cells[el].max()


def test_min_travel_weights_make_travel_matter():
    """With the paper's alpha = 0.01 the 1/L term is negligible against the clearance;
    min_travel's alpha makes it the main term for any L up to 50 m."""
    a = PARENT_STRATEGIES['min_travel']['alpha']
    assert 0.01 / 2.0 < 0.01                       # paper: < 1 cm-equivalent even at 2 m
    assert a / 50.0 > 1.0 and a / 10.0 > 5.0        # vs clearances of 0.3-3 m
    b = PARENT_STRATEGIES['max_gain']['beta']
    assert b * 1000 > 3.0                           # 1000 new cells outweigh 3 m clearance


def test_candidate_order_rules():
    plan = SimpleNamespace(eligible=np.array([True, True, False, True]),
                           score=np.array([1.0, 3.0, 9.0, 2.0]),
                           travel_m=np.array([5.0, 20.0, 1.0, 2.0]))
    assert candidate_order(plan, 'eq1').tolist() == [1, 3, 0]
    assert candidate_order(plan, 'nearest_frontier').tolist() == [3, 0, 1]


DEG20 = math.radians(20.0)


@pytest.mark.parametrize('name, check', [
    ('eq2', lambda c: c.strategy == 'score' and c.alpha_c == c.beta_c
     and c.min_line_angle_rad == DEG20),
    # (a): no angle consideration beyond the least spread any plan may have
    ('random', lambda c: c.strategy == 'random'
     and math.isclose(c.min_line_angle_rad, math.radians(5.0))),
    ('angle_only', lambda c: c.strategy == 'score' and c.alpha_c >= 50 * c.beta_c),
    ('distance_only', lambda c: c.strategy == 'score' and c.beta_c >= 50 * c.alpha_c
     and c.min_line_angle_rad == DEG20),
    ('error_aware', lambda c: c.strategy == 'error_aware' and c.min_line_angle_rad == DEG20),
])
def test_child_strategies_are_the_paper_conditions(name, check):
    cp = build_planner(_ns(CHILD, child_strategy=name), child=True)
    c = cp.params.child
    assert check(c)
    assert c.d_target_m == 3.0 and math.isclose(c.theta_target_rad, math.pi / 2)


def test_min_line_angle_parameter_overrides_the_strategy():
    c = build_planner(_ns(CHILD, child_strategy='random', min_line_angle_deg=20.0),
                      child=True).params.child
    assert c.strategy == 'random' and math.isclose(c.min_line_angle_rad, DEG20)
    with pytest.raises(SystemExit, match='min_line_angle_deg = 95.0'):
        build_planner(_ns(CHILD, min_line_angle_deg=95.0), child=True)


def test_both_clis_offer_every_strategy(capsys):
    from cps_planner import campaign, fast_campaign

    for main in (campaign.main, fast_campaign.main):
        with pytest.raises(SystemExit) as e:
            main(['--help'])
        assert e.value.code == 0
        out = capsys.readouterr().out
        for s in [*PARENT_STRATEGIES, *CHILD_STRATEGIES]:
            assert s in out


def test_short_error_aware_campaign_runs():
    """Two scans on a small shared map with error_aware children (the in-process engine)."""
    maps = pm.shared_map_paths()
    yard = [p for p in maps if p.stem == 'simple_building_yard']
    if not yard:
        pytest.skip('../shared/maps is absent')
    from cps_planner.fast_campaign import run_campaign

    res = run_campaign(yard[0], seed=1, children=2, max_scans=2, child_strategy='error_aware',
                       progress=None)
    assert res.scans == 2 and res.child_strategy == 'error_aware'
    assert len(res.resection_angles_deg) >= 1
    assert all(20.0 <= a <= 160.0 for r in res.resection_angles_deg for a in r)
    assert res.history[-1].error_m < 0.05
