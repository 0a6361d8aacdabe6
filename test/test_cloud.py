"""cps_msgs_py.cloud: PointCloud2 <-> numpy, checked against clouds packed by hand with
`struct` (as another producer would write them) and through rclpy serialisation."""
import math
import struct
from types import SimpleNamespace

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from cps_msgs_py import cloud
from cps_msgs_py.cloud import CloudError

# datatype -> (struct code, numpy type)
CODES = {
    PointField.INT8: ('b', np.int8), PointField.UINT8: ('B', np.uint8),
    PointField.INT16: ('h', np.int16), PointField.UINT16: ('H', np.uint16),
    PointField.INT32: ('i', np.int32), PointField.UINT32: ('I', np.uint32),
    PointField.FLOAT32: ('f', np.float32), PointField.FLOAT64: ('d', np.float64),
}


def pack_cloud(fields, values, height, width, point_step, row_step=None, big=False,
               frame_id='producer', fill=0xAB):
    """A PointCloud2 built byte by byte with struct: fields = [(name, datatype, offset,
    count)], values[name] = array (height*width, count). Padding bytes are `fill`."""
    row_step = point_step * width if row_step is None else row_step
    buf = bytearray([fill]) * (row_step * height)
    order = '>' if big else '<'
    for (name, datatype, offset, count) in fields:
        code = order + CODES[datatype][0] * count
        vals = np.asarray(values[name]).reshape(height * width, count).tolist()
        for p, v in enumerate(vals):
            r, c = divmod(p, width)
            struct.pack_into(code, buf, r * row_step + c * point_step + offset, *v)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, datatype=d, offset=o, count=c) for n, d, o, c in fields]
    msg.is_bigendian = big
    msg.point_step, msg.row_step = point_step, row_step
    msg.data = bytes(buf)
    return msg


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), PointCloud2)


def random_values(rng, datatype, n, count):
    np_t = CODES[datatype][1]
    if np.issubdtype(np_t, np.integer):
        info = np.iinfo(np_t)
        return rng.integers(info.min, info.max, size=(n, count), endpoint=True, dtype=np_t)
    return rng.normal(0, 1e3, size=(n, count)).astype(np_t)


# -- clouds from other producers ------------------------------------------------------------
def test_big_endian_float64_padding_row_padding_organised():
    rng = np.random.default_rng(1)
    h, w = 3, 4
    fields = [('z', PointField.FLOAT64, 0, 1), ('x', PointField.FLOAT64, 8, 1),
              ('intensity', PointField.UINT16, 20, 1), ('y', PointField.FLOAT64, 24, 1)]
    vals = {n: random_values(rng, d, h * w, c) for n, d, _, c in fields}
    msg = pack_cloud(fields, vals, h, w, point_step=40, row_step=40 * w + 13, big=True)
    pts = cloud.read_points(msg, reshape_organized=True)
    assert pts.shape == (h, w)
    assert all(pts.dtype[n].base.isnative for n in pts.dtype.names)
    assert list(pts.dtype.names) == ['z', 'x', 'intensity', 'y']
    for name in vals:
        np.testing.assert_array_equal(pts[name].reshape(-1), vals[name][:, 0])
    flat = cloud.read_points(msg)
    assert flat.shape == (h * w,)
    np.testing.assert_array_equal(flat['intensity'], vals['intensity'][:, 0])
    got = cloud.xyz(msg)
    assert got.dtype == np.float64 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, np.column_stack([vals['x'], vals['y'], vals['z']]))


def test_organised_is_height_by_width_not_width_by_height():
    h, w = 2, 5
    x = np.arange(h * w, dtype=np.float32)
    fields = [('x', PointField.FLOAT32, 0, 1), ('y', PointField.FLOAT32, 4, 1),
              ('z', PointField.FLOAT32, 8, 1)]
    msg = pack_cloud(fields, {'x': x, 'y': -x, 'z': 2 * x}, h, w, point_step=12)
    pts = cloud.read_points(msg, reshape_organized=True)
    assert pts.shape == (h, w)
    # point (row r, column c) is point r*width + c of the data
    assert pts['x'][1, 3] == 1 * w + 3
    np.testing.assert_array_equal(pts['x'], x.reshape(h, w))


