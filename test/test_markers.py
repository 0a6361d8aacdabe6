"""cps_msgs_py.markers: MarkerArray builders, serialised through rclpy."""
import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from shapely.geometry import Polygon
from visualization_msgs.msg import Marker, MarkerArray

from cps_msgs_py import markers as mk
from cps_msgs_py.grid import GridMap
from cps_msgs_py.markers import MarkerError


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def pts_of(marker):
    return np.array([(p.x, p.y, p.z) for p in marker.points])


def cols_of(marker):
    return np.array([(c.r, c.g, c.b, c.a) for c in marker.colors])


def test_points_marker_plain_and_spheres():
    xy = np.array([[0, 0], [1, 2], [3, 4.5]])
    m = roundtrip(mk.points_marker('cand', 3, xy, 'map', (1, 0, 0, 1), 0.2, 10 ** 9, z=0.3))
    assert (m.ns, m.id, m.type, m.action) == ('cand', 3, Marker.POINTS, Marker.ADD)
    assert m.header.frame_id == 'map' and m.header.stamp.sec == 1
    np.testing.assert_array_equal(pts_of(m), np.column_stack([xy, [0.3] * 3]))
    assert (m.scale.x, m.scale.y) == (pytest.approx(0.2), pytest.approx(0.2))
    assert (m.color.r, m.color.g, m.color.b, m.color.a) == (1, 0, 0, 1)
    assert len(m.colors) == 0
    s = mk.points_marker('cand', 4, np.column_stack([xy, [1, 2, 3]]), spheres=True)
    assert s.type == Marker.SPHERE_LIST
    np.testing.assert_array_equal(pts_of(s)[:, 2], [1, 2, 3])


def test_points_marker_colours_from_values_and_rgba():
    xy = np.random.default_rng(0).normal(size=(50, 2))
    v = np.linspace(0, 10, 50)
    m = mk.points_marker('scores', 0, xy, values=v, cmap='viridis')
    c = cols_of(m)
    assert c.shape == (50, 4)
    np.testing.assert_allclose(c, mk.colormap(v), atol=1e-6)
    assert not np.allclose(c[0], c[-1])
    np.testing.assert_allclose(mk.colormap([0.0, 5.0], vmin=0, vmax=5)[1],
                               mk.colormap([10.0], vmin=0, vmax=10)[0])
    rgb = np.tile([0.1, 0.2, 0.3], (50, 1))
    m2 = mk.points_marker('scores', 1, xy, colors=rgb)
    np.testing.assert_allclose(cols_of(m2), np.column_stack([rgb, np.ones(50)]), atol=1e-6)


def test_max_points_subsamples_deterministically():
    xy = np.column_stack([np.arange(10_001.0), np.zeros(10_001)])
    v = np.arange(10_001.0)
    a = mk.points_marker('big', 0, xy, values=v, max_points=500)
    b = mk.points_marker('big', 0, xy, values=v, max_points=500)
    pa = pts_of(a)
    assert len(pa) == 500 and len(a.colors) == 500
    np.testing.assert_array_equal(pa, pts_of(b))
    assert pa[0, 0] == 0 and pa[-1, 0] == 10_000
    assert np.all(np.diff(pa[:, 0]) > 0)
    # colours follow their points
    np.testing.assert_allclose(cols_of(a), mk.colormap(v)[pa[:, 0].astype(int)], atol=1e-6)
    assert len(mk.points_marker('all', 0, xy, max_points=None).points) == 10_001
    np.testing.assert_array_equal(mk.subsample_indices(5, 10), np.arange(5))


def test_line_list_and_strip():
    seg = np.array([[[0, 0], [1, 0]], [[1, 0], [1, 1]], [[2, 2], [3, 3]]], dtype=float)
    m = roundtrip(mk.line_list_marker('vg', 1, seg, 'map', width=0.1,
                                      colors=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]))
    assert m.type == Marker.LINE_LIST and m.scale.x == pytest.approx(0.1)
    np.testing.assert_array_equal(pts_of(m)[:, :2], seg.reshape(6, 2))
    np.testing.assert_array_equal(cols_of(m)[:, :3], np.repeat(np.eye(3), 2, axis=0))
    capped = mk.line_list_marker('vg', 1, np.zeros((100, 2, 3)), max_points=10)
    assert len(capped.points) == 20
    path = np.array([[0, 0, 0], [1, 1, 0.5], [2, 0, 1.0]])
    s = mk.line_strip_marker('path', 2, path, 'map')
    assert s.type == Marker.LINE_STRIP
    np.testing.assert_array_equal(pts_of(s), path)


def test_polygon_closed_from_shapely_and_coords():
    poly = Polygon([(0, 0), (2, 0), (2, 1), (0, 1)])
    m = mk.polygon_marker('and', 0, poly, 'map', (0, 1, 0, 0.5), 0.05, z=0.1)
    p = pts_of(m)
    assert m.type == Marker.LINE_STRIP and len(p) == 5
    np.testing.assert_array_equal(p[0], p[-1])
    np.testing.assert_array_equal(p[:, 2], 0.1)
    m2 = mk.polygon_marker('and', 1, [(0, 0), (2, 0), (2, 1)])
    assert len(m2.points) == 4 and pts_of(m2)[-1].tolist() == [0, 0, 0]


