"""Model accuracy of a CPS traverse: scans merged at CPS-localised poses vs the true mesh.

A pure simulation (no ROS) on `worlds/default_campus.yaml`: the parent stops at a hand-chosen
sequence of stations (`STATIONS_XY`, from the world's start eastwards, round the lab and up
the alley east of it); for each step the two children are placed about the middle of the step,
one on each side, at the first candidate offset (deterministic list) that the noise-free total
station sees from both the current and the next station and where a 0.3 m robot fits. Robots
are teleported (no path following): the truth poses are set directly and the parent's yaw is
the heading of the step it just drove. Each step runs

    children measured from the true parent pose (noisy TotalStation, seeded)
    -> Localizer.locate_children -> parent teleported -> children measured again
    -> Localizer.resect_parent

and at every station (the start included, whose pose is known exactly) the laser scans from
the TRUE pose (`LaserScanner.scan`, as the hardware does) and the scan is merged by the
`Mapper` at the ESTIMATED laser pose (estimated parent x, y, z + laser height, levelled, yaw =
estimated yaw).

Figures (`evaluate`): the raw points of every scan transformed with the estimated pose (what
the mapper merges, p = Rz(yaw_est) p_laser + t_est, float64) against the true mesh,
`RaycastingScene.compute_distance`. Ground returns are excluded from the headline figure (the
ground plane is in the mesh and a horizontal pose error slides ground points along it, which
would only dilute the RMS); a point is ground when its TRUE map z is below 2.5 cm. Also given:
the all-points figure with its bound (the same formula over all points; it is what catches a
vertical pose error, which walls do not see), and the mapper's voxel centroids (0.1 m voxels,
they carry up to voxel/2 quantisation at edges; ground: centroid z < 5 cm), for information.

Bound: for a point at horizontal range r from the laser of a station with predicted parent
covariance C (the localizer's propagated 4x4 over x, y, z, yaw),
sigma_i = sqrt(lambda_max(C_xyz)) + r * sqrt(C_yaw,yaw)  (largest position sigma in any
direction plus the lateral displacement of a yaw error, added linearly: conservative), and
bound = 2 * sqrt(mean_i sigma_i^2) + range_sigma_m (the laser's range noise), over the same
points as the RMS.

    python bench/model_accuracy.py [--stations N] [--seed S] [--centring-sigma-m C]
        [--angle-sigma-arcsec A] [--n-azimuth NA] [--n-elevation NE] [--wrong-m M]
        [--wrong-deg D] [--wrong-stations K] [--report-nominal-variances]

Prints per-station lines and, last, one JSON object. Units: m, rad (deg/arcsec on the
command line only).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
import json
import math
from pathlib import Path
import time

import numpy as np
import open3d as o3d

from cps_planner.core.localizer import ARCSEC, Localizer, wrap_angle
from cps_planner.core.mapper import Mapper, MapperParams
from cps_planner.core.measurement import TotalStationSpec
from cps_sim.laser import LaserScanner, LaserScannerSpec
from cps_sim.robots import Team
from cps_sim.total_station import TotalStation
from cps_sim.world import load_world

ROOT = Path(__file__).resolve().parents[1]
WORLD_PATH = ROOT / 'worlds' / 'default_campus.yaml'
# parent stations (m) on default_campus: start, east along the open strip between the
# buildings and the long block, round the lab's south-east corner, north up the alley
STATIONS_XY = ((22.0, 30.0), (28.0, 30.0), (34.0, 31.0), (39.5, 29.5), (45.5, 31.0),
               (51.5, 31.0), (57.5, 31.0), (63.5, 31.5), (69.5, 32.5), (76.0, 36.5),
               (77.0, 42.5), (77.0, 48.5))
# child candidates: (lateral offset m, shift along the step m) tried in this order, per side
CANDIDATES = tuple((d, a) for d in (3.0, 2.5, 3.5, 2.0, 4.0, 1.5) for a in (0.0, -1.0, 1.0))
CHILD_MARGIN_M = 0.2            # clearance wanted beyond the robot radius
GROUND_Z_M = 0.025              # true map z below which a return counts as ground
CENTROID_GROUND_Z_M = 0.05


class TraverseError(ValueError):
    """No valid child placement, a rejected measurement or a bad argument."""


@dataclass(frozen=True)
class Station:
    """One parent station. true_pose (x, y, yaw) [m, rad]; est_pose (x, y, z, yaw) of the
    parent base; cov (4, 4) the localizer's over (x, y, z, yaw); children_xy (2, 2) where the
    children stood for the resection that reached this station (None at the start);
    points_laser (N, 3) float32 the scan in the levelled laser frame."""

    index: int
    true_pose: tuple[float, float, float]
    est_pose: tuple[float, float, float, float]
    cov: np.ndarray
    children_xy: np.ndarray | None
    points_laser: np.ndarray
    chi2: float | None
    p_value: float | None

    def error(self) -> np.ndarray:
        """(4,) estimate - truth over (x, y, z, yaw) [m, rad] (true base z = 0)."""
        e = np.array(self.est_pose, dtype=float) - np.array(
            [self.true_pose[0], self.true_pose[1], 0.0, self.true_pose[2]])
        e[3] = float(wrap_angle(e[3]))
        return e

    def mahalanobis(self) -> float:
        """sqrt(e^T C^+ e) over the estimated (x, y, z, yaw); 0 where C is zero (start)."""
        if not np.any(self.cov):
            return 0.0
        e = self.error()
        return float(math.sqrt(max(e @ np.linalg.pinv(self.cov) @ e, 0.0)))

    def sigma_pos_m(self) -> float:
        """Largest position sigma (m) in any direction: sqrt of lambda_max of C_xyz."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov[:3, :3]).max(), 0.0)))

    def sigma_yaw_rad(self) -> float:
        return float(math.sqrt(max(self.cov[3, 3], 0.0)))


