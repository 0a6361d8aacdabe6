"""3D laser-scanner emulator: one omnidirectional scan of the truth mesh per call.

The scanner sits `laser_height_m` above the parent's base, same yaw (frame `<parent>/laser`:
x forward along the parent's heading, z up). A scan is `n_elevation` rings of `n_azimuth`
rays: azimuth 2*pi*k/n_azimuth counter-clockwise from x, elevations evenly spaced from
`elevation_min_rad` to `elevation_max_rad` inclusive. The ray directions are built once; each
scan rotates them by the yaw and makes one `RaycastingScene.cast_rays` call. Returned are the
hits whose measured range (true range + Gaussian noise of `range_sigma_m`) lies within
[min_range_m, max_range_m]; rays without a return are dropped and counted in `last_stats_`.
The mesh's ground plane gives ground returns.

Intensity (0..1): |cos(incidence)| * (1 - 0.5 * range / max_range_m), a simple Lambertian
falloff with range.

Units: m, rad. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np

from cps_sim.robots import check_finite, check_positive, SimParamError
from cps_sim.total_station import as_raycasting_scene

SCAN_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4')])


@dataclass(frozen=True)
class LaserScannerSpec:
    n_azimuth: int = 3600
    n_elevation: int = 64
    elevation_min_rad: float = -math.radians(30.0)
    elevation_max_rad: float = math.radians(30.0)
    max_range_m: float = 20.0
    min_range_m: float = 0.1
    range_sigma_m: float = 0.005
    laser_height_m: float = 1.0

    def __post_init__(self):
        for name in ('n_azimuth', 'n_elevation'):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise SimParamError(name, v, 'must be an integer >= 1')
        lo = check_finite('elevation_min_rad', self.elevation_min_rad)
        hi = check_finite('elevation_max_rad', self.elevation_max_rad)
        if not -math.pi / 2 <= lo <= hi <= math.pi / 2:
            raise SimParamError('elevation_max_rad', hi,
                                f'need -pi/2 <= elevation_min_rad ({lo}) <= it <= pi/2')
        check_positive('max_range_m', self.max_range_m)
        mn = check_finite('min_range_m', self.min_range_m)
        if not 0.0 <= mn < self.max_range_m:
            raise SimParamError('min_range_m', mn, 'must be in [0, max_range_m)')
        if check_finite('range_sigma_m', self.range_sigma_m) < 0:
            raise SimParamError('range_sigma_m', self.range_sigma_m, 'must be >= 0')
        check_finite('laser_height_m', self.laser_height_m)

    @property
    def n_rays(self) -> int:
        return int(self.n_azimuth) * int(self.n_elevation)

    def azimuths_rad(self) -> np.ndarray:
        return np.arange(int(self.n_azimuth)) * (2.0 * np.pi / int(self.n_azimuth))

    def elevations_rad(self) -> np.ndarray:
        return np.linspace(self.elevation_min_rad, self.elevation_max_rad, int(self.n_elevation))

    def directions(self) -> np.ndarray:
        """(n_elevation * n_azimuth, 3) unit ray directions in the scanner frame, ring by
        ring (elevation-major), float64."""
        az = self.azimuths_rad()[None, :]
        el = self.elevations_rad()[:, None]
        ce = np.cos(el)
        d = np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), np.sin(el)), axis=-1)
        return d.reshape(-1, 3)


@dataclass(frozen=True)
class ScanStats:
    """Book-keeping of the last scan: ray counts and wall times (s)."""

    n_rays: int
    n_returns: int
    n_no_return: int       # no surface within max range (after noise)
    n_too_close: int       # a surface nearer than min_range_m
    raycast_s: float       # the cast_rays call
    total_s: float         # the whole scan() call


class LaserScanner:
    """Emulated 3D scanner over a truth mesh. `scene_or_world`: a RaycastingScene, a World,
    a TriangleMesh (see `cps_sim.total_station.as_raycasting_scene`). `nthreads` 0 = all."""

    @classmethod
    def from_params(cls, scene_or_world, p) -> 'LaserScanner':
        """The scanner laser_scanner_node emulates from its parameters `p` (any namespace with
        its names: n_azimuth, n_elevation, elevation_min_deg, elevation_max_deg, max_range_m,
        range_sigma_m, laser_height_m, seed)."""
        spec = LaserScannerSpec(n_azimuth=p.n_azimuth, n_elevation=p.n_elevation,
                                elevation_min_rad=math.radians(p.elevation_min_deg),
                                elevation_max_rad=math.radians(p.elevation_max_deg),
                                max_range_m=p.max_range_m, range_sigma_m=p.range_sigma_m,
                                laser_height_m=p.laser_height_m)
        return cls(scene_or_world, spec, seed=p.seed)

    def __init__(self, scene_or_world, spec: LaserScannerSpec | None = None, seed=None,
                 nthreads: int = 0):
        import open3d as o3d

        self._o3d = o3d
        self.spec = spec or LaserScannerSpec()
        if not isinstance(self.spec, LaserScannerSpec):
            raise SimParamError('spec', type(spec).__name__, 'must be a LaserScannerSpec')
        self.seed = seed
        self.nthreads = int(nthreads)
        self.scene_ = as_raycasting_scene(scene_or_world)
        self._rng = np.random.default_rng(seed)
        d = self.spec.directions().astype(np.float32)
        self.directions_ = d                                    # scanner frame, cached
        # homogeneous directions: one (N, 4) @ (4, 6) product gives the rays of a pose
        self._d4 = np.concatenate([d, np.ones((d.shape[0], 1), np.float32)], axis=1)
        self._dx, self._dy, self._dz = (np.ascontiguousarray(d[:, k]) for k in range(3))
        self._rays = np.empty((d.shape[0], 6), dtype=np.float32)   # reused buffers
        self._noise = np.empty(d.shape[0], dtype=np.float32)
        self.last_stats_: ScanStats | None = None

    def laser_xyz(self, pose) -> tuple[float, float, float]:
        """Scanner origin in `map` for a parent pose (x, y, yaw)."""
        return (check_finite('pose[0]', pose[0]), check_finite('pose[1]', pose[1]),
                float(self.spec.laser_height_m))

    def rays_world(self, pose) -> np.ndarray:
        """The (N, 6) float32 rays (origin, unit direction) in `map` for `pose`: a view of an
        internal buffer that the next call overwrites."""
        x, y, z = self.laser_xyz(pose)
        yaw = check_finite('pose[2]', pose[2])
        c, s = math.cos(yaw), math.sin(yaw)
        m = np.zeros((4, 6), dtype=np.float32)
        m[3, 0:3] = (x, y, z)
        m[0, 3], m[0, 4] = c, s
        m[1, 3], m[1, 4] = -s, c
        m[2, 5] = 1.0
        return np.matmul(self._d4, m, out=self._rays)

    def scan(self, pose) -> np.ndarray:
        """One scan from the parent pose (x, y, yaw) in `map`: structured array SCAN_DTYPE
        (float32 x, y, z in `<parent>/laser`, intensity 0..1), one row per return."""
        t0 = time.perf_counter()
        spec = self.spec
        rays = self.rays_world(pose)
        t1 = time.perf_counter()
        hit = self.scene_.cast_rays(self._o3d.core.Tensor.from_numpy(rays),
                                    nthreads=self.nthreads)
        t2 = time.perf_counter()
        r = hit['t_hit'].numpy()
        nrm = hit['primitive_normals'].numpy()
        # |cos(incidence)| of every ray (contiguous passes are cheaper than gathering normals)
        cos_inc = np.abs(nrm[:, 0] * rays[:, 3] + nrm[:, 1] * rays[:, 4]
                         + nrm[:, 2] * rays[:, 5])
        sigma = np.float32(spec.range_sigma_m)
        r_max, r_min = np.float32(spec.max_range_m), np.float32(spec.min_range_m)
        idx = None
        cand = r <= r_max + np.float32(6.0) * sigma
        if not cand.all():
            idx = np.flatnonzero(cand)
            r = r[idx]
        if sigma > 0:
            noise = self._noise[:r.shape[0]]
            self._rng.standard_normal(dtype=np.float32, out=noise)
            noise *= sigma
            r = r + noise
        keep = (r <= r_max) & (r >= r_min)
        n_close = int(np.count_nonzero(r < r_min))
        if not keep.all():
            k = np.flatnonzero(keep)
            idx = k if idx is None else idx[k]
            r = r[k]
        if idx is None:
            dx, dy, dz = self._dx, self._dy, self._dz
        else:
            dx, dy, dz, cos_inc = self._dx[idx], self._dy[idx], self._dz[idx], cos_inc[idx]
        out = np.empty((r.shape[0], 4), dtype=np.float32)
        np.multiply(dx, r, out=out[:, 0])
        np.multiply(dy, r, out=out[:, 1])
        np.multiply(dz, r, out=out[:, 2])
        np.multiply(np.minimum(cos_inc, np.float32(1.0)),
                    np.float32(1.0) - np.float32(0.5) / r_max * r, out=out[:, 3])
        pts = out.view(SCAN_DTYPE).reshape(-1)
        t3 = time.perf_counter()
        n_ret = int(pts.shape[0])
        self.last_stats_ = ScanStats(
            n_rays=spec.n_rays, n_returns=n_ret, n_no_return=spec.n_rays - n_ret - n_close,
            n_too_close=n_close, raycast_s=t2 - t1, total_s=t3 - t0)
        return pts

    def to_map(self, points: np.ndarray, pose) -> np.ndarray:
        """(N, 3) float64 map-frame coordinates of scan points taken at `pose`."""
        x, y, z = self.laser_xyz(pose)
        yaw = float(pose[2])
        c, s = math.cos(yaw), math.sin(yaw)
        px = points['x'].astype(float)
        py = points['y'].astype(float)
        return np.stack([x + c * px - s * py, y + s * px + c * py,
                         z + points['z'].astype(float)], axis=1)
