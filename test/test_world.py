"""Ground-truth worlds: the default campus, map_server worlds, meshes against grids, errors."""
import itertools
import math
from pathlib import Path
import pickle

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage
import yaml

from cps_msgs_py.grid import GridMap
from cps_planner.core.maps import analyze, MapParams
from cps_sim.map_io import write_map_server
from cps_sim.world import load_world, World, world_from_grid, WorldFileError

ROOT = Path(__file__).resolve().parents[1]
CAMPUS = ROOT / 'worlds' / 'default_campus.yaml'
MAPS = Path(__file__).resolve().parents[2] / 'shared' / 'maps'
EIGHT = np.ones((3, 3), dtype=bool)


@pytest.fixture(scope='module')
def campus() -> World:
    return load_world(CAMPUS)


@pytest.fixture(scope='module')
def house() -> World:
    if not MAPS.is_dir():
        pytest.skip(f'{MAPS} not present')
    return load_world(MAPS / 'small_house.yaml')


def cast(scene, origins, dirs):
    """Open3D ray cast straight on the scene: (t_hit, normals)."""
    o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
    d = np.broadcast_to(np.asarray(dirs, dtype=np.float32).reshape(-1, 3), o.shape)
    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], axis=1)))
    return ans['t_hit'].numpy(), ans['primitive_normals'].numpy()


def grid_first_hit(grid: GridMap, xy, direction, max_m: float, step_m: float = 0.002):
    """Distance along a 2D ray to the first sample that falls in an occupied cell."""
    t = np.arange(0.0, max_m, step_m)
    vals = grid.value_at(xy[0] + t * direction[0], xy[1] + t * direction[1], outside=100)
    k = np.nonzero(vals == 100)[0]
    return float(t[k[0]]) if k.size else math.inf


# -- the default campus ---------------------------------------------------------------------
def test_campus_grid(campus):
    g = campus.grid
    assert campus.name == 'default_campus' and campus.kind == 'polygons'
    assert g.shape == (600, 800) and g.resolution == 0.1
    assert (g.origin_x, g.origin_y, g.origin_yaw) == (0.0, 0.0, 0.0)
    assert set(np.unique(g.data)) == {0, 100}
    assert g.bounds_xy() == pytest.approx((0.0, 0.0, 80.0, 60.0))
    # the fence: the outer two rings of cells are occupied, the third is free nearly everywhere
    assert (g.data[:2] == 100).all() and (g.data[:, -2:] == 100).all()
    assert (g.data[2, 100:700] == 0).mean() > 0.9
    # the lab box [60, 74] x [40, 52] has cell-aligned edges: exactly 140 x 120 cells
    assert (g.data[400:520, 600:740] == 100).all()
    assert (g.data[399, 600:740] == 0).all() and (g.data[520, 600:740] == 0).all()
    assert (g.data[400:520, 599] == 0).all() and (g.data[400:520, 740] == 0).all()
    # start in the open
    assert g.value_at(*campus.start_xy)[()] == 0
    ana = analyze(g, MapParams(robot_radius_m=0.3))
    i, j = g.world_to_cell(*campus.start_xy)
    assert ana.clearance_m[j, i] > 3.0


def test_campus_free_space_is_one_region(campus):
    g = campus.grid
    r = 0.3
    ana = analyze(g, MapParams(robot_radius_m=r))
    _, n = ndimage.label(ana.traversable, structure=EIGHT)
    assert n == 1
    reach = campus.free_reachable(campus.start_xy, r)
    np.testing.assert_array_equal(reach, ana.traversable)
    # no free pocket is out of reach: every free cell is within reach of the robot's body,
    # allowing for the corner cells a disc cannot touch (r * sqrt(2) + one cell)
    dist = ndimage.distance_transform_edt(~reach) * g.resolution
    assert dist[g.data == 0].max() <= r * math.sqrt(2) + g.resolution
    body = campus.free_reachable(campus.start_xy, r, include_footprint=True)
    assert body.sum() > reach.sum() and not (body & (g.data != 0)).any()


