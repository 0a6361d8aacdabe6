"""Tests of the scan-fusion mapper core on scans ray cast (Open3D) in a small box room."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from cps_planner.core.mapper import _read_scan_pcd, _VoxelTable, Mapper, MapperError, MapperParams
from cps_planner.core.raycast2d import visibility_mask

# room interior [X0, X1] x [Y0, Y1], walls WALL_T thick outside it, WALL_H high; the faces sit
# off the cell edges so that no surface lies on a cell boundary
X0, X1, Y0, Y1 = 2.03, 10.03, 2.03, 8.03
WALL_T, WALL_H = 0.1, 3.0
PILLAR = (7.03, 4.53, 0.4, 0.4)          # x0, y0, sx, sy; 3 m high
RES = 0.1
LASER_H = 1.0
SCAN_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4')])


def _box(x0, y0, z0, sx, sy, sz):
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate((x0, y0, z0))
    return m


def _room_boxes(extra=()):
    t = WALL_T
    boxes = [
        (-4.0, -4.0, -0.05, 20.0, 16.0, 0.05),                        # ground, top at z = 0
        (X0 - t, Y0 - t, 0.0, t, Y1 - Y0 + 2 * t, WALL_H),            # left
        (X1, Y0 - t, 0.0, t, Y1 - Y0 + 2 * t, WALL_H),                # right
        (X0, Y0 - t, 0.0, X1 - X0, t, WALL_H),                        # bottom
        (X0, Y1, 0.0, X1 - X0, t, WALL_H),                            # top
        (PILLAR[0], PILLAR[1], 0.0, PILLAR[2], PILLAR[3], WALL_H),
    ]
    return boxes + list(extra)


def _scene(extra=()):
    scene = o3d.t.geometry.RaycastingScene()
    for b in _room_boxes(extra):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(_box(*b)))
    return scene


_DIRS = {}


def _dirs(n_az, n_el):
    if (n_az, n_el) not in _DIRS:
        az = np.arange(n_az) * (2 * np.pi / n_az)
        el = np.radians(np.linspace(-30.0, 30.0, n_el))[:, None]
        d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                         np.sin(el)), axis=-1).reshape(-1, 3)
        _DIRS[n_az, n_el] = d
    return _DIRS[n_az, n_el]


def scan(scene, x, y, yaw, n_az=3600, n_el=64, max_range=20.0, noise_m=0.0, seed=0):
    """A structured scan (laser frame, levelled, yaw about z) from the laser at (x, y, 1 m)."""
    d_l = _dirs(n_az, n_el)
    c, s = math.cos(yaw), math.sin(yaw)
    d_m = np.stack([c * d_l[:, 0] - s * d_l[:, 1], s * d_l[:, 0] + c * d_l[:, 1], d_l[:, 2]],
                   axis=1)
    rays = np.concatenate([np.tile([x, y, LASER_H], (d_m.shape[0], 1)), d_m], axis=1)
    t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))['t_hit'].numpy()
    t = t.astype(float)
    if noise_m:
        t = t + np.random.default_rng(seed).normal(0.0, noise_m, t.shape)
    ok = t <= max_range
    out = np.zeros(int(ok.sum()), SCAN_DTYPE)
    p = d_l[ok] * t[ok, None]
    out['x'], out['y'], out['z'] = p[:, 0], p[:, 1], p[:, 2]
    out['intensity'] = 1.0 - t[ok] / max_range
    return out


def to_map(pts, pose):
    x, y, z, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    px, py, pz = (pts[k].astype(float) for k in 'xyz')
    return np.stack([x + c * px - s * py, y + s * px + c * py, z + pz], axis=1)


def params(**kw):
    base = dict(origin_x=0.0, origin_y=0.0, width=120, height=100, resolution=RES)
    base.update(kw)
    return MapperParams(**base)


def truth_masks(p: MapperParams):
    """Wall cells (centre inside one of the four walls, one cell thick), inside-room cells (the
    whole cell inside the interior and off the pillar) and far-outside cells (> 1 cell beyond
    the walls)."""
    i = np.arange(p.width)
    j = np.arange(p.height)
    cx = p.origin_x + (i + 0.5) * p.resolution
    cy = p.origin_y + (j + 0.5) * p.resolution
    X, Y = np.meshgrid(cx, cy)
    h = p.resolution / 2
    wall = np.zeros(X.shape, bool)
    for b in _room_boxes()[1:5]:
        wall |= (X >= b[0]) & (X <= b[0] + b[3]) & (Y >= b[1]) & (Y <= b[1] + b[4])
    px, py, sx, sy = PILLAR
    on_pillar = (X + h > px) & (X - h < px + sx) & (Y + h > py) & (Y - h < py + sy)
    inside = (X - h > X0) & (X + h < X1) & (Y - h > Y0) & (Y + h < Y1) & ~on_pillar
    blocked = wall | ((X >= px) & (X <= px + sx) & (Y >= py) & (Y <= py + sy))
    m = WALL_T + p.resolution
    outside = (X < X0 - m) | (X > X1 + m) | (Y < Y0 - m) | (Y > Y1 + m)
    return wall, inside, outside, blocked


@pytest.fixture(scope='module')
def room():
    return _scene()


@pytest.fixture(scope='module')
def room_scan(room):
    pose = (4.0, 5.0, LASER_H, 0.7)
    return pose, scan(room, pose[0], pose[1], pose[3])


def test_known_room_walls_free_and_unknown(room_scan):
    pose, pts = room_scan
    p = params()
    m = Mapper(p)
    rec = m.add_scan(pts, pose, stamp_ns=5)
    g = m.grid()
    assert g.shape == (p.height, p.width) and g.frame_id == 'map'
    assert (g.origin_x, g.origin_y, g.resolution, g.stamp_ns) == (0.0, 0.0, RES, 5)
    assert set(np.unique(g.data)) <= {-1, 0, 100}
    wall, inside, outside, blocked = truth_masks(p)
    occ = g.data == 100
    near_occ = ndimage.binary_dilation(occ, np.ones((3, 3), bool))
    assert near_occ[wall].mean() >= 0.95
    # free truth: inside cells in line of sight of the scanner (grid ray caster, centres)
    u, v = g.world_to_cell_float(pose[0], pose[1])
    seen = visibility_mask(blocked, (float(u), float(v)), 200.0, include_hit=False)
    truth_free = inside & seen
    assert truth_free.sum() > 3000
    assert (g.data[truth_free] == 0).mean() >= 0.90
    # the pillar's shadow stays unknown, everything beyond the walls too
    shadow = inside & ~seen
    assert shadow.sum() > 50
    assert (g.data[shadow] == -1).mean() >= 0.8
    assert (g.data[outside] == -1).all()
    # occupied cells are true walls or touch one (no spurious obstacles in the room)
    assert near_occ.sum() > 0
    wall_near = ndimage.binary_dilation(blocked, np.ones((3, 3), bool))
    assert wall_near[occ].all()
    assert rec.n_points == pts.shape[0] and rec.n_outside_dropped == 0
    t = rec.times
    assert t.total_ms >= t.voxel_ms + t.free_ms > 0 and t.write_ms == 0.0


def _wall_thickness(points, band=0.5, min_points=500):
    """Robust (2-98 %) spread of the distance of points near the left wall's inner face to it,
    away from the corners and the pillar."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    sel = (np.abs(x - X0) < band) & (y > Y0 + 0.5) & (y < Y1 - 0.5) & (z > 0.3) & (z < 2.7)
    dist = x[sel] - X0
    assert sel.sum() > min_points
    lo, hi = np.percentile(dist, [2, 98])
    return hi - lo


