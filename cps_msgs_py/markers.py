"""visualization_msgs/MarkerArray builders for RViz / Foxglove (planner candidates, AND
regions, visibility graphs, paths, labels).

Coordinates are metres in `frame_id`; (N, 2) inputs get a constant `z`. Colours are RGBA in
[0, 1]. The message API needs one geometry_msgs/Point (and std_msgs/ColorRGBA) object per
point, about 1 µs each; everything else is numpy. Large sets are capped at `max_points` by
a deterministic, evenly spaced subsample (first and last kept).

Validation: `MarkerError(ValueError)` naming the field and the value (non-finite coordinates,
bad shapes, colours outside [0, 1], non-positive scales).
"""
from __future__ import annotations

import math

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.pose import to_stamp
from cps_msgs_py.topics import MAP_FRAME

DEFAULT_MAX_POINTS = 20_000
WHITE = (1.0, 1.0, 1.0, 1.0)


class MarkerError(FieldError):
    """Marker input is malformed; the message names the field and its value."""

    template = 'invalid marker field {field!r} = {value!r}: {reason}'


# -- helpers --------------------------------------------------------------------------------
def colormap(values, cmap: str = 'viridis', vmin: float | None = None,
             vmax: float | None = None) -> np.ndarray:
    """Values (N,) -> RGBA (N, 4) in [0, 1] through a matplotlib colormap.

    vmin/vmax default to the finite min/max of `values`; NaN values get the map's 'bad'
    colour (transparent). matplotlib is imported on first use.
    """
    import matplotlib

    v = np.asarray(values, dtype=float).reshape(-1)
    finite = v[np.isfinite(v)]
    lo = float(vmin) if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = float(vmax) if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    span = hi - lo if hi > lo else 1.0
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise MarkerError('cmap', cmap, 'not a matplotlib colormap') from None
    return np.asarray(cm(np.ma.masked_invalid((v - lo) / span)), dtype=float)


def subsample_indices(n: int, max_points: int | None) -> np.ndarray:
    """Indices of at most `max_points` of n items, evenly spaced, first and last kept."""
    if max_points is None or n <= max_points:
        return np.arange(n)
    if max_points < 1:
        raise MarkerError('max_points', max_points, 'must be >= 1')
    if max_points == 1:
        return np.zeros(1, dtype=np.int64)
    return np.round(np.linspace(0, n - 1, int(max_points))).astype(np.int64)


