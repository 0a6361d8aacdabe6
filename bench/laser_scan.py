"""Time one 3600 x 64 laser scan: Open3D ray casting vs the whole emulator call.

Uses `cps_sim.world.load_world('worlds/default_campus.yaml')` when that module and file exist,
else a synthetic campus (ground plane and a few box buildings). Prints a table, then a JSON
object as the last line. The machine is shared: figures are pessimistic.

    .venv/bin/python bench/laser_scan.py [--world PATH] [--repeats N]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import statistics
import time

import numpy as np
import open3d as o3d

from cps_sim.laser import LaserScanner, LaserScannerSpec

ROOT = Path(__file__).resolve().parents[1]


def synthetic_campus():
    """Ground plane 120 m x 90 m and eight box buildings 4-15 m high (legacy mesh)."""
    mesh = o3d.geometry.TriangleMesh()
    ground = o3d.geometry.TriangleMesh()
    ground.vertices = o3d.utility.Vector3dVector(
        [[-60, -45, 0], [60, -45, 0], [60, 45, 0], [-60, 45, 0]])
    ground.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    mesh += ground
    for x, y, w, d, h in [(-30, -20, 12, 8, 10), (-8, -25, 20, 6, 6), (18, -18, 8, 14, 15),
                          (-35, 10, 10, 18, 8), (-10, 8, 6, 6, 4), (5, 12, 25, 10, 12),
                          (35, 5, 10, 10, 9), (-20, 30, 30, 5, 5)]:
        b = o3d.geometry.TriangleMesh.create_box(w, d, h)
        b.translate((x, y, 0.0))
        mesh += b
    return mesh


def load_scene(world_path: str | None):
    path = Path(world_path) if world_path else ROOT / 'worlds' / 'default_campus.yaml'
    try:
        from cps_sim.world import load_world
    except ImportError:
        load_world = None
    if load_world is not None and path.exists():
        world = load_world(str(path))
        start = world.start_xy
        if start is None:
            xmin, ymin, xmax, ymax = world.grid.bounds_xy()
            start = (0.5 * (xmin + xmax), 0.5 * (ymin + ymax))
        n_tri = len(world.mesh.triangles)
        return world.scene(), (float(start[0]), float(start[1]), 0.3), world.name, n_tri
    mesh = synthetic_campus()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene, (0.0, 0.0, 0.3), 'synthetic_campus', len(mesh.triangles)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--world', default=None)
    ap.add_argument('--repeats', type=int, default=20)
    ap.add_argument('--seed', type=int, default=1)
    args = ap.parse_args()

    t0 = time.perf_counter()
    scene, pose, name, n_tri = load_scene(args.world)
    t_load = time.perf_counter() - t0
    spec = LaserScannerSpec()
    t0 = time.perf_counter()
    scanner = LaserScanner(scene, spec, seed=args.seed)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    scanner.scan(pose)                         # first cast builds Embree's BVH
    t_first = time.perf_counter() - t0

    rng = np.random.default_rng(args.seed)
    raw_rays = o3d.core.Tensor.from_numpy(np.ascontiguousarray(scanner.rays_world(pose)))
    raw, ray, tot, n_ret = [], [], [], []
    for _ in range(args.repeats):
        p = (pose[0] + rng.uniform(-0.5, 0.5), pose[1] + rng.uniform(-0.5, 0.5),
             rng.uniform(-np.pi, np.pi))
        t0 = time.perf_counter()
        scene.cast_rays(raw_rays)
        raw.append(time.perf_counter() - t0)
        scanner.scan(p)
        st = scanner.last_stats_
        ray.append(st.raycast_s)
        tot.append(st.total_s)
        n_ret.append(st.n_returns)
    ms = 1e3
    res = {
        'world': name, 'triangles': n_tri, 'rays': spec.n_rays,
        'max_range_m': spec.max_range_m, 'repeats': args.repeats,
        'load_s': round(t_load, 3), 'init_ms': round(t_init * ms, 2),
        'first_scan_ms': round(t_first * ms, 2),
        'raw_cast_ms_median': round(statistics.median(raw) * ms, 2),
        'raycast_ms_median': round(statistics.median(ray) * ms, 2),
        'total_ms_median': round(statistics.median(tot) * ms, 2),
        'overhead_ms_median': round(statistics.median(np.subtract(tot, ray)) * ms, 2),
        'total_ms_min': round(min(tot) * ms, 2),
        'overhead_ms_min': round(min(np.subtract(tot, ray)) * ms, 2),
        'mrays_per_s': round(spec.n_rays / statistics.median(ray) / 1e6, 2),
        'returns_median': int(statistics.median(n_ret)),
    }
    for k, v in res.items():
        print(f'{k:>20}: {v}')
    print(json.dumps(res))


if __name__ == '__main__':
    main()
