"""cps_msgs_py.pose: poses, paths, quaternions and stamps through rclpy serialisation."""
import math

from builtin_interfaces.msg import Time
from geometry_msgs.msg import (Pose, PoseStamped, PoseWithCovariance,
                               PoseWithCovarianceStamped)
from hypothesis import given, settings, strategies as st
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.time import Time as RclpyTime
from scipy.spatial.transform import Rotation

from cps_msgs_py import pose
from cps_msgs_py.pose import PoseError


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


coord = st.floats(-1e5, 1e5, allow_nan=False)
angle = st.floats(-10.0, 10.0, allow_nan=False)


def random_cov(seed):
    a = np.random.default_rng(seed).normal(size=(6, 6))
    return a @ a.T


@settings(max_examples=80, deadline=None)
@given(coord, coord, coord, angle, st.integers(0, 2 ** 32 - 1),
       st.integers(-2 ** 31 * 10 ** 9, (2 ** 31 - 1) * 10 ** 9))
def test_pose_round_trip(x, y, z, yaw, seed, ns):
    cov = random_cov(seed)
    msg = roundtrip(pose.pose_to_msg(x, y, z, yaw, cov, 'map', ns))
    assert msg.header.frame_id == 'map'
    assert pose.stamp_to_ns(msg.header.stamp) == ns
    got = pose.pose_from_msg(msg, expected_frame='map')
    gx, gy, gz, gyaw, gcov = got                     # unpacks as a 5-tuple
    assert (gx, gy, gz) == (x, y, z)
    assert abs(wrap(gyaw - yaw)) < 1e-9
    np.testing.assert_array_equal(gcov, cov)
    assert got.yaw_rad == gyaw
    st_msg = roundtrip(pose.pose_stamped(x, y, z, yaw, 'map', ns))
    sx, sy, sz, syaw, scov = pose.pose_from_msg(st_msg, 'map')
    assert (sx, sy, sz) == (x, y, z) and abs(wrap(syaw - yaw)) < 1e-9
    np.testing.assert_array_equal(scov, np.zeros((6, 6)))


def test_headerless_messages():
    ps = pose.pose_to_msg(1.0, 2.0, 0.5, 0.3, np.eye(6) * 0.01)
    for msg in (ps.pose, ps.pose.pose):
        assert isinstance(msg, (Pose, PoseWithCovariance))
        x, y, z, yaw, cov = pose.pose_from_msg(msg)
        assert (x, y, z) == (1.0, 2.0, 0.5) and yaw == pytest.approx(0.3)
    np.testing.assert_array_equal(pose.pose_from_msg(ps.pose).cov, np.eye(6) * 0.01)
    with pytest.raises(PoseError, match=r"'header' = None.*'map'"):
        pose.pose_from_msg(ps.pose.pose, expected_frame='map')


def test_general_quaternion_gives_its_yaw():
    rot = Rotation.from_euler('ZYX', [1.2, 0.3, -0.4])
    msg = PoseStamped()
    msg.header.frame_id = 'map'
    qx, qy, qz, qw = rot.as_quat()
    msg.pose.orientation.x, msg.pose.orientation.y = qx, qy
    msg.pose.orientation.z, msg.pose.orientation.w = qz, qw
    assert pose.pose_from_msg(msg).yaw_rad == pytest.approx(1.2)


@settings(max_examples=80, deadline=None)
@given(st.floats(-math.pi + 1e-3, math.pi - 1e-3), st.floats(-1.5, 1.5),
       st.floats(-math.pi + 1e-3, math.pi - 1e-3))
def test_quaternion_to_rpy_matches_scipy(yaw, pitch, roll):
    q = Rotation.from_euler('ZYX', [yaw, pitch, roll]).as_quat()      # x, y, z, w
    r, p, y = pose.quaternion_to_rpy(q)
    assert (r, p, y) == pytest.approx((roll, pitch, yaw), abs=1e-7)
    assert pose.quaternion_to_yaw(q) == pytest.approx(yaw, abs=1e-7)