@pytest.mark.parametrize('pose_error', [False, True])
def test_two_scans_make_one_wall(room, pose_error):
    poses = [(4.0, 3.5, LASER_H, 0.3), (5.5, 6.8, LASER_H, -2.1)]
    scans = [scan(room, q[0], q[1], q[3], n_az=1800, n_el=48) for q in poses]
    err_xy, err_yaw = 0.003, math.radians(20.0 / 3600.0)
    given = list(poses)
    if pose_error:
        given[1] = (poses[1][0] + err_xy, poses[1][1] - err_xy, poses[1][2],
                    poses[1][3] + err_yaw)
    p = params(voxel_size_m=0.1)
    m = Mapper(p)
    for q, s in zip(given, scans):
        m.add_scan(s, q, stamp_ns=0)
    max_dist = 9.0
    bound = 2 * p.voxel_size_m + (err_xy * math.sqrt(2) + err_yaw * max_dist) * pose_error
    for centres in (False, True):
        assert _wall_thickness(m.model_points(centres=centres)) <= bound
    # one wall, not two: centroids of the wall lie on its plane to a few mm
    assert _wall_thickness(m.model_points()) <= 0.01
    # a wrong pose (the second scan 0.3 m off across the wall) does make the wall thick
    bad = Mapper(p)
    bad.add_scan(scans[0], poses[0], 0)
    bad.add_scan(scans[1], (poses[1][0] + 0.3,) + poses[1][1:], 0)
    assert _wall_thickness(bad.model_points()) > bound


