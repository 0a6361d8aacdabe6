"""World + total station + localizer as real processes: CPS estimates within their covariance,
bad measurement epochs rejected with a named field while the node keeps working."""
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import create_cloud
from cps_msgs_py.measurements import measurements_to_msg
from cps_msgs_py.pose import path_to_msg, pose_from_msg, stamp_to_ns
from cps_planner.core.measurement import make_epoch
from ros_util import Client, Nodes, ROOT, ros_domain, wait_for

WORLD = str(ROOT / 'worlds' / 'default_campus.yaml')


@pytest.fixture(scope='module')
def team(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('loc')
    with ros_domain() as dom:
        nodes = Nodes(dom, tmp)
        nodes.start('world_node', 'cps_sim.nodes.world_node',
                    {'world_file': WORLD, 'sim_rate': 50.0})
        nodes.start('total_station_node', 'cps_sim.nodes.total_station_node',
                    {'world_file': WORLD, 'use_sim_time': True, 'seed': 5})
        nodes.start('localizer_node', 'cps_planner.nodes.localizer_node',
                    {'initial_x': 22.0, 'initial_y': 30.0, 'use_sim_time': True,
                     'state_file': str(tmp / 'loc_state.npz')})
        c = Client(dom)
        for r in ('parent', 'child1', 'child2'):
            c.subscribe(f'/sim/{r}/true_pose', PoseStamped, qos.POSE)
            c.subscribe(f'/{r}/pose', PoseWithCovarianceStamped, qos.POSE)
            c.subscribe(f'/{r}/driver_status', DiagnosticStatus, qos.STATUS)
        try:
            yield nodes, c
        finally:
            c.close()
            nodes.stop_all(check=True)


def _nees_xy(est, truth):
    e = np.array([est.x_m - truth.x_m, est.y_m - truth.y_m])
    return float(e @ np.linalg.solve(est.cov[:2, :2], e))


def _latest(c, topic):
    return pose_from_msg(c.wait_message(topic, 20))   # waits for the first one if need be


def test_cps_cycle_estimates_within_covariance(team):
    nodes, c = team
    c.wait_message('/parent/pose', 30)
    res = c.call_until(Trigger, '/parent/total_station/measure_points')
    assert res.success, res.message
    for ch in ('child1', 'child2'):
        est = pose_from_msg(c.wait_message(f'/{ch}/pose', 20), expected_frame='map')
        truth = _latest(c, f'/sim/{ch}/true_pose')
        assert np.hypot(est.x_m - truth.x_m, est.y_m - truth.y_m) < 0.02
        assert _nees_xy(est, truth) < 16.0     # ~4 sigma in 2 dof
    # the parent drives 6 m east while the children stand, then resects
    pub = c.publisher('/parent/cmd_path', Path, qos.COMMAND)
    c.wait_subscribers(pub)
    p0 = _latest(c, '/sim/parent/true_pose')
    pub.publish(path_to_msg(np.array([[p0.x_m, p0.y_m], [p0.x_m + 6.0, p0.y_m]]), stamp=99))
    c.wait_message('/parent/driver_status', 30, pred=lambda m: any(
        kv.key == 'state' and kv.value == 'arrived' for kv in m.values))
    wait_for(lambda: abs(_latest(c, '/sim/parent/true_pose').x_m - (p0.x_m + 6)) < 1e-3, 10,
             'true parent pose at the new station')
    n_before = len(c.messages('/parent/pose'))
    res = c.call(Trigger, '/parent/total_station/measure_resection')
    assert res.success, res.message
    c.wait_message('/parent/pose', 20, count=n_before + 1)
    est = _latest(c, '/parent/pose')
    truth = _latest(c, '/sim/parent/true_pose')
    err = np.hypot(est.x_m - truth.x_m, est.y_m - truth.y_m)
    sd = np.sqrt(est.cov[0, 0] + est.cov[1, 1])
    assert 0 < sd < 0.01
    assert err < 0.02
    assert _nees_xy(est, truth) < 16.0
    assert abs(est.yaw_rad - truth.yaw_rad) < 5 * np.sqrt(est.cov[5, 5]) + 1e-6


def test_bad_epochs_are_logged_and_node_keeps_working(team):
    nodes, c = team
    loc = nodes.procs[2]
    c.subscribe('/localizer/status', DiagnosticStatus, qos.STATUS)
    pub = c.publisher('/parent/total_station/points', PointCloud2, qos.MEASUREMENT)
    c.wait_subscribers(pub)
    ep = make_epoch([0, 1], [[5.0, 0.1, 0.0], [float('nan'), 1.0, 0.0]],
                    [[1e-6, 1e-11, 1e-11]] * 2)
    pub.publish(create_cloud(ep, 'parent/total_station', stamp=1))  # bypasses validation
    wait_for(lambda: 'range' in loc.log_text() and 'rejected' in loc.log_text(), 15,
             'the NaN range logged')
    st = c.wait_message('/localizer/status', 10, pred=lambda m: any(
        kv.key == 'epoch_stamp_ns' and kv.value == '1' for kv in m.values))
    vals = {kv.key: kv.value for kv in st.values}
    assert vals['accepted'] == 'False' and 'range' in vals['reason']
    ok = make_epoch([0], [[5.0, 0.1, 0.0]], [[1e-6, 1e-11, 1e-11]])
    pub.publish(measurements_to_msg(ok, 'odom', stamp=2))
    wait_for(lambda: "'odom'" in loc.log_text() or 'odom' in loc.log_text(), 15,
             'the wrong frame logged')
    pub.publish(create_cloud(np.zeros((3, 3), np.float32), 'parent/total_station'))
    wait_for(lambda: loc.log_text().count('rejected') >= 3, 15, 'a cloud without fields')
    assert loc.alive()
    # still working: a real epoch is accepted afterwards
    n = len(c.messages('/child1/pose'))
    assert c.call(Trigger, '/parent/total_station/measure_points').success
    c.wait_message('/child1/pose', 20, count=n + 1)


def test_restart_restores_state(team):
    nodes, c = team
    loc = nodes.procs[2]
    before = _latest(c, '/parent/pose')
    n = len(c.messages('/parent/pose'))
    loc.stop()
    assert loc.returncode() == 0
    loc.start()
    wait_for(lambda: 'restored from' in loc.log_text(), 30, 'the restored state logged')
    c.wait_message('/parent/pose', 20, count=n + 1)
    after = _latest(c, '/parent/pose')
    assert (after.x_m, after.y_m) == pytest.approx((before.x_m, before.y_m), abs=1e-9)
    assert np.allclose(after.cov, before.cov)
    assert stamp_to_ns(c.messages('/parent/pose')[-1].header.stamp) > 0