def test_campus_layout(campus):
    obs = campus.obstacles
    kinds = [o.kind for o in obs]
    assert kinds.count('fence') == 1
    assert kinds.count('polygon') >= 2 and kinds.count('circle') >= 3 and kinds.count('box') >= 4
    buildings = [o for o in obs if o.kind != 'fence' and o.polygon.area > 20.0]
    assert len(buildings) >= 6
    assert all(3.0 <= o.height_m <= 15.0 for o in buildings)
    assert len({round(o.height_m, 1) for o in buildings}) >= 4
    # the U-shape really is open: its convex hull holds free space the robot can reach
    block = next(o for o in obs if o.name == 'courtyard_block')
    assert block.polygon.convex_hull.area - block.polygon.area > 100.0
    # passages >= 2 m: any two obstacles are apart by >= 2 m (or overlap as one)
    for a, b in itertools.combinations(obs, 2):
        d = a.polygon.distance(b.polygon)
        assert d == 0.0 or d >= 2.0, (a.name, b.name, d)


def test_campus_mesh_ray_hits_known_walls(campus):
    scene = campus.scene()
    assert campus.scene() is scene                       # cached
    assert campus.triangle_count < 5000
    origins = [[30.0, 40.0, 1.0],     # west of the courtyard block's west wall (x = 32)
               [16.0, 30.0, 1.0],     # north of the round tower (top at y = 22.5)
               [10.0, 30.0, 10.0],    # south of the L hall (y = 36, 12 m tall), below roof
               [10.0, 30.0, 13.0],    # above the L hall and the 2 m fence: no hit
               [67.0, 46.0, 20.0],    # above the lab roof (15 m)
               [30.0, 30.0, 1.0],     # down to the ground
               [40.0, 30.0, 1.0]]     # east, through the gap, to the fence at x = 79.8
    dirs = [[1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 1, 0], [0, 0, -1], [0, 0, -1], [1, 0, 0]]
    t, normals = cast(scene, origins, np.asarray(dirs, dtype=float))
    expected = [2.0, 7.5, 6.0, math.inf, 5.0, 1.0, 39.8]
    np.testing.assert_allclose(t, expected, atol=0.01)
    # faces point out of the solids, against the rays
    hit = np.isfinite(t)
    assert (np.einsum('ij,ij->i', normals[hit], np.asarray(dirs, dtype=float)[hit]) < -0.99).all()
    np.testing.assert_allclose(campus.ray_distances(origins, dirs), expected, atol=0.01)


def test_world_pickles(campus):
    back = pickle.loads(pickle.dumps(campus))
    assert back.triangle_count == campus.triangle_count and back.start_xy == campus.start_xy
    np.testing.assert_array_equal(back.grid.data, campus.grid.data)
    ray = [[30.0, 40.0, 1.0]], [[1.0, 0.0, 0.0]]
    assert back.ray_distances(*ray) == pytest.approx(campus.ray_distances(*ray))


def test_campus_mesh_matches_grid_horizontally(campus):
    # 72 horizontal rays at 1.0 m from the start: the mesh's hit is where the grid's occupied
    # cells start. The grid's staircase lies within half a cell diagonal of the true outline,
    # so along a ray that meets a face at incidence cos = |n . d| the two differ by up to
    # 0.07 m / cos: allow one cell / cos (capped for grazing rays)
    x, y = campus.start_xy
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    t, normals = cast(campus.scene(), np.tile([x, y, 1.0], (72, 1)), dirs)
    g_hit = np.array([grid_first_hit(campus.grid, (x, y), d, 100.0, 0.01) for d in dirs])
    cos = np.abs(np.einsum('ij,ij->i', normals, dirs))
    tol = campus.grid.resolution / np.maximum(cos, 0.2)
    assert np.isfinite(t).all()
    assert (np.abs(t - g_hit) <= tol).all(), np.abs(t - g_hit) - tol
    assert np.median(np.abs(t - g_hit)) < 0.05