def test_little_endian_read_is_zero_copy_and_read_only():
    pts = np.zeros(100, dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('i', 'u2')])
    pts['x'] = np.arange(100)
    msg = cloud.create_cloud(pts, 'f')
    out = cloud.read_points(msg)
    raw = np.frombuffer(msg.data, np.uint8)
    assert np.shares_memory(out, raw)
    assert not out.flags.writeable
    sub = cloud.read_points(msg, field_names=['y', 'x'])
    assert np.shares_memory(sub, raw)
    assert list(sub.dtype.names) == ['y', 'x']
    np.testing.assert_array_equal(sub['x'], np.arange(100))
    with pytest.raises(ValueError):
        out['x'][0] = 1.0
    # big-endian data is swapped into a new, native array
    be = pack_cloud([('x', PointField.FLOAT32, 0, 1)], {'x': np.arange(4.0)}, 1, 4, 4,
                    big=True)
    swapped = cloud.read_points(be)
    assert swapped.dtype.isnative
    assert not np.shares_memory(swapped, np.frombuffer(be.data, np.uint8))
    np.testing.assert_array_equal(swapped['x'], np.arange(4.0))


def test_row_padding_read_zero_copy_when_organised():
    fields = [('x', PointField.FLOAT32, 0, 1)]
    msg = pack_cloud(fields, {'x': np.arange(6.0)}, 2, 3, point_step=4, row_step=16)
    org = cloud.read_points(msg, reshape_organized=True)
    assert np.shares_memory(org, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(org['x'], [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(cloud.read_points(msg)['x'], np.arange(6.0))


def test_count_greater_than_one_is_a_subarray():
    rng = np.random.default_rng(2)
    fields = [('x', PointField.FLOAT32, 0, 1), ('y', PointField.FLOAT32, 4, 1),
              ('z', PointField.FLOAT32, 8, 1), ('normal', PointField.FLOAT32, 16, 3),
              ('label', PointField.INT16, 28, 2)]
    vals = {n: random_values(rng, d, 7, c) for n, d, _, c in fields}
    msg = pack_cloud(fields, vals, 1, 7, point_step=32)
    pts = cloud.read_points(msg)
    assert pts['normal'].shape == (7, 3)
    np.testing.assert_array_equal(pts['normal'], vals['normal'])
    np.testing.assert_array_equal(pts['label'], vals['label'])
    back = cloud.read_points(roundtrip(cloud.create_cloud(pts, 'f')))
    assert back.dtype == pts.dtype
    assert back.tobytes() == pts.tobytes()


def test_xyz_other_orders_mixed_types_and_float32():
    n = 9
    x = np.arange(n, dtype=np.float64) + 0.25
    y = -np.arange(n, dtype=np.float32)
    z = np.arange(n, dtype=np.int16) * 3
    fields = [('z', PointField.INT16, 0, 1), ('y', PointField.FLOAT32, 4, 1),
              ('x', PointField.FLOAT64, 8, 1)]
    for big in (False, True):
        msg = pack_cloud(fields, {'x': x, 'y': y, 'z': z}, 1, n, point_step=16, big=big)
        got = cloud.xyz(msg)
        np.testing.assert_array_equal(got, np.column_stack([x, y, z]))
        assert cloud.xyz(msg, dtype=None).dtype == np.float64
    f32 = cloud.create_cloud(np.column_stack([x, y, z]), 'f')
    got32 = cloud.xyz(f32, dtype=None)
    assert got32.dtype == np.float32 and got32.flags.c_contiguous
    np.testing.assert_array_equal(got32, np.column_stack([x, y, z]).astype(np.float32))
    assert not np.shares_memory(got32, np.frombuffer(f32.data, np.uint8))


def test_skip_nans_over_xyz_only():
    p = np.arange(24, dtype=np.float32).reshape(6, 4)
    p[1, 0] = np.nan          # x
    p[3, 1] = np.nan          # y
    p[4, 2] = np.nan          # z
    p[5, 3] = np.nan          # intensity: kept
    msg = cloud.create_cloud(p, 'f', fields=['x', 'y', 'z', 'intensity'])
    assert msg.is_dense is False
    kept = cloud.read_points(msg, skip_nans=True)
    np.testing.assert_array_equal(kept['x'], p[[0, 2, 5], 0])
    assert math.isnan(kept['intensity'][-1])
    np.testing.assert_array_equal(cloud.xyz(msg, skip_nans=True), p[[0, 2, 5], :3])
    assert len(cloud.read_points(msg, skip_nans=True, field_names=['intensity'])) == 3
    assert len(cloud.xyz(msg)) == 6
    dense = cloud.create_cloud(np.zeros((3, 3)), 'f')
    assert dense.is_dense is True
    huge = np.full((4, 3), 3e38, np.float32)           # the float32 sum overflows
    assert cloud.create_cloud(huge, 'f').is_dense is True
    huge[2, 1] = -np.inf
    assert cloud.create_cloud(huge, 'f').is_dense is False
    assert cloud.create_cloud(huge, 'f', is_dense=True).is_dense is True


def test_duck_typed_message_with_ndarray_data():
    """rosbags-style messages: data a uint8 ndarray, fields plain objects."""
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(5, 3)).astype(np.float32)
    ref = cloud.create_cloud(xyz, 'f')
    duck = SimpleNamespace(
        header=ref.header, height=1, width=5, point_step=12, row_step=60, is_bigendian=False,
        fields=[SimpleNamespace(name=f.name, offset=f.offset, datatype=f.datatype,
                                count=f.count) for f in ref.fields],
        data=np.frombuffer(bytes(ref.data), np.uint8), is_dense=True)
    np.testing.assert_array_equal(cloud.xyz(duck, dtype=np.float32), xyz)
    duck.data = list(bytes(ref.data))
    np.testing.assert_array_equal(cloud.read_points(duck)['z'], xyz[:, 2])


def test_empty_cloud():
    msg = roundtrip(cloud.create_cloud(np.zeros((0, 3)), 'f'))
    assert msg.width == 0 and len(msg.data) == 0
    assert cloud.read_points(msg).shape == (0,)
    assert cloud.xyz(msg).shape == (0, 3)


# -- writing ---------------------------------------------------------------------------------
def test_create_cloud_layouts():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(10, 4))
    m = cloud.create_cloud(pts, 'parent/laser', 12345678901, ['x', 'y', 'z', 'intensity'])
    assert m.header.frame_id == 'parent/laser'
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (12, 345678901)
    assert [f.name for f in m.fields] == ['x', 'y', 'z', 'intensity']
    assert [f.offset for f in m.fields] == [0, 4, 8, 12]
    assert all(f.datatype == PointField.FLOAT32 and f.count == 1 for f in m.fields)
    assert (m.height, m.width, m.point_step, m.row_step) == (1, 10, 16, 160)
    assert len(m.data) == 160 and m.is_bigendian is False
    np.testing.assert_array_equal(cloud.xyz(m), pts[:, :3].astype(np.float32))
    # padding to point_step 32
    p32 = cloud.create_cloud(pts, 'f', fields=['x', 'y', 'z', 'intensity'], point_step=32)
    assert p32.point_step == 32 and len(p32.data) == 320
    np.testing.assert_array_equal(cloud.read_points(p32)['intensity'],
                                  pts[:, 3].astype(np.float32))
    # explicit PointFields with a gap; integer and float64 columns
    fields = [PointField(name='x', offset=0, datatype=PointField.FLOAT64, count=1),
              PointField(name='y', offset=8, datatype=PointField.FLOAT64, count=1),
              PointField(name='z', offset=16, datatype=PointField.FLOAT64, count=1),
              PointField(name='ring', offset=28, datatype=PointField.UINT16, count=1)]
    ints = pts.copy()
    ints[:, 3] = np.arange(10)
    mf = cloud.create_cloud(ints, 'f', fields=fields)
    assert mf.point_step == 30
    back = cloud.read_points(roundtrip(mf))
    np.testing.assert_array_equal(back['ring'], np.arange(10))
    np.testing.assert_array_equal(cloud.xyz(mf), pts[:, :3])
    # (name, dtype, count) tuples: a count-3 field takes three columns
    mt = cloud.create_cloud(np.arange(20.0).reshape(4, 5), 'f',
                            fields=[('x', 'f4'), ('rgb', 'u1', 3), ('t', 'f8')])
    rt = cloud.read_points(mt)
    np.testing.assert_array_equal(rt['rgb'], [[1, 2, 3], [6, 7, 8], [11, 12, 13],
                                              [16, 17, 18]])
    np.testing.assert_array_equal(rt['t'], [4, 9, 14, 19])


def test_create_cloud_organised_and_structured_foreign_order():
    rng = np.random.default_rng(5)
    org = rng.normal(size=(3, 7, 3))
    m = roundtrip(cloud.create_cloud(org, 'f', fields=[('x', 'f8'), ('y', 'f8'),
                                                       ('z', 'f8')]))
    assert (m.height, m.width, m.row_step) == (3, 7, 7 * 24)
    got = cloud.read_points(m, reshape_organized=True)
    np.testing.assert_array_equal(got['y'], org[..., 1])
    np.testing.assert_array_equal(cloud.xyz(m), org.reshape(-1, 3))
    # a big-endian structured array is written native, values kept
    be = np.zeros(5, dtype=[('x', '>f8'), ('n', '>i4')])
    be['x'], be['n'] = np.arange(5) / 3, -np.arange(5)
    mb = cloud.create_cloud(be, 'f')
    assert mb.is_bigendian is False
    rb = cloud.read_points(mb)
    np.testing.assert_array_equal(rb['x'], np.arange(5) / 3)
    np.testing.assert_array_equal(rb['n'], -np.arange(5))
    # structured input written to a requested layout, by field name
    src = np.zeros(4, dtype=[('z', 'f4'), ('x', 'f4'), ('y', 'f4')])
    src['x'], src['y'], src['z'] = 1, 2, 3
    ms = cloud.create_cloud(src, 'f', fields=['x', 'y', 'z'])
    assert [f.name for f in ms.fields] == ['x', 'y', 'z']
    np.testing.assert_array_equal(cloud.xyz(ms), np.tile([1, 2, 3], (4, 1)))


# -- hypothesis: random layouts read from hand-packed bytes, then round-tripped ------------------
@st.composite
def layouts(draw):
    n_fields = draw(st.integers(1, 5))
    names = draw(st.lists(st.sampled_from(['x', 'y', 'z', 'intensity', 'ring', 't', 'rgb',
                                           'normal']),
                          min_size=n_fields, max_size=n_fields, unique=True))
    fields, offset = [], 0
    for name in names:
        datatype = draw(st.sampled_from(sorted(CODES)))
        count = draw(st.integers(1, 3))
        offset += draw(st.integers(0, 5))              # gap before the field
        fields.append((name, datatype, offset, count))
        offset += np.dtype(CODES[datatype][1]).itemsize * count
    if draw(st.booleans()):
        fields = draw(st.permutations(fields))          # offsets no longer in name order
    point_step = offset + draw(st.integers(0, 9))
    height = draw(st.integers(0, 4))
    width = draw(st.integers(0, 6))
    row_pad = draw(st.integers(0, 11))
    big = draw(st.booleans())
    seed = draw(st.integers(0, 2 ** 32 - 1))
    return fields, point_step, height, width, row_pad, big, seed


@settings(max_examples=80, deadline=None)
@given(layouts())
def test_hand_packed_clouds_read_back(layout):
    fields, point_step, h, w, row_pad, big, seed = layout
    rng = np.random.default_rng(seed)
    vals = {n: random_values(rng, d, h * w, c) for n, d, _, c in fields}
    msg = pack_cloud(fields, vals, h, w, point_step, point_step * w + row_pad, big)
    msg = roundtrip(msg)
    pts = cloud.read_points(msg, reshape_organized=True)
    assert pts.shape == (h, w)
    assert pts.dtype.itemsize == point_step
    for name, _, _, count in fields:
        got = pts[name].reshape(h * w, count)
        assert got.dtype == CODES[dict((f[0], f[1]) for f in fields)[name]][1]
        # bit-exact, NaN included
        assert got.tobytes() == vals[name].astype(got.dtype).tobytes()
    # write what we read, serialise, read again: identical
    again = cloud.read_points(roundtrip(cloud.create_cloud(pts, 'f', 7)),
                              reshape_organized=True)
    assert again.dtype == pts.dtype and again.shape == pts.shape
    for name in pts.dtype.names:
        assert again[name].tobytes() == pts[name].tobytes()
    names = [f[0] for f in fields]
    if {'x', 'y', 'z'} <= set(names) and all(
            f[3] == 1 for f in fields if f[0] in 'xyz'):
        expect = np.column_stack([vals[c][:, 0].astype(np.float64) for c in 'xyz'])
        assert cloud.xyz(msg).tobytes() == expect.tobytes()


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 200), st.integers(1, 6), st.sampled_from(['f4', 'f8', 'i2', 'u4']),
       st.integers(0, 2 ** 32 - 1))
