"""Poses, paths, quaternions and stamps: numpy/float <-> geometry_msgs / nav_msgs messages.

Planar robots: a pose is (x, y, z, yaw) in metres and radians, z up (REP-103); the
orientation is a rotation about z only when we write it, and any unit quaternion is accepted
on read (`quaternion_to_rpy` gives roll and pitch too).

Covariance: 6x6, row-major, order (x, y, z, rot_x, rot_y, rot_z), units m² / rad²
(geometry_msgs/PoseWithCovariance). Messages that carry none give a zero matrix on read.

Validation: `PoseError(ValueError)` naming the field and its value for NaN/inf positions,
NaN or non-unit quaternions, NaN or asymmetric covariances, negative variances and a frame
other than `expected_frame`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.topics import MAP_FRAME

NS_PER_S = 1_000_000_000
QUATERNION_NORM_TOL = 1e-3       # |‖q‖ - 1| allowed on read (float32 producers)
COVARIANCE_SYMMETRY_TOL = 1e-9   # relative to the largest |entry|

_INT32_MIN, _INT32_MAX = -2 ** 31, 2 ** 31 - 1


class PoseError(FieldError):
    """A pose, path or stamp is malformed; the message names the field and its value."""

    template = 'invalid pose field {field!r} = {value!r}: {reason}'


class PoseXYZYaw(NamedTuple):
    """A planar pose read from a message. Unpacks as (x, y, z, yaw, cov)."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    cov: np.ndarray      # (6, 6) float64, m² / rad²; zeros when the message had none


