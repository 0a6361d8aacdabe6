"""Ground-truth worlds: a truth occupancy grid plus a 3D triangle mesh for the simulated sensors.

`load_world(path)` reads either kind of world file, chosen by content:

1. A nav2 map_server YAML (it has an `image:` key; see `cps_sim.map_io`). Cells with a value in
   [0, 50) are free, every other cell (occupied, unknown, >= 50) is occupied, except unknown
   pockets of at most `unknown_pocket_m2` (optional YAML key, default 0.25 m², 0: none)
   that touch only free cells, which are floor, and free cells on the image's edge, which
   become walls (`truth_grid`). Occupied cells are
   extruded to `default_height_m` (argument, else an optional YAML key `default_height_m`,
   else 3.0 m). An optional extra key `start: [x, y]` (ignored by map_server) gives the
   suggested start; without it the start is the cell of largest clearance in the largest
   region a 0.3 m robot can roam.

2. A polygon world YAML (this project's format; units m and rad)::

       name: default_campus          # optional, default: the file's stem
       description: free text        # optional
       resolution: 0.1               # m/cell, > 0
       bounds: [0.0, 0.0, 80.0, 60.0]  # xmin, ymin, xmax, ymax; sides whole multiples of
                                     # resolution; the grid's origin is (xmin, ymin), yaw 0
       default_height_m: 3.0         # optional (3.0): height of obstacles without height_m
       start: [10.0, 10.0]           # optional suggested parent start; must be a free cell
       fence: true                   # optional (false): a closed wall along the bounds
       fence_height_m: 2.0           # optional (2.0)
       fence_thickness_m: 0.2        # optional (0.2), inside the bounds
       obstacles:                    # optional list; each has exactly one shape key:
         - name: library             #   optional label
           polygon: [[x, y], ...]    #   >= 3 vertices, simple (not self-intersecting)
           holes: [[[x, y], ...]]    #   optional inner rings (polygon only)
           height_m: 12.0            #   optional, > 0
         - box: [cx, cy, sx, sy, yaw]  # centre, side lengths along its own x and y, yaw (rad)
         - circle: [cx, cy, r]       #   a 64-gon inscribed in the circle in the mesh

   Every obstacle must lie within the bounds. Unknown keys are errors (typos do not pass).

Rasterisation rule: a cell is occupied when its centre lies inside or on the boundary of an
obstacle (shapely `intersects_xy`, vectorised over the cell centres of the obstacle's bounding
window). Cell edges are therefore within half a cell of the true outline; an obstacle that
covers no cell centre is rejected (it would be in the mesh but not in the grid).

Mesh (`open3d.geometry.TriangleMesh`, frame `map`, z up): a ground plane at z = 0 over the
grid's extent (2 triangles) plus
- grid worlds: the vertical faces between occupied and free cells (outside the grid counts as
  free), merged into one quad per straight run of cell edges, and roof quads merged per row
  run of occupied cells, runs split every 16 cells; no face between two occupied cells, no
  box per cell.
- polygon worlds: each obstacle's true outline extruded to its own height (one quad per ring
  edge) with a roof from shapely's constrained Delaunay triangulation; the fence is a ring
  polygon. Faces are wound so their normals point out of the solid.
`World.scene()` builds an Open3D `RaycastingScene` over that mesh once and caches it.

No rclpy. Errors are `WorldFileError` (a ValueError) naming the key and its value.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path
import threading

import numpy as np
from scipy import ndimage
import shapely
from shapely import affinity
from shapely.geometry import box as shapely_box
from shapely.geometry import Point, Polygon
import yaml

from cps_msgs_py.grid import GridMap
from cps_planner.core.maps import analyze, MapParams
from cps_sim import map_io

DEFAULT_GRID_HEIGHT_M = 3.0
# unknown pockets of a map_server map up to this area, enclosed by free cells, are floor
DEFAULT_UNKNOWN_POCKET_M2 = 0.25
DEFAULT_FENCE_HEIGHT_M = 2.0
DEFAULT_FENCE_THICKNESS_M = 0.2
START_ROBOT_RADIUS_M = 0.3
# merged wall/roof runs are split every this many cells: a tighter BVH casts ~15 % faster
# than unbounded runs (bench/world_raycast.py), at 1.5-5x the (still small) triangle count
MAX_RUN_CELLS = 16
CIRCLE_QUAD_SEGS = 16          # quarter-circle segments: circles become 64-gons
_EIGHT = np.ones((3, 3), dtype=bool)
_WORLD_KEYS = {'name', 'description', 'resolution', 'bounds', 'default_height_m', 'start',
               'fence', 'fence_height_m', 'fence_thickness_m', 'obstacles'}
_SHAPE_KEYS = ('polygon', 'box', 'circle')
_OBSTACLE_KEYS = {'name', 'height_m', 'holes', *_SHAPE_KEYS}


class WorldFileError(ValueError):
    """A world file or world argument is malformed; the message names the key and value."""

    def __init__(self, key: str, value, reason: str, path=None):
        self.key = key
        self.value = value
        self.path = None if path is None else str(path)
        where = f'{self.path}: ' if self.path else ''
        super().__init__(f'{where}invalid world key {key!r} = {value!r}: {reason}')


@dataclass(frozen=True)
class Obstacle:
    """One extruded obstacle of a polygon world: footprint polygon (m) and height (m)."""

    name: str
    kind: str                  # 'polygon', 'box', 'circle' or 'fence'
    polygon: Polygon
    height_m: float


@dataclass(eq=False)
class World:
    """A ground-truth world: truth grid (0 free / 100 occupied) and its 3D mesh in `map`."""

    name: str
    grid: GridMap
    mesh: object                                   # open3d.geometry.TriangleMesh
    start_xy: tuple[float, float] | None = None
    source: str = ''
    kind: str = 'grid'                             # 'grid' (map_server) or 'polygons'
    default_height_m: float = DEFAULT_GRID_HEIGHT_M
    obstacles: tuple[Obstacle, ...] = ()
    _scene: object = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def __getstate__(self):
        """Picklable (process pools): the mesh travels as arrays, the scene is rebuilt."""
        state = {k: v for k, v in self.__dict__.items() if k not in ('_scene', '_lock', 'mesh')}
        state['mesh'] = (np.asarray(self.mesh.vertices).copy(),
                         np.asarray(self.mesh.triangles).copy())
        return state

    def __setstate__(self, state):
        verts, tris = state.pop('mesh')
        self.__dict__.update(state)
        self.mesh = _legacy_mesh(verts, tris)
        self._scene = None
        self._lock = threading.Lock()

    @property
    def triangle_count(self) -> int:
        return int(np.asarray(self.mesh.triangles).shape[0])

    def scene(self):
        """The cached `open3d.t.geometry.RaycastingScene` over `mesh` (built on first use)."""
        with self._lock:
            if self._scene is None:
                import open3d as o3d

                verts = np.asarray(self.mesh.vertices, dtype=np.float32)
                tris = np.asarray(self.mesh.triangles, dtype=np.uint32)
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
                self._scene = scene
            return self._scene

    def ray_distances(self, origins_xyz, directions_xyz) -> np.ndarray:
        """Distance (m) along each unit direction to the first mesh hit; inf for no hit.
        origins and directions (N, 3) in `map`."""
        import open3d as o3d

        o = np.asarray(origins_xyz, dtype=np.float32).reshape(-1, 3)
        d = np.asarray(directions_xyz, dtype=np.float32).reshape(-1, 3)
        rays = np.concatenate([o, d], axis=1)
        return self.scene().cast_rays(o3d.core.Tensor(rays))['t_hit'].numpy().astype(float)

    def free_reachable(self, start_xy, robot_radius_m: float = START_ROBOT_RADIUS_M,
                       include_footprint: bool = False) -> np.ndarray:
        """Boolean (h, w) mask of free cells a robot of `robot_radius_m` can drive its centre
        to from `start_xy` (8-connected traversable cells, `MapAnalysis.reachable_from`).
        With `include_footprint`, also the free cells its body covers on the way (within
        the radius of such a cell's centre). Raises WorldFileError if the start is stuck."""
        if not (isinstance(robot_radius_m, (int, float)) and math.isfinite(robot_radius_m)
                and robot_radius_m >= 0):
            raise WorldFileError('robot_radius_m', robot_radius_m, 'must be finite and >= 0')
        x, y = (float(v) for v in start_xy)
        ana = analyze(self.grid, MapParams(robot_radius_m=float(robot_radius_m)))
        i, j = self.grid.world_to_cell(x, y)
        mask = ana.reachable_from(int(i), int(j))
        if not mask.any():
            raise WorldFileError('start_xy', (x, y),
                                 f'no traversable cell for radius {robot_radius_m} m there')
        if include_footprint:
            dist_m = ndimage.distance_transform_edt(~mask) * self.grid.resolution
            mask = ana.free & (dist_m <= robot_radius_m + 1e-9)
        return mask


# -- mesh pieces (vectorised) ---------------------------------------------------------------
def _runs(code: np.ndarray, max_len: int | None = None):
    """Runs of equal non-zero values along axis 1 of an int array (n, m), split into pieces of
    at most `max_len`. Returns (row, start, stop, value) arrays; `stop` is exclusive."""
    n, m = code.shape
    p = np.zeros((n, m + 2), dtype=code.dtype)
    p[:, 1:-1] = code
    change = p[:, 1:] != p[:, :-1]
    sr, sk = np.nonzero(change & (p[:, 1:] != 0))
    _, ek = np.nonzero(change & (p[:, :-1] != 0))
    if max_len is not None and sr.size:
        pieces = (ek - sk + max_len - 1) // max_len
        run = np.repeat(np.arange(sr.size), pieces)
        k = np.arange(run.size) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        sr, sk, ek = sr[run], sk[run] + k * max_len, ek[run]
        ek = np.minimum(sk + max_len, ek)
    return sr, sk, ek, code[sr, sk]


def _wall_quads(p0: np.ndarray, p1: np.ndarray, z0, z1):
    """Vertical quads over segments p0 -> p1 (n, 2) from z0 to z1; the face normal points to
    the right of p0 -> p1. Returns vertices (4n, 3) and triangles (2n, 3) (local indices)."""
    n = p0.shape[0]
    z0 = np.broadcast_to(np.asarray(z0, dtype=float), (n,))
    z1 = np.broadcast_to(np.asarray(z1, dtype=float), (n,))
    v = np.empty((n, 4, 3))
    v[:, 0, :2], v[:, 0, 2] = p0, z0
    v[:, 1, :2], v[:, 1, 2] = p1, z0
    v[:, 2, :2], v[:, 2, 2] = p1, z1
    v[:, 3, :2], v[:, 3, 2] = p0, z1
    return v.reshape(-1, 3), _quad_tris(n)


def _roof_quads(x0, y0, x1, y1, z):
    """Horizontal quads [x0, x1] x [y0, y1] at height z, normals up."""
    n = np.shape(x0)[0]
    v = np.empty((n, 4, 3))
    v[:, 0, 0], v[:, 0, 1] = x0, y0
    v[:, 1, 0], v[:, 1, 1] = x1, y0
    v[:, 2, 0], v[:, 2, 1] = x1, y1
    v[:, 3, 0], v[:, 3, 1] = x0, y1
    v[:, :, 2] = np.asarray(z, dtype=float).reshape(-1, 1) if np.ndim(z) else z
    return v.reshape(-1, 3), _quad_tris(n)


def _quad_tris(n: int) -> np.ndarray:
    base = (np.arange(n, dtype=np.int64) * 4)[:, None]
    return np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])]
                          ).reshape(2, n, 3).transpose(1, 0, 2).reshape(-1, 3)