# -- map_server worlds ----------------------------------------------------------------------
def test_house_horizontal_rays_match_grid(house):
    g = house.grid
    assert house.kind == 'grid' and house.name == 'small_house'
    assert g.shape == (200, 206)
    assert house.default_height_m == 3.0
    x, y = house.start_xy
    assert g.value_at(x, y)[()] == 0
    ang = np.linspace(0, 2 * np.pi, 90, endpoint=False) + 0.013
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    t, normals = cast(house.scene(), np.tile([x, y, 1.0], (90, 1)), dirs)
    g_hit = np.array([grid_first_hit(g, (x, y), d, 30.0) for d in dirs])
    assert np.isfinite(t).all()
    np.testing.assert_allclose(t, g_hit, atol=g.resolution)
    assert np.abs(t - g_hit).max() < 0.01                  # in fact to the sample step
    assert (np.einsum('ij,ij->i', normals, dirs) < 0).all()


def test_house_roofs_and_ground(house):
    g = house.grid
    occ_j, occ_i = np.nonzero(g.data == 100)
    free_j, free_i = np.nonzero(g.data == 0)
    rng = np.random.default_rng(3)
    k = rng.choice(occ_i.size, 200)
    m = rng.choice(free_i.size, 200)
    xo, yo = g.cell_to_world(occ_i[k], occ_j[k])
    xf, yf = g.cell_to_world(free_i[m], free_j[m])
    pts = np.concatenate([np.stack([xo, yo], 1), np.stack([xf, yf], 1)])
    origins = np.concatenate([pts, np.full((400, 1), 10.0)], axis=1)
    t, _ = cast(house.scene(), origins, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(t[:200], 7.0, atol=1e-4)     # roofs at 3.0 m
    np.testing.assert_allclose(t[200:], 10.0, atol=1e-4)    # ground at 0
    assert house.triangle_count < 20000


def test_shared_maps_load_as_worlds():
    if not MAPS.is_dir():
        pytest.skip(f'{MAPS} not present')
    for path in sorted(MAPS.glob('*.yaml')):
        w = load_world(path)
        assert w.kind == 'grid' and w.grid.resolution == pytest.approx(0.1)
        assert w.grid.value_at(*w.start_xy)[()] == 0
        assert w.free_reachable(w.start_xy, 0.3).sum() > 1000
        assert 0 < w.triangle_count < 200000


def test_map_server_world_extra_keys_and_yaw(tmp_path):
    data = np.zeros((20, 30), dtype=np.int8)
    data[:, 20] = 100                                  # a wall along column 20
    data[5, 5] = -1                                    # an unknown speck in free space
    data[5, 19] = -1                                   # unknown next to the wall
    g = GridMap(data=data, resolution=0.1, origin_x=1.0, origin_y=-2.0,
                origin_yaw=math.pi / 2)
    path = write_map_server(g, tmp_path / 'rot.yaml')
    with open(path, 'a') as f:
        f.write('start: [0.5, -1.0]\ndefault_height_m: 4.5\n')
    w = load_world(path)
    assert w.start_xy == (0.5, -1.0) and w.default_height_m == 4.5
    assert w.grid.data[5, 5] == 0 and w.grid.data[5, 19] == 100    # floor; part of the wall
    assert w.grid.meta['unknown_pocket_cells'] == 1 and set(np.unique(w.grid.data)) == {0, 100}
    # the grid's +u axis is world +y: the wall at u = 20 cells is at y = -2.0 + 2.0 = 0.0
    t, _ = cast(w.scene(), [[0.5, -1.0, 1.0]], [0.0, 1.0, 0.0])
    assert t[0] == pytest.approx(1.0, abs=1e-4)
    t, _ = cast(w.scene(), [[0.5, 0.8, 10.0]], [0.0, 0.0, -1.0])     # u = 28: ground
    assert t[0] == pytest.approx(10.0, abs=1e-4)
    t, _ = cast(w.scene(), [[0.5, 0.05, 10.0]], [0.0, 0.0, -1.0])    # u = 20.5: the wall
    assert t[0] == pytest.approx(10.0 - 4.5, abs=1e-4)
    assert load_world(path, default_height_m=2.0).default_height_m == 2.0


def test_world_from_grid_merged_faces():
    data = np.zeros((10, 40), dtype=np.int8)
    data[3:6, 2:38] = 100                              # one 36 x 3 block
    w = world_from_grid(GridMap(data=data, resolution=0.1), close_border=False)
    # walls: 2 short sides (3 cells) + 2 long sides (36 cells -> 3 pieces of <= 16);
    # roof: 3 rows x 3 pieces; ground: 1 quad -> (2 + 6 + 9 + 1) quads
    assert w.triangle_count == 2 * (2 + 6 + 9 + 1)
    assert w.free_reachable((0.5, 0.1), 0.0).sum() == 400 - 108


def test_unknown_pockets_in_free_space_are_floor(tmp_path):
    """A SLAM map's unknown specks inside free space are floor, not pillars; unknown next to
    a wall or on the edge, and pockets larger than `unknown_pocket_m2`, stay occupied."""
    data = np.zeros((40, 60), dtype=np.int8)
    data[[0, -1], :] = 100
    data[:, [0, -1]] = 100
    data[10, 10] = -1                                  # 1 cell
    data[20:24, 20:25] = -1                            # 20 cells = 0.2 m^2
    data[10:16, 40:46] = -1                            # 36 cells = 0.36 m^2: too large
    data[30, 30] = 100
    data[30, 31] = -1                                  # next to an occupied cell
    data[0, 50] = -1                                   # on the edge
    path = write_map_server(GridMap(data=data, resolution=0.1), tmp_path / 'specks.yaml')
    w = load_world(path)
    t = w.grid.data
    assert t[10, 10] == 0 and (t[20:24, 20:25] == 0).all()
    assert (t[10:16, 40:46] == 100).all() and t[30, 31] == 100 and t[0, 50] == 100
    assert w.grid.meta['unknown_pocket_cells'] == 21
    with open(path, 'a') as f:
        f.write('unknown_pocket_m2: 0.0\n')
    assert load_world(path).grid.data[10, 10] == 100
    with open(path, 'a') as f:
        f.write('unknown_pocket_m2: -1\n')
    with pytest.raises(WorldFileError, match='unknown_pocket_m2'):
        load_world(path)


def test_open_map_is_closed_at_its_edge(tmp_path):
    """Free cells on the image's edge (an open map) become occupied: the world ends there
    (a ray from inside meets the edge cells' face) and the start is not put on the edge."""
    data = np.zeros((20, 30), dtype=np.int8)
    data[8:12, 12:18] = 100                            # one box in an open field
    path = write_map_server(GridMap(data=data, resolution=0.1, origin_x=-1.0,
                                    origin_y=2.0), tmp_path / 'open.yaml')
    w = load_world(path)
    assert w.grid.shape == (20, 30) and w.grid.origin_x == -1.0
    assert w.grid.meta['closed_border_cells'] == 2 * (20 + 30) - 4
    assert (w.grid.data[[0, -1], :] == 100).all() and (w.grid.data[:, [0, -1]] == 100).all()
    assert (w.grid.data[1:-1, 1:-1] == data[1:-1, 1:-1]).all()
    # from (x, y) = (-1.0 + 0.5, 2.0 + 0.5) towards -x: the edge column's face at x = -0.9
    t, _ = cast(w.scene(), [[-0.5, 2.5, 1.0]], [-1.0, 0.0, 0.0])
    assert t[0] == pytest.approx(0.4, abs=1e-4)
    i, j = w.grid.world_to_cell(*w.start_xy)
    assert 3 <= i <= 26 and 3 <= j <= 16
    closed = write_map_server(w.grid, tmp_path / 'closed.yaml')
    assert load_world(closed).grid.meta['closed_border_cells'] == 0


# -- errors ---------------------------------------------------------------------------------
BASE = {'resolution': 0.1, 'bounds': [0.0, 0.0, 10.0, 8.0],
        'obstacles': [{'box': [5.0, 4.0, 2.0, 2.0, 0.0], 'height_m': 3.0}]}


def _write(tmp_path, doc):
    path = tmp_path / 'w.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


def test_small_polygon_world(tmp_path):
    doc = dict(BASE, obstacles=[
        {'name': 'ring', 'polygon': [[1, 1], [4, 1], [4, 4], [1, 4]],
         'holes': [[[2, 2], [3, 2], [3, 3], [2, 3]]]},
        {'circle': [7.0, 6.0, 0.5], 'height_m': 1.0}], default_height_m=2.5)
    w = load_world(_write(tmp_path, doc))
    assert w.name == 'w' and w.start_xy is None and w.grid.shape == (80, 100)
    assert w.obstacles[0].height_m == 2.5 and w.grid.value_at(2.5, 2.5)[()] == 0
    assert w.grid.value_at(1.5, 2.5)[()] == 100
    # from inside the hole, the hole's wall at x = 3 faces the ray
    t, n = cast(w.scene(), [[2.5, 2.5, 1.0]], [1.0, 0.0, 0.0])
    assert t[0] == pytest.approx(0.5, abs=1e-5) and n[0, 0] == pytest.approx(-1.0)
    # above the 1 m circle
    t, _ = cast(w.scene(), [[7.01, 6.02, 5.0]], [0.0, 0.0, -1.0])
    assert t[0] == pytest.approx(4.0, abs=1e-5)


@pytest.mark.parametrize('change, key', [
    ({'resolution': None}, 'resolution'),
    ({'bounds': None}, 'bounds'),
    ({'resolution': 0.0}, 'resolution'),
    ({'bounds': [0.0, 0.0, 10.0]}, 'bounds'),
    ({'bounds': [10.0, 0.0, 0.0, 8.0]}, 'bounds'),
    ({'bounds': [0.0, 0.0, 10.05, 8.0]}, 'bounds'),
    ({'colour': 'red'}, 'colour'),
    ({'fence': 'yes'}, 'fence'),
    ({'fence': True, 'fence_thickness_m': 0.04}, 'fence_thickness_m'),
    ({'default_height_m': -1.0}, 'default_height_m'),
    ({'start': [5.0, 4.0]}, 'start'),
    ({'start': [50.0, 4.0]}, 'start'),
    ({'start': [1.0]}, 'start'),
    ({'obstacles': [{'box': [5, 4, 2, 2, 0], 'circle': [1, 1, 1]}]}, 'obstacles[0]'),
    ({'obstacles': [{'height_m': 2.0}]}, 'obstacles[0]'),
    ({'obstacles': [{'box': [5, 4, 2, 2]}]}, 'obstacles[0].box'),
    ({'obstacles': [{'box': [5, 4, 0, 2, 0]}]}, 'obstacles[0].box'),
    ({'obstacles': [{'circle': [5, 4, -1]}]}, 'obstacles[0].circle'),
    ({'obstacles': [{'polygon': [[0, 0], [1, 1]]}]}, 'obstacles[0].polygon'),
    ({'obstacles': [{'polygon': [[1, 1], [3, 3], [3, 1], [1, 3]]}]}, 'obstacles[0].polygon'),
    ({'obstacles': [{'circle': [5, 4, 1], 'height_m': 0}]}, 'obstacles[0].height_m'),
    ({'obstacles': [{'circle': [5, 4, 1], 'holes': []}]}, 'obstacles[0].holes'),
    ({'obstacles': [{'circle': [5, 4, 1], 'colour': 1}]}, 'obstacles[0].colour'),
    ({'obstacles': [{'circle': [9.5, 4, 1]}]}, 'obstacles[0]'),
    ({'obstacles': [{'box': [5, 4, 2, 0.02, 0]}]}, 'obstacles[0]'),
])
def test_world_errors_name_the_key(tmp_path, change, key):
    doc = {k: v for k, v in dict(BASE, **change).items() if v is not None}
    with pytest.raises(WorldFileError) as err:
        load_world(_write(tmp_path, doc))
    assert err.value.key == key
    assert repr(key) in str(err.value)


def test_unrecognised_file_and_stuck_start(tmp_path, campus):
    with pytest.raises(WorldFileError, match="'world'"):
        load_world(_write(tmp_path, {'foo': 1}))
    with pytest.raises(WorldFileError, match="'path'"):
        load_world(tmp_path / 'absent.yaml')
    with pytest.raises(WorldFileError, match="'start_xy'"):
        campus.free_reachable((67.0, 46.0), 0.3)            # inside the lab
    with pytest.raises(WorldFileError, match="'robot_radius_m'"):
        campus.free_reachable(campus.start_xy, -0.1)