# -- stamps ---------------------------------------------------------------------------------
def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (or rclpy.time.Time, or int ns) -> integer nanoseconds."""
    if stamp is None:
        return 0
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
        return int(stamp)
    if hasattr(stamp, 'nanoseconds'):                  # rclpy.time.Time
        return int(stamp.nanoseconds)
    try:
        sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    except AttributeError:
        raise PoseError('stamp', stamp, 'must be a builtin_interfaces/Time or int ns') from None
    if not 0 <= nanosec < NS_PER_S:
        raise PoseError('stamp.nanosec', nanosec, f'must be in [0, {NS_PER_S})')
    return sec * NS_PER_S + nanosec


def ns_to_stamp(ns: int):
    """Integer nanoseconds -> builtin_interfaces/Time (floor division: nanosec in [0, 1e9))."""
    from builtin_interfaces.msg import Time

    if isinstance(ns, bool) or not isinstance(ns, (int, np.integer)):
        raise PoseError('stamp_ns', ns, 'must be an integer number of nanoseconds')
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise PoseError('stamp_ns', ns, 'seconds do not fit builtin_interfaces/Time (int32)')
    return Time(sec=sec, nanosec=nanosec)


def to_stamp(stamp):
    """None (time zero), int ns, rclpy.time.Time or builtin_interfaces/Time -> Time message."""
    if stamp is None:
        return ns_to_stamp(0)
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
        return ns_to_stamp(stamp)
    if hasattr(stamp, 'to_msg'):                       # rclpy.time.Time
        return stamp.to_msg()
    stamp_to_ns(stamp)                                 # validates sec / nanosec
    return stamp


# -- quaternions ----------------------------------------------------------------------------
def yaw_to_quaternion(yaw):
    """Rotation about z -> quaternion (x, y, z, w). Scalar -> tuple; array (...) -> (..., 4)."""
    if np.ndim(yaw) == 0:
        h = 0.5 * float(yaw)
        return (0.0, 0.0, math.sin(h), math.cos(h))
    h = 0.5 * np.asarray(yaw, dtype=float)
    zeros = np.zeros_like(h)
    return np.stack([zeros, zeros, np.sin(h), np.cos(h)], axis=-1)


def _quat_array(q) -> np.ndarray:
    if hasattr(q, 'w'):
        return np.array([q.x, q.y, q.z, q.w], dtype=float)
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (4,):
        raise PoseError('quaternion', q.shape, 'must be (x, y, z, w) or shaped (..., 4)')
    return q


def quaternion_to_rpy(q):
    """Quaternion (x, y, z, w) -> (roll, pitch, yaw), rad, intrinsic Z-Y-X (yaw-pitch-roll).

    `q` is a geometry_msgs/Quaternion, a 4-sequence or an array (..., 4) (normalised here);
    the result is a tuple of floats or three arrays (...). Pitch is clipped to ±pi/2.
    """
    arr = _quat_array(q)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(arr / norm, -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    if arr.ndim == 1:
        return float(roll), float(pitch), float(yaw)
    return roll, pitch, yaw


def quaternion_to_yaw(q):
    """Quaternion -> yaw about z, rad in (-pi, pi] (the Z-Y-X yaw; see `quaternion_to_rpy`)."""
    return quaternion_to_rpy(q)[2]


# -- validation -----------------------------------------------------------------------------
def _check_finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PoseError(name, value, 'must be a number') from None
    if not math.isfinite(v):
        raise PoseError(name, value, 'must be finite')
    return v


def _check_quaternion(prefix: str, q) -> tuple[float, float, float, float]:
    comps = (q.x, q.y, q.z, q.w)
    for k, c in zip('xyzw', comps):
        if not math.isfinite(c):
            raise PoseError(f'{prefix}.{k}', c, 'must be finite')
    norm = math.sqrt(sum(c * c for c in comps))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise PoseError(prefix, comps, f'must be a unit quaternion (norm {norm:.6g})')
    return comps


def check_covariance(cov, name: str = 'covariance') -> np.ndarray:
    """Validate a 6x6 pose covariance (36 values row-major or (6, 6)); returns (6, 6) float64.

    Finite, symmetric (to 1e-9 relative) and with a non-negative diagonal, else PoseError.
    """
    c = np.asarray(cov, dtype=float)
    if c.size != 36:
        raise PoseError(name, c.shape, 'must hold 36 values (6x6 row-major)')
    c = c.reshape(6, 6)
    bad = ~np.isfinite(c)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise PoseError(f'{name}[{6 * i + j}]', float(c[i, j]), 'must be finite')
    scale = max(float(np.abs(c).max()), 1e-300)
    asym = np.abs(c - c.T)
    if asym.max() > COVARIANCE_SYMMETRY_TOL * scale:
        i, j = np.unravel_index(int(np.argmax(asym)), asym.shape)
        raise PoseError(f'{name}[{6 * i + j}]', float(c[i, j]),
                        f'must be symmetric: [{i},{j}] != [{j},{i}] = {float(c[j, i])!r}')
    diag = np.diag(c)
    if (diag < 0).any():
        k = int(np.argmax(diag < 0))
        raise PoseError(f'{name}[{7 * k}]', float(diag[k]), 'variances must be >= 0')
    return c


def _check_frame(frame_id, expected_frame):
    if expected_frame is not None and frame_id != expected_frame:
        raise PoseError('header.frame_id', frame_id, f'expected {expected_frame!r}')


# -- poses ----------------------------------------------------------------------------------
def _fill_pose(pose, x, y, z, yaw):
    pose.position.x = _check_finite('x', x)
    pose.position.y = _check_finite('y', y)
    pose.position.z = _check_finite('z', z)
    qx, qy, qz, qw = yaw_to_quaternion(_check_finite('yaw', yaw))
    pose.orientation.x, pose.orientation.y = qx, qy
    pose.orientation.z, pose.orientation.w = qz, qw


def _check_frame_id(frame_id):
    if not isinstance(frame_id, str):
        raise PoseError('frame_id', frame_id, 'must be a string')
    return frame_id


def pose_to_msg(x, y, z, yaw, cov6=None, frame_id: str = MAP_FRAME, stamp=None):
    """(x, y, z [m], yaw [rad], 6x6 covariance) -> geometry_msgs/PoseWithCovarianceStamped.

    `cov6`: (6, 6) or 36 values (m², rad²), validated; None -> zeros. `stamp`: None, int ns,
    rclpy.time.Time or builtin_interfaces/Time.
    """
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = _check_frame_id(frame_id)
    msg.header.stamp = to_stamp(stamp)
    _fill_pose(msg.pose.pose, x, y, z, yaw)
    if cov6 is not None:
        c = check_covariance(cov6, 'cov6')
        msg.pose.covariance = c.reshape(36).tolist()
    return msg


def pose_stamped(x, y, z, yaw, frame_id: str = MAP_FRAME, stamp=None):
    """(x, y, z [m], yaw [rad]) -> geometry_msgs/PoseStamped."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.frame_id = _check_frame_id(frame_id)
    msg.header.stamp = to_stamp(stamp)
    _fill_pose(msg.pose, x, y, z, yaw)
    return msg


