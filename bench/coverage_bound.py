"""How much more a campaign could have seen: coverage bounds from its final map.

Runs the in-process campaign engine (`cps_planner.fast_campaign.run_campaign`, the product
defaults: parent `paper`, children `error_aware`, real noise) on `--world` and then, on the
campaign's final map, measures:

- `robot_reachable_cells`: cells the planner could send the parent to - traversable and
  connected to its last station in the final map, analysed with the planner's own map
  parameters (unknown counts as an obstacle, robot radius 0.3 m).
- `unreachable_seen_free`: truly reachable cells (the coverage's denominator) that the final
  map shows as free but does not let the robot reach. Most lie in the one-cell band along
  the walls, which the map draws one cell thicker (a return on a wall face lands half the
  time in the free cell in front of it); `unreachable_seen_free_beyond` counts those more
  than 1.5 cells from any robot-reachable cell: places behind passages the map narrows.
- `bound_from_robot_reachable`: the coverage if the parent scanned, in addition, from every
  robot-reachable cell of a 0.3 m lattice - the unobserved reachable cells that the truth map's
  2D line of sight (unknown is nothing here: the truth has none inside) reaches within the
  scanner's range from one of them count as observed. An upper bound for a planner that only
  goes where the final map lets it; more scans could widen the map, so it is not a strict
  bound for every planner.
- `bound_from_truly_reachable`: the same from a 0.3 m lattice of the truly reachable cells
  (a robot that enters every place it physically fits).
- `wide_reachable_0.05` / `wide_reachable_0.10` (truth only): the fraction of the truly
  reachable cells that a robot 0.05 / 0.10 m wider in radius reaches too, counting the cells
  within that margin plus one cell of its centres. The rest lies behind passages with less
  slack than that: a map drawn to the cell cannot show the robot that it fits.

The rays are cast with Open3D (`GridRayCaster`, one scene, fans in chunks); each origin then
tests only the unobserved cells within range (KD-tree), so no per-cell loop.

Run: .venv/bin/python bench/coverage_bound.py [--world YAML] [--seed 1] [--max-scans 250]
The last line is a JSON object.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
LATTICE_M = 0.3


def seeable(blocked: np.ndarray, origins_ij: np.ndarray, targets_ij: np.ndarray,
            range_cells: float, chunk: int = 256) -> np.ndarray:
    """(T,) bool: target cells (i, j) whose centre is within `range_cells` of, and in 2D line
    of sight (fan of rays over the `blocked` mask) from, the centre of any origin cell."""
    from cps_planner.core.raycast2d import GridRayCaster, rays_for_range, TWO_PI

    seen = np.zeros(targets_ij.shape[0], bool)
    if targets_ij.shape[0] == 0 or origins_ij.shape[0] == 0:
        return seen
    caster = GridRayCaster(blocked)
    n_rays = rays_for_range(range_cells, 0.7)
    tc = targets_ij + 0.5
    tree = cKDTree(tc)
    for c0 in range(0, origins_ij.shape[0], chunk):
        o = origins_ij[c0:c0 + chunk] + 0.5
        ranges = caster.cast_fans(o, n_rays, range_cells)
        near = tree.query_ball_point(o, range_cells)
        for k, idx in enumerate(near):          # per origin: its targets within range only
            if not idx:
                continue
            idx = np.asarray(idx)
            d = tc[idx] - o[k]
            dist = np.hypot(d[:, 0], d[:, 1])
            b = np.rint(np.arctan2(d[:, 1], d[:, 0]) * (n_rays / TWO_PI)).astype(
                np.int64) % n_rays
            seen[idx[dist <= ranges[k, b]]] = True
    return seen


def wide_fraction(world, reach: np.ndarray, radius_m: float, extra_m: float) -> float:
    """Fraction of `reach` (cells a robot of `radius_m` reaches) that a robot of
    `radius_m + extra_m` reaches as well (its centres' cells, plus `extra_m` + one cell)."""
    try:
        wide = world.free_reachable(world.start_xy, robot_radius_m=radius_m + extra_m)
    except ValueError:                  # the wider robot does not fit at the start
        return 0.0
    d = ndimage.distance_transform_edt(~wide) * world.grid.resolution
    near = reach & (d <= extra_m + world.grid.resolution + 1e-9)
    return float(near.sum() / max(int(reach.sum()), 1))


def lattice(mask: np.ndarray, step: int) -> np.ndarray:
    """(N, 2) cells (i, j) of `mask` on the lattice i % step == j % step == 0."""
    jj, ii = np.nonzero(mask)
    sel = (ii % step == 0) & (jj % step == 0)
    return np.stack([ii[sel], jj[sel]], axis=1)


def main(argv=None):
    from cps_planner.core.maps import analyze
    from cps_planner.fast_campaign import build_cps_planner, node_parameters, run_campaign
    from cps_sim.world import load_world

    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--world', default=str(ROOT.parent / 'shared' / 'maps' /
                                           'willow_office.yaml'))
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--max-scans', type=int, default=250)
    a = ap.parse_args(argv)
    world = load_world(a.world)
    r = run_campaign(world, seed=a.seed, max_scans=a.max_scans, progress=None)
    t0 = time.perf_counter()
    truth = world.grid
    g = r.grid
    res = truth.resolution
    ns = node_parameters(world, world.source, a.seed)
    mp = build_cps_planner(ns['parent_planner_node'], ns['child_planner_node']).params.parent.map
    ana = analyze(g, mp)                                     # the planner's view, whole grid
    last = r.stations[-1][1:] if r.stations else world.start_xy
    i, j = g.world_to_cell(last[0], last[1])
    start = ana.nearest_traversable(int(i), int(j))
    labels, _ = ana.labels()
    robot = labels == labels[start[1], start[0]]
    # truth cells <-> robot-map cells through their centres (the grids may differ in extent)
    reach = world.free_reachable(world.start_xy, robot_radius_m=0.3)
    tj, ti = np.nonzero(reach)
    x, y = truth.cell_to_world(ti, tj)
    val = g.value_at(x, y)
    observed = val >= 0
    gi, gj = g.world_to_cell(x, y)
    inside = (gi >= 0) & (gi < g.width) & (gj >= 0) & (gj < g.height)
    robot_at = np.zeros(x.shape, bool)
    robot_at[inside] = robot[gj[inside], gi[inside]]
    free_seen = (val >= 0) & (val <= mp.free_thresh)
    on_truth = np.zeros(reach.shape, bool)
    on_truth[tj[robot_at], ti[robot_at]] = True
    beyond = ndimage.distance_transform_edt(~on_truth)[tj, ti] > 1.5
    blocked = ~analyze(truth).free
    unseen = np.stack([ti[~observed], tj[~observed]], axis=1)
    rc = 20.0 / res
    step = max(1, int(round(LATTICE_M / res)))
    rj, ri = np.nonzero(robot)
    rx, ry = g.cell_to_world(ri[(ri % step == 0) & (rj % step == 0)],
                             rj[(ri % step == 0) & (rj % step == 0)])
    oi, oj = truth.world_to_cell(rx, ry)
    ok = (oi >= 0) & (oi < truth.width) & (oj >= 0) & (oj < truth.height)
    from_robot = np.stack([oi[ok], oj[ok]], axis=1)
    from_truth = lattice(reach, step)
    s_robot = seeable(blocked, from_robot, unseen, rc)
    s_truth = seeable(blocked, from_truth, unseen, rc)
    n = int(reach.sum())
    out = {'world': Path(a.world).stem, 'seed': a.seed, 'phase': r.phase, 'scans': r.scans,
           'coverage': round(r.coverage, 4), 'reachable_cells': n,
           'unobserved_cells': int(unseen.shape[0]),
           'robot_reachable_cells': int(robot.sum()),
           'unreachable_seen_free': int((free_seen & ~robot_at).sum()),
           'unreachable_seen_free_beyond': int((free_seen & ~robot_at & beyond).sum()),
           'lattice_origins_robot': int(from_robot.shape[0]),
           'lattice_origins_truth': int(from_truth.shape[0]),
           'bound_from_robot_reachable': round(1 - (unseen.shape[0] - int(s_robot.sum())) / n,
                                               4),
           'bound_from_truly_reachable': round(1 - (unseen.shape[0] - int(s_truth.sum())) / n,
                                               4),
           'wide_reachable_0.05': round(wide_fraction(world, reach, 0.3, 0.05), 4),
           'wide_reachable_0.10': round(wide_fraction(world, reach, 0.3, 0.10), 4),
           'campaign_wall_s': round(r.wall_s, 1),
           'bound_wall_s': round(time.perf_counter() - t0, 1)}
    line = [f"{out['world']} seed {a.seed}: {r.phase}, {r.scans} scans",
            f"coverage {r.coverage:.3f}",
            f"{out['unobserved_cells']} of {n} reachable cells unobserved",
            f"{out['unreachable_seen_free']} seen free but not reachable in the map "
            f"({out['unreachable_seen_free_beyond']} beyond the wall band)",
            f"bound from robot-reachable places {out['bound_from_robot_reachable']:.3f}",
            f"from truly reachable places {out['bound_from_truly_reachable']:.3f}",
            f"a robot 0.05 / 0.10 m wider reaches {out['wide_reachable_0.05']:.3f} / "
            f"{out['wide_reachable_0.10']:.3f} of the reachable cells"]
    print('; '.join(line), flush=True)
    print(json.dumps(out))


if __name__ == '__main__':
    main()
