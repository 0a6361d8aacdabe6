"""The in-process campaign engine (`cps_planner.fast_campaign`) on the small yard of
test_campaign.py: whole campaigns with the real cores, no DDS, about a second each."""
import json
import math

import pytest

from cps_planner.fast_campaign import (FastCampaignError, main, run_campaign, ScanState,
                                       TIMING_KEYS)
from cps_sim.world import load_world

from planning_maps import offices, SMALL_WORLD  # noqa: E402  (shared test worlds)
METRIC_KEYS = ('scans', 'coverage', 'parent_travel_m', 'child_travel_m', 'subgoal_retrievals',
               'final_parent_error_m', 'error_pct_of_travel', 'predicted_sigma_m',
               'plan_ms_p50', 'plan_ms_p95', 'wall_s', 'seed', 'world')


@pytest.fixture(scope='module')
def world_file(tmp_path_factory):
    path = tmp_path_factory.mktemp('yard') / 'yard.yaml'
    path.write_text(SMALL_WORLD)
    return path


@pytest.fixture(scope='module')
def world(world_file):
    return load_world(world_file)


@pytest.fixture(scope='module')
def full(world):
    lines = []
    return run_campaign(world, seed=3, progress=lines.append), lines


def _stable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


def test_campaign_until_done_covers_the_yard(full):
    res, lines = full
    assert res.phase == 'finished' and res.reason.startswith('planner done'), res.reason
    assert res.coverage >= 0.99
    assert res.scans >= 3 and len(res.history) == res.scans == len(res.stations)
    assert res.failures == ()
    assert res.parent_travel_m > 10.0 and all(t > 1.0 for t in res.child_travel_m)
    m = res.metrics()
    for key in METRIC_KEYS:
        assert key in m, key
    assert m['scans'] == res.scans and len(m['history']) == res.scans
    assert [h['scan'] for h in m['history']] == list(range(1, res.scans + 1))
    json.dumps(m)                                    # plain JSON types only
    # coverage and travel per scan grow; the last entry is the final state
    cov = [h.coverage for h in res.history]
    travel = [h.parent_travel_m for h in res.history]
    assert cov == sorted(cov) and travel == sorted(travel)
    assert cov[-1] == pytest.approx(res.coverage)
    assert travel[-1] == pytest.approx(res.parent_travel_m)
    assert res.plan_ms and all(t > 0 for t in res.plan_ms)
    assert any('scan 1 ' in s for s in lines) and lines[-1].startswith('[fast] finished')


def test_same_seed_gives_the_same_campaign(world, full):
    res, _ = full
    again = run_campaign(world, seed=3, progress=None)
    assert _stable(again.metrics(tracks=True)) == _stable(res.metrics(tracks=True))
    assert (again.grid.data == res.grid.data).all()
    other = run_campaign(world, seed=4, max_scans=2, progress=None)
    assert other.history[1] != res.history[1]        # the seed does reach the noise


def test_error_stays_within_the_predicted_sigma(full):
    """What holds per scan: error <= 4 sigma + 1 mm, and the predicted yaw sigma never
    falls below that of the first resection. Neither sigma need grow from scan to scan: the
    yaw error's lever arm changes with the station, and a child that stays where it was
    located from an earlier station carries that station's frame, without the noise of the
    resections since, into the next resection."""
    res, _ = full
    h: list[ScanState] = list(res.history)
    assert h[0].predicted_sigma_m == 0.0 and h[0].error_m == pytest.approx(0.0, abs=1e-12)
    assert all(s.predicted_sigma_m > 0 for s in h[1:])
    for s in h:
        assert s.error_m <= 4.0 * s.predicted_sigma_m + 1e-3, s
        assert math.hypot(s.est_xy[0] - s.true_xy[0], s.est_xy[1] - s.true_xy[1]) == \
            pytest.approx(s.error_m)
    yaw = [s.predicted_sigma_yaw_rad for s in h]
    assert yaw[0] == 0.0 and all(b >= yaw[1] * (1 - 1e-9) for b in yaw[1:]), yaw
    assert res.predicted_sigma_m == pytest.approx(h[-1].predicted_sigma_m)
    assert res.final_parent_error_m == pytest.approx(h[-1].error_m)


def test_random_child_strategy_and_three_children_run(world):
    res = run_campaign(world, seed=2, child_strategy='random', max_scans=3, progress=None)
    assert res.phase == 'finished' and res.scans == 3 and res.reason == 'max_scans 3 reached'
    assert res.child_strategy == 'random'
    three = run_campaign(world, seed=2, children=3, max_scans=2, progress=None)
    assert three.scans == 2 and len(three.child_travel_m) == 3