@dataclass(frozen=True)
class Traverse:
    stations: tuple[Station, ...]
    mapper: Mapper | None
    laser_height_m: float
    range_sigma_m: float
    sim_s: float


@dataclass(frozen=True)
class StationFigures:
    index: int
    n_points: int
    rms_m: float
    bound_m: float
    sigma_pred_m: float      # RMS over this station's points of sigma_i


@dataclass(frozen=True)
class AccuracyReport:
    """Distances (m) of the merged raw points (ground excluded) to the true mesh."""

    n_points: int
    n_ground_excluded: int
    rms_m: float
    median_m: float
    p95_m: float
    max_m: float
    rms_all_points_m: float          # ground included
    bound_all_points_m: float        # the bound over all points (ground included)
    predicted_sigma_m: float         # sqrt(mean sigma_i^2) over the same points
    bound_m: float                   # 2 * predicted_sigma_m + range_sigma_m
    stations: tuple[StationFigures, ...]
    centroid_rms_m: float | None     # mapper voxel centroids, ground excluded
    centroid_median_m: float | None
    n_centroids: int


def _heading(a, b) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _fits(team: Team, xy) -> bool:
    grid = team.grid
    i, j = grid.world_to_cell(xy[0], xy[1])
    if not bool(grid.in_bounds(i, j)):
        return False
    r = team.parent.radius_m + CHILD_MARGIN_M
    return bool(team.analysis_.clearance_m[int(j), int(i)] >= r)


