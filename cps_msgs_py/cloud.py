"""sensor_msgs/PointCloud2 <-> numpy structured arrays, written for this project.

Layout (sensor_msgs/PointCloud2): `height` rows of `width` points; a point is `point_step`
bytes holding the `fields` at their byte offsets (other bytes are padding); a row is
`row_step` >= width*point_step bytes (the rest is row padding); `data` is height*row_step
bytes, big- or little-endian as `is_bigendian` says.

Reading builds a structured dtype from the fields (itemsize = point_step) and lays it over
`msg.data` with `np.ndarray(buffer=..., strides=(row_step, point_step))`: no copy, whatever
the field order, padding or row padding. The result is a read-only view of the message
(`.copy()` it to write); a copy is made only to byte-swap to native order, to skip NaNs, or
to flatten a cloud with row padding. Organised clouds come out shaped (height, width).

Writing: the points are laid out once in the target dtype and copied into an
`array.array('B')` with `frombytes`, which the `data` setter takes by a single memcpy (and
keeps as is when ROS_PYTHON_CHECK_FIELDS=1, where bytes or lists are checked value by value).

Errors: `CloudError(ValueError)` naming the field and the value.
"""
from __future__ import annotations

import array
import sys

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.pose import to_stamp

# sensor_msgs/PointField datatype constants
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)

DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8), UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16), UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32), UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32), FLOAT64: np.dtype(np.float64),
}
_DATATYPE_OF = {(d.kind, d.itemsize): k for k, d in DATATYPES.items()}

NATIVE_BIGENDIAN = sys.byteorder == 'big'
XYZ = ('x', 'y', 'z')


class CloudError(FieldError):
    """A cloud or cloud message is malformed; the message names the field and its value."""

    template = 'invalid cloud field {field!r} = {value!r}: {reason}'


# -- dtype <-> PointField ---------------------------------------------------------------------
def dtype_from_fields(fields, point_step: int | None = None,
                      is_bigendian: bool = False) -> np.dtype:
    """PointField list -> structured dtype with the fields' offsets and itemsize point_step.

    Fields with count > 1 become subarrays (count,). `point_step` None means the smallest
    size that holds every field. Byte order is big-endian when `is_bigendian`.
    Raises CloudError for an unknown datatype, count < 1, a bad or repeated name, or a
    point_step smaller than the fields need.
    """
    if fields is None or len(fields) == 0:
        raise CloudError('fields', [], 'a cloud needs at least one field')
    order = '>' if is_bigendian else '<'
    names, formats, offsets = [], [], []
    need, last = 0, None
    for i, f in enumerate(fields):
        name = f.name
        if not isinstance(name, str) or not name:
            raise CloudError(f'fields[{i}].name', name, 'must be a non-empty string')
        if name in names:
            raise CloudError(f'fields[{i}].name', name, 'appears twice')
        datatype = int(f.datatype)
        if datatype not in DATATYPES:
            raise CloudError(f'{name}.datatype', datatype,
                             'unknown PointField datatype (1 INT8 .. 8 FLOAT64)')
        count = int(f.count)
        if count < 1:
            raise CloudError(f'{name}.count', count, 'must be >= 1')
        offset = int(f.offset)
        if offset < 0:
            raise CloudError(f'{name}.offset', offset, 'must be >= 0')
        base = DATATYPES[datatype].newbyteorder(order)
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
        end = offset + base.itemsize * count
        if end > need:
            need, last = end, name
    if point_step is None:
        point_step = need
    elif int(point_step) < need:
        raise CloudError('point_step', int(point_step),
                         f'fields need {need} bytes (field {last!r} ends at byte {need})')
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                     'itemsize': int(point_step)})


def fields_from_dtype(dtype) -> list:
    """Structured dtype -> list of sensor_msgs/PointField (offsets kept, 1-D subarrays as
    count). Byte order is not part of a PointField; raises CloudError for other types."""
    from sensor_msgs.msg import PointField

    dtype = np.dtype(dtype)
    if dtype.names is None:
        raise CloudError('dtype', str(dtype), 'must be a structured dtype')
    out = []
    for name in dtype.names:
        fdt, offset = dtype.fields[name][:2]
        count = 1
        if fdt.subdtype is not None:
            fdt, shape = fdt.subdtype
            if len(shape) != 1:
                raise CloudError(f'{name}.shape', shape, 'subarrays must be one-dimensional')
            count = int(shape[0])
        datatype = _DATATYPE_OF.get((fdt.kind, fdt.itemsize))
        if datatype is None or fdt.kind not in 'iuf':
            raise CloudError(f'{name}.dtype', str(fdt),
                             'has no PointField datatype (int8..uint32, float32, float64)')
        out.append(PointField(name=name, offset=int(offset), datatype=datatype, count=count))
    return out