def test_parameter_overrides_reach_the_nodes(world):
    # flat: every node declaring min_gain_cells (the parent planner) -> done after scan 1
    res = run_campaign(world, seed=3, params={'min_gain_cells': 1e9}, progress=None)
    assert res.phase == 'finished' and res.scans == 1
    assert 'nothing left to see' in res.reason
    # by node, as a --params YAML
    res = run_campaign(world, seed=3, progress=None,
                       params={'coordinator_node': {'ros__parameters': {'max_scans': 2}}})
    assert res.scans == 2


def test_refused_measurements_fail_after_max_retries(world):
    # the children start 2 m from the parent: out of a 1.5 m total station's reach
    res = run_campaign(world, seed=3, progress=None,
                       params={'total_station_node': {'max_range_m': 1.5},
                               'coordinator_node': {'max_retries': 2}})
    assert res.phase == 'failed' and res.scans == 0
    assert len(res.failures) == 3 and res.retries_last == 3
    assert 'measurement points' in res.failures[0] and 'out of range' in res.failures[0]
    assert 'never located' in res.reason


@pytest.mark.parametrize('kw, field', [
    (dict(parent_strategy='greedy'), 'parent_strategy'),
    (dict(child_strategy='greedy'), 'child_strategy'),
    (dict(children=1), 'children'),
    (dict(params={'no_such_param': 1}), 'no_such_param'),
    (dict(params={'mapper_node': {'resolution': 'fine'}}), 'mapper_node.resolution'),
    (dict(params={'laser_scanner_node': {'max_range_m': -1.0}}), 'max_range_m'),
])
def test_bad_input_names_the_field(world, kw, field):
    with pytest.raises(FastCampaignError, match=field):
        run_campaign(world, progress=None, **kw)


def test_cli_prints_json_and_writes_metrics(world_file, tmp_path, capsys):
    out = tmp_path / 'out'
    code = main(['--world', str(world_file), '--seed', '3', '--max-scans', '2',
                 '--out', str(out)])
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(s.startswith('[fast] scan 2') for s in lines)
    last = json.loads(lines[-1])
    assert last['scans'] == 2 and 'history' not in last and last['seed'] == 3
    saved = json.loads((out / 'metrics.json').read_text())
    assert len(saved['history']) == 2 and saved['coverage'] == last['coverage']
    assert (out / 'map.yaml').exists() and (out / 'map.pgm').exists()


@pytest.fixture(scope='module')
def open_yard():
    """The shared yard map with its fence ring made free: its free space reaches the image's
    edge, as in an outdoor map cut where the recording ended."""
    from pathlib import Path

    from cps_sim.map_io import read_map_server

    path = Path(__file__).resolve().parents[2] / 'shared' / 'maps' / \
        'simple_building_yard.yaml'
    if not path.is_file():
        pytest.skip(f'{path} not present')
    g = read_map_server(path)
    d = g.data.copy()
    d[[0, -1], :] = 0
    d[:, [0, -1]] = 0
    return g.copy(d)


def test_open_map_campaign_covers_it(open_yard):
    from cps_sim.world import world_from_grid

    w = world_from_grid(open_yard, name='open_yard')
    assert w.grid.meta['closed_border_cells'] > 0
    res = run_campaign(w, seed=1, progress=None)
    assert res.phase == 'finished' and res.coverage >= 0.99, res.reason


def test_planner_error_is_a_failure_not_done(world):
    # planners that read every known cell as occupied (occupied_thresh 0) find the parent
    # in an occupied cell after the first scan: the planner's status is 'error', which
    # coordinator_node counts as a failure (retries, then 'failed'), not as "nothing left
    # to see"
    on = {'ros__parameters': {'occupied_thresh': 0}}
    res = run_campaign(world, seed=3, progress=None,
                       params={'parent_planner_node': on, 'child_planner_node': on,
                               'coordinator_node': {'max_retries': 1}})
    assert res.phase == 'failed' and res.scans == 1
    assert len(res.failures) == 2
    assert all('planner: error' in f and "'parent_xy'" in f and 'occupied' in f
               for f in res.failures)


def test_map_in_another_form_is_covered(tmp_path):
    """A map as other tools write them: the shared small_house at 0.05 m/cell (the mapper
    keeps 0.1 m), unknown (205) outside its walls as SLAM maps have, a far-off origin, as a
    PNG with negate: 1. The campaign covers it as it covers the original (0.993)."""
    from pathlib import Path

    import numpy as np
    from PIL import Image
    from scipy import ndimage

    src = Path(__file__).resolve().parents[2] / 'shared' / 'maps' / 'small_house.pgm'
    if not src.is_file():
        pytest.skip(f'{src} not present')
    img = np.array(Image.open(src))
    free = img > 200
    img[ndimage.distance_transform_edt(~free) > 2] = 205
    fine = np.kron(img, np.ones((2, 2), np.uint8))
    Image.fromarray(255 - fine).save(tmp_path / 'house.png')
    (tmp_path / 'house.yaml').write_text(
        'image: house.png\nmode: trinary\nresolution: 0.05\norigin: [-250.0, 1300.5, 0.0]\n'
        'negate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\n')
    res = run_campaign(tmp_path / 'house.yaml', seed=1, progress=None)
    assert res.phase == 'finished' and res.coverage >= 0.99, (res.reason, res.coverage)