def test_text_marker():
    m = roundtrip(mk.text_marker('lbl', 5, 'S1', (1.0, 2.0), 'map', height=0.4))
    assert m.type == Marker.TEXT_VIEW_FACING and m.text == 'S1'
    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == (1, 2, 0)
    assert m.scale.z == pytest.approx(0.4)


def test_marker_array_delete_all_first():
    a = mk.points_marker('a', 0, np.zeros((1, 2)), 'map', stamp=3 * 10 ** 9)
    b = mk.text_marker('b', 1, 'x', (0, 0, 0), 'map')
    arr = roundtrip(mk.marker_array([a, b]))
    assert isinstance(arr, MarkerArray) and len(arr.markers) == 3
    assert arr.markers[0].action == Marker.DELETEALL
    assert arr.markers[0].header.frame_id == 'map' and arr.markers[0].header.stamp.sec == 3
    assert [m.ns for m in arr.markers[1:]] == ['a', 'b']
    kept = mk.marker_array([a, b], clear_first=False)
    assert [m.action for m in kept.markers] == [Marker.ADD, Marker.ADD]
    only = mk.marker_array([])
    assert len(only.markers) == 1 and only.markers[0].action == Marker.DELETEALL


@pytest.mark.parametrize('yaw', [0.0, 0.7])
def test_cells_marker_matches_grid_geometry(yaw):
    data = np.zeros((6, 9), np.int8)
    data[2, 3] = data[5, 8] = data[0, 0] = 100
    grid = GridMap(data, 0.25, origin_x=-1.0, origin_y=2.0, origin_yaw=yaw, frame_id='map')
    mask = grid.occupied_mask()
    m = roundtrip(mk.cells_marker('occ', 0, grid, mask, (0, 0, 1, 1), height=0.2,
                                  values=np.arange(54.0).reshape(6, 9)))
    assert m.type == Marker.CUBE_LIST and m.header.frame_id == 'map'
    assert (m.scale.x, m.scale.y, m.scale.z) == (0.25, 0.25, pytest.approx(0.2))
    local = pts_of(m)
    assert len(local) == 3
    # apply the marker pose (origin + yaw) and compare with the grid's cell centres
    c, s = math.cos(yaw), math.sin(yaw)
    assert m.pose.orientation.z == pytest.approx(math.sin(yaw / 2))
    wx = m.pose.position.x + c * local[:, 0] - s * local[:, 1]
    wy = m.pose.position.y + s * local[:, 0] + c * local[:, 1]
    rows, cols = np.nonzero(mask)
    ex, ey = grid.cell_to_world(cols, rows)
    np.testing.assert_allclose(wx, ex, atol=1e-12)
    np.testing.assert_allclose(wy, ey, atol=1e-12)
    np.testing.assert_allclose(local[:, 2], 0.1)
    # colours from a grid-shaped value array, in the masked cells' order
    np.testing.assert_allclose(cols_of(m), mk.colormap(np.array([0.0, 21.0, 53.0])),
                               atol=1e-6)


# -- validation -----------------------------------------------------------------------------
def test_errors_name_the_field():
    with pytest.raises(MarkerError, match=r"'points\[1\]\[0\]' = nan"):
        mk.points_marker('a', 0, [[0, 0], [math.nan, 1]])
    with pytest.raises(MarkerError, match=r"'points.shape' = \(3,\)"):
        mk.points_marker('a', 0, [1, 2, 3])
    with pytest.raises(MarkerError, match=r"'color' = \(1.0, 2.0, 0.0, 1.0\)"):
        mk.points_marker('a', 0, [[0, 0]], color=(1, 2, 0))
    with pytest.raises(MarkerError, match=r"'scale' = 0"):
        mk.points_marker('a', 0, [[0, 0]], scale=0)
    with pytest.raises(MarkerError, match=r"'colors\[0\]\[2\]' = -0.5"):
        mk.points_marker('a', 0, [[0, 0]], colors=[[0, 0, -0.5]])
    with pytest.raises(MarkerError, match=r"'values' = \(2,\)"):
        mk.points_marker('a', 0, [[0, 0]], values=[1, 2])
    with pytest.raises(MarkerError, match=r"'id' = 2147483648"):
        mk.points_marker('a', 2 ** 31, [[0, 0]])
    with pytest.raises(MarkerError, match=r"'segments.shape' = \(2, 3, 2\)"):
        mk.line_list_marker('a', 0, np.zeros((2, 3, 2)))
    with pytest.raises(MarkerError, match=r"'width' = -1"):
        mk.line_strip_marker('a', 0, np.zeros((2, 2)), width=-1)
    with pytest.raises(MarkerError, match=r"'polygon' = 2"):
        mk.polygon_marker('a', 0, [(0, 0), (1, 1)])
    grid = GridMap(np.zeros((3, 3), np.int8), 0.1)
    with pytest.raises(MarkerError, match=r"'mask.shape' = \(3, 4\)"):
        mk.cells_marker('a', 0, grid, np.zeros((3, 4), bool))
    with pytest.raises(MarkerError, match=r"'cmap' = 'nope'"):
        mk.colormap([1, 2], cmap='nope')
    with pytest.raises(MarkerError, match=r"'max_points' = 0"):
        mk.subsample_indices(5, 0)