def place_children(team: Team, checker: TotalStation, a_pose, b_pose):
    """(2, 2) child positions for the step a -> b: per side (left, right) the first
    `CANDIDATES` entry where a robot fits and the noise-free station sees the marker from
    both a and b (TotalStation rejection). Raises TraverseError when a side has none."""
    a, b = np.asarray(a_pose[:2], float), np.asarray(b_pose[:2], float)
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    mid = 0.5 * (a + b)
    h = team.children[0].marker_height_m
    out = []
    for side in (1.0, -1.0):
        cands = [mid + side * d * n + s * u for d, s in CANDIDATES]
        cands = [c for c in cands if _fits(team, c)]
        targets = {k: (c[0], c[1], h) for k, c in enumerate(cands)}
        if targets:
            seen_a = checker.measure(a_pose, targets).targets
            seen_b = set(checker.measure(b_pose, targets).targets)
            ok = [k for k in seen_a if k in seen_b]
        else:
            ok = []
        if not ok:
            raise TraverseError(f'step {tuple(a)} -> {tuple(b)}: no child placement on side '
                                f'{side:+.0f} is free and visible from both stations')
        out.append(cands[min(ok)])
    return np.array(out)


def total_station_spec(centring_sigma_m: float = 0.0,
                       angle_sigma_arcsec: float = 1.0) -> TotalStationSpec:
    """The default spec with the given centring noise (m per axis) and angle noise (arcsec,
    azimuth and elevation)."""
    if not (math.isfinite(centring_sigma_m) and centring_sigma_m >= 0):
        raise TraverseError(f'centring_sigma_m={centring_sigma_m!r}: must be >= 0')
    if not (math.isfinite(angle_sigma_arcsec) and angle_sigma_arcsec > 0):
        raise TraverseError(f'angle_sigma_arcsec={angle_sigma_arcsec!r}: must be > 0')
    return replace(TotalStationSpec(), centring_sigma_m=float(centring_sigma_m),
                   sigma_azimuth_rad=angle_sigma_arcsec * ARCSEC,
                   sigma_elevation_rad=angle_sigma_arcsec * ARCSEC)


def _measure(ts: TotalStation, pose, markers, what: str, reported_spec=None):
    """The epoch's points; with `reported_spec`, its variances replace the ones the station
    reports (an over-confident or pessimistic noise model fed to the localizer)."""
    ep = ts.measure(pose, markers)
    if ep.rejected:
        raise TraverseError(f'{what}: total station rejected {ep.rejected}')
    pts = ep.points
    if reported_spec is not None:
        pts = pts.copy()
        pts['var_range'], pts['var_azimuth'], pts['var_elevation'] = \
            reported_spec.variances(pts['range'])
    return pts