def test_numeric_points_round_trip(n, k, kind, seed):
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(n, k)) * 1000).astype(kind)
    names = ['x', 'y', 'z', 'a', 'b', 'c'][:k]
    msg = roundtrip(cloud.create_cloud(pts, 'f', fields=[(nm, kind) for nm in names]))
    back = cloud.read_points(msg)
    for j, nm in enumerate(names):
        np.testing.assert_array_equal(back[nm], pts[:, j])


# -- validation ---------------------------------------------------------------------------------
def _xyz_msg(n=4):
    return cloud.create_cloud(np.zeros((n, 3)), 'f')


def test_error_data_length():
    msg = _xyz_msg()
    msg.data = bytes(47)
    with pytest.raises(CloudError, match=r"'data' = 'length 47'.*row_step\*height = 48\*1"):
        cloud.read_points(msg)
    with pytest.raises(CloudError, match='length 47'):
        cloud.xyz(msg)


def test_error_row_step_too_small():
    msg = _xyz_msg()
    msg.row_step = 40
    with pytest.raises(CloudError, match=r"'row_step' = 40.*4\*12 = 48"):
        cloud.read_points(msg)


def test_error_point_step_too_small():
    msg = _xyz_msg()
    msg.point_step, msg.row_step = 10, 40
    msg.data = bytes(40)
    with pytest.raises(CloudError, match=r"'point_step' = 10.*need 12 bytes.*'z'"):
        cloud.read_points(msg)
    with pytest.raises(CloudError, match=r"'point_step' = 8"):
        cloud.create_cloud(np.zeros((2, 3)), 'f', point_step=8)