def test_quaternion_helpers_vectorised():
    yaws = np.linspace(-3.1, 3.1, 25)
    q = pose.yaw_to_quaternion(yaws)
    assert q.shape == (25, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    np.testing.assert_allclose(pose.quaternion_to_yaw(q), yaws, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q).as_euler('ZYX')[:, 0], yaws, atol=1e-12)
    assert pose.yaw_to_quaternion(math.pi / 2) == pytest.approx(
        (0, 0, math.sqrt(0.5), math.sqrt(0.5)))
    rolls, pitches, _ = pose.quaternion_to_rpy(q)
    np.testing.assert_allclose(rolls, 0, atol=1e-12)
    np.testing.assert_allclose(pitches, 0, atol=1e-12)


def test_stamps():
    for ns in (0, 1, 1_700_000_000_123_456_789, -1, -1_500_000_000):
        t = pose.ns_to_stamp(ns)
        assert 0 <= t.nanosec < 10 ** 9
        assert pose.stamp_to_ns(roundtrip(t)) == ns
    assert pose.stamp_to_ns(Time(sec=3, nanosec=5)) == 3_000_000_005
    assert pose.stamp_to_ns(RclpyTime(nanoseconds=42)) == 42
    assert pose.stamp_to_ns(None) == 0
    m = pose.pose_stamped(0, 0, 0, 0, 'map', RclpyTime(nanoseconds=7_000_000_001))
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (7, 1)
    with pytest.raises(PoseError, match=r"'stamp_ns' = 9223372036854775807"):
        pose.ns_to_stamp(2 ** 63 - 1)
    with pytest.raises(PoseError, match=r"'stamp_ns' = 1.5"):
        pose.ns_to_stamp(1.5)
    with pytest.raises(PoseError, match=r"'stamp' = 'noon'"):
        pose.stamp_to_ns('noon')


def test_path_round_trip():
    rng = np.random.default_rng(7)
    a = np.column_stack([rng.normal(size=(30, 2)) * 50, rng.uniform(-3, 3, 30)])
    msg = roundtrip(pose.path_to_msg(a, 'map', 5 * 10 ** 9))
    assert len(msg.poses) == 30
    assert all(p.header.frame_id == 'map' and p.header.stamp.sec == 5 for p in msg.poses)
    back = pose.path_from_msg(msg, expected_frame='map')
    np.testing.assert_array_equal(back[:, :2], a[:, :2])
    np.testing.assert_allclose(wrap(back[:, 2] - a[:, 2]), 0, atol=1e-12)
    # the per-pose headers are independent objects
    msg.poses[0].header.frame_id = 'other'
    assert msg.poses[1].header.frame_id == 'map'


def test_path_xy_gets_headings():
    xy = np.array([[0, 0], [1, 0], [1, 2], [0, 2]], dtype=float)
    back = pose.path_from_msg(pose.path_to_msg(xy, 'map'))
    np.testing.assert_allclose(back[:, 2], [0, math.pi / 2, math.pi, math.pi])
    one = pose.path_from_msg(pose.path_to_msg(xy[:1], 'map'))
    np.testing.assert_array_equal(one, [[0, 0, 0]])
    assert pose.path_from_msg(Path()).shape == (0, 3)


# -- validation -----------------------------------------------------------------------------
@pytest.mark.parametrize('k', ['x', 'y', 'z'])
def test_error_non_finite_position(k):
    msg = pose.pose_to_msg(1, 2, 3, 0.1)
    setattr(msg.pose.pose.position, k, math.nan)
    with pytest.raises(PoseError, match=rf"'pose.pose.position.{k}' = nan"):
        pose.pose_from_msg(msg)
    st_msg = pose.pose_stamped(1, 2, 3, 0.1)
    setattr(st_msg.pose.position, k, math.inf)
    with pytest.raises(PoseError, match=rf"'pose.position.{k}' = inf"):
        pose.pose_from_msg(st_msg)
    args = {'x': 1.0, 'y': 2.0, 'z': 3.0}
    args[k] = math.nan
    with pytest.raises(PoseError, match=rf"'{k}' = nan"):
        pose.pose_to_msg(args['x'], args['y'], args['z'], 0.0)