def simulate_traverse(world=None, n_stations: int = 8, seed: int = 0,
                      spec: TotalStationSpec | None = None,
                      laser_spec: LaserScannerSpec | None = None,
                      use_mapper: bool = True, stations_xy=STATIONS_XY,
                      reported_spec: TotalStationSpec | None = None) -> Traverse:
    """Run the CPS traverse over the first `n_stations` of `stations_xy` (>= 2). `seed`
    seeds the total station (seed) and the laser (seed + 1); `spec` is the station's true
    noise, `reported_spec` (default: the same) the noise model whose variances the localizer
    is given. Returns every station's truth, estimate, covariance and scan, and the mapper
    (scans merged at the estimated poses) when `use_mapper`."""
    t0 = time.perf_counter()
    world = load_world(WORLD_PATH) if world is None else world
    if not isinstance(n_stations, int) or not 2 <= n_stations <= len(stations_xy):
        raise TraverseError(f'n_stations={n_stations!r}: must be an int in '
                            f'[2, {len(stations_xy)}]')
    xy = [tuple(map(float, p)) for p in stations_xy[:n_stations]]
    spec = TotalStationSpec() if spec is None else spec
    laser_spec = LaserScannerSpec() if laser_spec is None else laser_spec
    yaws = [_heading(xy[0], xy[1])] + [_heading(xy[k - 1], xy[k]) for k in range(1, len(xy))]
    team = Team.spawn(world.grid, xy[0], n_children=2, start_yaw=yaws[0])
    ts_h = 1.2
    ts = TotalStation(world, spec, instrument_height_m=ts_h, seed=seed)
    checker = TotalStation(world, spec, instrument_height_m=ts_h, add_noise=False)
    laser = LaserScanner(world, laser_spec, seed=seed + 1)
    g = world.grid
    mapper = None
    if use_mapper:
        mapper = Mapper(MapperParams(origin_x=g.origin_x, origin_y=g.origin_y, width=g.width,
                                     height=g.height, resolution=g.resolution))
    loc = Localizer(2, initial_pose=(xy[0][0], xy[0][1], 0.0, yaws[0]),
                    total_station_height_m=ts_h,
                    marker_height_m=team.children[0].marker_height_m)
    stations = []

    def scan_here(k, children_xy, res):
        pose = team.parent.pose
        pts = laser.scan(pose)
        p_l = np.stack([pts['x'], pts['y'], pts['z']], axis=1)
        est = loc.parent_pose()
        est4 = (est.x_m, est.y_m, est.z_m, est.yaw_rad)
        if mapper is not None:
            mapper.add_scan(pts, (est.x_m, est.y_m, est.z_m + laser_spec.laser_height_m,
                                  est.yaw_rad), stamp_ns=k + 1)
        stations.append(Station(k, tuple(map(float, pose)), est4, np.array(est.cov),
                                children_xy, p_l,
                                None if res is None else res.chi2,
                                None if res is None else res.p_value))

    scan_here(0, None, None)
    for k in range(1, n_stations):
        a_pose = team.parent.pose
        b_pose = (xy[k][0], xy[k][1], yaws[k])
        ch = place_children(team, checker, a_pose, b_pose)
        for c, p in zip(team.children, ch):
            c.teleport(p[0], p[1])
        loc.locate_children(_measure(ts, a_pose, team.markers(), f'locate at station {k - 1}',
                                     reported_spec))
        team.parent.teleport(*b_pose)
        res = loc.resect_parent(_measure(ts, b_pose, team.markers(), f'resect at station {k}',
                                         reported_spec))
        scan_here(k, ch, res)
    return Traverse(tuple(stations), mapper, float(laser_spec.laser_height_m),
                    float(laser_spec.range_sigma_m), time.perf_counter() - t0)


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _distances(scene, pts):
    t = o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32))
    return scene.compute_distance(t).numpy().astype(float)


