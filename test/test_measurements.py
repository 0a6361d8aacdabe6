"""cps_msgs_py.measurements: total-station epochs <-> PointCloud2."""
import math
import struct

from hypothesis import given, settings, strategies as st
import numpy as np
from numpy.lib import recfunctions as rf
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from cps_msgs_py import cloud, measurements as ms
from cps_msgs_py.cloud import CloudError
from cps_msgs_py.measurements import MeasurementError
from cps_msgs_py.topics import MEASUREMENT_FIELDS
from cps_planner.core.measurement import make_epoch, measurement_dtype, TotalStationSpec

FRAME = 'parent/total_station'


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), PointCloud2)


def epoch(n=3, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(2, 200, n)
    spec = TotalStationSpec()
    var = np.column_stack(spec.variances(d))
    rae = np.column_stack([d, rng.uniform(-math.pi, math.pi, n), rng.uniform(-0.2, 0.2, n)])
    return make_epoch(np.arange(n), rae, var)


def test_layout_follows_the_contract():
    assert ms.MEASUREMENT_DTYPE == measurement_dtype()
    msg = ms.measurements_to_msg(epoch(), FRAME, 10 ** 9)
    assert [f.name for f in msg.fields] == [n for n, _ in MEASUREMENT_FIELDS]
    types = {'uint32': PointField.UINT32, 'float64': PointField.FLOAT64}
    assert [f.datatype for f in msg.fields] == [types[t] for _, t in MEASUREMENT_FIELDS]
    assert msg.header.frame_id == FRAME and msg.header.stamp.sec == 1
    assert (msg.height, msg.width, msg.point_step) == (1, 3, 52)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 12), st.integers(0, 2 ** 32 - 1))
def test_round_trip(n, seed):
    e = epoch(n, seed)
    back = ms.measurements_from_msg(roundtrip(ms.measurements_to_msg(e, FRAME)),
                                    expected_frame=FRAME)
    assert back.dtype == ms.MEASUREMENT_DTYPE and back.shape == (n,)
    assert back.tobytes() == e.tobytes()


def test_reads_another_producers_layout():
    """Big-endian, other field order, float32 angles, padding: read by name, cast."""
    order = [('elevation', PointField.FLOAT32, 'f'), ('target', PointField.UINT16, 'H'),
             ('range', PointField.FLOAT64, 'd'), ('var_elevation', PointField.FLOAT64, 'd'),
             ('azimuth', PointField.FLOAT32, 'f'), ('var_range', PointField.FLOAT64, 'd'),
             ('var_azimuth', PointField.FLOAT64, 'd'), ('quality', PointField.UINT8, 'B')]
    offsets, off = [], 0
    for _, _, code in order:
        offsets.append(off)
        off += struct.calcsize(code) + 2                        # 2 bytes of padding each
    rows = [dict(target=1, range=12.5, azimuth=0.5, elevation=-0.125, var_range=4e-6,
                 var_azimuth=2.5e-11, var_elevation=2.5e-11, quality=7),
            dict(target=0, range=3.25, azimuth=-2.0, elevation=0.0625, var_range=1e-6,
                 var_azimuth=1e-11, var_elevation=3e-11, quality=9)]
    buf = bytearray(off * len(rows))
    for i, r in enumerate(rows):
        for (name, _, code), o in zip(order, offsets):
            struct.pack_into('>' + code, buf, i * off + o, r[name])
    msg = PointCloud2()
    msg.header.frame_id = FRAME
    msg.height, msg.width, msg.point_step, msg.row_step = 1, 2, off, 2 * off
    msg.is_bigendian = True
    msg.fields = [PointField(name=n, datatype=d, offset=o, count=1)
                  for (n, d, _), o in zip(order, offsets)]
    msg.data = bytes(buf)
    got = ms.measurements_from_msg(roundtrip(msg))
    for name, _ in MEASUREMENT_FIELDS:
        np.testing.assert_array_equal(got[name], [r[name] for r in rows])
    assert got.dtype == ms.MEASUREMENT_DTYPE


# -- validation -----------------------------------------------------------------------------
def test_error_missing_field():
    e = epoch()
    short = rf.drop_fields(e, 'var_azimuth')
    with pytest.raises(MeasurementError, match=r"'var_azimuth' = 'missing'"):
        ms.measurements_to_msg(short, FRAME)
    msg = cloud.create_cloud(short, FRAME)
    with pytest.raises(MeasurementError, match=r"'var_azimuth' = 'missing'"):
        ms.measurements_from_msg(msg)


@pytest.mark.parametrize('value', [math.nan, -1.0, 0.0, math.inf])
def test_error_bad_range(value):
    e = epoch()
    e['range'][2] = value
    with pytest.raises(MeasurementError, match=rf"'range\[2\]' = {value!r}"):
        ms.measurements_to_msg(e, FRAME)
    good = ms.measurements_to_msg(epoch(), FRAME)
    raw = np.frombuffer(good.data, ms.MEASUREMENT_DTYPE).copy()
    raw['range'][1] = value
    good.data = raw.tobytes()
    with pytest.raises(MeasurementError, match=rf"'range\[1\]' = {value!r}"):
        ms.measurements_from_msg(good)


@pytest.mark.parametrize('name', ['var_range', 'var_azimuth', 'var_elevation'])
@pytest.mark.parametrize('value', [-1e-9, math.nan])
def test_error_bad_variance(name, value):
    e = epoch()
    e[name][0] = value
    with pytest.raises(MeasurementError, match=rf"'{name}\[0\]' = {value!r}"):
        ms.measurements_to_msg(e, FRAME)
    msg = ms.measurements_to_msg(epoch(), FRAME)
    raw = np.frombuffer(msg.data, ms.MEASUREMENT_DTYPE).copy()
    raw[name][0] = value
    msg.data = raw.tobytes()
    with pytest.raises(MeasurementError, match=rf"'{name}\[0\]' = {value!r}"):
        ms.measurements_from_msg(msg)


def test_error_angles_frame_and_types():
    e = epoch()
    e['azimuth'][1] = math.inf
    with pytest.raises(MeasurementError, match=r"'azimuth\[1\]' = inf"):
        ms.measurements_to_msg(e, FRAME)
    msg = ms.measurements_to_msg(epoch(), 'parent/laser')
    with pytest.raises(MeasurementError, match=r"'header.frame_id' = 'parent/laser'"):
        ms.measurements_from_msg(msg, expected_frame=FRAME)
    bad = np.zeros(2, dtype=[(n, 'f8') for n, _ in MEASUREMENT_FIELDS])
    bad['range'] = 1.0
    with pytest.raises(MeasurementError, match=r"'target.dtype' = 'float64'"):
        ms.measurements_to_msg(bad, FRAME)
    signed = ms.empty(2).astype([(n, 'i4' if n == 'target' else 'f8')
                                 for n, _ in MEASUREMENT_FIELDS])
    signed['range'] = 1.0
    signed['target'][1] = -1
    with pytest.raises(MeasurementError, match=r"'target\[1\]' = -1"):
        ms.measurements_to_msg(signed, FRAME)
    with pytest.raises(MeasurementError, match=r"'measurements' = 'float64'"):
        ms.measurements_to_msg(np.zeros((2, 7)), FRAME)
    broken = ms.measurements_to_msg(epoch(), FRAME)
    broken.data = bytes(10)
    with pytest.raises(CloudError, match=r"'data' = 'length 10'"):
        ms.measurements_from_msg(broken)
