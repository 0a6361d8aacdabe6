"""Time of full plan cycles (`CpsPlanner.plan`: parent + children + safe paths).

How the map is revealed (a short simulated exploration, no robots, no noise):
1. The truth grid of `--map` (any nav2 map_server YAML or polygon world YAML, read with
   `cps_sim.world.load_world`), optionally scaled up by `--scale K` in each direction
   (`np.kron`, cells stay 0.1 m: 800 x 600 -> 4000 x 3000 at K = 5; the world's start and
   the metric geometry scale by K).
2. State 0: the truth seen by a 2D scanner at the start (`planning_maps.reveal`, range
   `--reveal-range-m`, default 20 m x K so that the scaled campaign's states are the unscaled
   ones magnified: known area x K^2, border x K). Two children on traversable cells 1.5-3 m
   from the start (largest clearance, >= 1.5 m apart).
3. Each further state: plan a cycle on the previous one; the parent moves to the chosen
   target, the children to their last-step cells, and a scan from the target is added. Up to
   `--steps` states, fewer when the planner says 'done' or 'unreachable'.
4. `--cycles N` cycles are timed on those states, state k * S // N for cycle k (early and
   late campaign states alike), each on a fresh `CpsPlanner` plan call (no cache survives a
   new map: every cycle analyses its map anew), after untimed warm-up cycles on the first
   and the last state (imports, Open3D start-up).

Prints one line per state and cycle and, last, a JSON object: map, cells (of the truth
grid), shape, scale, cycles, p50_ms / p95_ms / max_ms of the cycle's wall time, cpu_p50_ms /
cpu_p95_ms of its process CPU time (Open3D's ray casting threads included), stages_ms (per
stage the median over the cycles, 0 where a stage did not run), the states' known cells,
the plan outcomes, the 1-minute load average at the end and `calibration_ms`: the median
time of a fixed EDT + Delaunay + sort workload before and after the cycles. Wall times on
a 2-core machine shared with other jobs are pessimistic: compare the CPU figures when the
load is high, and the calibration times between runs (the machine's speed changes within
minutes).

The planner is the one planner_node runs: built from the parent and child planner nodes'
parameter tables (their defaults, which config/cps.yaml holds; child strategy error_aware),
as `cps_planner.fast_campaign.build_cps_planner` does; `--core-defaults` times the core's own
defaults instead (`CpsPlanner()`, Eq. 2 children).

Run: .venv/bin/python bench/plan_cycle.py --map worlds/default_campus.yaml [--cycles 30]
     [--scale 5] [--seed 1] [--steps 12] [--core-defaults]
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test'))

from cps_msgs_py.grid import GridMap  # noqa: E402
from cps_planner.core.planner import CpsPlanner  # noqa: E402
from cps_sim.world import load_world  # noqa: E402
from planning_maps import place_children, reveal  # noqa: E402


def calibration_ms(repeats: int = 15) -> float:
    """Median wall time (ms) of a fixed workload like a plan cycle's kernels: a Euclidean
    distance transform of an 800 x 600 mask, a Delaunay of 2000 points and a sort of 10^5
    numbers (seeded inputs). Printed before and after the timed cycles: on a shared machine
    it tells how fast the machine was while they ran."""
    from scipy import ndimage
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    mask = rng.random((600, 800)) > 0.01
    pts = rng.random((2000, 2)) * 100.0
    vals = rng.random(100_000)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ndimage.distance_transform_edt(mask)
        Delaunay(pts)
        np.sort(vals)
        out.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(out))


def scaled_truth(grid: GridMap, start_xy, k: int):
    """(truth grid scaled by `k` in each direction, the start scaled about the origin)."""
    if k == 1:
        return grid, start_xy
    data = np.kron(grid.data, np.ones((k, k), np.int8)).astype(np.int8)
    g = GridMap(data=data, resolution=grid.resolution, origin_x=grid.origin_x,
                origin_y=grid.origin_y, origin_yaw=grid.origin_yaw, frame_id=grid.frame_id)
    c, s = math.cos(grid.origin_yaw), math.sin(grid.origin_yaw)
    # the start's cell centre maps to the centre of its k x k block
    u, v = grid.world_to_cell_float(*start_xy)
    u2, v2 = (math.floor(u) + 0.5) * k, (math.floor(v) + 0.5) * k
    x = grid.origin_x + (c * u2 - s * v2) * grid.resolution
    y = grid.origin_y + (s * u2 + c * v2) * grid.resolution
    return g, (float(x), float(y))


def make_planner(seed: int, core_defaults: bool = False) -> CpsPlanner:
    """planner_node's planner (the nodes' parameter defaults) or the core's defaults."""
    if core_defaults:
        return CpsPlanner(seed=seed)
    from types import SimpleNamespace

    from cps_planner.fast_campaign import build_cps_planner
    from cps_planner.nodes.planners import CHILD, PARENT

    def ns(table):
        v = {p.name.replace('.', '_'): p.default for p in table}
        v['seed'] = int(seed)
        return SimpleNamespace(**v)
    return build_cps_planner(ns(PARENT), ns(CHILD))