def evaluate(trav: Traverse, scene, pose_offset=(0.0, 0.0, 0.0, 0.0),
             cov_override=None) -> AccuracyReport:
    """Distances of the merged raw points to the true mesh and the bound.

    pose_offset (dx, dy, dz, dyaw) [m, rad] is added to every estimated pose except the
    start's before the points are transformed (a deliberately wrong pose, for the negative
    check); the bound still uses the localizer's covariance (or `cov_override` (4, 4) for
    every station but the start). Mapper centroid figures only for a zero offset."""
    off = np.asarray(pose_offset, dtype=float)
    pts_all, sig_all, ground_all, st_idx = [], [], [], []
    for st in trav.stations:
        p_l = st.points_laser.astype(float)
        est = np.array(st.est_pose, dtype=float)
        cov = st.cov
        if st.index > 0:
            est = est + off
            if cov_override is not None:
                cov = np.asarray(cov_override, dtype=float)
        t_est = np.array([est[0], est[1], est[2] + trav.laser_height_m])
        pm = p_l @ _rz(est[3]).T + t_est
        true_z = p_l[:, 2] + trav.laser_height_m
        sig_pos = math.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))
        sig_yaw = math.sqrt(max(cov[3, 3], 0.0))
        sig = sig_pos + np.hypot(p_l[:, 0], p_l[:, 1]) * sig_yaw
        pts_all.append(pm)
        sig_all.append(sig)
        ground_all.append(true_z < GROUND_Z_M)
        st_idx.append(np.full(pm.shape[0], st.index))
    pm = np.concatenate(pts_all)
    sig = np.concatenate(sig_all)
    ground = np.concatenate(ground_all)
    idx = np.concatenate(st_idx)
    d = _distances(scene, pm)
    keep = ~ground
    dk, sk, ik = d[keep], sig[keep], idx[keep]
    sig_pred = float(np.sqrt(np.mean(sk ** 2)))
    per = []
    for st in trav.stations:
        m = ik == st.index
        sp = float(np.sqrt(np.mean(sk[m] ** 2))) if m.any() else 0.0
        per.append(StationFigures(st.index, int(m.sum()),
                                  float(np.sqrt(np.mean(dk[m] ** 2))) if m.any() else 0.0,
                                  2.0 * sp + trav.range_sigma_m, sp))
    c_rms = c_med = None
    n_c = 0
    if trav.mapper is not None and not np.any(off) and cov_override is None:
        cen = trav.mapper.model_points()
        cen = cen[cen[:, 2] >= CENTROID_GROUND_Z_M]
        n_c = int(cen.shape[0])
        if n_c:
            dc = _distances(scene, cen)
            c_rms, c_med = float(np.sqrt(np.mean(dc ** 2))), float(np.median(dc))
    return AccuracyReport(
        n_points=int(keep.sum()), n_ground_excluded=int(ground.sum()),
        rms_m=float(np.sqrt(np.mean(dk ** 2))), median_m=float(np.median(dk)),
        p95_m=float(np.percentile(dk, 95)), max_m=float(dk.max()),
        rms_all_points_m=float(np.sqrt(np.mean(d ** 2))),
        bound_all_points_m=2.0 * float(np.sqrt(np.mean(sig ** 2))) + trav.range_sigma_m,
        predicted_sigma_m=sig_pred,
        bound_m=2.0 * sig_pred + trav.range_sigma_m, stations=tuple(per),
        centroid_rms_m=c_rms, centroid_median_m=c_med, n_centroids=n_c)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--stations', type=int, default=8)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--centring-sigma-m', type=float, default=0.0)
    ap.add_argument('--angle-sigma-arcsec', type=float, default=1.0)
    ap.add_argument('--n-azimuth', type=int, default=3600)
    ap.add_argument('--n-elevation', type=int, default=64)
    ap.add_argument('--wrong-m', type=float, default=0.05,
                    help='negative check: position offset (m, along x)')
    ap.add_argument('--wrong-deg', type=float, default=0.5,
                    help='negative check: yaw offset (deg)')
    ap.add_argument('--wrong-stations', type=int, default=4,
                    help='negative check over the first this many stations')
    ap.add_argument('--report-nominal-variances', action='store_true',
                    help='feed the localizer the default spec\'s variances whatever the true '
                         'noise (an over-confident localizer)')
    args = ap.parse_args(argv)
    world = load_world(WORLD_PATH)
    spec = total_station_spec(args.centring_sigma_m, args.angle_sigma_arcsec)
    laser_spec = LaserScannerSpec(n_azimuth=args.n_azimuth, n_elevation=args.n_elevation)
    trav = simulate_traverse(world, args.stations, args.seed, spec, laser_spec,
                             reported_spec=(TotalStationSpec() if args.report_nominal_variances
                                            else None))
    t0 = time.perf_counter()
    rep = evaluate(trav, world.scene())
    eval_s = time.perf_counter() - t0
    short = replace(trav, stations=trav.stations[:max(2, args.wrong_stations)], mapper=None)
    wrong = evaluate(short, world.scene(),
                     (args.wrong_m, 0.0, 0.0, math.radians(args.wrong_deg)))
    print(f'world {world.name}, {len(trav.stations)} stations, seed {args.seed}, centring '
          f'{args.centring_sigma_m * 1e3:.1f} mm, angles {args.angle_sigma_arcsec:.1f}", '
          f'laser {args.n_azimuth}x{args.n_elevation}, range sigma '
          f'{trav.range_sigma_m * 1e3:.1f} mm; robots teleported (no path following)')
    print(' k   true x     y   err_xy mm  err_z mm  err_yaw"  sig_pos mm  sig_yaw"  maha'
          '   n_pts  rms mm  bound mm')
    for st, fig in zip(trav.stations, rep.stations):
        e = st.error()
        print(f'{st.index:2d} {st.true_pose[0]:6.1f} {st.true_pose[1]:5.1f} '
              f'{math.hypot(e[0], e[1]) * 1e3:9.2f} {e[2] * 1e3:9.2f} {e[3] / ARCSEC:9.2f} '
              f'{st.sigma_pos_m() * 1e3:11.2f} {st.sigma_yaw_rad() / ARCSEC:9.2f} '
              f'{st.mahalanobis():5.2f} {fig.n_points:7d} {fig.rms_m * 1e3:7.2f} '
              f'{fig.bound_m * 1e3:9.2f}')
    print(f'raw points (ground excluded, {rep.n_points}, {rep.n_ground_excluded} ground): '
          f'rms {rep.rms_m * 1e3:.2f} mm, median {rep.median_m * 1e3:.2f}, p95 '
          f'{rep.p95_m * 1e3:.2f}, max {rep.max_m * 1e3:.1f}; all points rms '
          f'{rep.rms_all_points_m * 1e3:.2f} mm (bound {rep.bound_all_points_m * 1e3:.2f})')
    print(f'bound 2 * {rep.predicted_sigma_m * 1e3:.2f} + {trav.range_sigma_m * 1e3:.1f} = '
          f'{rep.bound_m * 1e3:.2f} mm -> {"within" if rep.rms_m <= rep.bound_m else "EXCEEDS"}')
    if rep.centroid_rms_m is not None:
        print(f'mapper centroids ({rep.n_centroids}, z >= {CENTROID_GROUND_Z_M} m): rms '
              f'{rep.centroid_rms_m * 1e3:.2f} mm, median {rep.centroid_median_m * 1e3:.2f}')
    print(f'wrong pose (+{args.wrong_m * 100:.0f} cm x, +{args.wrong_deg} deg yaw at stations '
          f'1..{len(short.stations) - 1}): rms {wrong.rms_m * 1e3:.1f} mm vs the bound from the '
          f'localizer\'s sigma {wrong.bound_m * 1e3:.2f} mm -> '
          f'{"within" if wrong.rms_m <= wrong.bound_m else "exceeds"}')
    last = trav.stations[-1]
    e = last.error()
    out = {
        'world': world.name, 'stations': len(trav.stations), 'seed': args.seed,
        'centring_sigma_m': args.centring_sigma_m,
        'angle_sigma_arcsec': args.angle_sigma_arcsec,
        'n_points': rep.n_points, 'n_ground_excluded': rep.n_ground_excluded,
        'rms_m': rep.rms_m, 'median_m': rep.median_m, 'p95_m': rep.p95_m,
        'rms_all_points_m': rep.rms_all_points_m, 'bound_all_points_m': rep.bound_all_points_m,
        'predicted_sigma_m': rep.predicted_sigma_m, 'bound_m': rep.bound_m,
        'within_bound': bool(rep.rms_m <= rep.bound_m),
        'centroid_rms_m': rep.centroid_rms_m,
        'final_parent_error_m': float(math.hypot(e[0], e[1])),
        'final_parent_error_yaw_rad': float(e[3]),
        'final_parent_sigma_pos_m': last.sigma_pos_m(),
        'final_parent_sigma_yaw_rad': last.sigma_yaw_rad(),
        'max_mahalanobis': max(s.mahalanobis() for s in trav.stations),
        'wrong_pose_rms_m': wrong.rms_m, 'wrong_pose_bound_m': wrong.bound_m,
        'wrong_pose_within_bound': bool(wrong.rms_m <= wrong.bound_m),
        'report_nominal_variances': bool(args.report_nominal_variances),
        'sim_s': trav.sim_s, 'eval_s': eval_s,
    }
    print(json.dumps(out))
    return out


if __name__ == '__main__':
    main()
