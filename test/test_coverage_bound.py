"""bench/coverage_bound.py's two measures on hand-made grids: `seeable` (2D line of sight from
any of a set of origins, within range) and `wide_fraction` (cells a wider robot still
reaches). Loaded by path, as the bench is a script."""
import importlib.util
from pathlib import Path
import sys

import numpy as np

from cps_msgs_py.grid import GridMap
from cps_sim.world import world_from_grid

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    name = 'bench_coverage_bound'
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / 'bench' / 'coverage_bound.py')
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def test_seeable_stops_at_walls_and_range():
    cb = _bench()
    blocked = np.zeros((40, 60), bool)
    blocked[:, 30] = True                       # a wall at column 30, no gap
    blocked[18:22, 30] = False                  # ... but a door in rows 18-21
    targets = np.array([[10, 20],               # open side, near the origin
                        [50, 20],               # through the door, in line
                        [40, 5]])               # behind the wall, not through the door
    origin = np.array([[5, 20]])
    seen = cb.seeable(blocked, origin, targets, range_cells=48.0)
    assert seen.tolist() == [True, True, False]
    # out of range: nothing beyond range_cells
    assert cb.seeable(blocked, origin, targets, range_cells=4.0).tolist() == [False] * 3
    # a second origin on the far side sees the cell behind the wall
    both = cb.seeable(blocked, np.array([[5, 20], [45, 5]]), targets, range_cells=48.0)
    assert both.tolist() == [True, True, True]
    assert not cb.seeable(blocked, np.zeros((0, 2), int), targets, 30.0).any()


def test_wide_fraction_counts_what_a_wider_robot_reaches():
    cb = _bench()
    # two rooms joined by a 0.7 m door
    data = np.full((60, 110), 100, np.int8)
    data[5:55, 5:50] = 0
    data[5:55, 60:105] = 0
    data[26:33, 50:60] = 0                      # the door, 7 cells = 0.7 m
    grid = GridMap(data, 0.1, 0.0, 0.0)
    world = world_from_grid(grid, start_xy=(2.0, 3.0))
    reach = world.free_reachable(world.start_xy, robot_radius_m=0.3)
    assert reach[30, 80]                        # the 0.3 m robot reaches the far room
    # the door's centre cells clear 0.35 m (4 cells to the jambs' centres, less half a
    # cell): a robot 0.02 m wider passes, one 0.10 m wider reaches only its own room
    assert cb.wide_fraction(world, reach, 0.3, 0.02) == 1.0
    f = cb.wide_fraction(world, reach, 0.3, 0.10)
    assert 0.35 < f < 0.65