def explore(truth: GridMap, start_xy, steps: int, range_m: float, seed: int,
            core_defaults: bool = False):
    """States (known grid, parent xy, children xy) of a short simulated campaign."""
    known = reveal(truth, start_xy, range_m)
    parent = np.asarray(start_xy, float)
    kids = place_children(known, start_xy)
    states, outcome = [(known, parent, kids)], 'steps'
    planner = make_planner(seed, core_defaults)
    for _ in range(steps - 1):
        c = planner.plan(known, parent, kids)
        if c.state != 'planned':
            outcome = f'{c.state}: {c.reason[:120]}'
            break
        parent = np.asarray(c.target_xy, float)
        kids = np.asarray(c.steps[-1].children_xy, float)
        known = reveal(truth, parent, range_m, known=known)
        states.append((known, parent, kids))
    return states, outcome


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--map', required=True, help='map_server YAML or polygon world YAML')
    ap.add_argument('--cycles', type=int, default=30, help='timed cycles')
    ap.add_argument('--scale', type=int, default=1, help='scale the map by K per axis')
    ap.add_argument('--seed', type=int, default=1, help='planner seed')
    ap.add_argument('--steps', type=int, default=12, help='exploration states (at most)')
    ap.add_argument('--reveal-range-m', type=float, default=None,
                    help='scanner range of the simulated exploration (default 20 m x scale)')
    ap.add_argument('--core-defaults', action='store_true',
                    help="the core's default parameters instead of planner_node's")
    a = ap.parse_args(argv)
    if a.cycles < 1 or a.scale < 1 or a.steps < 1:
        raise SystemExit('--cycles, --scale and --steps must be >= 1')
    world = load_world(a.map)
    if world.start_xy is None:
        raise SystemExit(f'{a.map}: no start and no traversable cell for one')
    truth, start = scaled_truth(world.grid, world.start_xy, a.scale)
    range_m = a.reveal_range_m or 20.0 * a.scale
    t0 = time.perf_counter()
    states, outcome = explore(truth, start, a.steps, range_m, a.seed, a.core_defaults)
    explore_s = time.perf_counter() - t0
    for k, (g, p, kids) in enumerate(states):
        print(f'state {k}: known {int((g.data >= 0).sum())} cells, parent '
              f'({p[0]:.1f}, {p[1]:.1f}), children {np.round(kids, 1).tolist()}')
    print(f'exploration: {len(states)} states in {explore_s:.1f} s ({outcome})')
    for g, p, kids in (states[0], states[-1]):   # warm-up: imports, Open3D start-up
        make_planner(a.seed, a.core_defaults).plan(g, p, kids)
    cal0 = calibration_ms()
    totals, cpus, stages, results = [], [], [], []
    for k in range(a.cycles):
        g, p, kids = states[k * len(states) // a.cycles]
        planner = make_planner(a.seed, a.core_defaults)
        c0, t0 = time.process_time(), time.perf_counter()
        c = planner.plan(g, p, kids)
        totals.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
        stages.append(c.stages_ms)
        results.append(c.state)
        print(f'cycle {k}: state {k * len(states) // a.cycles}, {c.state}, '
              f'{totals[-1]:.1f} ms (cpu {cpus[-1]:.1f} ms)')
    cal1 = calibration_ms()
    print(f'calibration workload: {cal0:.1f} ms before, {cal1:.1f} ms after the cycles')
    names = sorted({n for s in stages for n in s})
    med = {n: round(float(np.median([s.get(n, 0.0) for s in stages])), 2) for n in names}
    out = {
        'map': Path(a.map).stem, 'cells': int(truth.data.size), 'shape': list(truth.shape),
        'scale': a.scale, 'seed': a.seed, 'cycles': a.cycles, 'states': len(states),
        'planner': 'core defaults' if a.core_defaults else 'planner_node parameters',
        'reveal_range_m': range_m, 'exploration': outcome,
        'p50_ms': round(float(np.percentile(totals, 50)), 1),
        'p95_ms': round(float(np.percentile(totals, 95)), 1),
        'max_ms': round(float(np.max(totals)), 1),
        'mean_ms': round(float(np.mean(totals)), 1),
        'cpu_p50_ms': round(float(np.percentile(cpus, 50)), 1),
        'cpu_p95_ms': round(float(np.percentile(cpus, 95)), 1),
        'load_avg_1min': round(os.getloadavg()[0], 2),
        'calibration_ms': [round(cal0, 2), round(cal1, 2)],
        'known_cells': [int((s[0].data >= 0).sum()) for s in states],
        'outcomes': {r: results.count(r) for r in sorted(set(results))},
        'stages_ms': med,
    }
    print(json.dumps(out))


if __name__ == '__main__':
    main()
