"""Parent target planning, Eq. (1): hand-made maps with known answers, variants, errors, and
exploration campaigns on the shared maps (reveal from the target, plan again)."""
import math

import numpy as np
import pytest

from cps_msgs_py.grid import GridMap
from cps_planner.core.frontier import FrontierParams
from cps_planner.core.maps import analyze
from cps_planner.core.parent import ParentParams, ParentPlanner, PlanningError
import planning_maps as pm

STAGES = {'analyze', 'reachable', 'frontier', 'geodesic', 'clearance', 'gain', 'score', 'total'}


def _two_frontiers():
    """Corridor y in [9, 11] m across a 60 m x 20 m grid; known only for x in [4, 14] m.
    West border at x = 4 m (2 m from the robot, small unknown area behind it, the grid's
    edge is 4 m away); east border at x = 14 m (8 m away, 46 m of unknown behind it)."""
    d = np.full((200, 600), 100, np.int8)
    d[90:110, 10:590] = 0
    truth = GridMap(data=d, resolution=0.1)
    return pm.mask_outside(truth, (4.0, 8.0, 14.0, 12.0)), (6.0, 10.0)


def test_room_with_one_door_target_goes_to_the_door():
    truth = pm.room_with_door()
    known = pm.mask_outside(truth, truth.meta['room_box'])
    plan = ParentPlanner().plan(known, truth.meta['start_xy'], seed=0)
    assert not plan.done and plan.reason == ''
    tx, ty = plan.target_xy
    assert math.hypot(tx - 12.1, ty - 10.0) < 1.6
    assert tx < 12.0  # inside the room (the hall is unknown)
    border = plan.border_xy()
    assert np.all((border[:, 0] > 12.0) & (border[:, 0] < 12.2))
    assert plan.walls_xy().shape[0] > 300
    t = plan.target
    assert t.reachable and t.eligible and t.new_cells > 1000
    assert t.score == pytest.approx(t.clearance_m + 0.01 / t.travel_m + 0.001 * t.new_cells)
    assert set(plan.stages_ms) == STAGES and plan.stages_ms['total'] > 0


def test_alpha_zero_takes_largest_gain_beta_zero_takes_nearest():
    known, xy = _two_frontiers()
    base = dict(frontier=FrontierParams(cluster_length_m=100.0))
    big_s = ParentPlanner(ParentParams(alpha=0.0, beta=0.001, **base)).plan(known, xy)
    near = ParentPlanner(ParentParams(alpha=1.0, beta=0.0, **base)).plan(known, xy)
    paper = ParentPlanner(ParentParams(**base)).plan(known, xy)
    assert big_s.candidates_xy.shape[0] == 2
    west = int(np.argmin(big_s.candidates_xy[:, 0]))
    east = 1 - west
    s, L = big_s.new_cells, big_s.travel_m
    assert s[east] > 3 * s[west] and s[west] >= 100
    assert L[east] > 3 * L[west]
    assert big_s.target_index == east == int(np.argmax(s))
    assert near.target_index == west == int(np.argmin(near.travel_m))
    assert paper.target_index == east  # beta * S dominates with the paper's weights
    # with alpha = 0 the travel term vanishes from G; with beta = 0 the gain term does
    assert np.allclose(big_s.score, big_s.clearance_m + 0.001 * s)
    assert np.allclose(near.score, near.clearance_m + 1.0 / np.maximum(near.travel_m, 0.1))


def test_l_corridor_travel_follows_the_corridor():
    truth = pm.l_corridor()
    known = pm.mask_outside(truth, (0.0, 0.0, 30.0, 20.0))
    plan = ParentPlanner().plan(known, truth.meta['start_xy'])
    assert not plan.done
    tx, ty = plan.target_xy
    assert 24.0 < tx < 26.0 and 18.0 < ty < 20.0
    straight = math.hypot(tx - 3.0, ty - 3.0)
    travel = plan.travel_m[plan.target_index]
    assert travel > straight + 6.0
    assert travel == pytest.approx(21.0 + (ty - 3.0), abs=1.5)