def test_error_unknown_datatype_and_bad_count():
    msg = _xyz_msg()
    msg.fields[1].datatype = 9
    with pytest.raises(CloudError, match=r"'y.datatype' = 9"):
        cloud.read_points(msg)
    msg = _xyz_msg()
    msg.fields[2].count = 0
    with pytest.raises(CloudError, match=r"'z.count' = 0"):
        cloud.read_points(msg)
    msg = _xyz_msg()
    msg.fields[2].name = 'x'
    with pytest.raises(CloudError, match=r"'fields\[2\].name' = 'x'.*twice"):
        cloud.read_points(msg)
    msg.fields = []
    with pytest.raises(CloudError, match=r"'fields' = \[\]"):
        cloud.read_points(msg)


def test_error_missing_xyz():
    msg = cloud.create_cloud(np.zeros((3, 2)), 'f', fields=['x', 'y'])
    with pytest.raises(CloudError, match=r"'fields' = \['x', 'y'\].*missing \['z'\]"):
        cloud.xyz(msg)
    sub = cloud.create_cloud(np.zeros((3, 5)), 'f', fields=['x', ('y', 'f4', 3), 'z'])
    with pytest.raises(CloudError, match=r"'y.count' = 3"):
        cloud.xyz(sub)


def test_error_reading_options():
    msg = _xyz_msg()
    with pytest.raises(CloudError, match=r"'field_names' = 'w'"):
        cloud.read_points(msg, field_names=['x', 'w'])
    with pytest.raises(CloudError, match=r"'skip_nans' = True"):
        cloud.read_points(msg, skip_nans=True, reshape_organized=True)


