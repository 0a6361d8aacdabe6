"""Occupancy grids: the `GridMap` value type and nav_msgs/OccupancyGrid conversions.

Conventions (nav_msgs/OccupancyGrid, nav2 map_server):
- `data` is int8 shaped (height, width), row-major, row j is y, column i is x;
  -1 unknown, 0 free, 100 occupied (values 1..99 are probabilities and are kept).
- `origin` is the pose of the corner of cell (0, 0); `yaw` rotates the grid about it.
- The centre of cell (i, j) is origin + R(yaw) · ((i + 0.5)·res, (j + 0.5)·res).

This module imports no rclpy; message classes are imported lazily so the core can use
`GridMap` without a ROS installation.
"""
from __future__ import annotations

import array
from dataclasses import dataclass, field, replace
import math

import numpy as np

from cps_msgs_py.errors import FieldError

UNKNOWN = -1
FREE = 0
OCCUPIED = 100


class GridError(FieldError):
    """A grid or grid message is malformed; the message names the field and its value."""

    template = 'invalid grid field {field!r} = {value!r}: {reason}'


@dataclass
class GridMap:
    """A 2D occupancy grid in a fixed frame. Units: metres, radians."""

    data: np.ndarray
    resolution: float
    origin_x: float = 0.0
    origin_y: float = 0.0
    origin_yaw: float = 0.0
    frame_id: str = 'map'
    stamp_ns: int = 0
    meta: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        self.validate()

    # -- validation ------------------------------------------------------------------------
    def validate(self) -> 'GridMap':
        data = self.data
        if not isinstance(data, np.ndarray):
            raise GridError('data', type(data).__name__, 'must be a numpy array')
        if data.ndim != 2:
            raise GridError('data.shape', data.shape, 'must be (height, width)')
        if data.dtype != np.int8:
            if data.size and (not np.issubdtype(data.dtype, np.integer)):
                raise GridError('data.dtype', str(data.dtype), 'must be an integer type')
            bad = _first_out_of_range(data)
            if bad is not None:
                raise GridError('data', bad, 'cell values must be -1 or in [0, 100]')
            self.data = data.astype(np.int8)
        else:
            bad = _first_out_of_range(data)
            if bad is not None:
                raise GridError('data', bad, 'cell values must be -1 or in [0, 100]')
        res = self.resolution
        if not isinstance(res, (int, float, np.floating, np.integer)) or not math.isfinite(res) \
                or res <= 0:
            raise GridError('resolution', res, 'must be finite and > 0')
        self.resolution = float(res)
        for name in ('origin_x', 'origin_y', 'origin_yaw'):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise GridError(name, v, 'must be finite')
            setattr(self, name, float(v))
        if not isinstance(self.frame_id, str):
            raise GridError('frame_id', self.frame_id, 'must be a string')
        return self

    # -- shape -----------------------------------------------------------------------------
    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    def copy(self, data: np.ndarray | None = None) -> 'GridMap':
        """A deep copy; with `data`, the same geometry holding other cells."""
        d = self.data.copy() if data is None else data
        return replace(self, data=d, meta=dict(self.meta))

    # -- masks -----------------------------------------------------------------------------
    def free_mask(self, free_thresh: int = 25) -> np.ndarray:
        return (self.data >= 0) & (self.data <= free_thresh)

    def occupied_mask(self, occupied_thresh: int = 65) -> np.ndarray:
        return self.data >= occupied_thresh

    def unknown_mask(self) -> np.ndarray:
        return self.data < 0

    # -- coordinates -----------------------------------------------------------------------
    def world_to_cell_float(self, x, y):
        """Continuous cell coordinates (u, v): cell (i, j) spans [i, i+1) × [j, j+1)."""
        x = np.asarray(x, dtype=float) - self.origin_x
        y = np.asarray(y, dtype=float) - self.origin_y
        if self.origin_yaw != 0.0:
            c, s = math.cos(self.origin_yaw), math.sin(self.origin_yaw)
            x, y = c * x + s * y, -s * x + c * y
        return x / self.resolution, y / self.resolution

    def world_to_cell(self, x, y):
        """Cell indices (i, j) = (column, row) holding world points; may be outside the grid."""
        u, v = self.world_to_cell_float(x, y)
        return np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)

    def cell_to_world(self, i, j):
        """World coordinates of cell centres (i = column, j = row)."""
        u = (np.asarray(i, dtype=float) + 0.5) * self.resolution
        v = (np.asarray(j, dtype=float) + 0.5) * self.resolution
        if self.origin_yaw != 0.0:
            c, s = math.cos(self.origin_yaw), math.sin(self.origin_yaw)
            u, v = c * u - s * v, s * u + c * v
        return u + self.origin_x, v + self.origin_y

    def in_bounds(self, i, j):
        i = np.asarray(i)
        j = np.asarray(j)
        return (i >= 0) & (i < self.width) & (j >= 0) & (j < self.height)

    def value_at(self, x, y, outside: int = UNKNOWN):
        """Cell values at world points; `outside` for points off the grid."""
        i, j = self.world_to_cell(x, y)
        ok = self.in_bounds(i, j)
        out = np.full(np.shape(i), outside, dtype=np.int8)
        out[ok] = self.data[j[ok], i[ok]]
        return out

    def bounds_xy(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the grid's corners in the world frame."""
        cu = np.array([0, self.width, self.width, 0], dtype=float) * self.resolution
        cv = np.array([0, 0, self.height, self.height], dtype=float) * self.resolution
        c, s = math.cos(self.origin_yaw), math.sin(self.origin_yaw)
        xs = c * cu - s * cv + self.origin_x
        ys = s * cu + c * cv + self.origin_y
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())