def test_open_field_targets_on_the_band_with_clearance():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    plan = ParentPlanner().plan(known, truth.meta['start_xy'], seed=2)
    # k = round(border length / 5 m): about 60 m of border (cells x 0.1 m), 11-13 clusters
    assert not plan.done and 11 <= plan.frontier.k <= 13
    assert plan.frontier.k == round(plan.frontier.clustered_length_m / 5.0)
    assert plan.frontier.k - 1 <= plan.candidates_xy.shape[0] <= plan.frontier.k
    r = np.hypot(*(plan.candidates_xy - 25.0).T)
    assert np.all((r > 8.4) & (r < 9.8))
    assert np.all(plan.clearance_m >= 0.3) and plan.reachable.all()
    assert np.allclose(plan.potential_per_m, 1.0 / plan.clearance_m)
    # each candidate sees most of the unknown part of its 20 m disc
    assert np.all(plan.new_cells > 0.6 * math.pi * 200 ** 2)


def test_travel_guard_for_a_candidate_at_the_robot():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=1.2)
    plan = ParentPlanner(ParentParams(min_travel_m=0.1)).plan(known, truth.meta['start_xy'])
    assert not plan.done
    assert np.all(np.isfinite(plan.score))
    assert plan.travel_m.min() < 0.5
    expect = plan.clearance_m + 0.01 / np.maximum(plan.travel_m, 0.1) + 0.001 * plan.new_cells
    assert np.allclose(plan.score, expect)


def test_done_when_nothing_left():
    truth = pm.room_with_door()
    plan = ParentPlanner().plan(truth, truth.meta['start_xy'])
    assert plan.done and plan.target_xy is None and plan.target_index is None
    assert 'no border' in plan.reason and plan.candidates_xy.shape == (0, 2)
    assert set(plan.stages_ms) == STAGES and plan.stages_ms['gain'] == 0.0
    known = pm.mask_outside(truth, truth.meta['room_box'])
    plan = ParentPlanner(ParentParams(min_gain_cells=1e9)).plan(known, (7.0, 10.0))
    assert plan.done and 'nothing left to see' in plan.reason
    assert plan.candidates_xy.shape[0] >= 1 and not plan.eligible.any()


def test_deterministic_given_seed():
    truth = pm.open_field()
    known = pm.reveal(truth, truth.meta['start_xy'], range_m=10.0)
    a = ParentPlanner().plan(known, truth.meta['start_xy'], seed=5)
    b = ParentPlanner().plan(known, truth.meta['start_xy'], seed=5)
    assert a.target_xy == b.target_xy
    for name in ('candidates_xy', 'travel_m', 'new_cells', 'score'):
        assert np.array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize('xy,match', [
    ((float('nan'), 3.0), 'must be finite'),
    ((3.0, float('inf')), 'must be finite'),
    ((-5.0, 3.0), 'off the grid'),
    ((7.0, 400.0), 'off the grid'),
    ((1.85, 10.0), 'occupied'),       # the room's west wall
    ((20.0, 10.0), 'unknown'),        # the hall, not yet seen
    ('here', 'pair of numbers'),
    ((2.05, 5.05), 'stuck'),          # free corner cell, no traversable cell near
])
def test_bad_pose_names_the_field(xy, match):
    truth = pm.room_with_door()
    known = pm.mask_outside(truth, truth.meta['room_box'])
    with pytest.raises(PlanningError, match=match) as e:
        ParentPlanner().plan(known, xy)
    assert e.value.field == 'parent_xy' and 'parent_xy' in str(e.value)


@pytest.mark.parametrize('kwargs,name', [
    (dict(alpha=-1.0), 'alpha'), (dict(beta=float('nan')), 'beta'),
    (dict(min_gain_cells=-1), 'min_gain_cells'), (dict(min_travel_m=0.0), 'min_travel_m'),
    (dict(geodesic_factor=1.5), 'geodesic_factor'),
    (dict(frontier=FrontierParams(k_max=0)), 'frontier.k_max'),
    (dict(frontier=FrontierParams(band_m=0.0)), 'frontier.band_m'),
])
def test_bad_params_name_the_field(kwargs, name):
    with pytest.raises(PlanningError, match=name.replace('.', r'\.')):
        ParentParams(**kwargs)


def test_bad_arguments():
    truth = pm.room_with_door()
    with pytest.raises(PlanningError, match='grid'):
        ParentPlanner().plan(truth.data, (7.0, 10.0))
    with pytest.raises(PlanningError, match='seed'):
        ParentPlanner().plan(truth, (7.0, 10.0), seed=-1)
    with pytest.raises(PlanningError, match='params'):
        ParentPlanner({'alpha': 1})