def test_comb_of_channels_is_covered():
    """A map nobody here drew: nine parallel 1.9 m channels joined by a 2 m crossing. With
    the paper's clustering alone one K-means cluster served two border fragments and the
    campaign ended at 0.971 with the west channel half unseen; every fragment gets a
    candidate before "nothing left to see" (split_fragments), and the campaign covers it."""
    import numpy as np

    from cps_msgs_py.grid import GridMap
    from cps_sim.world import world_from_grid

    d = np.zeros((200, 200), np.int8)
    d[:5], d[-5:], d[:, :5], d[:, -5:] = 100, 100, 100, 100
    for k in range(20, 200, 20):
        d[:, k] = 100
        d[90:110, k] = 0
    w = world_from_grid(GridMap(data=d, resolution=0.1), name='comb')
    res = run_campaign(w, seed=1, progress=None)
    assert res.phase == 'finished' and res.coverage >= 0.99, (res.coverage, res.reason)


def test_rooms_behind_07m_doors_are_entered():
    """Six rooms whose 0.7 m doors a 0.3 m robot fits through with a cell to spare (7 free
    cells on the 0.1 m grid; the coverage counts them reachable). The walls' faces lie on
    cell edges. With the mapper of before (`hit_depth_m` 0, no `see_through_frees`) half the
    returns from a face land in the cell in front of it by the sign of the range noise,
    every wall is drawn a cell thick and each door 5 cells wide: with the configured 0.3 m
    alone the team never left the room it started in (3 scans, coverage 0.25). The
    planners' last resort, every robot with 0.25 m of clearance when nothing is left to plan
    with 0.3 m (`narrow_radius_m`), takes the team through. The mapper's defaults (each
    return 2 cm on into its wall, `see_through_frees` with `see_through_next`) draw the
    doors as they are, most of them at least: with 0.3 m and no last resort the team gets
    through into most rooms (coverage 0.953 measured)."""
    from cps_sim.world import world_from_grid

    w = world_from_grid(offices(0.7), name='offices', start_xy=(2.05, 2.55))
    thick = {'ros__parameters': {'hit_depth_m': 0.0, 'see_through_frees': False,
                                 'see_through_next': False}}
    res = run_campaign(w, seed=1, progress=None, params={'mapper_node': thick})
    assert res.phase == 'finished' and res.coverage >= 0.99, (res.coverage, res.reason)
    rooms = {(int(x // 4.0), int(y > 6.6)) for _, x, y in res.stations if not 5.0 < y < 6.6}
    assert len(rooms) >= 3, res.stations
    off = {'ros__parameters': {'narrow_radius_m': 0.0}}
    res = run_campaign(w, seed=1, progress=None, max_scans=6,
                       params={'parent_planner_node': off, 'child_planner_node': off,
                               'mapper_node': thick})
    assert res.coverage < 0.5 and res.scans < 6, (res.coverage, res.scans)
    res = run_campaign(w, seed=1, progress=None,
                       params={'parent_planner_node': off, 'child_planner_node': off})
    assert res.phase == 'finished' and res.coverage >= 0.9, (res.coverage, res.reason)
    rooms = {(int(x // 4.0), int(y > 6.6)) for _, x, y in res.stations if not 5.0 < y < 6.6}
    assert len(rooms) >= 3, res.stations


def test_rotated_map_is_covered(tmp_path):
    """A map_server map whose origin has a yaw (0.5 rad) and a far-off position: the world
    stands at an angle in `map`, so its walls cross the mapper's axis-aligned cells instead
    of lying on their edges. The campaign covers it, and every scan station lies in a cell
    that is free in the rotated truth."""
    from pathlib import Path

    import numpy as np

    src = Path(__file__).resolve().parents[2] / 'shared' / 'maps' / 'small_house.pgm'
    if not src.is_file():
        pytest.skip(f'{src} not present')
    (tmp_path / 'house.yaml').write_text(
        f'image: {src}\nmode: trinary\nresolution: 0.1\norigin: [-37.3, 12.7, 0.5]\n'
        'negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n')
    w = load_world(tmp_path / 'house.yaml')
    assert w.grid.origin_yaw == pytest.approx(0.5)
    res = run_campaign(w, seed=1, progress=None)
    assert res.phase == 'finished' and res.coverage >= 0.99, (res.coverage, res.reason)
    xy = np.array([(x, y) for _, x, y in res.stations])
    assert (w.grid.value_at(xy[:, 0], xy[:, 1]) == 0).all(), res.stations
    # the stations are spread over the house, not bunched in its first room
    assert np.ptp(xy, axis=0).min() > 5.0, res.stations