def test_hit_depth_keeps_faces_on_cell_edges_off_the_free_cells(room):
    # the grid shifted by 3 cm so that every face lies on a cell edge (as in a world made of
    # grid cells): 5 mm of range noise then puts about half the returns in the free cell in
    # front of a face, unless each return marks the cell a little behind it
    poses = [(4.0, 3.5, LASER_H, 0.3), (8.5, 6.8, LASER_H, -2.1)]
    scans = [scan(room, q[0], q[1], q[3], n_az=1800, n_el=48, noise_m=0.005, seed=k)
             for k, q in enumerate(poses)]
    grids = {}
    for depth in (0.0, 0.05):
        p = params(origin_x=0.03, origin_y=0.03, hit_depth_m=depth)
        m = Mapper(p)
        for q, sc in zip(poses, scans):
            m.add_scan(sc, q, 0)
        grids[depth] = m.grid().data
    # cell (i, j) spans 0.03 + 0.1 [i, i + 1) x [j, j + 1): interior i 20..99, j 20..59,
    # pillar i 70..73, j 45..48
    solid = np.ones((p.height, p.width), bool)
    solid[20:60, 20:100] = False
    solid[45:49, 70:74] = True
    four = ndimage.generate_binary_structure(2, 1)
    front = ~solid & ndimage.binary_dilation(solid, four)     # free cells touching a face
    faces = solid & ndimage.binary_dilation(~solid, four)    # solid cells behind a face
    assert front.sum() == 2 * (80 + 40) - 4 + 16
    plain, deep = grids[0.0], grids[0.05]
    assert (plain[front] == 100).mean() > 0.5                 # the walls grow a cell
    # what is left are the cells around the pillar's corners, which grazing rays pass
    assert (deep[front] == 100).sum() <= 6
    assert (deep[front] == 0).mean() > 0.95
    seen = plain[faces] == 100
    assert seen.sum() > 150 and (deep[faces][seen] == 100).mean() > 0.98   # (the pillar's
    # shadow and back hide the rest)


# a staircase wall (a diagonal drawn in cells, as a grid map draws one) and three one-cell
# posts, every face on an edge of the grid that test_corner_* uses (origin 0.03)
STAIR = [(3.03 + 0.1 * k, 6.03 - 0.1 * k, 0.0, 0.2, 0.1, WALL_H) for k in range(12)]
POSTS = [(5.53, 3.53, 0.0, 0.1, 0.1, WALL_H), (8.03, 7.03, 0.0, 0.1, 0.1, WALL_H),
         (9.03, 3.03, 0.0, 0.1, 0.1, WALL_H)]


@pytest.fixture(scope='module')
def stair_room():
    return _scene(STAIR + POSTS)


def _solid_cells(p, boxes):
    """(h, w) bool: cells (of the grid with faces on its edges) inside one of `boxes`."""
    cx = p.origin_x + (np.arange(p.width) + 0.5) * p.resolution
    cy = p.origin_y + (np.arange(p.height) + 0.5) * p.resolution
    X, Y = np.meshgrid(cx, cy)
    solid = np.zeros(X.shape, bool)
    for b in boxes:
        solid |= (X > b[0]) & (X < b[0] + b[3]) & (Y > b[1]) & (Y < b[1] + b[4])
    return solid


@pytest.mark.parametrize('noise_m, most', [(0.0, 0.25), (0.005, 0.7)])
def test_see_through_frees_drops_returns_pushed_past_a_corner(stair_room, noise_m, most):
    # hit_depth_m pushes each return 2 cm on along its ray; a ray grazing a face near a
    # convex corner (a step of the staircase, a post) leaves the solid cell through its
    # other face and marks the free cell beyond it. see_through_frees drops a scan's
    # returns in a cell whose centre the same scan saw through (a cell in the shadow of the
    # corner it cannot judge, so some stay). With see_through_next ('next') such a return
    # moves on a cell, lands in free space the scan's other rays saw through too, and is
    # dropped all the same
    poses = [(4.6, 3.3, LASER_H, 0.0), (8.7, 5.6, LASER_H, 0.0), (3.0, 7.4, LASER_H, 0.0)]
    scans = [scan(stair_room, q[0], q[1], q[3], n_az=1800, n_el=48, noise_m=noise_m, seed=k)
             for k, q in enumerate(poses)]
    grids = {}
    for see in (False, True, 'next'):
        p = params(origin_x=0.03, origin_y=0.03, hit_depth_m=0.02, see_through_frees=bool(see),
                   see_through_next=see == 'next')
        m = Mapper(p)
        for q, sc in zip(poses, scans):
            m.add_scan(sc, q, 0)
        grids[see] = m.grid().data
    solid = _solid_cells(p, _room_boxes()[1:] + STAIR + POSTS)
    eight = np.ones((3, 3), bool)
    near = ~solid & ndimage.binary_dilation(solid, eight)    # free cells touching a solid one
    faces = solid & ndimage.binary_dilation(~solid, eight)
    false = {k: int((g[near] == 100).sum()) for k, g in grids.items()}
    seen = {k: int((g[faces] == 100).sum()) for k, g in grids.items()}
    assert false[False] >= 8, false                          # the artifact is there to remove
    assert false[True] <= most * false[False], false
    # every face stays, and nothing inside a solid cell is called free
    assert seen[True] == seen[False] > 300, seen
    assert not (grids[True][solid] == 0).any()
    assert false['next'] <= false[True] + 2, false
    assert seen['next'] >= seen[True] and not (grids['next'][solid] == 0).any(), seen