def _is_native(dtype: np.dtype) -> bool:
    """Byte order native in every field (numpy's `isnative` misses subarray fields)."""
    if dtype.names is None:
        return dtype.base.isnative
    return all(_is_native(dtype.fields[n][0]) for n in dtype.names)


def _native(dtype: np.dtype) -> np.dtype:
    return dtype if _is_native(dtype) else dtype.newbyteorder('=')


# -- reading ----------------------------------------------------------------------------------
def _check_layout(msg) -> tuple[int, int, int, int]:
    h, w = int(msg.height), int(msg.width)
    ps, rs = int(msg.point_step), int(msg.row_step)
    if rs < w * ps:
        raise CloudError('row_step', rs, f'must be >= width*point_step = {w}*{ps} = {w * ps}')
    n = _nbytes(msg.data)
    if n != rs * h:
        raise CloudError('data', f'length {n}',
                         f'must equal row_step*height = {rs}*{h} = {rs * h}')
    return h, w, ps, rs


def _nbytes(data) -> int:
    if isinstance(data, memoryview):
        return data.nbytes
    if isinstance(data, np.ndarray):
        return data.nbytes
    if isinstance(data, array.array):
        return len(data) * data.itemsize
    return len(data)


def _buffer(data):
    try:
        memoryview(data)
        return data
    except TypeError:                   # a list of ints from a hand-made message
        return np.asarray(data, dtype=np.uint8)


def _view(msg, dtype: np.dtype, h: int, w: int, rs: int) -> np.ndarray:
    """(height, width) array of `dtype` (itemsize point_step) over msg.data, no copy."""
    if h * w == 0:
        return np.zeros((h, w), dtype)
    arr = np.ndarray(shape=(h, w), dtype=dtype, buffer=_buffer(msg.data), offset=0,
                     strides=(rs, dtype.itemsize))
    arr.flags.writeable = False
    return arr


def cloud_view(msg) -> np.ndarray:
    """The validated (height, width) structured view of msg.data in the message's byte
    order (no copy, read-only). Most callers want `read_points`."""
    h, w, ps, rs = _check_layout(msg)
    dtype = dtype_from_fields(msg.fields, ps, bool(msg.is_bigendian))
    return _view(msg, dtype, h, w, rs)


def _nan_mask(arr: np.ndarray) -> np.ndarray | None:
    """True where any floating x/y/z of a structured array is NaN; None if none is float."""
    mask = None
    for name in XYZ:
        if name in arr.dtype.names and arr.dtype[name].kind == 'f':
            m = np.isnan(arr[name])
            if m.ndim > arr.ndim:
                m = m.any(axis=tuple(range(arr.ndim, m.ndim)))
            mask = m if mask is None else mask | m
    return mask


def read_points(msg, field_names=None, skip_nans: bool = False,
                reshape_organized: bool = False) -> np.ndarray:
    """PointCloud2 -> structured array (field names as in the message, native byte order).

    Args:
        msg: a sensor_msgs/PointCloud2 (or any object with its attributes, e.g. from rosbags).
        field_names: fields to keep (a view on the same bytes); None keeps all.
        skip_nans: drop points whose x, y or z is NaN (those present and floating).
        reshape_organized: shape (height, width) instead of (height*width,).

    Returns a read-only view of msg.data when no copy is needed (native byte order, no NaN
    skipping, and no row padding unless `reshape_organized`); otherwise a new array.
    """
    full = cloud_view(msg)
    if skip_nans and reshape_organized:
        raise CloudError('skip_nans', True, 'cannot keep an organised shape while skipping')
    arr = full
    if field_names is not None:
        names = [field_names] if isinstance(field_names, str) else list(field_names)
        for name in names:
            if name not in full.dtype.names:
                raise CloudError('field_names', name, f'not in the cloud {full.dtype.names}')
        arr = full[names]
    if skip_nans:
        mask = _nan_mask(full)
        if mask is not None:
            arr = arr[~mask]
    if not reshape_organized:
        arr = arr.reshape(-1)
    if not _is_native(arr.dtype):
        arr = arr.astype(_native(arr.dtype))
    return arr


