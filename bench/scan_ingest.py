"""Throughput and memory of the scan-fusion mapper (`cps_planner.core.mapper.Mapper`).

A real test map (default: nav2_warehouse) is turned into a world with `cps_sim.world.load_world`
(occupied cells extruded to 3 m, ground plane) plus a ceiling at `--ceiling-m`, so that almost
every ray of a 3600 x 64 scan returns (about 230 k points). `--distinct` scans are ray cast
once up front (`cps_sim.laser.LaserScanner`) from random free poses; the mapper is then fed
scans cycling through them, each time at its true pose plus a random pose error (`--pose-sigma-m`,
`--yaw-sigma-deg`), until `--points-total` points have gone through, with out_dir unset. Only
the add_scan calls are timed. Disk writing (one binary PCD + JSON sidecar per scan) and the
replay of those files by `Mapper.load` are timed separately on `--write-scans` scans.

The machine (2 cores) is shared with other jobs: figures are pessimistic. Last line: JSON.

    .venv/bin/python bench/scan_ingest.py [--points-total 50e6] [--map PATH] [--profile]
"""
from __future__ import annotations

import argparse
import cProfile
import json
import math
from pathlib import Path
import pstats
import resource
import tempfile
import time

import numpy as np
import open3d as o3d

from cps_planner.core.maps import analyze, MapParams
from cps_planner.core.mapper import Mapper, MapperParams
from cps_sim.laser import LaserScanner, LaserScannerSpec
from cps_sim.world import load_world

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP = ROOT.parent / 'shared' / 'maps' / 'nav2_warehouse.yaml'


