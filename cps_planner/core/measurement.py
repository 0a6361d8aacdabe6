"""Total-station measurement model (TOPCON GPT-9005A, the paper's Table I).

A measurement is (range, azimuth, elevation) from the instrument to a marker, in the
instrument frame: azimuth counter-clockwise from the instrument x axis, elevation up from its
horizontal plane, range the slope distance. Units: m and rad. No rclpy here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARCSEC = np.pi / (180.0 * 3600.0)


@dataclass(frozen=True)
class TotalStationSpec:
    min_range_m: float = 1.3
    max_range_m: float = 3000.0
    sigma_range_const_m: float = 0.002      # 2 mm
    sigma_range_ppm: float = 2.0            # + 2 ppm x distance
    sigma_azimuth_rad: float = 1.0 * ARCSEC
    sigma_elevation_rad: float = 1.0 * ARCSEC
    centring_sigma_m: float = 0.0           # extra marker-centring noise (per axis), optional

    def sigma_range(self, distance_m):
        return self.sigma_range_const_m + self.sigma_range_ppm * 1e-6 * np.asarray(distance_m)

    def variances(self, distance_m):
        """(var_range, var_azimuth, var_elevation) for the given distances, centring included
        (its effect on the angles is centring_sigma / distance)."""
        d = np.asarray(distance_m, dtype=float)
        c2 = self.centring_sigma_m ** 2
        var_r = self.sigma_range(d) ** 2 + c2
        with np.errstate(divide='ignore'):
            var_a = self.sigma_azimuth_rad ** 2 + c2 / np.maximum(d, 1e-9) ** 2
            var_e = self.sigma_elevation_rad ** 2 + c2 / np.maximum(d, 1e-9) ** 2
        return var_r, np.broadcast_to(var_a, d.shape), np.broadcast_to(var_e, d.shape)


def cartesian_to_polar(xyz):
    """(N, 3) points in the instrument frame -> (N, 3) range, azimuth, elevation."""
    p = np.atleast_2d(np.asarray(xyz, dtype=float))
    horiz = np.hypot(p[:, 0], p[:, 1])
    return np.stack([np.sqrt(horiz ** 2 + p[:, 2] ** 2), np.arctan2(p[:, 1], p[:, 0]),
                     np.arctan2(p[:, 2], horiz)], axis=1)


def polar_to_cartesian(rae):
    """(N, 3) range, azimuth, elevation -> (N, 3) points in the instrument frame."""
    m = np.atleast_2d(np.asarray(rae, dtype=float))
    r, a, e = m[:, 0], m[:, 1], m[:, 2]
    ce = np.cos(e)
    return np.stack([r * ce * np.cos(a), r * ce * np.sin(a), r * np.sin(e)], axis=1)


def measurement_dtype() -> np.dtype:
    """Structured dtype of one measurement epoch (`cps_msgs_py.topics.MEASUREMENT_FIELDS`)."""
    from cps_msgs_py.topics import MEASUREMENT_FIELDS
    return np.dtype([(name, kind) for name, kind in MEASUREMENT_FIELDS])


def make_epoch(targets, rae, variances) -> np.ndarray:
    """Structured epoch array from child indices (M,), (M, 3) range [m] / azimuth [rad] /
    elevation [rad] and (M, 3) variances [m², rad², rad²]. No validation here: the consumer
    (the localizer) validates."""
    t = np.atleast_1d(np.asarray(targets))
    m = np.atleast_2d(np.asarray(rae, dtype=float))
    v = np.atleast_2d(np.asarray(variances, dtype=float))
    out = np.zeros(t.shape[0], dtype=measurement_dtype())
    out['target'] = t
    out['range'], out['azimuth'], out['elevation'] = m[:, 0], m[:, 1], m[:, 2]
    out['var_range'], out['var_azimuth'], out['var_elevation'] = v[:, 0], v[:, 1], v[:, 2]
    return out