def test_see_through_frees_loses_a_wall_seen_from_a_scan_placed_off(room):
    # the documented cost: a scan registered 3 cm away from a wall sees the wall's face in
    # the free cell in front of it, behind that cell's centre, and drops those returns
    pose = (6.0, 5.0, LASER_H, 0.0)
    sc = scan(room, pose[0], pose[1], pose[3], n_az=1800, n_el=48)
    off = (pose[0] - 0.03, pose[1], LASER_H, 0.0)           # map pose 3 cm west of the truth
    rows = slice(55, 75)                    # y 5.53 .. 7.53 (the pillar shadows below)
    grids = {}
    for see in (False, True):
        m = Mapper(params(origin_x=0.03, origin_y=0.03, hit_depth_m=0.02, see_through_frees=see))
        m.add_scan(sc, off, 0)
        grids[see] = m.grid().data
    # the east wall's face (x = 10.03, the edge of columns 99 | 100) appears at 10.00, in
    # column 99 (9.93 .. 10.03) behind its centre
    assert (grids[False][rows, 99] == 100).all()              # drawn there, a cell thick
    assert (grids[True][rows, 99] == 0).all()                 # dropped: seen free
    assert not (grids[True][rows, 100] == 100).any()          # and the wall not drawn


def test_see_through_next_marks_the_wall_behind_a_face_seen_in_front_of_it(room):
    # the same scan placed 3 cm off: with see_through_next its returns in column 99, which
    # it saw through, move on along their rays to column 100, which it did not: the wall
    # is drawn where it is, a cell thick, and column 99 stays free
    pose = (6.0, 5.0, LASER_H, 0.0)
    sc = scan(room, pose[0], pose[1], pose[3], n_az=1800, n_el=48)
    rows = slice(55, 75)
    for dx in (-0.03, 0.0):
        q = (pose[0] + dx, pose[1], LASER_H, 0.0)
        m = Mapper(params(origin_x=0.03, origin_y=0.03, hit_depth_m=0.02,
                          see_through_frees=True, see_through_next=True))
        m.add_scan(sc, q, 0)
        g = m.grid().data
        assert (g[rows, 99] == 0).all(), dx
        assert (g[rows, 100] == 100).all(), dx
        assert (g[rows, 101] == -1).all(), dx                 # nothing pushed beyond it


def test_points_outside_grid_dropped_and_counted(room_scan):
    pose, pts = room_scan
    p = params(origin_x=1.0, origin_y=0.55, width=50, height=61, voxel_z_max_m=2.0)
    m = Mapper(p)
    rec = m.add_scan(pts, pose, 0)
    q = to_map(pts, pose)
    inside = ((q[:, 0] >= 1.0) & (q[:, 0] < 6.0) & (q[:, 1] >= 0.55) & (q[:, 1] < 6.65)
              & (q[:, 2] >= p.voxel_z_min_m) & (q[:, 2] < 2.0))
    assert 10_000 < (~inside).sum() < pts.shape[0]
    assert abs(rec.n_outside_dropped - int((~inside).sum())) <= 2
    assert m.stats().n_outside_dropped == rec.n_outside_dropped
    g = m.grid()
    assert g.shape == (61, 50) and (g.origin_x, g.origin_y) == (1.0, 0.55)
    mp = m.model_points()
    assert mp[:, 0].min() >= 1.0 and mp[:, 0].max() < 6.0 and mp[:, 2].max() < 2.0
    # voxel count equals the distinct voxels of the kept points (independent np.unique)
    v = np.floor((q[inside] - [1.0, 0.55, p.voxel_z_min_m]) / p.voxel_size_m)
    n_true = np.unique(v, axis=0).shape[0]
    assert abs(m.n_voxels - n_true) <= 0.005 * n_true


def test_nan_rows_dropped_and_counted(room_scan):
    pose, pts = room_scan
    bad = pts.copy()
    rows = np.arange(0, pts.shape[0], 97)
    bad['y'][rows] = np.nan
    m1, m2 = Mapper(params()), Mapper(params())
    r1 = m1.add_scan(bad, pose, 0)
    m2.add_scan(np.delete(pts, rows), pose, 0)
    assert r1.n_nan_dropped == rows.shape[0]
    assert r1.n_points == pts.shape[0] - rows.shape[0]
    assert np.array_equal(m1.grid().data, m2.grid().data)
    assert m1.n_voxels == m2.n_voxels