def _first_out_of_range(data: np.ndarray):
    if data.size == 0 or (data.min() >= -1 and data.max() <= 100):
        return None           # the common case: two reductions, no boolean image
    bad = (data < -1) | (data > 100)
    if bad.any():
        return int(data[bad].flat[0])
    return None


# -- messages -------------------------------------------------------------------------------
def _yaw_from_quaternion(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def from_msg(msg) -> GridMap:
    """nav_msgs/OccupancyGrid -> GridMap (zero-copy read, validated; raises GridError)."""
    info = msg.info
    w, h = int(info.width), int(info.height)
    raw = msg.data
    n = len(raw)
    if n != w * h:
        raise GridError('data', f'length {n}',
                        f'must equal info.width*info.height = {w}*{h} = {w * h}')
    if isinstance(raw, (array.array, bytes, bytearray, memoryview)):
        flat = np.frombuffer(raw, dtype=np.int8)
    else:
        flat = np.asarray(raw, dtype=np.int16)
        bad = _first_out_of_range(flat)
        if bad is not None:
            raise GridError('data', bad, 'cell values must be -1 or in [0, 100]')
        flat = flat.astype(np.int8)
    o = info.origin
    for name, v in (('info.origin.position.x', o.position.x),
                    ('info.origin.position.y', o.position.y),
                    ('info.resolution', info.resolution)):
        if not math.isfinite(v):
            raise GridError(name, v, 'must be finite')
    qn = (o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w)
    if not all(math.isfinite(c) for c in qn):
        raise GridError('info.origin.orientation', qn, 'must be finite')
    if info.resolution <= 0:
        raise GridError('info.resolution', info.resolution, 'must be > 0')
    yaw = _yaw_from_quaternion(o.orientation) if any(qn[:3]) else 0.0
    stamp = msg.header.stamp
    return GridMap(data=flat.reshape(h, w), resolution=float(info.resolution),
                   origin_x=float(o.position.x), origin_y=float(o.position.y),
                   origin_yaw=yaw, frame_id=msg.header.frame_id,
                   stamp_ns=int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec))


def to_msg(grid: GridMap, stamp=None):
    """GridMap -> nav_msgs/OccupancyGrid. `stamp` (builtin_interfaces/Time) overrides stamp_ns."""
    from nav_msgs.msg import OccupancyGrid

    grid.validate()
    msg = OccupancyGrid()
    msg.header.frame_id = grid.frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    else:
        sec = int(grid.stamp_ns // 1_000_000_000)
        if not -2 ** 31 <= sec < 2 ** 31:
            raise GridError('stamp_ns', grid.stamp_ns, 'seconds must fit builtin_interfaces/Time')
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = int(grid.stamp_ns % 1_000_000_000)
    msg.info.map_load_time = msg.header.stamp
    msg.info.resolution = float(grid.resolution)
    msg.info.width = grid.width
    msg.info.height = grid.height
    msg.info.origin.position.x = grid.origin_x
    msg.info.origin.position.y = grid.origin_y
    msg.info.origin.orientation.z = math.sin(grid.origin_yaw / 2.0)
    msg.info.origin.orientation.w = math.cos(grid.origin_yaw / 2.0)
    msg.data = array.array('b', np.ascontiguousarray(grid.data, dtype=np.int8).tobytes())
    return msg
