"""Where a finished campaign's map closed the way: the truly reachable places it left out.

Reads a `cps-campaign` output folder (`metrics.json`, `map.yaml`), loads its world's truth
and compares, on the truth's cells:

- `truly_reachable`: the coverage's denominator (truth, robot radius 0.3 m, from the start).
- `map_reachable`: where the final map lets the planners send the parent (the planners' map
  parameters: unknown is an obstacle, radius 0.3 m): the traversable components of the
  map that hold a scan station.
- regions: the 8-connected components of truly reachable cells the map does not reach,
  largest unobserved first. Each lists its cells, how many of them no scan observed, its
  centre, its `gate` (its cells within 2 cells of the map-reachable area: the passage the
  map narrowed) and the `blockers` near the gate: map-occupied cells within 0.4 m of the
  gate that are free in the truth, with their distance to the nearest true wall in cells.
- `drawn_walls`: the map's occupied cells, split by their distance to the nearest true wall
  (0: on a true wall cell, 1: one cell in front of it, ...): a wall drawn a cell thick into
  free space narrows every door by that cell.

With `--png FILE` it draws the largest regions: reachable in the map (green), left out and
observed (orange) or unobserved (red), unknown (grey), drawn walls on true walls (black) and
in free space (blue), scan stations (magenta).

Run: .venv/bin/python bench/closed_passages.py --out DIR [--regions 6] [--png FILE]
The last line is a JSON object.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
RADIUS_M = 0.3


def on_truth(truth, grid, mask_on_grid=None):
    """Values of `grid` (or of a bool mask on it) at the truth cells' centres, (h, w) of
    the truth: -1 / False outside the grid."""
    tj, ti = np.indices(truth.data.shape)
    x, y = truth.cell_to_world(ti.ravel(), tj.ravel())
    gi, gj = grid.world_to_cell(x, y)
    gi, gj = np.asarray(gi), np.asarray(gj)
    inside = (gi >= 0) & (gi < grid.width) & (gj >= 0) & (gj < grid.height)
    src = grid.data if mask_on_grid is None else mask_on_grid
    out = np.full(x.shape, -1 if mask_on_grid is None else False, dtype=src.dtype)
    out[inside] = src[gj[inside], gi[inside]]
    return out.reshape(truth.data.shape)


def analyse(out_dir: Path, n_regions: int = 6):
    from cps_planner.core.maps import MapParams, analyze
    from cps_sim.map_io import read_map_server
    from cps_sim.world import load_world

    metrics = json.loads((out_dir / 'metrics.json').read_text())
    world = load_world(metrics['world'])
    truth = world.grid
    grid = read_map_server(out_dir / 'map.yaml')
    reach_t = world.free_reachable(world.start_xy, robot_radius_m=RADIUS_M)
    ana = analyze(grid, MapParams(robot_radius_m=RADIUS_M))
    stations = [s[1:3] for s in metrics.get('stations', [])] or [world.start_xy]
    labels, _ = ana.labels()
    keep = set()
    for x, y in stations:
        i, j = grid.world_to_cell(x, y)
        start = ana.nearest_traversable(int(i), int(j))
        if start is not None:
            keep.add(int(labels[start[1], start[0]]))
    reach_m = on_truth(truth, grid, np.isin(labels, sorted(keep)) & (labels > 0))
    val = on_truth(truth, grid)
    observed = val >= 0
    occ_m = val >= MapParams().occupied_thresh
    wall_t = ~analyze(truth).free
    wall_dist = ndimage.distance_transform_edt(~wall_t)      # cells to the nearest true wall

    lost = reach_t & ~reach_m
    lab, n = ndimage.label(lost, structure=np.ones((3, 3), bool))
    idx = np.arange(1, n + 1)
    cells = ndimage.sum_labels(np.ones(lab.shape), lab, idx).astype(int)
    unobs = ndimage.sum_labels(~observed, lab, idx).astype(int)
    near_m = ndimage.binary_dilation(reach_m, iterations=2)
    res = truth.resolution
    zone_iter = int(round(0.4 / res))
    regions = []
    for k in np.argsort(-unobs, kind='stable')[:n_regions]:
        comp = lab == k + 1
        jj, ii = np.nonzero(comp)
        gate = comp & near_m
        gj, gi = np.nonzero(gate)
        zone = ndimage.binary_dilation(gate, iterations=zone_iter) if gate.any() else gate
        blk = zone & occ_m & ~wall_t
        d = np.rint(wall_dist[blk]).astype(int)
        cx, cy = truth.cell_to_world(ii, jj)
        gx, gy = truth.cell_to_world(gi, gj) if gi.size else (np.array([np.nan]),) * 2
        regions.append({
            'cells': int(cells[k]), 'unobserved': int(unobs[k]),
            'centre': [round(float(np.mean(cx)), 2), round(float(np.mean(cy)), 2)],
            'gate_cells': int(gi.size),
            'gate': [round(float(np.mean(gx)), 2), round(float(np.mean(gy)), 2)],
            'blockers': int(blk.sum()),
            'blockers_by_wall_distance': {str(v): int(c) for v, c in
                                          zip(*np.unique(d, return_counts=True))},
            'bbox_ij': [int(ii.min()), int(jj.min()), int(ii.max()), int(jj.max())],
        })
    counts = np.bincount(np.minimum(np.rint(wall_dist[occ_m]).astype(int), 3), minlength=4)
    drawn = dict(zip(('0', '1', '2', '3+'), map(int, counts)))
    summary = {
        'out': str(out_dir), 'world': metrics['world'], 'coverage': metrics.get('coverage'),
        'truly_reachable': int(reach_t.sum()), 'map_reachable': int((reach_m & reach_t).sum()),
        'left_out': int(lost.sum()), 'left_out_unobserved': int((lost & ~observed).sum()),
        'unobserved_in_regions_listed': int(sum(r['unobserved'] for r in regions)),
        'drawn_walls': drawn, 'regions': regions,
    }
    layers = dict(truth=truth, reach_m=reach_m, lost=lab, observed=observed, occ_m=occ_m,
                  wall_t=wall_t, unknown=val < 0, metrics=metrics)
    return summary, layers


def draw(summary, layers, path: Path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    regions = summary['regions']
    if not regions:
        return
    truth = layers['truth']
    h, w = truth.data.shape
    ncol = min(3, len(regions))
    nrow = -(-len(regions) // ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(6 * ncol, 6 * nrow), squeeze=False)
    st = np.array([s[1:3] for s in layers['metrics'].get('stations', [])] or [[np.nan] * 2])
    lab = layers['lost']
    for ax in axs.ravel()[len(regions):]:
        ax.axis('off')
    for ax, r in zip(axs.ravel(), regions):
        i0, j0, i1, j1 = r['bbox_ij']
        i0, j0 = max(i0 - 25, 0), max(j0 - 25, 0)
        i1, j1 = min(i1 + 26, w), min(j1 + 26, h)
        s = (slice(j0, j1), slice(i0, i1))
        ci, cj = truth.world_to_cell(*r['centre'])
        comp = lab[s] == lab[int(cj), int(ci)] if lab[int(cj), int(ci)] else lab[s] > 0
        img = np.ones((j1 - j0, i1 - i0, 3))
        img[layers['unknown'][s]] = (0.75, 0.75, 0.75)
        img[layers['wall_t'][s] & layers['unknown'][s]] = (0.55, 0.4, 0.25)
        img[layers['reach_m'][s]] = (0.8, 1.0, 0.8)
        img[comp & layers['observed'][s]] = (1.0, 0.85, 0.6)
        img[comp & ~layers['observed'][s]] = (1.0, 0.5, 0.5)
        img[layers['occ_m'][s] & layers['wall_t'][s]] = (0, 0, 0)
        img[layers['occ_m'][s] & ~layers['wall_t'][s]] = (0, 0, 1)
        res = truth.resolution
        ext = (truth.origin_x + i0 * res, truth.origin_x + i1 * res,
               truth.origin_y + j0 * res, truth.origin_y + j1 * res)
        ax.imshow(img, origin='lower', extent=ext, interpolation='nearest')
        ax.plot(st[:, 0], st[:, 1], 'm.', ms=4)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_title(f"{r['unobserved']} unobserved of {r['cells']}; gate near "
                     f"({r['gate'][0]:.1f}, {r['gate'][1]:.1f}), {r['blockers']} blockers")
        ax.set_xlabel('x, m')
        ax.set_ylabel('y, m')
    fig.suptitle(f"{Path(summary['world']).stem}: coverage {summary['coverage']:.3f}; green: "
                 'the map lets the parent reach; orange/red: truly reachable, left out '
                 '(observed/unobserved); blue: drawn wall in free space')
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--out', required=True, help='a cps-campaign output folder')
    ap.add_argument('--regions', type=int, default=6)
    ap.add_argument('--png', default='', help='draw the regions into this file')
    a = ap.parse_args(argv)
    summary, layers = analyse(Path(a.out), a.regions)
    print(f"truly reachable {summary['truly_reachable']} cells, the map reaches "
          f"{summary['map_reachable']}; left out {summary['left_out']} "
          f"({summary['left_out_unobserved']} unobserved)")
    print(f"drawn wall cells by distance to the nearest true wall (cells): "
          f"{summary['drawn_walls']}")
    for r in summary['regions']:
        print(f"region at ({r['centre'][0]:.1f}, {r['centre'][1]:.1f}): {r['cells']} cells, "
              f"{r['unobserved']} unobserved; gate near ({r['gate'][0]:.1f}, "
              f"{r['gate'][1]:.1f}), {r['gate_cells']} cells; blockers "
              f"{r['blockers_by_wall_distance']}")
    if a.png:
        draw(summary, layers, Path(a.png))
        print(f'figure: {a.png}')
    print(json.dumps(summary))


if __name__ == '__main__':
    main()