def test_error_yaw_not_finite():
    with pytest.raises(PoseError, match=r"'yaw' = inf"):
        pose.pose_stamped(0, 0, 0, math.inf)


def test_error_quaternion():
    msg = pose.pose_stamped(0, 0, 0, 0.5)
    msg.pose.orientation.w = 2.0
    with pytest.raises(PoseError, match=r"'pose.orientation' = \(.*2.0\).*unit quaternion"):
        pose.pose_from_msg(msg)
    msg.pose.orientation.x, msg.pose.orientation.y = 0.0, 0.0
    msg.pose.orientation.z, msg.pose.orientation.w = 0.0, 0.0
    with pytest.raises(PoseError, match=r"'pose.orientation'.*norm 0"):
        pose.pose_from_msg(msg)
    msg.pose.orientation.y = math.nan
    with pytest.raises(PoseError, match=r"'pose.orientation.y' = nan"):
        pose.pose_from_msg(msg)


def test_error_covariance():
    cov = np.eye(6)
    cov[0, 1] = 0.5
    with pytest.raises(PoseError, match=r"'cov6\[1\]' = 0.5.*symmetric"):
        pose.pose_to_msg(0, 0, 0, 0, cov)
    msg = pose.pose_to_msg(0, 0, 0, 0, np.eye(6))
    msg.pose.covariance[6] = 0.25
    with pytest.raises(PoseError, match=r"'pose.covariance\[1\]' = 0.0.*\[1,0\] = 0.25"):
        pose.pose_from_msg(msg)
    msg = pose.pose_to_msg(0, 0, 0, 0, np.eye(6))
    msg.pose.covariance[14] = math.nan
    with pytest.raises(PoseError, match=r"'pose.covariance\[14\]' = nan.*finite"):
        pose.pose_from_msg(msg)
    with pytest.raises(PoseError, match=r"'cov6\[35\]' = -1.0.*>= 0"):
        pose.pose_to_msg(0, 0, 0, 0, np.diag([1, 1, 1, 1, 1, -1.0]))
    with pytest.raises(PoseError, match=r"'cov6' = \(3, 3\)"):
        pose.pose_to_msg(0, 0, 0, 0, np.eye(3))


def test_error_frame():
    msg = pose.pose_to_msg(0, 0, 0, 0, frame_id='odom')
    with pytest.raises(PoseError, match=r"'header.frame_id' = 'odom'.*'map'"):
        pose.pose_from_msg(msg, expected_frame='map')
    path = pose.path_to_msg(np.zeros((2, 3)), 'odom')
    with pytest.raises(PoseError, match=r"'header.frame_id' = 'odom'"):
        pose.path_from_msg(path, expected_frame='map')
    with pytest.raises(PoseError, match=r"'frame_id' = None"):
        pose.pose_stamped(0, 0, 0, 0, None)


def test_error_path():
    with pytest.raises(PoseError, match=r"'path' = \(3, 4\)"):
        pose.path_to_msg(np.zeros((3, 4)), 'map')
    with pytest.raises(PoseError, match=r"'path\[2\].yaw' = nan"):
        pose.path_to_msg(np.array([[0, 0, 0], [1, 1, 0], [2, 2, math.nan]]), 'map')
    msg = pose.path_to_msg(np.zeros((3, 2)), 'map')
    msg.poses[1].pose.position.y = math.inf
    with pytest.raises(PoseError, match=r"'poses\[1\].pose.position.y' = inf"):
        pose.path_from_msg(msg)
    msg = pose.path_to_msg(np.zeros((3, 2)), 'map')
    msg.poses[2].pose.orientation.w = 0.5
    with pytest.raises(PoseError, match=r"'poses\[2\].pose.orientation'.*norm 0.5"):
        pose.path_from_msg(msg)


def test_pose_with_covariance_stamped_type():
    assert isinstance(pose.pose_to_msg(0, 0, 0, 0), PoseWithCovarianceStamped)