def _concat(parts):
    """Join (vertices, triangles) pieces into one mesh's arrays."""
    verts, tris, offset = [], [], 0
    for v, t in parts:
        if t.shape[0] == 0:
            continue
        verts.append(v)
        tris.append(t + offset)
        offset += v.shape[0]
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def grid_mesh_arrays(occupied: np.ndarray, height_m: float,
                     max_run_cells: int | None = MAX_RUN_CELLS):
    """Extrusion of a boolean cell mask (h, w) in cell units (u = column, v = row, cell
    (i, j) spans [i, i+1) x [j, j+1)), z in metres: wall faces between occupied and free cells
    (outside the mask counts as free) merged along straight runs, plus roof quads merged per
    row run; runs are split every `max_run_cells` cells (None: never)."""
    occ = np.asarray(occupied, dtype=bool)
    h, w = occ.shape
    pad = np.zeros((h + 2, w + 2), dtype=bool)
    pad[1:-1, 1:-1] = occ
    # edges x = k between columns k-1 and k: 2 = solid on the left (-u), 1 = solid on the right
    left, right = pad[1:-1, :-1], pad[1:-1, 1:]
    code_v = np.where(left & ~right, 2, np.where(right & ~left, 1, 0)).astype(np.int8)
    k, j0, j1, val = _runs(code_v.T, max_run_cells)
    a = np.stack([k, np.where(val == 2, j0, j1)], axis=1).astype(float)
    b = np.stack([k, np.where(val == 2, j1, j0)], axis=1).astype(float)
    walls_v = _wall_quads(a, b, 0.0, height_m)
    # edges y = k between rows k-1 and k: 2 = solid below (-v), 1 = solid above
    below, above = pad[:-1, 1:-1], pad[1:, 1:-1]
    code_h = np.where(below & ~above, 2, np.where(above & ~below, 1, 0)).astype(np.int8)
    k, i0, i1, val = _runs(code_h, max_run_cells)
    a = np.stack([np.where(val == 2, i1, i0), k], axis=1).astype(float)
    b = np.stack([np.where(val == 2, i0, i1), k], axis=1).astype(float)
    walls_h = _wall_quads(a, b, 0.0, height_m)
    j, i0, i1, _ = _runs(occ.astype(np.int8), max_run_cells)
    roof = _roof_quads(i0.astype(float), j.astype(float), i1.astype(float),
                       j + 1.0, float(height_m))
    return _concat([walls_v, walls_h, roof])


