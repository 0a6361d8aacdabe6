"""report.png of a campaign: the final map, numbered scan stations, the parent's and children's
trajectories (truth solid, estimates dashed), as the paper's Fig. 9 / Fig. 12(c)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def draw_grid(ax, grid, image: np.ndarray, **imshow_kw):
    """imshow of `image` ((h, w) or (h, w, 4), row 0 at the grid's origin) where the grid's
    cells lie in the world frame: its extent in the grid's own frame, turned by
    `origin_yaw` about the origin (a map_server origin [x, y, yaw] with yaw != 0 otherwise
    comes out axis-aligned over the rotated map's bounding box). Returns the AxesImage."""
    from matplotlib.transforms import Affine2D

    ox, oy = grid.origin_x, grid.origin_y
    ext = [ox, ox + grid.width * grid.resolution, oy, oy + grid.height * grid.resolution]
    im = ax.imshow(image, origin='lower', extent=ext, interpolation='nearest', **imshow_kw)
    if grid.origin_yaw != 0.0:
        im.set_transform(Affine2D().rotate_around(ox, oy, grid.origin_yaw) + ax.transData)
    return im


def write_report(out: Path, world, metrics: dict, grid=None) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cps_sim.map_io import read_map_server

    out = Path(out)
    if grid is None and (out / 'map.yaml').exists():
        grid = read_map_server(out / 'map.yaml')
    truth = world.grid
    x0, y0, x1, y1 = truth.bounds_xy()
    fig, ax = plt.subplots(figsize=(12, 10 * (y1 - y0) / max(x1 - x0, 1e-9) + 1.0))
    draw_grid(ax, truth, np.where(truth.data >= 65, 0.55, 1.0), cmap='gray', vmin=0, vmax=1)
    if grid is not None:
        rgba = np.zeros(grid.data.shape + (4,))
        rgba[grid.data == 0] = (0.55, 0.8, 1.0, 0.55)      # observed free
        rgba[grid.data >= 65] = (0.8, 0.1, 0.1, 0.9)       # observed occupied
        draw_grid(ax, grid, rgba)
    tracks = metrics.get('tracks', {})
    colours = ['tab:green', 'tab:orange', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:olive']
    names = sorted({k.split('/')[-2] for k in tracks})
    for k, name in enumerate(sorted(names, key=lambda n: (n != 'parent', n))):
        c = 'tab:blue' if name == 'parent' else colours[k % len(colours)]
        t = np.asarray(tracks.get(f'/sim/{name}/true_pose', []))
        if t.size:
            ax.plot(t[:, 0], t[:, 1], '-', color=c, lw=1.6 if name == 'parent' else 0.9,
                    label=f'{name} (truth)')
        e = np.asarray(tracks.get(f'/{name}/pose', []))
        if e.size and name == 'parent':
            ax.plot(e[:, 0], e[:, 1], '--', color='k', lw=0.7, label='parent (estimate)')
    st = np.asarray(metrics.get('stations', []), dtype=float)
    if st.size:
        ax.plot(st[:, 1], st[:, 2], 'o', ms=7, mfc='yellow', mec='k', label='scan stations')
        for n, x, y in st:
            ax.annotate(str(int(n)), (x, y), xytext=(4, 4), textcoords='offset points',
                        fontsize=9, weight='bold')
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title(f"{world.name}: {metrics.get('scans', 0)} scans, coverage "
                 f"{metrics.get('coverage', 0):.3f}, parent {metrics.get('parent_travel_m', 0):.0f}"
                 f" m, error {metrics.get('final_parent_error_m', float('nan')) * 1e3:.1f} mm")
    # outside the map, on the right: inside it hid the stations and tracks in its corner
    ax.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.8)
    ax.set_aspect('equal')
    fig.tight_layout()
    path = out / 'report.png'
    fig.savefig(path, dpi=110, bbox_inches='tight')
    plt.close(fig)
    return path