def test_plain_float_arrays_match_structured(room_scan):
    pose, pts = room_scan
    arr = np.stack([pts['x'], pts['y'], pts['z'], pts['intensity']], axis=1).astype(float)
    m1, m2 = Mapper(params()), Mapper(params())
    m1.add_scan(pts, pose, 0)
    m2.add_scan(arr[:, :3], np.array(pose), np.int64(0))
    assert np.array_equal(m1.grid().data, m2.grid().data)
    assert np.allclose(m1.model_points(), m2.model_points(), atol=1e-6)


@pytest.mark.parametrize('clear', [True, False])
def test_later_scans_clear_a_moved_obstacle(clear):
    person = (6.03, 6.53, 0.0, 0.4, 0.4, 1.8)
    with_person = _scene([person])
    empty = _scene()
    p = params(clear_occupied=clear)
    m = Mapper(p)
    poses = [(4.0, 5.0, LASER_H, 0.0), (4.2, 4.8, LASER_H, 1.0), (3.5, 6.0, LASER_H, -0.5)]
    m.add_scan(scan(with_person, *poses[0][:2], poses[0][3], n_az=1800, n_el=32), poses[0], 1)
    g = m.grid()
    # cells holding the person's two faces seen from the first pose
    i, j = g.world_to_cell(np.array([6.05, 6.05, 6.25]), np.array([6.75, 6.85, 6.55]))
    assert (g.data[j, i] == 100).all()
    for k, q in enumerate(poses[1:]):
        m.add_scan(scan(empty, q[0], q[1], q[3], n_az=1800, n_el=32), q, 2 + k)
    g = m.grid()
    assert (g.data[j, i] == (0 if clear else 100)).all()
    hp, hs, fs = m.cell_counts()
    assert (hs[j, i] == 1).all() and (fs[j, i] == 2).all() and (hp[j, i] >= 2).all()
    # real walls stay occupied after the extra scans
    near_occ = ndimage.binary_dilation(g.data == 100, np.ones((3, 3), bool))
    assert near_occ[truth_masks(p)[0]].mean() >= 0.95


def test_persist_and_load_rebuilds_same_map(room, tmp_path):
    poses = [(4.0, 5.0, LASER_H, 0.7), (8.0, 3.0, LASER_H, -1.2), (9.0, 7.0, LASER_H, 2.5)]
    scans = [scan(room, q[0], q[1], q[3], n_az=1800, n_el=32) for q in poses]
    scans[1] = np.stack([scans[1]['x'], scans[1]['y'], scans[1]['z']], axis=1)  # no intensity
    p = params(out_dir=str(tmp_path / 'run'), fsync=True)
    m = Mapper(p)
    for k in range(2):
        rec = m.add_scan(scans[k], poses[k], 100 + k, scan_id=f'station{k}')
        assert rec.times.write_ms > 0
    files = sorted(f.name for f in (tmp_path / 'run' / 'scans').iterdir())
    assert files == ['scan_000000.json', 'scan_000000.pcd', 'scan_000001.json',
                     'scan_000001.pcd']
    meta = json.loads((tmp_path / 'run' / 'scans' / 'scan_000001.json').read_text())
    assert meta['pose'] == list(poses[1]) and meta['stamp_ns'] == 101
    pcd = o3d.t.io.read_point_cloud(m.scan_records[0].path)
    assert pcd.point.positions.shape[0] == scans[0].shape[0] and 'intensity' in pcd.point
    for r in m.scan_records:                     # the numpy reader agrees with open3d's
        ref = o3d.t.io.read_point_cloud(r.path).point.positions.numpy()
        assert np.array_equal(_read_scan_pcd(r.path), ref)
    with pytest.raises(MapperError, match='out_dir'):
        Mapper(p)
    m2 = Mapper.load(tmp_path / 'run')
    assert np.array_equal(m2.grid().data, m.grid().data)
    assert m2.n_voxels == m.n_voxels
    assert np.array_equal(m2.model_points(), m.model_points())
    for a, b in zip(m.scan_records, m2.scan_records):
        assert (a.scan_id, a.seq, a.pose, a.stamp_ns, a.n_points, a.path) == \
            (b.scan_id, b.seq, b.pose, b.stamp_ns, b.n_points, b.path)
    # the reloaded mapper continues the same run; a second restart keeps all three scans
    rec = m2.add_scan(scans[2], poses[2], 102)
    assert rec.seq == 2 and rec.scan_id == 'scan_000002'
    m.add_scan(scans[2], poses[2], 102)
    m3 = Mapper.load(tmp_path / 'run')
    assert [r.scan_id for r in m3.scan_records] == ['station0', 'station1', 'scan_000002']
    assert np.array_equal(m3.grid().data, m.grid().data)
    assert m3.stats().n_points == m.stats().n_points


