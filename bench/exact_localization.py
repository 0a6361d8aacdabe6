"""Coverage with (nearly) exact localization: how much of a map's shortfall is pose error.

Runs the in-process campaign engine (`cps_planner.fast_campaign.run_campaign`, the product
defaults: parent `paper`, children `error_aware`) with the total station's noise set to
1e-5 m and 0.005 arcsec (the localizer then places every robot to well under a millimetre;
its variance floor `MIN_VAR` keeps the estimate regular), once per `--hit-depth` value of
the mapper. The laser keeps its 5 mm range noise. For each run it prints the outcome and
where the unobserved reachable cells are: behind passages that a 0.30 m robot fits through
and a 0.35 m one does not (outside the 0.35 m reachable area and its one-cell rim), or not.

With `--noise-scale` the total station keeps the product's noise model scaled by each given
factor instead (1: the configured 2 mm + 2 ppm and 1 arcsec; 0.1: ten times better; `exact`:
the figures above), to see how accurate an instrument a map needs. `--see-through on` runs
with the mapper's `see_through_frees` (drops returns that the push carried past a corner).

Run: .venv/bin/python bench/exact_localization.py [--world YAML] [--seed 1]
     [--hit-depth 0,0.02] [--noise-scale exact,0.1,1] [--see-through off,on]
     [--max-scans 250]
The last line is a JSON list, one object per run.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
EXACT_TS = {'sigma_range_const_m': 1e-5, 'sigma_range_ppm': 0.0, 'sigma_angle_arcsec': 0.005}
NOISE_KEYS = ('sigma_range_const_m', 'sigma_range_ppm', 'sigma_angle_arcsec')


def total_station_noise(scale: str) -> dict:
    """total_station_node overrides for one `--noise-scale` entry ('exact' or a factor on the
    configured noise of config/cps.yaml)."""
    if scale.strip() == 'exact':
        return dict(EXACT_TS)
    k = float(scale)
    if not k > 0:
        raise SystemExit(f'--noise-scale: {scale!r} must be "exact" or a factor > 0')
    import yaml
    conf = yaml.safe_load((ROOT / 'config' / 'cps.yaml').read_text())
    ts = conf['total_station_node']['ros__parameters']
    return {key: float(ts[key]) * k for key in NOISE_KEYS}


def breakdown(world, grid, radius_m: float = 0.3, wider_m: float = 0.35) -> dict:
    """Reachable / unobserved cells of the final `grid`, and how many of the unobserved lie
    behind passages narrower than `wider_m` (see the module docstring)."""
    reach = world.free_reachable(world.start_xy, robot_radius_m=radius_m)
    wide = world.free_reachable(world.start_xy, robot_radius_m=wider_m)
    rim = ndimage.distance_transform_edt(~wide) * world.grid.resolution
    behind = reach & (rim > world.grid.resolution + 1e-9)
    jj, ii = np.nonzero(reach)
    x, y = world.grid.cell_to_world(ii, jj)
    seen = grid.value_at(x, y) >= 0
    unseen_behind = int(behind[jj[~seen], ii[~seen]].sum())
    rest = int(reach.sum() - behind.sum())
    return {'reachable_cells': int(reach.sum()),
            'behind_narrow_cells': int(behind.sum()),
            'unobserved_cells': int((~seen).sum()),
            'unobserved_behind_narrow': unseen_behind,
            'coverage_elsewhere': round(1.0 - (int((~seen).sum()) - unseen_behind)
                                        / max(rest, 1), 4)}


def main(argv=None):
    from cps_planner.fast_campaign import run_campaign
    from cps_sim.world import load_world

    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--world', default=str(ROOT.parent / 'shared' / 'maps' /
                                           'willow_office.yaml'))
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--hit-depth', default='0,0.02', help='mapper hit_depth_m values, m')
    ap.add_argument('--noise-scale', default='exact',
                    help='comma list: exact, or factors on the configured total station noise')
    ap.add_argument('--see-through', default='off',
                    help="comma list of off/on: the mapper's see_through_frees")
    ap.add_argument('--max-scans', type=int, default=250)
    a = ap.parse_args(argv)
    modes = [m.strip() for m in a.see_through.split(',') if m.strip()]
    if not modes or any(m not in ('off', 'on') for m in modes):
        raise SystemExit(f'--see-through: {a.see_through!r} must be a list of off/on')
    world = load_world(a.world)
    out = []
    runs = [(ns, float(hd), st) for ns in a.noise_scale.split(',') if ns.strip()
            for hd in a.hit_depth.split(',') if hd.strip() for st in modes]
    for ns, hd, st in runs:
        params = {'mapper_node': {'hit_depth_m': hd, 'see_through_frees': st == 'on'},
                  'total_station_node': total_station_noise(ns)}
        r = run_campaign(world, seed=a.seed, max_scans=a.max_scans, params=params,
                         progress=None)
        row = {'world': Path(a.world).stem, 'seed': a.seed, 'noise_scale': ns.strip(),
               'hit_depth_m': hd, 'see_through_frees': st == 'on', 'phase': r.phase,
               'scans': r.scans,
               'coverage': round(r.coverage, 4),
               'final_parent_error_mm': round(r.final_parent_error_m * 1e3, 2),
               'predicted_sigma_mm': round(r.predicted_sigma_m * 1e3, 2),
               'wall_s': round(r.wall_s, 1), 'reason': r.reason[:160]}
        row.update(breakdown(world, r.grid))
        out.append(row)
        print(f"noise {ns.strip()}, hit_depth {hd:.3f} m, see-through {st}: {r.phase}, "
              f"{r.scans} scans, coverage {r.coverage:.3f}, final error "
              f"{row['final_parent_error_mm']:.2f} mm (sigma "
              f"{row['predicted_sigma_mm']:.1f} mm); unobserved "
              f"{row['unobserved_cells']} of {row['reachable_cells']} reachable cells, "
              f"{row['unobserved_behind_narrow']} behind passages < 0.35 m; coverage "
              f"elsewhere {row['coverage_elsewhere']:.3f} ({r.reason[:100]})", flush=True)
    print(json.dumps(out))


if __name__ == '__main__':
    main()
