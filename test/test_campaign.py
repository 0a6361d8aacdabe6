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
    assert m['parent_travel_m'] > 1.0 and len(m['child_travel_m']) == 2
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