def _centre_start(truth: GridMap):
    a = analyze(truth)
    jj, ii = np.nonzero(a.traversable)
    k = np.argmin((ii - truth.width / 2) ** 2 + (jj - truth.height / 2) ** 2)
    return tuple(float(v) for v in truth.cell_to_world(ii[k], jj[k]))


def _campaign(truth: GridMap, max_iter: int):
    xy = _centre_start(truth)
    known = pm.reveal(truth, xy)
    planner = ParentPlanner()
    for it in range(max_iter):
        plan = planner.plan(known, xy, seed=it)
        if plan.done:
            return it, plan, known
        s = plan.new_cells[plan.target_index]
        assert s >= planner.params.min_gain_cells > 0
        xy = plan.target_xy
        before = int((known.data >= 0).sum())
        known = pm.reveal(truth, xy, known=known)
        assert int((known.data >= 0).sum()) > before  # the scan at the target saw new cells
    return max_iter, plan, known


_FULL = ('small_house', 'simple_building_yard', 'nav2_warehouse')


@pytest.mark.parametrize('path', pm.shared_map_paths(), ids=lambda p: p.stem)
def test_exploration_campaign_on_shared_maps(path):
    truth = pm.load_map(path)
    if path.stem in _FULL:
        n, plan, known = _campaign(truth, 40)
        assert plan.done, f'not done after {n} scans'
        free = truth.data == 0
        reach = analyze(truth).traversable
        seen = (known.data == 0) & free
        assert seen[reach].mean() > 0.95  # (almost) every reachable cell got scanned
    else:
        n, plan, known = _campaign(truth, 3)
        assert n == 3 and not plan.done


def test_capped_clusters_checked_again_before_nothing_left():
    """With the cluster cap reached, "nothing left to see" is only said after the band is
    clustered again with up to final_k_max clusters: one centroid for two border fragments
    may see little while one of the fragments still hides a lot."""
    known, start = _two_frontiers()

    def plan(k_max, final_k_max, min_gain):      # the clustering alone, no fragment split
        return ParentPlanner(ParentParams(
            min_gain_cells=min_gain, final_k_max=final_k_max, split_fragments=False,
            frontier=FrontierParams(k_max=k_max))).plan(known, start, seed=0)
    wide = plan(8, 8, 0.0)
    one = plan(1, 1, 0.0)
    assert one.frontier.k == 1 and wide.frontier.k >= 2
    s_one, s_best = float(one.new_cells.max()), float(wide.new_cells.max())
    assert s_best > s_one + 100          # the map has what the test needs
    gate = 0.5 * (s_one + s_best)
    capped = plan(1, 1, gate)
    assert capped.done and capped.reason.startswith('nothing left to see')
    checked = plan(1, 8, gate)
    assert not checked.done and checked.frontier.k == wide.frontier.k
    # the same candidates as clustering with 8 from the start, the best one above the gate
    best = int(np.argmax(np.where(wide.new_cells >= gate, wide.score, -np.inf)))
    assert np.array_equal(checked.candidates_xy, wide.candidates_xy)
    assert np.allclose(checked.target_xy, wide.candidates_xy[best])
    assert checked.stages_ms['frontier_final'] > 0
    # a cap that was not reached is not checked again
    assert 'frontier_final' not in plan(8, 96, 1e9).stages_ms


def test_every_fragment_gets_a_candidate_before_nothing_left():
    """One K-means cluster for both borders of the corridor (k_max 1, no finer clustering):
    its centroid's cell sees little. Before "nothing left to see" the cluster is split by
    border fragment, each piece gets a candidate, and the east one (46 m unseen behind it)
    is chosen; without the split the plan ends."""
    known, start = _two_frontiers()

    def plan(split, min_gain):
        return ParentPlanner(ParentParams(
            min_gain_cells=min_gain, final_k_max=1, split_fragments=split,
            frontier=FrontierParams(k_max=1))).plan(known, start, seed=0)
    one = plan(False, 0.0)
    assert one.frontier.k == 1 and one.frontier.n_fragments_kept == 2
    gate = float(one.new_cells.max()) + 100.0
    assert plan(False, gate).done
    split = plan(True, gate)
    assert not split.done, split.reason
    assert split.stages_ms['frontier_fragments'] > 0
    xs = split.candidates_xy[:, 0]
    assert ((xs > 4.0) & (xs < 5.6)).any() and ((xs > 12.4) & (xs < 14.0)).any()
    assert 12.4 < split.target_xy[0] < 14.0 and split.target.new_cells >= gate
    assert 'frontier_fragments' not in plan(True, 0.0).stages_ms   # only when nothing left