def pose_from_msg(msg, expected_frame: str | None = None) -> PoseXYZYaw:
    """PoseStamped, PoseWithCovarianceStamped, Pose or PoseWithCovariance -> PoseXYZYaw.

    Returns (x, y, z, yaw, cov (6, 6)); raises PoseError for non-finite positions, NaN or
    non-unit quaternions, a bad covariance, or a header frame other than `expected_frame`
    (a message without a header cannot satisfy `expected_frame`).
    """
    prefix = ''
    if hasattr(msg, 'header'):
        _check_frame(msg.header.frame_id, expected_frame)
        body = msg.pose
        prefix = 'pose.'
    else:
        if expected_frame is not None:
            raise PoseError('header', None, f'message has no header to match {expected_frame!r}')
        body = msg
    cov = np.zeros((6, 6))
    if hasattr(body, 'covariance'):                     # PoseWithCovariance
        cov = check_covariance(body.covariance, f'{prefix}covariance')
        pose = body.pose
        prefix += 'pose.'
    else:
        pose = body
    p = pose.position
    xyz = [_check_finite(f'{prefix}position.{k}', getattr(p, k)) for k in 'xyz']
    q = _check_quaternion(f'{prefix}orientation', pose.orientation)
    return PoseXYZYaw(xyz[0], xyz[1], xyz[2], quaternion_to_yaw(q), cov)


# -- paths ----------------------------------------------------------------------------------
def _path_array(poses) -> np.ndarray:
    a = np.asarray(poses, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise PoseError('path', a.shape, 'must be shaped (N, 2) x, y or (N, 3) x, y, yaw')
    bad = ~np.isfinite(a)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        what = ('x', 'y', 'yaw')[j]
        raise PoseError(f'path[{i}].{what}', float(a[i, j]), 'must be finite')
    if a.shape[1] == 2:
        yaw = np.zeros(len(a))
        if len(a) >= 2:
            d = np.diff(a, axis=0)
            seg = np.arctan2(d[:, 1], d[:, 0])
            yaw[:-1] = seg
            yaw[-1] = seg[-1]
        a = np.column_stack([a, yaw])
    return a


def path_to_msg(poses, frame_id: str = MAP_FRAME, stamp=None, z: float = 0.0):
    """(N, 3) x, y, yaw or (N, 2) x, y [m, rad] -> nav_msgs/Path.

    For (N, 2) each pose's yaw is the heading of the segment leaving it (the last pose keeps
    the heading of the last segment; a single pose gets yaw 0). Every pose carries the path's
    frame and stamp; z is constant.
    """
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    a = _path_array(poses)
    msg = Path()
    msg.header.frame_id = _check_frame_id(frame_id)
    msg.header.stamp = to_stamp(stamp)
    z = _check_finite('z', z)
    h = 0.5 * a[:, 2]
    rows = np.column_stack([a[:, 0], a[:, 1], np.sin(h), np.cos(h)]).tolist()
    sec, nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
    out = []
    for x, y, qz, qw in rows:                 # one message object per pose: the message API
        ps = PoseStamped()
        ps.header.frame_id = frame_id
        ps.header.stamp.sec, ps.header.stamp.nanosec = sec, nanosec
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = x, y, z
        ps.pose.orientation.z, ps.pose.orientation.w = qz, qw
        out.append(ps)
    msg.poses = out
    return msg


def path_from_msg(msg, expected_frame: str | None = None) -> np.ndarray:
    """nav_msgs/Path -> (N, 3) float64 x, y [m], yaw [rad]; validated like `pose_from_msg`."""
    _check_frame(msg.header.frame_id, expected_frame)
    n = len(msg.poses)
    if n == 0:
        return np.zeros((0, 3))
    vals = np.array([(p.pose.position.x, p.pose.position.y, p.pose.position.z,
                      p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                      p.pose.orientation.w) for p in msg.poses], dtype=float)
    bad = ~np.isfinite(vals)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        what = ('position.x', 'position.y', 'position.z', 'orientation.x', 'orientation.y',
                'orientation.z', 'orientation.w')[j]
        raise PoseError(f'poses[{i}].pose.{what}', float(vals[i, j]), 'must be finite')
    norm = np.linalg.norm(vals[:, 3:], axis=1)
    off = np.abs(norm - 1.0) > QUATERNION_NORM_TOL
    if off.any():
        i = int(np.argmax(off))
        raise PoseError(f'poses[{i}].pose.orientation', tuple(vals[i, 3:].tolist()),
                        f'must be a unit quaternion (norm {norm[i]:.6g})')
    yaw = quaternion_to_yaw(vals[:, 3:])
    return np.column_stack([vals[:, 0], vals[:, 1], yaw])
