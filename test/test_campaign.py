"""Full campaigns through `cps-campaign`: every node its own process over real DDS.

A small polygon world written here keeps them short (<= 5 scans). One campaign runs clean and
every output is checked; one has its mapper SIGKILLed after scan 2 and must still finish with
no scan lost.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from ros_util import ROOT

from planning_maps import SMALL_WORLD  # noqa: E402  (the test yard, shared)


def _campaign(tmp_path, *extra, timeout=400):
    world = tmp_path / 'yard.yaml'
    world.write_text(SMALL_WORLD)
    out = tmp_path / 'out'
    cmd = [sys.executable, '-m', 'cps_planner.campaign', '--world', str(world), '--out',
           str(out), '--seed', '3', '--timeout-s', '300', *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    return r, out


def test_short_campaign_writes_every_output(tmp_path):
    r, out = _campaign(tmp_path, '--max-scans', '4')
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert '[campaign] scan 4' in r.stdout          # progress lines
    m = json.loads((out / 'metrics.json').read_text())
    for key in ('scans', 'coverage', 'parent_travel_m', 'child_travel_m', 'subgoal_retrievals',
                'final_parent_error_m', 'error_pct_of_travel', 'predicted_sigma_m',
                'plan_ms_p50', 'plan_ms_p95', 'wall_s', 'seed', 'world'):
        assert key in m, key
    assert m['scans'] == 4 and m['scans_on_disk'] == 4
    assert m['phase'] == 'finished'
    assert 0.3 < m['coverage'] <= 1.0
    assert m['parent_travel_m'] > 1.0 and len(m['child_travel_m']) == 3   # the default team
    assert 0.0 <= m['final_parent_error_m'] < 0.05
    assert m['predicted_sigma_m'] > 0
    assert all(v == 0 for v in m['exit_codes'].values()), m['exit_codes']
    # the model
    import open3d as o3d
    pcd = o3d.io.read_point_cloud(str(out / 'model.ply'))
    assert len(pcd.points) > 1000
    assert (out / 'report.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert len(list((out / 'scans').glob('*.pcd'))) == 4
    # the recording, read back with rosbags
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    with AnyReader([out / 'campaign.mcap'],
                   default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert {'/map', '/parent/pose', '/planner/status', '/cps/state'} <= set(topics)
        maps = [reader.deserialize(raw, c.msgtype) for c, _, raw in
                reader.messages(connections=[topics['/map']])]
    assert len(maps) >= 4
    last = np.asarray(maps[-1].data)
    assert (last == 0).sum() > 1000 and (last == 100).sum() > 100


def test_killed_mapper_is_restarted_and_no_scan_is_lost(tmp_path):
    r, out = _campaign(tmp_path, '--max-scans', '4', '--kill', 'mapper_node:2')
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert 'SIGKILL mapper_node' in r.stdout
    m = json.loads((out / 'metrics.json').read_text())
    assert m['restarts'].get('mapper_node', 0) >= 1
    assert m['scans'] == 4 and m['scans_on_disk'] == 4
    log = (out / 'logs' / 'mapper_node.log').read_text()
    assert 'resumed with' in log


def test_a_campaign_whose_coordinator_freezes_ends_stalled(tmp_path):
    """The coordinator SIGSTOPped after the first scan: nothing moves any more, and with
    `--stall-s 6` (no wall limit) cps-campaign ends the campaign as `stalled` on its own,
    saves what the mapper holds and writes the metrics; no scan is lost."""
    import os
    import re
    import signal
    import time

    world = tmp_path / 'yard.yaml'
    world.write_text(SMALL_WORLD)
    out = tmp_path / 'out'
    cmd = [sys.executable, '-m', 'cps_planner.campaign', '--world', str(world), '--out',
           str(out), '--seed', '3', '--stall-s', '6']
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         cwd=ROOT)
    lines, pid, stopped_at = [], None, None
    try:
        deadline = time.monotonic() + 300
        for line in p.stdout:
            lines.append(line)
            m = re.search(r'started coordinator_node \(pid (\d+)\)', line)
            if m:
                pid = int(m.group(1))
            if pid and stopped_at is None and re.search(r'\] scan 1 cycle', line):
                os.kill(pid, signal.SIGSTOP)
                stopped_at = time.monotonic()
            assert time.monotonic() < deadline, ''.join(lines[-40:])
        code = p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
        if pid:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    text = ''.join(lines)
    assert stopped_at is not None, text[-4000:]
    assert code == 1, text[-4000:]
    assert '[campaign] stalled: no progress for 6 s' in text, text[-4000:]
    mt = json.loads((out / 'metrics.json').read_text())
    assert mt['phase'] == 'stalled' and 'no progress for 6 s' in mt['reason']
    assert mt['scans'] >= 1 and mt['scans_on_disk'] == mt['scans']
    assert mt['exit_codes']['coordinator_node'] != 0        # it was frozen, then killed
    assert all(v == 0 for k, v in mt['exit_codes'].items() if k != 'coordinator_node'), \
        mt['exit_codes']


@pytest.mark.parametrize('module', ['cps_planner.campaign', 'cps_planner.fast_campaign'])
def test_world_the_team_cannot_start_in_is_refused_before_any_node(tmp_path, module):
    """A 1 m corridor 2.5 m long: the children's rings around the start (at its west end)
    have room for one child only (1.5 m east; 2 m and beyond are in or at the east wall).
    Both engines exit 2 at once with an error naming the field and the
    start; cps-campaign starts no node (before, world_node died four times, then a
    traceback) and leaves an earlier output folder alone. A missing world file: the same."""
    from PIL import Image

    img = np.zeros((40, 600), np.uint8)
    img[15:25, 5:30] = 254
    Image.fromarray(img).save(tmp_path / 'corridor.pgm')
    world = tmp_path / 'corridor.yaml'
    world.write_text('image: corridor.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n'
                     'negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n')
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'keep.txt').write_text('earlier run')
    for w, words in ((world, ['the team does not fit at its start', 'spacing_m',
                              'no free spot for child2']),
                     (tmp_path / 'missing.yaml', ["'path'", 'missing.yaml', 'cannot read'])):
        cmd = [sys.executable, '-m', module, '--world', str(w), '--out', str(out)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2, (r.stdout[-2000:], r.stderr[-2000:])
        assert 'Traceback' not in r.stderr, r.stderr[-2000:]
        for word in words:
            assert word in r.stderr, r.stderr[-2000:]
        assert (out / 'keep.txt').exists() and not (out / 'logs').exists()


def test_team_leaves_a_room_behind_a_07m_door_over_dds(tmp_path):
    """Six rooms behind 0.7 m doors, the team in the south-west one. With the mapper of
    before (`hit_depth_m` 0, no `see_through_frees`), which puts half the returns of a face
    on a cell edge in the cell in front of it, the map draws each door 5 cells wide, where
    0.3 m of clearance needs 7. Over DDS the two planner halves and get_plan fall back to
    the narrow clearance (0.25 m) on their own, and the fourth scan is taken in another
    room."""
    from cps_sim.map_io import write_map_server

    from planning_maps import offices

    write_map_server(offices(0.7), tmp_path / 'offices.yaml')
    (tmp_path / 'thick.yaml').write_text(
        'mapper_node:\n  ros__parameters:\n    hit_depth_m: 0.0\n'
        '    see_through_frees: false\n    see_through_next: false\n')
    out = tmp_path / 'out'
    cmd = [sys.executable, '-m', 'cps_planner.campaign', '--world',
           str(tmp_path / 'offices.yaml'), '--out', str(out), '--seed', '1',
           '--max-scans', '4', '--timeout-s', '300', '--params', str(tmp_path / 'thick.yaml')]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    m = json.loads((out / 'metrics.json').read_text())
    assert m['scans'] == 4 and m['phase'] == 'finished'
    assert all(v == 0 for v in m['exit_codes'].values()), m['exit_codes']
    first = m['stations'][0]
    assert first[1] < 4.0 and first[2] < 5.0                  # started in the SW room
    assert any(y > 6.6 or x > 4.0 for _, x, y in m['stations']), m['stations']
    log = (out / 'logs' / 'planner_node.log').read_text()
    assert 'with the narrow clearance 0.25 m' in log


def test_team_of_four_children_over_dds(tmp_path):
    """`--children 4`, as CPS-VIII flew: the world spawns four children, the total station
    measures them, the localizer places them and the planners place them (one pair spread in
    angle, the others anywhere in the AND region)."""
    r, out = _campaign(tmp_path, '--max-scans', '3', '--children', '4')
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    m = json.loads((out / 'metrics.json').read_text())
    assert m['scans'] == 3 and m['phase'] == 'finished'
    assert len(m['child_travel_m']) == 4 and sum(v > 0.5 for v in m['child_travel_m']) >= 2
    assert 0.0 <= m['final_parent_error_m'] < 0.05
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    with AnyReader([out / 'campaign.mcap'],
                   default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        topics = {c.topic for c in reader.connections}
    assert {f'/child{k}/pose' for k in range(1, 5)} <= topics, sorted(topics)