def test_fragment_candidates_are_on_the_side_of_the_wall_that_sees_the_border():
    """Two 1.5 m channels side by side, a 1-cell wall between them; the west channel is
    known only in its south half, the east one whole. The band around the west channel's
    border reaches through the wall into the east channel; the fragment's candidate must lie
    in the west channel (seen from the east one the border is behind the wall)."""
    from cps_planner.core.frontier import find_frontier, fragment_candidates, FrontierParams
    from cps_planner.core.maps import analyze, MapParams

    d = np.full((120, 60), 100, np.int8)
    d[5:115, 5:20] = 0           # west channel x 0.5-2.0 m
    d[5:115, 21:36] = 0          # east channel x 2.1-3.6 m (wall column at x 2.0-2.1 m)
    d[5:25, 5:36] = 0            # joined at the south end (2 m)
    d[60:115, 5:20] = -1         # the west channel's north half unseen
    g = GridMap(data=d, resolution=0.1)
    ana = analyze(g, MapParams(robot_radius_m=0.3))
    labels, _ = ana.labels()
    reach = labels == labels[20, 28]
    fr = find_frontier(ana, reach, FrontierParams(k_max=1, band_m=1.5), seed=0)
    west = fr.samples_ij[:, 0] < 20
    assert west.any() and (~west).any()          # the band reaches both channels
    c = fragment_candidates(fr)
    assert c.shape[0] >= 1 and np.all(c[:, 0] < 20), c


def test_scanned_stations_are_not_chosen_again():
    """A station scanned before sees nothing new in a static world, whatever S expects: the
    candidates within rescan_radius_m of one are not eligible; the next best is chosen."""
    known, start = _two_frontiers()
    planner = ParentPlanner()
    first = planner.plan(known, start, seed=0)
    assert not first.done
    again = planner.plan(known, start, seed=0, scanned_xy=[start, first.target_xy])
    assert not again.done
    assert math.dist(again.target_xy, first.target_xy) > 0.5
    near = np.hypot(*(first.candidates_xy - np.array(first.target_xy)).T) <= 0.5
    assert not again.eligible[near].any()
    ok = first.eligible & ~near
    assert np.allclose(again.target_xy, first.candidates_xy[int(np.argmax(
        np.where(ok, first.score, -np.inf)))])
    # every candidate scanned: done, and the reason says why
    every = planner.plan(known, start, seed=0, scanned_xy=first.candidates_xy)
    assert every.done and 'within 0.5 m of a scan station' in every.reason
    with pytest.raises(PlanningError, match=r"'scanned_xy\[1\]'"):
        planner.plan(known, start, seed=0, scanned_xy=[start, (1.0, math.nan)])


def test_reserve_candidates_when_few_are_eligible_at_the_cap():
    """Fewer than min_candidates eligible with the cluster cap reached: the finer clustering's
    other candidates are added as reserves, ranked after the first clustering's (the target
    and the first ranks do not change); with enough eligible, or min_candidates 0, none."""
    from cps_planner.core.planner import candidate_order

    known, start = _two_frontiers()

    def plan(min_candidates, k_max=1):
        return ParentPlanner(ParentParams(
            min_gain_cells=0.0, final_k_max=8, min_candidates=min_candidates,
            frontier=FrontierParams(k_max=k_max))).plan(known, start, seed=0)
    off, on = plan(0), plan(5)
    assert off.reserve is None and 'frontier_reserve' not in off.stages_ms
    k = off.candidates_xy.shape[0]
    assert on.reserve is not None and on.reserve[:k].sum() == 0 and on.reserve[k:].all()
    assert on.candidates_xy.shape[0] > k and on.stages_ms['frontier_reserve'] > 0
    assert np.array_equal(on.candidates_xy[:k], off.candidates_xy)
    assert on.target_xy == off.target_xy
    order = candidate_order(on, 'eq1')
    first = candidate_order(off, 'eq1')
    assert np.array_equal(order[:first.size], first)
    assert on.reserve[order[first.size:]].all() and order.size > first.size
    # reserves in score order among themselves, whatever their score against the first
    rest = order[first.size:]
    assert np.all(np.diff(on.score[rest]) <= 0)
    # no reserve below the cap, or with enough eligible candidates
    assert plan(5, k_max=8).reserve is None
    assert plan(1).reserve is None