def _cells_to_world(grid: GridMap, verts_uv: np.ndarray) -> np.ndarray:
    """Cell-unit vertices (u, v, z) -> world (x, y, z) with the grid's origin and yaw."""
    out = verts_uv.astype(float).copy()
    u = verts_uv[:, 0] * grid.resolution
    v = verts_uv[:, 1] * grid.resolution
    c, s = math.cos(grid.origin_yaw), math.sin(grid.origin_yaw)
    out[:, 0] = grid.origin_x + c * u - s * v
    out[:, 1] = grid.origin_y + s * u + c * v
    return out


def ground_arrays(grid: GridMap):
    """Two triangles at z = 0 covering the grid's (possibly rotated) rectangle, normal up."""
    uv = np.array([[0, 0, 0], [grid.width, 0, 0], [grid.width, grid.height, 0],
                   [0, grid.height, 0]], dtype=float)
    return _cells_to_world(grid, uv), np.array([[0, 1, 2], [0, 2, 3]])


def polygon_mesh_arrays(polygon: Polygon, height_m: float):
    """A polygon (with holes) extruded from z = 0 to `height_m`: one wall quad per ring edge
    (normals outward) and a constrained-Delaunay roof (normals up)."""
    poly = shapely.orient_polygons(polygon)
    parts = []
    for ring in [poly.exterior, *poly.interiors]:
        xy = shapely.get_coordinates(ring)
        parts.append(_wall_quads(xy[:-1], xy[1:], 0.0, height_m))
    tris2 = shapely.get_coordinates(
        shapely.get_parts(shapely.constrained_delaunay_triangles(poly))).reshape(-1, 4, 2)[:, :3]
    e1 = tris2[:, 1] - tris2[:, 0]
    e2 = tris2[:, 2] - tris2[:, 0]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tris2[cw] = tris2[cw][:, ::-1]
    n = tris2.shape[0]
    roof_v = np.concatenate([tris2.reshape(-1, 2), np.full((3 * n, 1), float(height_m))],
                            axis=1)
    parts.append((roof_v, np.arange(3 * n).reshape(-1, 3)))
    return _concat(parts)