def xyz(msg, dtype=np.float64, skip_nans: bool = False) -> np.ndarray:
    """PointCloud2 -> (N, 3) C-contiguous array of x, y, z (N = height*width), a new array.

    `dtype` None keeps the fields' own float type (float32 stays float32). Raises CloudError
    when x, y or z is missing or has count > 1. `skip_nans` drops rows holding a NaN.
    """
    h, w, ps, rs = _check_layout(msg)
    full = dtype_from_fields(msg.fields, ps, bool(msg.is_bigendian))
    names = full.names
    missing = [c for c in XYZ if c not in names]
    if missing:
        raise CloudError('fields', list(names), f'x, y and z are needed; missing {missing}')
    bases = []
    for c in XYZ:
        fdt, off = full.fields[c][:2]
        if fdt.subdtype is not None:
            raise CloudError(f'{c}.count', fdt.subdtype[1][0], 'must be 1 for xyz()')
        bases.append((fdt, off))
    if dtype is None:
        dtype = np.result_type(*[_native(b) for b, _ in bases])
        if dtype.kind != 'f':
            dtype = np.dtype(np.float64)
    dtype = np.dtype(dtype)
    n = h * w
    b0, o0 = bases[0]
    size = b0.itemsize
    if dtype == b0 and all(b == b0 and o == o0 + k * size for k, (b, o) in enumerate(bases)):
        # x, y, z adjacent, alike and already of the wanted type: copy the 3*size-byte
        # block of every point as one void item (faster than a strided (N, 3) copy)
        block = np.dtype({'names': ['p'], 'formats': [f'V{3 * size}'], 'offsets': [o0],
                          'itemsize': ps})
        raw = np.array(_view(msg, block, h, w, rs)['p'], order='C', copy=True).reshape(n)
        out = raw.view(dtype).reshape(n, 3)
    else:
        # one structured cast per point (any types, offsets, byte order) into packed x, y, z
        packed = np.dtype({'names': list(XYZ), 'formats': [dtype] * 3})
        sub = _view(msg, full, h, w, rs)[list(XYZ)]
        out = sub.astype(packed).reshape(n).view(dtype).reshape(n, 3)
    if skip_nans and out.dtype.kind == 'f':
        keep = ~(np.isnan(out[:, 0]) | np.isnan(out[:, 1]) | np.isnan(out[:, 2]))
        if not keep.all():
            out = out[keep]
    return out


# -- writing ----------------------------------------------------------------------------------
def _target_dtype(fields, point_step: int | None) -> np.dtype:
    """The layout to write: from a dtype, PointFields, names (float32) or (name, type[, n])."""
    if isinstance(fields, np.dtype):
        dt = fields
        if dt.names is None:
            raise CloudError('fields', str(dt), 'must be a structured dtype')
    else:
        fields = list(fields)
        if not fields:
            raise CloudError('fields', [], 'a cloud needs at least one field')
        if all(hasattr(f, 'datatype') for f in fields):
            dt = dtype_from_fields(fields, point_step, NATIVE_BIGENDIAN)
        else:
            spec = []
            for f in fields:
                if isinstance(f, str):
                    spec.append((f, np.float32))
                elif isinstance(f, (tuple, list)) and len(f) in (2, 3):
                    spec.append((f[0], f[1]) if len(f) == 2 or f[2] == 1
                                else (f[0], f[1], (int(f[2]),)))
                else:
                    raise CloudError('fields', f, 'entries must be names, (name, dtype[, '
                                     'count]) or PointField')
            try:
                dt = np.dtype(spec)
            except (TypeError, ValueError) as e:
                raise CloudError('fields', fields, str(e)) from None
    dt = _native(dt)
    if point_step is not None and int(point_step) != dt.itemsize:
        if int(point_step) < dt.itemsize:
            raise CloudError('point_step', int(point_step),
                             f'fields need {dt.itemsize} bytes')
        dt = np.dtype({'names': list(dt.names),
                       'formats': [dt.fields[n][0] for n in dt.names],
                       'offsets': [dt.fields[n][1] for n in dt.names],
                       'itemsize': int(point_step)})
    fields_from_dtype(dt)        # every field must have a PointField datatype
    return dt