def test_export_ply_readable(room_scan, tmp_path):
    pose, pts = room_scan
    m = Mapper(params())
    m.add_scan(pts, pose, 0)
    path = tmp_path / 'model.ply'
    n = m.export_ply(path)
    assert n == m.n_voxels > 1000
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == m.n_voxels
    assert np.allclose(np.asarray(pc.points), m.model_points(), atol=1e-6)
    t = o3d.t.io.read_point_cloud(str(path))
    assert int(t.point['count'].numpy().sum()) == pts.shape[0]
    sub = m.model_points(max_points=500, seed=3)
    assert sub.shape == (500, 3)
    assert np.array_equal(sub, m.model_points(max_points=500, seed=3))


def test_voxel_table_matches_unique():
    rng = np.random.default_rng(1)
    t = _VoxelTable(bits=4)
    seen = {}
    for _ in range(6):
        keys = rng.integers(0, 5000, 3000) * 7919 + rng.integers(0, 3, 3000)
        ids, n_new = t.lookup_insert(keys.astype(np.int64))
        u_new = [k for k in np.unique(keys) if k not in seen]
        assert n_new == len(u_new)
        for k, i in zip(keys, ids):
            assert seen.setdefault(int(k), int(i)) == int(i)
        assert len(set(seen.values())) == len(seen) == t.n
        assert sorted(seen.values()) == list(range(t.n))
    assert (1 << t.bits) >= 2 * t.n


def test_voxel_table_rehash_wraps_past_the_end():
    t = _VoxelTable(bits=6)
    cand = np.arange(5000, dtype=np.int64)
    keys = cand[t._home(cand) >= 61][:12]               # homes in the last 3 slots: wrap
    ids = np.arange(100, 112)
    t._place(keys, ids)
    t.n = 12                                             # no growth on lookup
    assert (t.keys[:5] >= 0).any()                       # some went round to the start
    got, n_new = t.lookup_insert(keys)
    assert t.bits == 6 and n_new == 0 and np.array_equal(got, ids)


@pytest.mark.parametrize('points, field', [
    (np.zeros((5, 2)), 'points.shape'),
    (np.zeros(5), 'points.shape'),
    (np.zeros((5, 3), np.int32), 'points.dtype'),
    (np.zeros(4, [('x', 'f4'), ('y', 'f4')]), 'points.dtype'),
    (np.zeros(4, [('x', 'i4'), ('y', 'f4'), ('z', 'f4')]), "points.dtype['x']"),
    (np.array([[0, 0, 0], [1, np.inf, 0]], float), 'points'),
    ('abc', 'points.dtype'),
])
def test_bad_points_name_field(points, field):
    with pytest.raises(MapperError) as e:
        Mapper(params()).add_scan(points, (0, 0, 1, 0), 0)
    assert e.value.field == field and repr(field) in str(e.value)


@pytest.mark.parametrize('pose, stamp, field', [
    ((0, 0, 1, float('nan')), 0, 'laser_pose_map[3]'),
    ((0, float('inf'), 1, 0), 0, 'laser_pose_map[1]'),
    ((0, 0, 1), 0, 'laser_pose_map'),
    ((0, 0, 1, 0, 0), 0, 'laser_pose_map'),
    ((0, 0, 1, 0), -1, 'stamp_ns'),
    ((0, 0, 1, 0), 1.5, 'stamp_ns'),
])
def test_bad_pose_or_stamp_name_field(pose, stamp, field):
    m = Mapper(params())
    with pytest.raises(MapperError) as e:
        m.add_scan(np.zeros((3, 3)), pose, stamp)
    assert e.value.field == field
    assert m.scan_records == []


@pytest.mark.parametrize('kw, field', [
    (dict(width=0), 'width'), (dict(resolution=-0.1), 'resolution'),
    (dict(voxel_size_m=float('nan')), 'voxel_size_m'), (dict(z_max_m=0.1), 'z_max_m'),
    (dict(min_hits=0), 'min_hits'), (dict(voxel_z_max_m=-5.0), 'voxel_z_max_m'),
    (dict(hit_depth_m=-0.02), 'hit_depth_m'), (dict(hit_depth_m=float('inf')), 'hit_depth_m'),
])
def test_bad_params_name_field(kw, field):
    with pytest.raises(MapperError) as e:
        params(**kw)
    assert e.value.field == field