def test_error_writing():
    with pytest.raises(CloudError, match=r"'points.shape' = \(5, 4\).*\(N, 3\)"):
        cloud.create_cloud(np.zeros((5, 4)), 'f')
    with pytest.raises(CloudError, match=r"'big.dtype' = 'int64'"):
        cloud.create_cloud(np.zeros(3, dtype=[('x', 'f4'), ('big', 'i8')]), 'f')
    with pytest.raises(CloudError, match=r"'flag.dtype' = 'bool'"):
        cloud.fields_from_dtype(np.dtype([('flag', '?')]))
    with pytest.raises(CloudError, match=r"'m.shape' = \(2, 2\)"):
        cloud.fields_from_dtype(np.dtype([('m', 'f4', (2, 2))]))
    with pytest.raises(CloudError, match=r"'points' = 'z'.*missing"):
        cloud.create_cloud(np.zeros(3, dtype=[('x', 'f4'), ('y', 'f4')]), 'f',
                           fields=['x', 'y', 'z'])
    with pytest.raises(CloudError, match=r"'frame_id' = 3"):
        cloud.create_cloud(np.zeros((1, 3)), 3)


def test_dtype_from_fields_matches_fields_from_dtype():
    dt = np.dtype({'names': ['b', 'a', 'c'], 'formats': ['<f8', ('<u2', (3,)), 'i1'],
                   'offsets': [8, 0, 17], 'itemsize': 24})
    fields = cloud.fields_from_dtype(dt)
    assert [(f.name, f.offset, f.datatype, f.count) for f in fields] == [
        ('b', 8, PointField.FLOAT64, 1), ('a', 0, PointField.UINT16, 3),
        ('c', 17, PointField.INT8, 1)]
    assert cloud.dtype_from_fields(fields, 24, False) == dt
    assert cloud.dtype_from_fields(fields, 24, True) == dt.newbyteorder('>')
    assert cloud.dtype_from_fields(fields).itemsize == 18