def _xyz(name: str, coords, z: float) -> np.ndarray:
    a = np.asarray(coords, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise MarkerError(f'{name}.shape', a.shape, 'must be (N, 2) or (N, 3)')
    bad = ~np.isfinite(a)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise MarkerError(f'{name}[{i}][{j}]', float(a[i, j]), 'must be finite')
    if a.shape[1] == 2:
        a = np.column_stack([a, np.full(len(a), float(z))])
    return a


def _rgba(name: str, color) -> tuple[float, float, float, float]:
    c = np.asarray(color, dtype=float).reshape(-1)
    if c.size not in (3, 4):
        raise MarkerError(name, tuple(c.tolist()), 'must be (r, g, b) or (r, g, b, a)')
    if c.size == 3:
        c = np.append(c, 1.0)
    if not np.all((c >= 0) & (c <= 1)):
        raise MarkerError(name, tuple(c.tolist()), 'components must be in [0, 1]')
    return tuple(float(x) for x in c)


def _rgba_rows(name: str, colors, n: int) -> np.ndarray:
    c = np.asarray(colors, dtype=float)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise MarkerError(f'{name}.shape', c.shape, f'must be ({n}, 3) or ({n}, 4)')
    if c.shape[1] == 3:
        c = np.column_stack([c, np.ones(n)])
    bad = ~((c >= 0) & (c <= 1))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise MarkerError(f'{name}[{i}][{j}]', float(c[i, j]), 'must be in [0, 1]')
    return c


def _positive(name: str, value) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise MarkerError(name, value, 'must be finite and > 0 (m)')
    return v


def _point_list(xyz: np.ndarray) -> list:
    from geometry_msgs.msg import Point

    return [Point(x=x, y=y, z=z) for x, y, z in xyz.tolist()]


def _color_list(rgba: np.ndarray) -> list:
    from std_msgs.msg import ColorRGBA

    return [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in rgba.tolist()]


def _marker(ns: str, id: int, mtype: int, frame_id: str, color, stamp):
    from visualization_msgs.msg import Marker

    if not isinstance(ns, str):
        raise MarkerError('ns', ns, 'must be a string')
    if not isinstance(frame_id, str):
        raise MarkerError('frame_id', frame_id, 'must be a string')
    if isinstance(id, bool) or not isinstance(id, (int, np.integer)) \
            or not -2 ** 31 <= int(id) < 2 ** 31:
        raise MarkerError('id', id, 'must be an int32')
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = to_stamp(stamp)
    m.ns = ns
    m.id = int(id)
    m.type = mtype
    m.action = Marker.ADD
    r, g, b, a = _rgba('color', color)
    m.color.r, m.color.g, m.color.b, m.color.a = r, g, b, a
    return m


def _per_point_colors(m, n_all: int, idx: np.ndarray, colors, values, cmap, vmin, vmax):
    if colors is not None and values is not None:
        raise MarkerError('colors', 'and values', 'give one of them, not both')
    if values is not None:
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.size != n_all:
            raise MarkerError('values', v.shape, f'must hold {n_all} values')
        m.colors = _color_list(colormap(v, cmap, vmin, vmax)[idx])
    elif colors is not None:
        m.colors = _color_list(_rgba_rows('colors', colors, n_all)[idx])


# -- builders -------------------------------------------------------------------------------
def points_marker(ns: str, id: int, xy_or_xyz, frame_id: str = MAP_FRAME, color=WHITE,
                  scale: float = 0.1, stamp=None, colors=None, *, values=None,
                  cmap: str = 'viridis', vmin: float | None = None, vmax: float | None = None,
                  spheres: bool = False, z: float = 0.0,
                  max_points: int | None = DEFAULT_MAX_POINTS):
    """Points (N, 2|3) -> one POINTS marker (or SPHERE_LIST with `spheres`).

    `scale`: point size / sphere diameter, m. Per-point colours: `colors` (N, 3|4) RGBA,
    or `values` (N,) through `colormap(values, cmap, vmin, vmax)`; else `color`.
    """
    from visualization_msgs.msg import Marker

    pts = _xyz('points', xy_or_xyz, z)
    s = _positive('scale', scale)
    m = _marker(ns, id, Marker.SPHERE_LIST if spheres else Marker.POINTS, frame_id, color,
                stamp)
    m.scale.x, m.scale.y, m.scale.z = s, s, s
    idx = subsample_indices(len(pts), max_points)
    m.points = _point_list(pts[idx])
    _per_point_colors(m, len(pts), idx, colors, values, cmap, vmin, vmax)
    return m


def line_list_marker(ns: str, id: int, segments, frame_id: str = MAP_FRAME, color=WHITE,
                     width: float = 0.05, stamp=None, colors=None, *, z: float = 0.0,
                     max_points: int | None = DEFAULT_MAX_POINTS // 2):
    """Segments (M, 2, 2|3) -> a LINE_LIST marker; `colors` (M, 3|4) per segment.

    `width`: line width, m. At most `max_points` segments are drawn.
    """
    from visualization_msgs.msg import Marker

    seg = np.asarray(segments, dtype=float)
    if seg.ndim != 3 or seg.shape[1] != 2 or seg.shape[2] not in (2, 3):
        raise MarkerError('segments.shape', seg.shape, 'must be (M, 2, 2) or (M, 2, 3)')
    m_all = len(seg)
    pts = _xyz('segments', seg.reshape(2 * m_all, seg.shape[2]), z)
    m = _marker(ns, id, Marker.LINE_LIST, frame_id, color, stamp)
    m.scale.x = _positive('width', width)
    idx = subsample_indices(m_all, max_points)
    pidx = np.stack([2 * idx, 2 * idx + 1], axis=1).reshape(-1)
    m.points = _point_list(pts[pidx])
    if colors is not None:
        c = _rgba_rows('colors', colors, m_all)[idx]
        m.colors = _color_list(np.repeat(c, 2, axis=0))
    return m


def line_strip_marker(ns: str, id: int, path, frame_id: str = MAP_FRAME, color=WHITE,
                      width: float = 0.05, stamp=None, *, z: float = 0.0,
                      max_points: int | None = DEFAULT_MAX_POINTS):
    """A path (N, 2) x, y or (N, 3) x, y, z -> a LINE_STRIP marker (pass path[:, :2] for
    an (N, 3) x, y, yaw array from `pose.path_from_msg`). `width`: line width, m."""
    from visualization_msgs.msg import Marker

    pts = _xyz('path', path, z)
    m = _marker(ns, id, Marker.LINE_STRIP, frame_id, color, stamp)
    m.scale.x = _positive('width', width)
    m.points = _point_list(pts[subsample_indices(len(pts), max_points)])
    return m


def polygon_marker(ns: str, id: int, polygon, frame_id: str = MAP_FRAME, color=WHITE,
                   width: float = 0.05, stamp=None, *, z: float = 0.0):
    """A polygon's exterior (a shapely Polygon or (N, 2|3) coords) -> a closed LINE_STRIP."""
    if hasattr(polygon, 'exterior'):
        polygon = np.asarray(polygon.exterior.coords)
    pts = _xyz('polygon', polygon, z)
    if len(pts) < 3:
        raise MarkerError('polygon', len(pts), 'needs at least 3 vertices')
    if not np.array_equal(pts[0], pts[-1]):
        pts = np.vstack([pts, pts[:1]])
    return line_strip_marker(ns, id, pts, frame_id, color, width, stamp, max_points=None)


def text_marker(ns: str, id: int, text: str, xyz, frame_id: str = MAP_FRAME, color=WHITE,
                height: float = 0.5, stamp=None):
    """A TEXT_VIEW_FACING label at `xyz` (x, y[, z]); `height`: letter height, m."""
    from visualization_msgs.msg import Marker

    p = _xyz('xyz', np.reshape(np.asarray(xyz, dtype=float), (1, -1)), 0.0)[0]
    m = _marker(ns, id, Marker.TEXT_VIEW_FACING, frame_id, color, stamp)
    m.scale.z = _positive('height', height)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(c) for c in p)
    m.text = str(text)
    return m


def cells_marker(ns: str, id: int, grid, mask, color=WHITE, stamp=None, colors=None, *,
                 values=None, cmap: str = 'viridis', vmin: float | None = None,
                 vmax: float | None = None, height: float = 0.05, z: float = 0.0,
                 frame_id: str | None = None,
                 max_points: int | None = DEFAULT_MAX_POINTS):
    """Cells of a GridMap where `mask` (h, w) is True -> a CUBE_LIST of res x res x height.

    The marker's pose is the grid origin (yaw included), so cubes line up with rotated grids.
    Per-cell colours: `colors` (K, 3|4) or `values` (K,) for the K masked cells in row-major
    order (as `grid.data[mask]`), or `values` shaped like the grid. Frame: grid.frame_id.
    """
    from visualization_msgs.msg import Marker

    mask = np.asarray(mask, dtype=bool)
    if mask.shape != grid.shape:
        raise MarkerError('mask.shape', mask.shape, f'must equal the grid shape {grid.shape}')
    if values is not None and np.shape(values) == grid.shape:
        values = np.asarray(values)[mask]
    rows, cols = np.nonzero(mask)
    res = grid.resolution
    local = np.column_stack([(cols + 0.5) * res, (rows + 0.5) * res,
                             np.full(len(rows), float(z) + 0.5 * float(height))])
    m = _marker(ns, id, Marker.CUBE_LIST, grid.frame_id if frame_id is None else frame_id,
                color, stamp)
    m.scale.x, m.scale.y, m.scale.z = res, res, _positive('height', height)
    m.pose.position.x, m.pose.position.y = grid.origin_x, grid.origin_y
    m.pose.orientation.z = math.sin(0.5 * grid.origin_yaw)
    m.pose.orientation.w = math.cos(0.5 * grid.origin_yaw)
    idx = subsample_indices(len(local), max_points)
    m.points = _point_list(local[idx])
    _per_point_colors(m, len(local), idx, colors, values, cmap, vmin, vmax)
    return m


def delete_all_marker(frame_id: str = MAP_FRAME, stamp=None, ns: str = ''):
    """A DELETEALL marker (clears the display's markers before new ones)."""
    from visualization_msgs.msg import Marker

    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = to_stamp(stamp)
    m.ns = ns
    m.action = Marker.DELETEALL
    return m


def marker_array(markers, clear_first: bool = True):
    """Markers -> visualization_msgs/MarkerArray, led by a DELETEALL when `clear_first`
    (in the first marker's frame and stamp)."""
    from visualization_msgs.msg import MarkerArray

    markers = list(markers)
    out = MarkerArray()
    if clear_first:
        first = markers[0] if markers else None
        lead = delete_all_marker(first.header.frame_id if first else MAP_FRAME,
                                 first.header.stamp if first else None)
        markers = [lead] + markers
    out.markers = markers
    return out