def test_duplicate_scan_id_rejected():
    m = Mapper(params())
    m.add_scan(np.zeros((0, 3), np.float32), (1, 1, 1, 0), 0, scan_id='a')
    with pytest.raises(MapperError, match='scan_id'):
        m.add_scan(np.zeros((0, 3), np.float32), (1, 1, 1, 0), 0, scan_id='a')
    assert len(m.scan_records) == 1 and m.n_voxels == 0


def test_memory_bounded_by_voxels_not_points(room_scan):
    pose, pts = room_scan
    m = Mapper(params())
    m.add_scan(pts, pose, 0)
    n_vox, vbytes = m.n_voxels, m.stats().voxel_bytes
    for k in range(4):
        m.add_scan(pts, pose, k + 1)
    st = m.stats()
    assert st.n_points == 5 * pts.shape[0]
    assert st.n_voxels == n_vox and st.voxel_bytes == vbytes
    assert vbytes < 0.5 * pts.shape[0] * 12          # below one scan's raw xyz already
    assert int(m.voxel_counts().sum()) == st.n_points


def test_int64_keys_and_other_voxel_sizes_agree(room_scan):
    pose, pts = room_scan
    ref = Mapper(params())
    ref.add_scan(pts, pose, 0)
    big = Mapper(params(voxel_z_max_m=18000.0))          # > 2**31 voxels: int64 keys
    assert big._key_dtype == np.int64 and ref._key_dtype == np.int32
    big.add_scan(pts, pose, 0)
    assert np.array_equal(big.grid().data, ref.grid().data)
    assert np.array_equal(big.model_points(), ref.model_points())
    for v in (0.05, 0.2):
        m = Mapper(params(voxel_size_m=v))
        m.add_scan(pts, pose, 0)
        assert np.mean(m.grid().data == ref.grid().data) > 0.999
        assert _wall_thickness(m.model_points(), min_points=100) <= 0.01


def test_with_the_laser_emulator():
    laser_mod = pytest.importorskip('cps_sim.laser')
    mesh = o3d.geometry.TriangleMesh()
    for b in _room_boxes():
        mesh += _box(*b)
    spec = laser_mod.LaserScannerSpec(n_azimuth=1800, n_elevation=32)
    pose2 = (4.0, 5.0, 0.7)
    pts = laser_mod.LaserScanner(mesh, spec, seed=0).scan(pose2)
    p = params()
    m = Mapper(p)
    m.add_scan(pts, (pose2[0], pose2[1], spec.laser_height_m, pose2[2]), 0)
    g = m.grid()
    wall, inside, outside, blocked = truth_masks(p)
    near_occ = ndimage.binary_dilation(g.data == 100, np.ones((3, 3), bool))
    assert near_occ[wall].mean() >= 0.95
    u, v = g.world_to_cell_float(pose2[0], pose2[1])
    seen = visibility_mask(blocked, (float(u), float(v)), 200.0, include_hit=False)
    assert (g.data[inside & seen] == 0).mean() >= 0.90
    assert (g.data[outside] == -1).all()


def test_empty_scan_persists(tmp_path):
    m = Mapper(params(out_dir=str(tmp_path)))
    rec = m.add_scan(np.zeros((0, 3), np.float32), (1, 1, 1, 0), 7)
    assert rec.path is None and rec.n_points == 0
    m2 = Mapper.load(tmp_path)
    assert [(r.scan_id, r.stamp_ns, r.n_points) for r in m2.scan_records] == \
        [(rec.scan_id, 7, 0)]


def test_centroids_close_to_exact(room_scan):
    pose, pts = room_scan
    p = params()
    m = Mapper(p)
    m.add_scan(pts, pose, 0)
    q = to_map(pts, pose)
    base = np.array([p.origin_x, p.origin_y, p.voxel_z_min_m])
    vox = np.floor((q - base) / p.voxel_size_m).astype(np.int64)
    u, inv, cnt = np.unique(vox, axis=0, return_inverse=True, return_counts=True)
    exact = np.zeros((u.shape[0], 3))
    np.add.at(exact, inv.ravel(), q)
    exact /= cnt[:, None]
    mp = m.model_points().astype(float)
    centres = m.model_points(centres=True).astype(float)
    mv = np.floor((centres - base) / p.voxel_size_m).astype(np.int64)
    nx, ny = 10 ** 4, 10 ** 4
    code_u = (u[:, 2] * ny + u[:, 1]) * nx + u[:, 0]
    code_m = (mv[:, 2] * ny + mv[:, 1]) * nx + mv[:, 0]
    order = np.argsort(code_u)
    pos = np.searchsorted(code_u[order], code_m)
    assert np.array_equal(code_u[order][pos], code_m)      # same voxel set
    err = np.linalg.norm(mp - exact[order][pos], axis=1)
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 0.01
    assert np.all(np.abs(mp - centres) <= p.voxel_size_m / 2 + 1e-5)   # inside its voxel


