"""report.png drawing: grids with a turned origin (map_server `origin: [x, y, yaw]`) are drawn
where their cells are in the world frame."""
import json
import math

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cps_msgs_py.grid import GridMap  # noqa: E402
from cps_planner.report import draw_grid, write_report  # noqa: E402
from cps_sim.world import world_from_grid  # noqa: E402


def block_grid(yaw: float) -> GridMap:
    data = np.zeros((20, 40), np.int8)
    data[5:10, 5:10] = 100                     # one occupied block, cells i, j in 5..9
    return GridMap(data=data, resolution=0.1, origin_x=1.0, origin_y=2.0, origin_yaw=yaw)


def pixel_at(fig, ax, xy) -> np.ndarray:
    """RGB (0..255) of the rendered figure at world point xy."""
    fig.canvas.draw()
    buf = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    px, py = ax.transData.transform(np.asarray(xy, float))
    return buf[int(round(buf.shape[0] - py)), int(round(px))].astype(int)


@pytest.mark.parametrize('yaw', [0.0, 0.6, -math.pi / 2])
def test_grid_cells_are_drawn_where_they_are(yaw):
    g = block_grid(yaw)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    draw_grid(ax, g, np.where(g.data >= 65, 0.0, 1.0), cmap='gray', vmin=0, vmax=1)
    x0, y0, x1, y1 = g.bounds_xy()
    ax.set_xlim(x0 - 0.5, x1 + 0.5)
    ax.set_ylim(y0 - 0.5, y1 + 0.5)
    ax.set_aspect('equal')
    occ = g.cell_to_world(7, 7)                # the block's centre cell
    free = g.cell_to_world(30, 15)
    assert pixel_at(fig, ax, occ).max() < 40, 'occupied cell not drawn dark'
    assert pixel_at(fig, ax, free).min() > 215, 'free cell not drawn white'
    # the point the block's centre would be at with the yaw ignored is a free cell (or off
    # the grid) for a turned grid: it must not be dark
    if yaw != 0.0:
        naive = (g.origin_x + 7.5 * g.resolution, g.origin_y + 7.5 * g.resolution)
        assert pixel_at(fig, ax, naive).min() > 215
    plt.close(fig)


def test_report_of_a_turned_world(tmp_path):
    g = block_grid(0.6)
    world = world_from_grid(g, name='turned', start_xy=g.cell_to_world(30, 10))
    metrics = {'scans': 1, 'coverage': 0.5, 'parent_travel_m': 0.0,
               'final_parent_error_m': 0.0, 'stations': [[1, *world.start_xy]],
               'tracks': {'/sim/parent/true_pose': [list(world.start_xy)] * 2}}
    (tmp_path / 'metrics.json').write_text(json.dumps(metrics))
    path = write_report(tmp_path, world, metrics, grid=g)
    img = plt.imread(path)
    assert img.shape[0] > 100 and img.shape[1] > 100
