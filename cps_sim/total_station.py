"""Total-station emulator (TOPCON GPT-9005A, the paper's Table I) on a truth mesh.

`TotalStation.measure(parent_pose, targets)` measures range, azimuth and elevation from the
instrument centre (on the parent, `instrument_height_m` above its base, levelled, azimuth
counter-clockwise from the parent's heading) to each child's marker. A target is measured when
its range is within the spec's limits and the straight line from the instrument to the marker
is clear in the truth mesh (Open3D RaycastingScene; robots are not part of the mesh). Noise:
optional marker-centring offset (spec.centring_sigma_m per axis), then Gaussian range noise of
sigma 2 mm + 2 ppm x d and angle noise of 1 arcsec each; the reported variances are the spec's
(`TotalStationSpec.variances`). Seeded: the same seed and calls give the same epochs.

Units: m, rad. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from cps_msgs_py.topics import MEASUREMENT_FIELDS
from cps_planner.core.measurement import TotalStationSpec
from cps_sim.robots import check_finite, SimParamError, wrap_angle

MEASUREMENT_DTYPE = np.dtype(list(MEASUREMENT_FIELDS))


def as_raycasting_scene(scene_or_world):
    """An `open3d.t.geometry.RaycastingScene` from a scene, a World (its `scene()`), a legacy
    or tensor TriangleMesh, or None (an empty scene: nothing blocks)."""
    import open3d as o3d

    obj = scene_or_world
    if isinstance(obj, o3d.t.geometry.RaycastingScene):
        return obj
    if obj is not None and callable(getattr(obj, 'scene', None)):
        return obj.scene()
    scene = o3d.t.geometry.RaycastingScene()
    if obj is None:
        return scene
    if isinstance(obj, o3d.geometry.TriangleMesh):
        obj = o3d.t.geometry.TriangleMesh.from_legacy(obj)
    if isinstance(obj, o3d.t.geometry.TriangleMesh):
        scene.add_triangles(obj)
        return scene
    raise SimParamError('scene_or_world', type(obj).__name__,
                        'must be a RaycastingScene, a World, a TriangleMesh or None')


@dataclass(frozen=True)
class MeasurementEpoch:
    """One measurement round: `points` (structured, MEASUREMENT_FIELDS: target, range m,
    azimuth rad, elevation rad, var_range m^2, var_azimuth rad^2, var_elevation rad^2) in the
    instrument frame, sorted by target; `rejected` maps each target not measured to why."""

    points: np.ndarray
    rejected: dict = field(default_factory=dict)

    @property
    def targets(self) -> list[int]:
        return [int(t) for t in self.points['target']]

    def xyz(self) -> np.ndarray:
        """(N, 3) measured marker positions in the instrument frame, m."""
        p = self.points
        ce = np.cos(p['elevation'])
        return np.stack([p['range'] * ce * np.cos(p['azimuth']),
                         p['range'] * ce * np.sin(p['azimuth']),
                         p['range'] * np.sin(p['elevation'])], axis=1)


class TotalStation:
    """Emulated total station. `scene_or_world`: see `as_raycasting_scene`."""

    def __init__(self, scene_or_world=None, spec: TotalStationSpec | None = None,
                 instrument_height_m: float = 1.2, marker_height_m: float = 0.6,
                 seed=None, los_tolerance_m: float = 0.01, add_noise: bool = True):
        self.spec = spec or TotalStationSpec()
        if not isinstance(self.spec, TotalStationSpec):
            raise SimParamError('spec', type(spec).__name__, 'must be a TotalStationSpec')
        self.instrument_height_m = check_finite('instrument_height_m', instrument_height_m)
        self.marker_height_m = check_finite('marker_height_m', marker_height_m)
        self.los_tolerance_m = check_finite('los_tolerance_m', los_tolerance_m)
        if self.los_tolerance_m < 0:
            raise SimParamError('los_tolerance_m', los_tolerance_m, 'must be >= 0')
        self.add_noise = bool(add_noise)
        self.seed = seed
        self.scene_ = as_raycasting_scene(scene_or_world)
        self._rng = np.random.default_rng(seed)

    @classmethod
    def from_params(cls, scene_or_world, p) -> 'TotalStation':
        """The instrument total_station_node emulates from its parameters `p` (any namespace
        with its names: min_range_m, max_range_m, sigma_range_const_m, sigma_range_ppm,
        sigma_angle_arcsec, centring_sigma_m, instrument_height_m, marker_height_m, seed)."""
        arcsec = math.pi / (180 * 3600)
        spec = TotalStationSpec(min_range_m=p.min_range_m, max_range_m=p.max_range_m,
                                sigma_range_const_m=p.sigma_range_const_m,
                                sigma_range_ppm=p.sigma_range_ppm,
                                sigma_azimuth_rad=p.sigma_angle_arcsec * arcsec,
                                sigma_elevation_rad=p.sigma_angle_arcsec * arcsec,
                                centring_sigma_m=p.centring_sigma_m)
        return cls(scene_or_world, spec, instrument_height_m=p.instrument_height_m,
                   marker_height_m=p.marker_height_m, seed=p.seed)

    def instrument_xyz(self, parent_pose) -> np.ndarray:
        """Instrument centre in `map` for a parent pose (x, y, yaw)."""
        x, y = check_finite('parent_pose[0]', parent_pose[0]), check_finite(
            'parent_pose[1]', parent_pose[1])
        return np.array([x, y, self.instrument_height_m])

    def _targets_array(self, targets):
        if not isinstance(targets, dict):
            raise SimParamError('targets', type(targets).__name__,
                                'must be a dict {index: (x, y) or (x, y, z)}')
        ids = sorted(targets)
        xyz = np.empty((len(ids), 3))
        for k, i in enumerate(ids):
            if int(i) != i or i < 0:
                raise SimParamError('targets key', i, 'must be an integer >= 0')
            p = np.asarray(targets[i], dtype=float).ravel()
            if p.shape[0] == 2:
                p = np.array([p[0], p[1], self.marker_height_m])
            if p.shape[0] != 3 or not np.isfinite(p).all():
                raise SimParamError(f'targets[{i}]', tuple(p), 'must be finite (x, y[, z])')
            xyz[k] = p
        return np.asarray(ids, dtype=np.int64), xyz

    def measure(self, parent_pose, targets) -> MeasurementEpoch:
        """Measure every target from the parent pose (x, y, yaw in `map`). `targets` maps the
        target index to its marker position (x, y) at marker height or (x, y, z), in `map`."""
        import open3d as o3d

        yaw = check_finite('parent_pose[2]', parent_pose[2])
        c = self.instrument_xyz(parent_pose)
        ids, xyz = self._targets_array(targets)
        n = ids.shape[0]
        # draw the noise of every target, seen or not, so one target's noise does not depend on
        # the others' visibility
        spec = self.spec
        centring = self._rng.standard_normal((n, 3)) * spec.centring_sigma_m
        z = self._rng.standard_normal((n, 3))
        v = xyz - c[None, :]
        d = np.linalg.norm(v, axis=1)
        rejected: dict[int, str] = {}
        ok = np.ones(n, dtype=bool)
        for k in np.nonzero(d < spec.min_range_m)[0]:
            rejected[int(ids[k])] = f'out of range {d[k]:.1f} m < {spec.min_range_m:.1f} m'
        for k in np.nonzero(d > spec.max_range_m)[0]:
            rejected[int(ids[k])] = f'out of range {d[k]:.1f} m > {spec.max_range_m:.1f} m'
        ok &= (d >= spec.min_range_m) & (d <= spec.max_range_m)
        if ok.any():
            rays = np.zeros((int(ok.sum()), 6), dtype=np.float32)
            rays[:, 0:3] = c
            rays[:, 3:6] = v[ok] / d[ok, None]
            t_hit = self.scene_.cast_rays(o3d.core.Tensor(rays))['t_hit'].numpy()
            blocked = t_hit < d[ok] - self.los_tolerance_m
            idx = np.nonzero(ok)[0]
            for k, t in zip(idx[blocked], t_hit[blocked]):
                rejected[int(ids[k])] = f'blocked by obstacle at {t:.1f} m'
            ok[idx[blocked]] = False
        vv = v[ok] + (centring[ok] if self.add_noise else 0.0)
        horiz = np.hypot(vv[:, 0], vv[:, 1])
        r = np.sqrt(horiz ** 2 + vv[:, 2] ** 2)
        az = np.arctan2(vv[:, 1], vv[:, 0]) - yaw
        el = np.arctan2(vv[:, 2], horiz)
        if self.add_noise:
            zz = z[ok]
            r = r + zz[:, 0] * spec.sigma_range(r)
            az = az + zz[:, 1] * spec.sigma_azimuth_rad
            el = el + zz[:, 2] * spec.sigma_elevation_rad
        var_r, var_a, var_e = spec.variances(r)
        pts = np.zeros(int(ok.sum()), dtype=MEASUREMENT_DTYPE)
        pts['target'] = ids[ok]
        pts['range'] = r
        pts['azimuth'] = wrap_angle(az)
        pts['elevation'] = el
        pts['var_range'] = var_r
        pts['var_azimuth'] = var_a
        pts['var_elevation'] = var_e
        return MeasurementEpoch(points=pts, rejected=rejected)

    def true_polar(self, parent_pose, targets) -> np.ndarray:
        """(N, 3) noise-free (range, azimuth, elevation) to the targets (sorted by index),
        ignoring line of sight and range limits; for tests and metrics."""
        c = self.instrument_xyz(parent_pose)
        _, xyz = self._targets_array(targets)
        v = xyz - c[None, :]
        horiz = np.hypot(v[:, 0], v[:, 1])
        return np.stack([np.linalg.norm(v, axis=1),
                         wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - float(parent_pose[2])),
                         np.arctan2(v[:, 2], horiz)], axis=1)