def _legacy_mesh(verts: np.ndarray, tris: np.ndarray):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.ascontiguousarray(verts, dtype=np.float64))
    mesh.triangles = o3d.utility.Vector3iVector(np.ascontiguousarray(tris, dtype=np.int32))
    return mesh


# -- grid worlds ----------------------------------------------------------------------------
def truth_grid(grid: GridMap, close_border: bool = True,
               unknown_pocket_m2: float = DEFAULT_UNKNOWN_POCKET_M2) -> GridMap:
    """0/100 copy of `grid`: values in [0, 50) free, anything else (unknown too) occupied.

    `unknown_pocket_m2`: an unknown pocket (8-connected) of at most this area that touches
    only free cells (no occupied or uncertain cell, not the grid's edge) is free: a SLAM map's
    specks of floor no ray happened to cross, not pillars. Larger unknown regions, and any
    next to a wall, stay occupied. `meta['unknown_pocket_cells']` counts the cells freed.

    `close_border`: a map whose free cells reach the image's edge (an open map: the
    recorded area ended there, not a wall) gets those edge cells occupied, so that the
    world ends at the map's edge: no ray escapes into a void with nothing to return it and
    no robot is planned off the map. The grid keeps the image's cells and geometry;
    `meta['closed_border_cells']` counts the edge cells made occupied."""
    d = grid.data
    free = (d >= 0) & (d < 50)
    pockets = np.zeros(free.shape, dtype=bool)
    unknown = d < 0
    max_cells = int(math.floor(unknown_pocket_m2 / grid.resolution ** 2 + 1e-9))
    if max_cells >= 1 and unknown.any():
        lab, n = ndimage.label(unknown, structure=_EIGHT)
        size = np.bincount(lab.ravel(), minlength=n + 1)
        bad = np.zeros(n + 1, dtype=bool)
        bad[0] = True
        bad[size > max_cells] = True
        # next to a known cell that is not free, or on the grid's edge
        near = ndimage.binary_dilation(~free & ~unknown, structure=_EIGHT) & unknown
        bad[np.unique(lab[near])] = True
        for rim in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
            bad[np.unique(rim)] = True
        pockets = ~bad[lab]
        free = free | pockets
    data = np.where(free, 0, 100).astype(np.int8)
    edge = np.zeros(free.shape, dtype=bool)
    if close_border:
        edge[[0, -1], :] = True
        edge[:, [0, -1]] = True
        edge &= free
        data[edge] = 100
    out = grid.copy(data)
    out.meta['closed_border_cells'] = int(edge.sum())
    out.meta['unknown_pocket_cells'] = int(pockets.sum())
    return out