# -- traversed space ----------------------------------------------------------------------------
# a path across the room that passes 0.2 m below the pillar (y 4.53) and an obstacle that a
# later scan puts on it (as a scan placed a little off would put a wall into a door)
TRAV_PATH = np.array([[3.0, 4.33], [9.0, 4.33]])
TRAV_BOX = (5.0, 3.6, 0.0, 0.6, 1.0, WALL_H)           # x 5.0-5.6, y 3.6-4.6


def _cells(p, box):
    cx = p.origin_x + (np.arange(p.width) + 0.5) * p.resolution
    cy = p.origin_y + (np.arange(p.height) + 0.5) * p.resolution
    X, Y = np.meshgrid(cx, cy)
    return (X > box[0]) & (X < box[0] + box[2]) & (Y > box[1]) & (Y < box[1] + box[3])


def _dist_to_path(p, path):
    cx = p.origin_x + (np.arange(p.width) + 0.5) * p.resolution
    cy = p.origin_y + (np.arange(p.height) + 0.5) * p.resolution
    X, Y = np.meshgrid(cx, cy)
    (x0, y0), (x1, y1) = path
    t = np.clip(((X - x0) * (x1 - x0) + (Y - y0) * (y1 - y0)) / ((x1 - x0) ** 2 + (y1 - y0) ** 2),
                0, 1)
    return np.hypot(X - (x0 + t * (x1 - x0)), Y - (y0 + t * (y1 - y0)))


@pytest.mark.parametrize('radius', [0.0, 0.4])
def test_traversed_cells_stay_free_mapped_walls_stay(room, radius, tmp_path):
    blocked_scene = _scene([TRAV_BOX])
    pose1, pose2 = (4.0, 6.0, LASER_H, 0.7), (8.0, 6.5, LASER_H, -1.2)
    s1 = scan(room, pose1[0], pose1[1], pose1[3], n_az=1800, n_el=32)
    s2 = scan(blocked_scene, pose2[0], pose2[1], pose2[3], n_az=1800, n_el=32)
    p = params(traversed_radius_m=radius, out_dir=str(tmp_path / 'run'))
    m = Mapper(p)
    m.add_scan(s1, pose1, 1)
    before = m.grid().data.copy()
    n = m.add_traversed(TRAV_PATH, robot='parent', goal_id='5')
    assert m.add_traversed(TRAV_PATH, robot='parent', goal_id='5') == 0   # kept once
    m.add_scan(s2, pose2, 2)
    g = m.grid().data
    d = _dist_to_path(p, TRAV_PATH)
    box = _cells(p, TRAV_BOX[:2] + TRAV_BOX[3:5])
    pillar = _cells(p, PILLAR)
    assert (before[pillar] == 100).any() and (g[box] == 100).any()
    if radius == 0:
        assert n == 0 and m.traversals == []
        assert (g[box & (d < 0.4)] == 100).any()        # the late obstacle closes the way
        return
    near = d <= radius - 1e-9
    assert n == int((near & (before != 100)).sum()) and m.traversals == [('parent', '5')]
    # on the path: free, the late obstacle included; beyond the radius the obstacle stays
    assert (g[near & (before != 100)] == 0).all()
    assert (g[box & (d > radius + 1e-9)] == 100).any()
    # the pillar, mapped before the robot drove by, stays occupied even within the radius
    held = pillar & near & (before == 100)
    assert held.any() and (g[held] == 100).all()
    # the path is on disk and a restarted mapper replays it between the two scans
    doc = json.loads((tmp_path / 'run' / 'traversed' / 'path_000000.json').read_text())
    assert doc['after_scans'] == 1 and doc['goal_id'] == '5'
    m2 = Mapper.load(tmp_path / 'run')
    assert np.array_equal(m2.grid().data, g) and m2.traversals == m.traversals
    assert m2.add_traversed(TRAV_PATH, robot='parent', goal_id='5') == 0


@pytest.mark.parametrize('path, field', [
    ([[1.0, 2.0], [np.nan, 3.0]], 'path_xy[1]'),
    ([1.0, 2.0], 'path_xy'),
    (np.zeros((0, 2)), 'path_xy'),
    ('abc', 'path_xy'),
])
def test_bad_traversed_path_names_field(path, field):
    m = Mapper(params(traversed_radius_m=0.4))
    with pytest.raises(MapperError, match=re.escape(f"'{field}'")):
        m.add_traversed(path, 'child1', '1')
    assert m.traversals == [] and not (m.grid().data == 0).any()
