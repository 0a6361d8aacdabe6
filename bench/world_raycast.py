"""Mesh size, scene build time and a 3600 x 64 scan's ray-cast time for each world.

Worlds: `worlds/default_campus.yaml` and every map in `../shared/maps/`. For each: load time,
triangles, RaycastingScene build (ms, first cast included as Open3D builds its BVH lazily),
and the median of 5 casts of a 3600 x 64 scan (20 m range, elevations -30..+30 deg) from the
world's suggested start at 1.0 m height. Last line: a JSON object with every figure.

Run: .venv/bin/python bench/world_raycast.py
"""
from __future__ import annotations

import json
from pathlib import Path
import time

import numpy as np
import open3d as o3d

from cps_sim.world import load_world

ROOT = Path(__file__).resolve().parents[1]
MAPS = ROOT.parent / 'shared' / 'maps'
N_AZ, N_EL = 3600, 64
LASER_HEIGHT_M = 1.0
RANGE_M = 20.0


def scan_rays(x: float, y: float) -> o3d.core.Tensor:
    az = np.arange(N_AZ) * (2 * np.pi / N_AZ)
    el = np.deg2rad(np.linspace(-30.0, 30.0, N_EL))
    a, e = np.meshgrid(az, el, indexing='ij')
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    o = np.broadcast_to([x, y, LASER_HEIGHT_M], d.shape)
    return o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))


def bench(path: Path) -> dict:
    t0 = time.perf_counter()
    world = load_world(path)
    load_ms = (time.perf_counter() - t0) * 1e3
    rays = scan_rays(*world.start_xy)
    t0 = time.perf_counter()
    scene = world.scene()
    scene.cast_rays(rays[:1])
    build_ms = (time.perf_counter() - t0) * 1e3
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        t_hit = scene.cast_rays(rays)['t_hit'].numpy()
        times.append((time.perf_counter() - t0) * 1e3)
    hits = float(np.mean(t_hit <= RANGE_M))
    return {'world': world.name, 'cells': list(world.grid.shape[::-1]),
            'triangles': world.triangle_count, 'load_ms': round(load_ms, 1),
            'scene_build_ms': round(build_ms, 1), 'scan_ms': round(float(np.median(times)), 1),
            'mrays_per_s': round(N_AZ * N_EL / np.median(times) / 1e3, 1),
            'hit_fraction_20m': round(hits, 3)}


def main():
    paths = [ROOT / 'worlds' / 'default_campus.yaml']
    if MAPS.is_dir():
        paths += sorted(MAPS.glob('*.yaml'))
    rows = []
    print(f'{"world":22s} {"cells":>10s} {"triangles":>9s} {"load":>7s} {"build":>7s} '
          f'{"scan":>7s} {"Mray/s":>6s}')
    for p in paths:
        r = bench(p)
        rows.append(r)
        print(f'{r["world"]:22s} {r["cells"][0]:>4d}x{r["cells"][1]:<5d} {r["triangles"]:9d} '
              f'{r["load_ms"]:6.1f}ms {r["scene_build_ms"]:6.1f}ms {r["scan_ms"]:6.1f}ms '
              f'{r["mrays_per_s"]:6.1f}')
    print(json.dumps({'bench': 'world_raycast', 'rays_per_scan': N_AZ * N_EL,
                      'worlds': rows}))


if __name__ == '__main__':
    main()