def suggest_start(grid: GridMap, robot_radius_m: float = START_ROBOT_RADIUS_M):
    """(x, y) of the cell with the largest clearance in the largest 8-connected region of
    cells traversable for `robot_radius_m`; None if there is none."""
    ana = analyze(grid, MapParams(robot_radius_m=robot_radius_m))
    labels, n = ndimage.label(ana.traversable, structure=_EIGHT)
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel())[1:]
    biggest = labels == (int(np.argmax(sizes)) + 1)
    k = int(np.argmax(np.where(biggest, ana.clearance_m, -1.0)))
    j, i = np.unravel_index(k, grid.shape)
    x, y = grid.cell_to_world(i, j)
    return float(x), float(y)


def world_from_grid(grid: GridMap, name: str = 'grid',
                    height_m: float = DEFAULT_GRID_HEIGHT_M, start_xy=None,
                    source: str = '', close_border: bool = True,
                    unknown_pocket_m2: float = DEFAULT_UNKNOWN_POCKET_M2) -> World:
    """A world from an occupancy grid: occupied (and unknown) cells extruded to `height_m`;
    free cells on the grid's edge too unless `close_border` is false, small unknown pockets
    inside free space are floor (`truth_grid`)."""
    if not (isinstance(height_m, (int, float)) and math.isfinite(height_m) and height_m > 0):
        raise WorldFileError('default_height_m', height_m, 'must be a finite number > 0')
    truth = truth_grid(grid, close_border, unknown_pocket_m2)
    verts_uv, tris = grid_mesh_arrays(truth.data == 100, float(height_m))
    verts, tris = _concat([(_cells_to_world(truth, verts_uv), tris), ground_arrays(truth)])
    if start_xy is None:
        start_xy = suggest_start(truth)
    else:
        start_xy = _check_start(truth, start_xy, source)
    return World(name=name, grid=truth, mesh=_legacy_mesh(verts, tris), start_xy=start_xy,
                 source=source, kind='grid', default_height_m=float(height_m))


