"""cps_msgs_py.grid: GridMap <-> nav_msgs/OccupancyGrid through rclpy serialisation, and
every validation error of grid.py naming its field."""
import array
import math

from hypothesis import given, settings, strategies as st
import numpy as np
from nav_msgs.msg import OccupancyGrid
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from cps_msgs_py.grid import from_msg, GridError, GridMap, to_msg


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), OccupancyGrid)


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), seed=st.integers(0, 2 ** 32 - 1),
       res=st.floats(1e-3, 10.0), ox=finite, oy=finite,
       yaw=st.floats(-math.pi + 1e-6, math.pi),
       stamp_ns=st.integers(0, (2 ** 31 - 1) * 10 ** 9))   # int32 seconds
def test_grid_round_trip(h, w, seed, res, ox, oy, yaw, stamp_ns):
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([-1, 0, 100, 1, 50, 99], dtype=np.int8), size=(h, w))
    grid = GridMap(data, res, ox, oy, yaw, frame_id='map', stamp_ns=stamp_ns)
    msg = roundtrip(to_msg(grid))
    assert (msg.info.width, msg.info.height) == (w, h)
    # row-major, index y*width + x
    assert msg.data[w * (h - 1) + (w - 1)] == data[h - 1, w - 1]
    back = from_msg(msg)
    assert back.data.dtype == np.int8
    np.testing.assert_array_equal(back.data, data)
    assert back.frame_id == 'map'
    assert back.stamp_ns == stamp_ns
    assert back.resolution == pytest.approx(res, rel=1e-6)      # float32 on the wire
    assert (back.origin_x, back.origin_y) == (ox, oy)
    d = (back.origin_yaw - yaw + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-9


def test_grid_msg_fast_path_is_zero_copy_read():
    data = np.zeros((600, 800), np.int8)
    data[10, 20] = 100
    msg = to_msg(GridMap(data, 0.1))
    assert isinstance(msg.data, array.array) and msg.data.typecode == 'b'
    back = from_msg(msg)
    assert np.shares_memory(back.data, np.frombuffer(msg.data, np.int8))
    assert back.data[10, 20] == 100 and back.data.sum() == 100


def _msg(w=4, h=3):
    return to_msg(GridMap(np.zeros((h, w), np.int8), 0.5))


def test_error_data_length():
    msg = _msg()
    msg.data = array.array('b', bytes(11))
    with pytest.raises(GridError, match=r"'data' = 'length 11'.*4\*3 = 12"):
        from_msg(msg)


@pytest.mark.parametrize('res', [0.0, -0.1, math.nan, math.inf])
def test_error_resolution(res):
    with pytest.raises(GridError, match=r"'resolution' = " + ('nan' if res != res else
                                                              repr(res))):
        GridMap(np.zeros((2, 2), np.int8), res)
    msg = _msg()
    msg.info.resolution = res
    with pytest.raises(GridError, match=r"'info.resolution'"):
        from_msg(msg)


@pytest.mark.parametrize('bad', [-2, 101, 127, -128])
def test_error_values_out_of_range(bad):
    data = np.zeros((2, 3), np.int16)
    data[1, 2] = bad
    with pytest.raises(GridError, match=rf"'data' = {bad}:.*-1 or in \[0, 100\]"):
        GridMap(data, 0.1)
    msg = _msg()
    msg.data[5] = bad                      # int8 on the wire: -2, 101 fit
    if -128 <= bad <= 127:
        with pytest.raises(GridError, match=rf"'data' = {bad}"):
            from_msg(msg)


def test_error_values_out_of_range_in_a_list_message():
    """Messages from other producers may hold a list (rosbags/numpy); checked too."""
    class Duck:
        pass
    msg = _msg()
    duck = Duck()
    duck.info, duck.header = msg.info, msg.header
    duck.data = [0] * 11 + [300]
    with pytest.raises(GridError, match=r"'data' = 300"):
        from_msg(duck)


@pytest.mark.parametrize('name', ['origin_x', 'origin_y', 'origin_yaw'])
def test_error_non_finite_origin(name):
    kw = {name: math.inf}
    with pytest.raises(GridError, match=rf"'{name}' = inf.*finite"):
        GridMap(np.zeros((2, 2), np.int8), 0.1, **kw)


@pytest.mark.parametrize('attr', ['x', 'y'])
def test_error_non_finite_origin_in_msg(attr):
    msg = _msg()
    setattr(msg.info.origin.position, attr, math.nan)
    with pytest.raises(GridError, match=rf"'info.origin.position.{attr}' = nan"):
        from_msg(msg)
    msg = _msg()
    msg.info.origin.orientation.z = math.nan
    with pytest.raises(GridError, match=r"'info.origin.orientation'"):
        from_msg(msg)


def test_error_data_shape_and_type():
    with pytest.raises(GridError, match=r"'data.shape' = \(4,\)"):
        GridMap(np.zeros(4, np.int8), 0.1)
    with pytest.raises(GridError, match=r"'data.dtype' = 'float64'"):
        GridMap(np.zeros((2, 2)), 0.1)
    with pytest.raises(GridError, match=r"'data' = 'list'"):
        GridMap([[0, 0]], 0.1)
