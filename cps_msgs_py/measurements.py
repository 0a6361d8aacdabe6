"""Total-station measurement epochs <-> sensor_msgs/PointCloud2 (`topics.MEASUREMENT_FIELDS`).

One cloud per epoch, one point per target seen, in the frame `<parent>/total_station`
(a parameter). Fields: target uint32 (index into `child_names`), range m (slope distance),
azimuth rad (counter-clockwise from the instrument's x axis), elevation rad (up from its
horizontal plane), var_range m², var_azimuth rad², var_elevation rad².

Writing lays the fields out as `MEASUREMENT_DTYPE` (packed in the order of the contract,
point_step 52). Reading accepts any layout, field order, byte order or numeric type of
another producer, as long as every field is there (target an integer type). Both directions
validate: range finite and > 0, angles finite, variances finite and >= 0; otherwise
`MeasurementError(ValueError)` naming the field and the value.
"""
from __future__ import annotations

import numpy as np

from cps_msgs_py import cloud
from cps_msgs_py.errors import FieldError
from cps_msgs_py.topics import MEASUREMENT_FIELDS

# packed (point_step 52), the same dtype as cps_planner.core.measurement.measurement_dtype()
MEASUREMENT_DTYPE = np.dtype([(name, np.dtype(t)) for name, t in MEASUREMENT_FIELDS])
FIELD_NAMES = tuple(name for name, _ in MEASUREMENT_FIELDS)
_ANGLES = ('azimuth', 'elevation')
_VARIANCES = ('var_range', 'var_azimuth', 'var_elevation')


class MeasurementError(FieldError):
    """A measurement epoch is malformed; the message names the field and its value."""

    template = 'invalid measurement field {field!r} = {value!r}: {reason}'


def _first_bad(values: np.ndarray, bad: np.ndarray):
    k = int(np.argmax(bad))
    return k, values[k].item()


def validate(arr: np.ndarray) -> np.ndarray:
    """Check an array of MEASUREMENT_DTYPE; returns it. Raises MeasurementError."""
    rng = arr['range']
    bad = ~np.isfinite(rng) | (rng <= 0)
    if bad.any():
        k, v = _first_bad(rng, bad)
        raise MeasurementError(f'range[{k}]', v, 'must be finite and > 0 (m)')
    for name in _ANGLES:
        bad = ~np.isfinite(arr[name])
        if bad.any():
            k, v = _first_bad(arr[name], bad)
            raise MeasurementError(f'{name}[{k}]', v, 'must be finite (rad)')
    for name in _VARIANCES:
        bad = ~np.isfinite(arr[name]) | (arr[name] < 0)
        if bad.any():
            k, v = _first_bad(arr[name], bad)
            raise MeasurementError(f'{name}[{k}]', v, 'must be finite and >= 0')
    return arr


def _as_measurements(arr) -> np.ndarray:
    """Any structured array holding the fields -> a new 1-D MEASUREMENT_DTYPE array."""
    arr = np.asarray(arr)
    names = arr.dtype.names
    if names is None:
        raise MeasurementError('measurements', str(arr.dtype), 'must be a structured array')
    if arr.ndim != 1:
        raise MeasurementError('measurements.shape', arr.shape, 'must be one-dimensional')
    out = np.empty(arr.shape, MEASUREMENT_DTYPE)
    for name in FIELD_NAMES:
        if name not in names:
            raise MeasurementError(name, 'missing', f'fields present: {list(names)}')
        src = arr[name]
        if src.ndim != 1:
            raise MeasurementError(f'{name}.count', src.shape[1:], 'must be a scalar field')
        if name == 'target':
            if src.dtype.kind not in 'iu':
                raise MeasurementError('target.dtype', str(src.dtype), 'must be an integer')
            if src.dtype.kind == 'i' and (src < 0).any():
                k, v = _first_bad(src, src < 0)
                raise MeasurementError(f'target[{k}]', v, 'must be >= 0')
        elif src.dtype.kind not in 'iuf':
            raise MeasurementError(f'{name}.dtype', str(src.dtype), 'must be numeric')
        out[name] = src
    return out


def empty(n: int = 0) -> np.ndarray:
    """A zeroed measurement array of n rows (fill it, then `measurements_to_msg`)."""
    return np.zeros(n, MEASUREMENT_DTYPE)


def measurements_to_msg(measurements, frame_id: str, stamp=None):
    """Structured array with the MEASUREMENT_FIELDS (any order/extra fields) -> PointCloud2.

    `frame_id`: `<parent>/total_station`; `stamp`: None, int ns, rclpy Time or Time message.
    The cloud is unorganised (height 1, width = number of targets); raises MeasurementError.
    """
    arr = validate(_as_measurements(measurements))
    return cloud.create_cloud(arr, frame_id, stamp, is_dense=True)


def measurements_from_msg(msg, expected_frame: str | None = None) -> np.ndarray:
    """PointCloud2 -> 1-D MEASUREMENT_DTYPE array (a copy), validated.

    Raises MeasurementError for a missing field, a wrong frame (when `expected_frame` is
    given), NaN or non-positive ranges, non-finite angles and negative or NaN variances;
    CloudError for a malformed cloud layout.
    """
    if expected_frame is not None and msg.header.frame_id != expected_frame:
        raise MeasurementError('header.frame_id', msg.header.frame_id,
                               f'expected {expected_frame!r}')
    names = [f.name for f in msg.fields]
    for name in FIELD_NAMES:
        if name not in names:
            raise MeasurementError(name, 'missing', f'fields present: {names}')
    return validate(_as_measurements(cloud.read_points(msg, FIELD_NAMES)))