def _check_start(grid: GridMap, start, path):
    if (not isinstance(start, (list, tuple)) or len(start) != 2
            or not all(map_io._is_number(v) for v in start)):
        raise WorldFileError('start', start, 'must be [x, y] in metres', path)
    x, y = float(start[0]), float(start[1])
    if grid.value_at(x, y, outside=100)[()] != 0:
        raise WorldFileError('start', start, 'must be on a free cell inside the grid', path)
    return x, y


# -- polygon worlds -------------------------------------------------------------------------
def _number(d: dict, key: str, path, default=None, label: str | None = None):
    v = d.get(key, default)
    if not map_io._is_number(v) or v <= 0:
        raise WorldFileError(label or key, v, 'must be a finite number > 0', path)
    return float(v)


def _numbers(v, n: int, key: str, path):
    if (not isinstance(v, (list, tuple)) or len(v) != n
            or not all(map_io._is_number(c) for c in v)):
        raise WorldFileError(key, v, f'must be a list of {n} finite numbers', path)
    return [float(c) for c in v]


def _ring(v, key: str, path) -> np.ndarray:
    if (not isinstance(v, (list, tuple)) or len(v) < 3
            or not all(isinstance(p, (list, tuple)) and len(p) == 2
                       and all(map_io._is_number(c) for c in p) for p in v)):
        raise WorldFileError(key, v, 'must be a list of >= 3 [x, y] points', path)
    return np.asarray(v, dtype=float)


def _parse_obstacle(k: int, ob, default_height_m: float, path) -> Obstacle:
    key = f'obstacles[{k}]'
    if not isinstance(ob, dict):
        raise WorldFileError(key, ob, 'must be a mapping', path)
    unknown = set(ob) - _OBSTACLE_KEYS
    if unknown:
        raise WorldFileError(f'{key}.{sorted(unknown)[0]}', ob[sorted(unknown)[0]],
                             f'unknown key (allowed: {sorted(_OBSTACLE_KEYS)})', path)
    shapes = [s for s in _SHAPE_KEYS if s in ob]
    if len(shapes) != 1:
        raise WorldFileError(key, ob, f'needs exactly one of {_SHAPE_KEYS}', path)
    kind = shapes[0]
    name = str(ob.get('name', f'{kind}_{k}'))
    height = _number(ob, 'height_m', path, default=default_height_m, label=f'{key}.height_m')
    if kind != 'polygon' and 'holes' in ob:
        raise WorldFileError(f'{key}.holes', ob['holes'], 'only a polygon may have holes', path)
    if kind == 'polygon':
        shell = _ring(ob['polygon'], f'{key}.polygon', path)
        holes_v = ob.get('holes', [])
        if not isinstance(holes_v, (list, tuple)):
            raise WorldFileError(f'{key}.holes', holes_v, 'must be a list of rings', path)
        holes = [_ring(h, f'{key}.holes[{m}]', path) for m, h in enumerate(holes_v)]
        poly = Polygon(shell, holes)
    elif kind == 'box':
        cx, cy, sx, sy, yaw = _numbers(ob['box'], 5, f'{key}.box', path)
        if sx <= 0 or sy <= 0:
            raise WorldFileError(f'{key}.box', ob['box'], 'side lengths must be > 0', path)
        poly = affinity.rotate(shapely_box(-sx / 2, -sy / 2, sx / 2, sy / 2), yaw,
                               origin=(0.0, 0.0), use_radians=True)
        poly = affinity.translate(poly, cx, cy)
    else:
        cx, cy, r = _numbers(ob['circle'], 3, f'{key}.circle', path)
        if r <= 0:
            raise WorldFileError(f'{key}.circle', ob['circle'], 'radius must be > 0', path)
        poly = Point(cx, cy).buffer(r, quad_segs=CIRCLE_QUAD_SEGS)
    if not poly.is_valid or poly.area <= 0:
        raise WorldFileError(f'{key}.{kind}', ob[kind],
                             f'not a valid polygon: {shapely.is_valid_reason(poly)}', path)
    return Obstacle(name=name, kind=kind, polygon=poly, height_m=height)


