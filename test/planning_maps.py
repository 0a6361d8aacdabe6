"""Hand-made ground-truth maps for the planning tests, plus partial-knowledge helpers.

Every map is a truth `GridMap` at 0.1 m/cell with origin (0, 0), values 0 (free) / 100
(occupied), no unknown cells, and an occupied outer ring of cells (the map is closed).
`grid.meta['start_xy']` holds a suggested start (metres, a traversable free cell centre).
A box (x0, y0, x1, y1) below means the cells whose centres lie in [x0, x1] x [y0, y1] metres.

These functions are shared with the child-planning tests: keep their signatures stable.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cps_msgs_py.grid import GridMap
from cps_planner.core.raycast2d import rays_for_range, visibility_mask

RES_M = 0.1
SHARED_MAPS = Path(__file__).resolve().parents[2] / 'shared' / 'maps'


def _blank(width_m: float, height_m: float, value: int = 100) -> np.ndarray:
    return np.full((int(round(height_m / RES_M)), int(round(width_m / RES_M))), value,
                   dtype=np.int8)


def _box(data: np.ndarray, x0: float, y0: float, x1: float, y1: float, value: int) -> None:
    """Set the cells whose centres lie in [x0, x1] x [y0, y1] (metres) to `value`."""
    xs = (np.arange(data.shape[1]) + 0.5) * RES_M
    ys = (np.arange(data.shape[0]) + 0.5) * RES_M
    ci = (xs >= x0 - 1e-9) & (xs <= x1 + 1e-9)
    rj = (ys >= y0 - 1e-9) & (ys <= y1 + 1e-9)
    data[np.ix_(rj, ci)] = value


def _close(data: np.ndarray) -> np.ndarray:
    data[0, :] = data[-1, :] = 100
    data[:, 0] = data[:, -1] = 100
    return data


def _grid(data: np.ndarray, start_xy) -> GridMap:
    g = GridMap(data=_close(data), resolution=RES_M)
    g.meta['start_xy'] = (float(start_xy[0]), float(start_xy[1]))
    return g


def l_corridor() -> GridMap:
    """L-shaped corridor, 2 m wide, in a 30 m x 30 m grid (300 x 300 cells), rest occupied.

    Horizontal leg: box (2, 2, 26, 4); vertical leg: box (24, 2, 26, 28).
    Start (3, 3) at the west end; the far (north) end is at about (25, 27).
    Geodesic (3, 3) -> (25, 27) is about 21 + 24 = 45 m; the straight line is 32.6 m.
    """
    d = _blank(30.0, 30.0)
    _box(d, 2.0, 2.0, 26.0, 4.0, 0)
    _box(d, 24.0, 2.0, 26.0, 28.0, 0)
    return _grid(d, (3.0, 3.0))


def room_with_door() -> GridMap:
    """A 10 m x 10 m room with one 1.2 m door, inside a free 30 m x 20 m hall.

    Grid 30 m x 20 m (300 x 200 cells), all free inside the outer ring except the room's
    walls: a 0.2 m thick square ring whose interior is box (2, 5, 12, 15) and whose walls are
    x in [1.8, 2) and (12, 12.2], y in [4.8, 5) and (15, 15.2]. The door is a gap in the east
    wall at y in [9.4, 10.6] (centre (12.1, 10)). Start (7, 10), the room centre.
    Meta 'room_box' = (1.8, 4.8, 12.2, 15.2): the room with its walls.
    """
    d = _blank(30.0, 20.0, value=0)
    _box(d, 1.8, 4.8, 12.2, 15.2, 100)
    _box(d, 2.0, 5.0, 12.0, 15.0, 0)
    _box(d, 12.0, 9.4, 12.2, 10.6, 0)
    g = _grid(d, (7.0, 10.0))
    g.meta['room_box'] = (1.8, 4.8, 12.2, 15.2)
    g.meta['door_xy'] = (12.1, 10.0)
    return g


def open_field() -> GridMap:
    """An empty 50 m x 50 m field (500 x 500 cells): all free inside the occupied outer ring.

    Start (25, 25), the centre; a 20 m disc around it stays inside the field.
    """
    return _grid(_blank(50.0, 50.0, value=0), (25.0, 25.0))


def straight_corridor() -> GridMap:
    """A straight corridor 2 m wide and 40 m long: grid 42 m x 4 m (420 x 40 cells).

    Free box (1, 1, 41, 3), rest occupied. Start (2, 2) at the west end.
    """
    d = _blank(42.0, 4.0)
    _box(d, 1.0, 1.0, 41.0, 3.0, 0)
    return _grid(d, (2.0, 2.0))


def offices(door_m: float) -> GridMap:
    """A map nobody here drew: a 1.5 m corridor between two rows of three 4 m x 5 m rooms,
    each room with one door of `door_m` in the corridor wall; walls 0.1 m, on the 0.1 m
    cells; the team starts in the south-west room."""
    d = np.zeros((117, 121), np.int8)                   # 12.1 m x 11.7 m
    d[:, ::40] = 100                                    # outer and partition walls
    d[50, :] = d[66, :] = 100                           # the corridor's walls, y 5.0 / 6.6
    d[51:66, 1:120] = 0                                 # the corridor
    n = int(round(door_m / 0.1))
    for x0 in (15, 55, 95):
        d[50, x0:x0 + n] = d[66, x0:x0 + n] = 0          # a door into each room
    d[0, :] = d[-1, :] = 100
    return GridMap(data=d, resolution=0.1)


def reveal(truth: GridMap, xy, range_m: float = 20.0, known: GridMap | None = None) -> GridMap:
    """A partly revealed copy of `truth`: the cells a 2D scanner at `xy` (metres) sees within
    `range_m` carry their true value, the rest are -1. Seen = cells whose centre is within
    the free range of the nearest ray, plus the occupied cell each ray hits (dense rays: 0.25
    cell apart at full range; `raycast2d.visibility_mask` with `include_hit`). With `known`,
    the newly seen cells are written over a copy of `known` instead (a second scan added to
    a map)."""
    blocked = truth.data >= 65
    u, v = truth.world_to_cell_float(xy[0], xy[1])
    rc = range_m / truth.resolution
    seen = visibility_mask(blocked, (float(u), float(v)), rc, rays_for_range(rc, 0.25),
                           include_hit=True)
    base = np.full(truth.shape, -1, np.int8) if known is None else known.data.copy()
    base[seen] = truth.data[seen]
    return truth.copy(base)


def place_children(known: GridMap, start_xy, n: int = 2, lo_m: float = 1.5, hi_m: float = 3.0,
                   sep_m: float = 1.5, robot_radius_m: float = 0.3) -> np.ndarray:
    """(n, 2) child positions (m) next to a parent at `start_xy` on the map `known`:
    traversable cells reachable from the start at lo_m..hi_m from it, greedily by largest
    clearance, at least sep_m apart. ValueError when there is no room."""
    from cps_planner.core.maps import analyze, MapParams

    ana = analyze(known, MapParams(robot_radius_m=robot_radius_m), crop=True)
    i, j = ana.grid.world_to_cell(*start_xy)
    jj, ii = np.nonzero(ana.reachable_from(int(i), int(j)))
    x, y = ana.grid.cell_to_world(ii, jj)
    d = np.hypot(x - start_xy[0], y - start_xy[1])
    ring = np.flatnonzero((d >= lo_m) & (d <= hi_m))
    xy = np.stack([x[ring], y[ring]], axis=1)
    clear = ana.clearance_m[jj[ring], ii[ring]]
    out = []
    for k in np.argsort(-clear, kind='stable'):
        if all(np.hypot(*(xy[k] - q)) >= sep_m for q in out):
            out.append(xy[k])
        if len(out) == n:
            return np.array(out)
    raise ValueError(f'start_xy {tuple(start_xy)}: no room for {n} children within {hi_m} m')


def mask_outside(grid: GridMap, box) -> GridMap:
    """A copy of `grid` with every cell whose centre lies outside box (x0, y0, x1, y1) metres
    set to unknown (-1)."""
    x0, y0, x1, y1 = box
    xs, ys = grid.cell_to_world(np.arange(grid.width), np.arange(grid.height))
    ci = (xs >= x0 - 1e-9) & (xs <= x1 + 1e-9)
    rj = (ys >= y0 - 1e-9) & (ys <= y1 + 1e-9)
    d = np.full(grid.shape, -1, np.int8)
    d[np.ix_(rj, ci)] = grid.data[np.ix_(rj, ci)]
    return grid.copy(d)


def shared_map_paths() -> list[Path]:
    """The YAML files of the six shared test maps (empty if the folder is absent)."""
    return sorted(SHARED_MAPS.glob('*.yaml')) if SHARED_MAPS.is_dir() else []


def load_map(yaml_path) -> GridMap:
    """A nav2 map_server map (trinary, negate 0) as a truth GridMap (0 free / 100 occupied).

    The image is flipped vertically (its first row is the map's top, +y)."""
    import yaml
    from PIL import Image

    yaml_path = Path(yaml_path)
    meta = yaml.safe_load(yaml_path.read_text())
    img = np.asarray(Image.open(yaml_path.parent / meta['image']), dtype=float) / 255.0
    occ = 1.0 - img  # negate 0: dark is occupied
    d = np.full(img.shape, -1, np.int8)
    d[occ >= meta.get('occupied_thresh', 0.65)] = 100
    d[occ <= meta.get('free_thresh', 0.25)] = 0
    ox, oy = meta['origin'][0], meta['origin'][1]
    g = GridMap(data=np.ascontiguousarray(d[::-1]), resolution=float(meta['resolution']),
                origin_x=float(ox), origin_y=float(oy))
    g.meta['name'] = yaml_path.stem
    return g


# A small polygon world (36 m x 24 m): the campaign tests' yard.
SMALL_WORLD = """\
name: test_yard
resolution: 0.1
bounds: [0.0, 0.0, 36.0, 24.0]
default_height_m: 4.0
fence: true
start: [6.0, 12.0]
obstacles:
  - polygon: [[12, 4], [20, 4], [20, 10], [12, 10]]
    height_m: 6.0
  - polygon: [[14, 15], [24, 15], [24, 20], [14, 20]]
    height_m: 5.0
  - circle: [29.0, 9.0, 1.5]
    height_m: 8.0
"""


def check_child_plan(analysis, plan, vis, min_sep_m: float = 1.0, min_line_angle_rad=None):
    """Every child target is an AND cell, seen exactly from both stations, within the total
    station's range of both, at least `min_sep_m` apart (and, when given, with a pair of them
    spread by at least `min_line_angle_rad` seen from both stations; with two children, that
    pair). Shared by the child-planning tests."""
    import math

    from cps_planner.core.visibility import sight_map

    assert plan.valid, plan.reason
    tg = plan.targets_xy
    i, j = analysis.grid.world_to_cell(tg[:, 0], tg[:, 1])
    assert plan.and_region.mask[j, i].all()
    sp = sight_map(analysis, vis)
    assert sp.line_of_sight(tg, plan.parent_xy).all()
    assert sp.line_of_sight(tg, plan.target_xy).all()
    for st in (plan.parent_xy, plan.target_xy):
        d = np.hypot(*(tg - st).T)
        assert (d >= vis.min_range_m).all() and (d <= vis.max_range_m).all()
    n = tg.shape[0]
    dd = np.hypot(*(tg[:, None] - tg[None]).transpose(2, 0, 1))
    assert (dd[np.triu_indices(n, 1)] >= min_sep_m - 1e-9).all()
    if min_line_angle_rad is not None:
        assert math.degrees(plan.spread_line_angle_rad) >= \
            math.degrees(min_line_angle_rad) - 1e-6