def _uniform_base(dt: np.dtype) -> np.dtype | None:
    """The base type if `dt` is scalar fields of one type packed from offset 0, else None."""
    base = None
    pos = 0
    for name in dt.names:
        fdt, off = dt.fields[name][:2]
        if fdt.subdtype is not None:
            fdt, shape = fdt.subdtype
            n = int(np.prod(shape))
        else:
            n = 1
        if base is None:
            base = fdt
        if fdt != base or off != pos:
            return None
        pos += n * fdt.itemsize
    return base if pos == dt.itemsize else None


def _field_width(fdt: np.dtype) -> int:
    return int(np.prod(fdt.subdtype[1])) if fdt.subdtype is not None else 1


def _lay_out(points: np.ndarray, dt: np.dtype) -> tuple[np.ndarray, int, int]:
    """Points -> C-contiguous array whose bytes are the cloud's data; (array, height, width)."""
    if points.dtype.names is not None:
        if points.ndim not in (1, 2):
            raise CloudError('points.shape', points.shape,
                             'structured points must be (N,) or (height, width)')
        h, w = (1, points.shape[0]) if points.ndim == 1 else points.shape
        if points.dtype == dt and points.flags.c_contiguous:
            return points, h, w
        raw = np.zeros(points.shape, dt)
        for name in dt.names:
            if name not in points.dtype.names:
                raise CloudError('points', name, f'field missing; points have '
                                 f'{points.dtype.names}')
            raw[name] = points[name]
        return raw, h, w
    k = sum(_field_width(dt.fields[n][0]) for n in dt.names)
    if points.ndim not in (2, 3) or points.shape[-1] != k:
        raise CloudError('points.shape', points.shape,
                         f'must be (N, {k}) or (height, width, {k}) for fields {dt.names}')
    h, w = (1, points.shape[0]) if points.ndim == 2 else points.shape[:2]
    base = _uniform_base(dt)
    if base is not None:
        return np.ascontiguousarray(points, dtype=base), h, w
    raw = np.zeros(points.shape[:-1], dt)
    col = 0
    for name in dt.names:
        n = _field_width(dt.fields[name][0])
        scalar = dt[name].subdtype is None
        raw[name] = points[..., col] if scalar else points[..., col:col + n]
        col += n
    return raw, h, w


def _is_dense(arr: np.ndarray) -> bool:
    for name in XYZ:
        if name in arr.dtype.names and arr.dtype[name].kind == 'f':
            col = arr[name]
            # a finite sum proves every value finite (NaN/inf propagate); only a non-finite
            # sum (NaN, inf, or an overflow of huge values) needs the exact test
            with np.errstate(over='ignore', invalid='ignore'):
                total = col.sum()
            if not np.isfinite(total) and not np.isfinite(col).all():
                return False
    return True


def create_cloud(points, frame_id: str, stamp=None, fields=None, *,
                 point_step: int | None = None, is_dense: bool | None = None):
    """numpy -> sensor_msgs/PointCloud2 in native byte order.

    Args:
        points: a structured array (N,) or organised (height, width), written with its own
            layout (offsets, padding) unless `fields` is given; or a numeric array (N, k) or
            (height, width, k) whose columns fill `fields` in order (a count-n field takes
            n columns).
        frame_id: header frame.
        stamp: None (zero), int ns, rclpy.time.Time or builtin_interfaces/Time.
        fields: the layout to write: None (x, y, z float32 for numeric points), names
            (float32 each, packed), (name, dtype[, count]) tuples (packed), a structured
            dtype, or PointFields (their offsets).
        point_step: pad each point to this many bytes (>= what the fields need).
        is_dense: None computes it (True when every float x, y, z is finite).
    """
    from sensor_msgs.msg import PointCloud2

    if not isinstance(frame_id, str):
        raise CloudError('frame_id', frame_id, 'must be a string')
    points = np.asarray(points)
    if fields is None:
        if points.dtype.names is not None:
            fields = points.dtype
        else:
            fields = XYZ
    dt = _target_dtype(fields, point_step)
    raw, h, w = _lay_out(points, dt)
    buf = array.array('B')
    buf.frombytes(raw.reshape(-1).view(np.uint8))
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp = to_stamp(stamp)
    msg.height, msg.width = int(h), int(w)
    msg.fields = fields_from_dtype(dt)
    msg.is_bigendian = NATIVE_BIGENDIAN
    msg.point_step = dt.itemsize
    msg.row_step = dt.itemsize * int(w)
    msg.data = buf
    if is_dense is None:
        is_dense = _is_dense(np.frombuffer(buf, dt)) if len(buf) else True
    msg.is_dense = bool(is_dense)
    return msg