def rasterise(grid: GridMap, polygons) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose centre lies inside or on one of `polygons` (grid yaw must be 0).
    Returns (occupied (h, w) bool, cells per polygon (n,) int)."""
    occ = np.zeros(grid.shape, dtype=bool)
    counts = np.zeros(len(polygons), dtype=np.int64)
    res = grid.resolution
    for n, poly in enumerate(polygons):
        xmin, ymin, xmax, ymax = poly.bounds
        i0 = max(0, int(math.floor((xmin - grid.origin_x) / res - 0.5)))
        i1 = min(grid.width, int(math.ceil((xmax - grid.origin_x) / res + 0.5)))
        j0 = max(0, int(math.floor((ymin - grid.origin_y) / res - 0.5)))
        j1 = min(grid.height, int(math.ceil((ymax - grid.origin_y) / res + 0.5)))
        if i0 >= i1 or j0 >= j1:
            continue
        xs = grid.origin_x + (np.arange(i0, i1) + 0.5) * res
        ys = grid.origin_y + (np.arange(j0, j1) + 0.5) * res
        shapely.prepare(poly)
        inside = shapely.intersects_xy(poly, xs[None, :], ys[:, None])
        counts[n] = int(inside.sum())
        occ[j0:j1, i0:i1] |= inside
    return occ, counts


def world_from_polygons(doc: dict, path='', default_height_m: float | None = None) -> World:
    """A world from a parsed polygon world document (format in the module docstring)."""
    if not isinstance(doc, dict):
        raise WorldFileError('world', type(doc).__name__, 'top level must be a mapping', path)
    unknown = set(doc) - _WORLD_KEYS
    if unknown:
        k = sorted(unknown)[0]
        raise WorldFileError(k, doc[k], f'unknown key (allowed: {sorted(_WORLD_KEYS)})', path)
    for key in ('resolution', 'bounds'):
        if key not in doc:
            raise WorldFileError(key, None, 'required key is missing', path)
    res = _number(doc, 'resolution', path)
    xmin, ymin, xmax, ymax = _numbers(doc['bounds'], 4, 'bounds', path)
    if xmax <= xmin or ymax <= ymin:
        raise WorldFileError('bounds', doc['bounds'], 'needs xmin < xmax and ymin < ymax', path)
    cells = []
    for side in (xmax - xmin, ymax - ymin):
        c = round(side / res)
        if c < 1 or abs(c * res - side) > 1e-6 * max(1.0, side):
            raise WorldFileError('bounds', doc['bounds'],
                                 f'side {side} m is not a whole number of {res} m cells', path)
        cells.append(int(c))
    if default_height_m is None:
        default_height_m = _number(doc, 'default_height_m', path,
                                   default=DEFAULT_GRID_HEIGHT_M)
    elif not (map_io._is_number(default_height_m) and default_height_m > 0):
        raise WorldFileError('default_height_m', default_height_m, 'must be > 0', path)
    name = doc.get('name', Path(path).stem if path else 'world')
    if not isinstance(name, str) or not name:
        raise WorldFileError('name', name, 'must be a non-empty string', path)
    obs_v = doc.get('obstacles', []) or []
    if not isinstance(obs_v, list):
        raise WorldFileError('obstacles', obs_v, 'must be a list', path)
    obstacles = [_parse_obstacle(k, ob, float(default_height_m), path)
                 for k, ob in enumerate(obs_v)]
    area = shapely_box(xmin, ymin, xmax, ymax)
    for k, ob in enumerate(obstacles):
        if not area.buffer(1e-9).covers(ob.polygon):
            raise WorldFileError(f'obstacles[{k}]', ob.name,
                                 f'must lie within bounds {doc["bounds"]}', path)
    fence = doc.get('fence', False)
    if not isinstance(fence, bool):
        raise WorldFileError('fence', fence, 'must be true or false', path)
    if fence:
        fh = _number(doc, 'fence_height_m', path, default=DEFAULT_FENCE_HEIGHT_M)
        ft = _number(doc, 'fence_thickness_m', path, default=DEFAULT_FENCE_THICKNESS_M)
        if 2 * ft >= min(xmax - xmin, ymax - ymin):
            raise WorldFileError('fence_thickness_m', ft, 'leaves no inside', path)
        ring = area.difference(shapely_box(xmin + ft, ymin + ft, xmax - ft, ymax - ft))
        obstacles.append(Obstacle(name='fence', kind='fence', polygon=ring, height_m=fh))
    grid = GridMap(data=np.zeros((cells[1], cells[0]), dtype=np.int8), resolution=res,
                   origin_x=xmin, origin_y=ymin, origin_yaw=0.0, frame_id='map')
    occ, counts = rasterise(grid, [ob.polygon for ob in obstacles])
    empty = np.nonzero(counts == 0)[0]
    if empty.size:
        k = int(empty[0])
        key = 'fence_thickness_m' if obstacles[k].kind == 'fence' else f'obstacles[{k}]'
        raise WorldFileError(key, obstacles[k].name,
                             f'covers no cell centre at {res} m/cell (too thin)', path)
    grid.data[occ] = 100
    start = _check_start(grid, doc['start'], path) if doc.get('start') is not None else None
    parts = [polygon_mesh_arrays(ob.polygon, ob.height_m) for ob in obstacles]
    verts, tris = _concat([*parts, ground_arrays(grid)])
    return World(name=name, grid=grid, mesh=_legacy_mesh(verts, tris), start_xy=start,
                 source=str(path), kind='polygons', default_height_m=float(default_height_m),
                 obstacles=tuple(obstacles))


# -- entry point ----------------------------------------------------------------------------
def load_world(path, default_height_m: float | None = None) -> World:
    """Load a world file: a nav2 map_server YAML (has `image:`) or a polygon world YAML.
    `default_height_m` (m) overrides the extrusion height of grid cells / of obstacles that
    give no `height_m`."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise WorldFileError('path', str(path), f'cannot read: {exc}') from exc
    except yaml.YAMLError as exc:
        raise WorldFileError('path', str(path), f'not valid YAML: {exc}') from exc
    if not isinstance(doc, dict):
        raise WorldFileError('world', type(doc).__name__, 'top level must be a mapping', path)
    if 'image' in doc:
        params = map_io.parse_map_yaml(doc, path)
        data = map_io.load_image_occupancy(params['image_path'], params['mode'],
                                           params['negate'], params['occupied_thresh'],
                                           params['free_thresh'])
        ox, oy, oyaw = params['origin']
        grid = GridMap(data=data, resolution=params['resolution'], origin_x=ox, origin_y=oy,
                       origin_yaw=oyaw, frame_id='map')
        extra = params['extra']
        if default_height_m is None:
            default_height_m = _number(extra, 'default_height_m', path,
                                       default=DEFAULT_GRID_HEIGHT_M)
        pocket = extra.get('unknown_pocket_m2', DEFAULT_UNKNOWN_POCKET_M2)
        if not map_io._is_number(pocket) or pocket < 0:
            raise WorldFileError('unknown_pocket_m2', pocket, 'must be a finite number >= 0',
                                 path)
        return world_from_grid(grid, name=path.stem, height_m=default_height_m,
                               start_xy=extra.get('start'), source=str(path),
                               unknown_pocket_m2=float(pocket))
    if 'bounds' in doc or 'obstacles' in doc:
        return world_from_polygons(doc, path, default_height_m)
    raise WorldFileError('world', sorted(doc),
                         "neither a map_server YAML ('image') nor a polygon world ('bounds')",
                         path)