def rss_mb() -> float:
    """Current resident set (MB) from /proc."""
    for line in Path('/proc/self/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return float('nan')


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_scans(map_path: Path, n: int, ceiling_m: float, seed: int):
    world = load_world(str(map_path))
    mesh = o3d.geometry.TriangleMesh(world.mesh)
    xmin, ymin, xmax, ymax = world.grid.bounds_xy()
    if ceiling_m > 0:
        roof = o3d.geometry.TriangleMesh()
        roof.vertices = o3d.utility.Vector3dVector(
            [[xmin, ymin, ceiling_m], [xmax, ymin, ceiling_m], [xmax, ymax, ceiling_m],
             [xmin, ymax, ceiling_m]])
        roof.triangles = o3d.utility.Vector3iVector([[0, 2, 1], [0, 3, 2]])
        mesh += roof
    spec = LaserScannerSpec()
    laser = LaserScanner(mesh, spec, seed=seed)
    ana = analyze(world.grid, MapParams(robot_radius_m=0.5))
    jj, ii = np.nonzero(ana.reachable_from(*world.grid.world_to_cell(*world.start_xy)))
    rng = np.random.default_rng(seed)
    pick = rng.choice(ii.shape[0], size=n, replace=False)
    xs, ys = world.grid.cell_to_world(ii[pick], jj[pick])
    yaws = rng.uniform(-math.pi, math.pi, n)
    scans, poses = [], []
    t0 = time.perf_counter()
    for x, y, yaw in zip(xs, ys, yaws):
        scans.append(laser.scan((float(x), float(y), float(yaw))))
        poses.append((float(x), float(y), spec.laser_height_m, float(yaw)))
    cast_s = time.perf_counter() - t0
    return world, scans, poses, cast_s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--points-total', type=float, default=50e6)
    ap.add_argument('--map', default=str(DEFAULT_MAP))
    ap.add_argument('--distinct', type=int, default=16, help='scans ray cast up front')
    ap.add_argument('--ceiling-m', type=float, default=4.0, help='0: no ceiling')
    ap.add_argument('--pose-sigma-m', type=float, default=0.05)
    ap.add_argument('--yaw-sigma-deg', type=float, default=0.5)
    ap.add_argument('--write-scans', type=int, default=8)
    ap.add_argument('--fsync', action='store_true', help='fsync each scan file (disk figure)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--profile', action='store_true', help='cProfile 10 scans, print top 15')
    a = ap.parse_args()

    world, scans, poses, cast_s = make_scans(Path(a.map), a.distinct, a.ceiling_m, a.seed)
    g = world.grid
    params = MapperParams(origin_x=g.origin_x, origin_y=g.origin_y, width=g.width,
                          height=g.height, resolution=g.resolution)
    n_pts = np.array([s.shape[0] for s in scans])
    raw_mb = sum(s.nbytes for s in scans) / 2 ** 20
    rss_before = rss_mb()
    peak_before = peak_rss_mb()
    print(f'world {world.name}: grid {g.width} x {g.height} cells, {len(world.mesh.triangles)} '
          f'triangles; {a.distinct} scans cast in {cast_s:.2f} s, points/scan '
          f'{n_pts.min()}..{n_pts.max()} (mean {n_pts.mean():.0f}), cache {raw_mb:.0f} MB')

    rng = np.random.default_rng(a.seed + 1)
    sig_xy, sig_yaw = a.pose_sigma_m, math.radians(a.yaw_sigma_deg)

    def noisy(k):
        x, y, z, yaw = poses[k]
        e = rng.normal(0.0, 1.0, 3)
        return (x + sig_xy * e[0], y + sig_xy * e[1], z, yaw + sig_yaw * e[2])

    if a.profile:
        m = Mapper(params)
        pr = cProfile.Profile()
        pr.enable()
        for k in range(10):
            m.add_scan(scans[k % a.distinct], noisy(k % a.distinct), k)
        pr.disable()
        pstats.Stats(pr).sort_stats('tottime').print_stats(15)

    mapper = Mapper(params)
    total_pts, total_s, k = 0, 0.0, 0
    stages = []
    while total_pts < a.points_total:
        i = k % a.distinct
        pose = noisy(i)
        t0 = time.perf_counter()
        rec = mapper.add_scan(scans[i], pose, stamp_ns=k * 1_000_000_000)
        total_s += time.perf_counter() - t0
        total_pts += rec.n_points
        stages.append(rec.times)
        k += 1
    st = mapper.stats()
    peak = peak_rss_mb()
    names = ['validate_ms', 'transform_ms', 'voxel_ms', 'occupied_ms', 'free_ms', 'total_ms']
    mean = {n: float(np.mean([getattr(t, n) for t in stages])) for n in names}
    p95_total = float(np.percentile([t.total_ms for t in stages], 95))
    t_grid = time.perf_counter()
    grid = mapper.grid()
    grid_ms = (time.perf_counter() - t_grid) * 1e3
    known = float(np.mean(grid.data >= 0))
    print(f'ingest: {k} scans, {total_pts / 1e6:.1f} M points in {total_s:.2f} s = '
          f'{total_pts / total_s / 1e6:.2f} M points/s; per scan (ms) '
          + ', '.join(f'{n[:-3]} {v:.2f}' for n, v in mean.items())
          + f', total p95 {p95_total:.2f}')
    print(f'map: {st.n_voxels} voxels, voxel map {st.voxel_bytes / 2 ** 20:.1f} MB, grid '
          f'counters {st.grid_bytes / 2 ** 20:.1f} MB, {known:.1%} of cells known, grid() '
          f'{grid_ms:.1f} ms; raw points fed would be {total_pts * 12 / 2 ** 20:.0f} MB as xyz')
    print(f'memory: RSS before mapper {rss_before:.0f} MB (peak {peak_before:.0f}), '
          f'after {rss_mb():.0f} MB, peak {peak:.0f} MB')

    write_ms, bytes_per_scan, load_s = float('nan'), 0, float('nan')
    if a.write_scans > 0:
        with tempfile.TemporaryDirectory() as td:
            pw = MapperParams(**{**params.__dict__, 'out_dir': td, 'fsync': a.fsync})
            mw = Mapper(pw)
            recs = [mw.add_scan(scans[j % a.distinct], poses[j % a.distinct], j)
                    for j in range(a.write_scans)]
            write_ms = float(np.median([r.times.write_ms for r in recs]))
            bytes_per_scan = int(np.mean([Path(r.path).stat().st_size for r in recs]))
            t0 = time.perf_counter()
            ml = Mapper.load(td)
            load_s = time.perf_counter() - t0
            assert np.array_equal(ml.grid().data, mw.grid().data)
            assert ml.n_voxels == mw.n_voxels
        print(f'disk: {write_ms:.1f} ms per scan file (median of {a.write_scans}; binary PCD '
              f'{bytes_per_scan / 2 ** 20:.2f} MB + JSON sidecar, fsync {a.fsync}), Mapper.load '
              f'replays {a.write_scans} scans in {load_s:.2f} s '
              f'({load_s / a.write_scans * 1e3:.0f} ms/scan), same grid and voxels')

    out = {
        'points': int(total_pts), 'points_per_s': round(total_pts / total_s),
        'peak_rss_mb': round(peak_rss_mb(), 1), 'peak_rss_after_ingest_mb': round(peak, 1),
        'voxels': int(st.n_voxels), 'scans': k,
        'voxel_map_mb': round(st.voxel_bytes / 2 ** 20, 1),
        'rss_before_mapper_mb': round(rss_before, 1),
        'scan_ms_mean': round(mean['total_ms'], 2), 'scan_ms_p95': round(p95_total, 2),
        'stage_ms_mean': {n: round(v, 2) for n, v in mean.items() if n != 'total_ms'},
        'write_ms_per_scan': round(write_ms, 1), 'scan_file_bytes': bytes_per_scan,
        'load_ms_per_scan': round(load_s / max(a.write_scans, 1) * 1e3, 1),
        'world': world.name, 'distinct_scans': a.distinct,
    }
    print(json.dumps(out))


if __name__ == '__main__':
    main()
