"""Scan-fusion mapper: laser scans + estimated laser poses -> voxel model and 2D occupancy grid.

Each scan arrives in the levelled laser frame with the *estimated* laser pose in `map` at scan
time, (x, y, z, yaw): p_map = Rz(yaw) p_laser + (x, y, z). No ICP; the transform is three fused
float32 multiply-adds per point.

Voxel model. Voxels of `voxel_size_m` tile the grid's horizontal extent from its origin and
[voxel_z_min_m, voxel_z_max_m) vertically; points outside that volume are dropped and counted.
A voxel's key is `(iz * ny + iy) * nx + ix` (int32 arithmetic when the volume has < 2**31
voxels, else int64). The keys live in a dict-free, open-addressing hash table held in two numpy
arrays (int64 key, int32 id; linear probing, Fibonacci hashing, load <= 1/2, doubled when
needed); a whole scan is looked up / inserted in a few vectorised probe rounds, duplicates in
the batch included, so no sort of the scan or of the map is ever done. Consecutive points of a
scan that fall in one voxel (runs along a ring of an organised scan; about 0.4 runs per point
in the bench worlds) are collapsed first, so the table sees one lookup per run.
Per voxel (compact id in insertion order): the point count (int32) and the sum of the points'
offsets inside the voxel (float32, voxel units, so the sums keep their precision), from which
the centroid follows. A run contributes (length x the midpoint of its first and last point),
exact for points evenly spaced on a line and exact across any planar surface; measured on the
room scan of the tests, the centroid is within 0.15 mm (median), 5 mm (99 %) of the exact
one. Memory: 16 B per voxel plus 24-48 B per voxel of table (power-of-two capacities),
independent of the number of raw points.

Occupancy grid (geometry fixed at construction, frame `map`, yaw 0). Per cell three counters:
`hit_points` (points with map z in [z_min_m, z_max_m], all scans), `hit_scans` (scans with at
least one such point in the cell) and `free_scans` (scans that saw through the cell and put
no such point in it). With `hit_depth_m` > 0 an in-band point counts for the cell that holds
the point moved `hit_depth_m` farther along its horizontal ray: a return lies on a surface and
the material is behind it, so a face on a cell edge (a world made of grid cells; walls on the
grid lines of a building) marks the cell behind it, not - by the sign of the range noise - the
free cell in front, which would narrow every door by a cell on each side. A few cm covers
several noise sigmas; at a convex corner a grazing ray's point may cross into the free cell
beyond the corner. Free space uses a polar free-range profile per scan: the scan is binned
by azimuth (`n_azimuth_bins`, laser frame); each point certifies its horizontal distance
(ground and in-band points: the whole distance; points above the band: up to where the ray
leaves the band); a bin's free range is the largest certified distance but no more than its
nearest in-band hit. A cell within `free_max_range_m` whose centre lies inside its bin's free
range is seen free by that scan (this includes the cells near the scanner, under the ground
hits) unless the same scan hit it; the band test assumes the laser below `z_max_m`. Rule
(`grid()`): a cell is occupied when `hit_points >= min_hits` and - with `clear_occupied` -
`hit_scans >= free_scans` (a majority vote of the scans that observed it, ties occupied;
without it occupied stays occupied); else free when `free_scans >= 1`; else unknown.
Occupied wins within a scan, except with `see_through_frees`: a scan's returns in a cell
whose centre the same scan saw free are dropped. With `hit_depth_m` those are mostly grazing
rays pushed out of a solid cell through its other face, past a convex corner; without it,
returns that range noise put in front of a face on a cell edge. It assumes scans placed to
well under a cell: a scan placed a few cm off sees its wall's face inside the free cell in
front of it, behind that cell's centre, and loses those returns, so a wall that only such
scans saw keeps an unknown gap (measured: nav2_warehouse, real noise, 60 scans instead of 26,
its planner scanning the gaps). With `see_through_next` such a return moves on along its ray,
half a cell and then a cell, to the first cell the scan did not see through, and marks that
one: the wall cell behind a face seen a few cm in front of it. A grazing ray pushed past a
convex corner lands in free space the scan's other rays saw through, and is dropped still.

Traversed space (`add_traversed`, when `traversed_radius_m` > 0): a path a robot drove to its
end (map frame, as commanded) marks the cells within `traversed_radius_m` of it that were not
occupied at that moment; those cells are free in every later grid, whatever later scans put
there. A robot passed through them, so in a static world a later hit there is a scan placed a
little off (its pose error), and without the mark such hits close the doors behind the team.
Walls already mapped when the robot drove stay occupied. Each path is kept once per
(robot, goal_id).

Persistence (when `out_dir` is set): each accepted scan is written before it is integrated,
as `out_dir/scans/scan_NNNNNN.pcd` (binary PCD via open3d.t.io: float32 x, y, z in the laser
frame, intensity when given; NaN rows left out; no file for an empty scan) and a JSON sidecar
`scan_NNNNNN.json` with its id, pose, stamp and counts, both written to a temporary name and
renamed, the sidecar last (with `fsync`, both and the directory are fsynced);
`out_dir/mapper.json` holds the parameters. A traversed path is written (before it is applied)
as `out_dir/traversed/path_NNNNNN.json` with the number of scans merged before it.
`Mapper.load(out_dir)` replays every scan that has a sidecar and every traversed path, in
their order, and reproduces the same grid and voxel model.

Units: m, rad, ns; stage times in ms. No rclpy. Not thread-safe.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
import json
import math
import os
from pathlib import Path
import time

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.grid import FREE, GridMap, OCCUPIED, UNKNOWN

_TWO_PI = 2.0 * math.pi
_FIB = np.uint64(0x9E3779B97F4A7C15)
_EMPTY = np.int64(-1)
_SCAN_FORMAT = 'cps_mapper_scan/1'
_PARAMS_FILE = 'mapper.json'
_SCANS_DIR = 'scans'
_TRAVERSED_DIR = 'traversed'
_TRAVERSED_FORMAT = 'cps_mapper_traversed/1'


class MapperError(FieldError):
    """Bad mapper input or parameter; the message names the field and its value."""

    template = 'invalid mapper field {field!r} = {value!r}: {reason}'


# -- parameters and results -----------------------------------------------------------------
@dataclass(frozen=True)
class MapperParams:
    """Mapper configuration. Grid: `width` x `height` cells of `resolution` m, corner of cell
    (0, 0) at (origin_x, origin_y) m in `frame_id`, yaw 0."""

    origin_x: float = 0.0
    origin_y: float = 0.0
    width: int = 800                 # cells
    height: int = 600                # cells
    resolution: float = 0.1          # m per cell
    frame_id: str = 'map'
    voxel_size_m: float = 0.1
    voxel_z_min_m: float = -2.05     # voxel volume, map z (ground voxels centred on z = 0)
    voxel_z_max_m: float = 30.0
    z_min_m: float = 0.15            # obstacle band above the ground (z = 0)
    z_max_m: float = 2.5
    min_hits: int = 2                # in-band points a cell needs to be occupied
    clear_occupied: bool = True      # later scans may free occupied cells (majority vote)
    n_azimuth_bins: int = 1800       # free-range profile bins over 2 pi
    free_max_range_m: float = 30.0   # cells farther than this from the scanner are not freed
    out_dir: str | None = None       # raw scans go to out_dir/scans when set
    fsync: bool = False              # fsync each scan file and sidecar before add_scan returns
    traversed_radius_m: float = 0.0  # cells this close to a driven path stay free (0: off)
    hit_depth_m: float = 0.0         # an in-band return marks the cell this far behind it
    see_through_frees: bool = False  # a scan's returns in a cell it saw through are dropped
    see_through_next: bool = False   # ... unless the next cell along its ray was not seen
                                     # through: the return marks that one

    def __post_init__(self):
        for name in ('origin_x', 'origin_y', 'voxel_z_min_m', 'voxel_z_max_m', 'z_min_m',
                     'z_max_m'):
            _finite(name, getattr(self, name))
        for name in ('resolution', 'voxel_size_m', 'free_max_range_m'):
            if _finite(name, getattr(self, name)) <= 0:
                raise MapperError(name, getattr(self, name), 'must be > 0')
        if _finite('traversed_radius_m', self.traversed_radius_m) < 0:
            raise MapperError('traversed_radius_m', self.traversed_radius_m, 'must be >= 0')
        if _finite('hit_depth_m', self.hit_depth_m) < 0:
            raise MapperError('hit_depth_m', self.hit_depth_m, 'must be >= 0')
        for name, lo in (('width', 1), ('height', 1), ('min_hits', 1), ('n_azimuth_bins', 8)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise MapperError(name, v, f'must be an integer >= {lo}')
        if self.voxel_z_max_m <= self.voxel_z_min_m:
            raise MapperError('voxel_z_max_m', self.voxel_z_max_m,
                              f'must be > voxel_z_min_m ({self.voxel_z_min_m})')
        if self.z_max_m <= self.z_min_m:
            raise MapperError('z_max_m', self.z_max_m, f'must be > z_min_m ({self.z_min_m})')
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise MapperError('frame_id', self.frame_id, 'must be a non-empty string')
        if self.out_dir is not None and not isinstance(self.out_dir, (str, os.PathLike)):
            raise MapperError('out_dir', self.out_dir, 'must be a path or None')
        nx, ny, nz = _voxel_dims(self)
        if nx * ny * nz >= 2 ** 62:
            raise MapperError('voxel_size_m', self.voxel_size_m, 'voxel volume too large')


@dataclass(frozen=True)
class StageTimesMs:
    """Wall time of each add_scan stage (ms)."""

    validate_ms: float
    write_ms: float          # raw scan to disk (0 when out_dir is unset)
    transform_ms: float      # laser -> map, voxel keys, bounds
    voxel_ms: float          # hash lookup/insert and per-voxel accumulation
    occupied_ms: float       # in-band hits per cell
    free_ms: float           # polar profile and free cells
    total_ms: float


@dataclass(frozen=True)
class ScanRecord:
    """One accepted scan. `pose` is the laser pose in `map` (x_m, y_m, z_m, yaw_rad)."""

    scan_id: str
    seq: int
    pose: tuple[float, float, float, float]
    stamp_ns: int
    n_points: int              # finite points (stored on disk, fed to the map)
    n_nan_dropped: int         # rows with a NaN coordinate
    n_outside_dropped: int     # finite points outside the voxel volume / grid
    n_new_voxels: int
    path: str | None           # the PCD file, None when out_dir is unset
    times: StageTimesMs


@dataclass(frozen=True)
class MapperStats:
    """Totals over all scans; memory in bytes."""

    n_scans: int
    n_points: int
    n_nan_dropped: int
    n_outside_dropped: int
    n_voxels: int
    voxel_bytes: int           # per-voxel arrays + hash table (allocated capacity)
    grid_bytes: int


# -- validation helpers ---------------------------------------------------------------------
def _finite(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise MapperError(name, v, 'must be a finite number')
    return float(v)


def _voxel_dims(p: MapperParams) -> tuple[int, int, int]:
    v = p.voxel_size_m
    nx = int(math.ceil(p.width * p.resolution / v - 1e-9))
    ny = int(math.ceil(p.height * p.resolution / v - 1e-9))
    nz = int(math.ceil((p.voxel_z_max_m - p.voxel_z_min_m) / v - 1e-9))
    return nx, ny, nz


def _as_pose(pose) -> tuple[float, float, float, float]:
    try:
        vals = [pose[k] for k in range(4)]
        n = len(pose)
    except (TypeError, IndexError, KeyError):
        raise MapperError('laser_pose_map', pose, 'must be (x, y, z, yaw)') from None
    if n != 4:
        raise MapperError('laser_pose_map', pose, f'must have 4 values, has {n}')
    return tuple(_finite(f'laser_pose_map[{k}]', v) for k, v in enumerate(vals))


def _as_stamp(stamp_ns) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) \
            or stamp_ns < 0:
        raise MapperError('stamp_ns', stamp_ns, 'must be an integer >= 0 (ns)')
    return int(stamp_ns)


def _as_points(points, want_intensity: bool):
    """(x, y, z, intensity|None) as contiguous float32 1D arrays, from a structured array with
    fields x, y, z [, intensity] or a float (N, >=3) array (column 3 = intensity). The
    intensity is only converted when `want_intensity`."""
    if not isinstance(points, np.ndarray):
        try:
            points = np.asarray(points)
        except (ValueError, TypeError):
            raise MapperError('points', type(points).__name__, 'not an array') from None
    names = points.dtype.names
    if names is not None:
        missing = [c for c in ('x', 'y', 'z') if c not in names]
        if missing:
            raise MapperError('points.dtype', str(points.dtype), f'has no field(s) {missing}')
        if points.ndim != 1:
            points = points.reshape(-1)
        cols = [points[c] for c in ('x', 'y', 'z')]
        for c, a in zip('xyz', cols):
            if a.dtype.kind != 'f' or a.ndim != 1:
                raise MapperError(f'points.dtype[{c!r}]', str(a.dtype),
                                  'must be a scalar float field')
        inten = points['intensity'] if 'intensity' in names else None
        if inten is not None and (inten.dtype.kind not in 'fiu' or inten.ndim != 1):
            raise MapperError("points.dtype['intensity']", str(inten.dtype),
                              'must be a scalar number field')
    else:
        if points.dtype.kind != 'f':
            raise MapperError('points.dtype', str(points.dtype), 'must be float32 or float64')
        if points.ndim != 2 or points.shape[1] < 3:
            raise MapperError('points.shape', points.shape, 'must be (N, 3) or (N, >=3)')
        cols = [points[:, k] for k in range(3)]
        inten = points[:, 3] if points.shape[1] >= 4 else None
    x, y, z = (np.ascontiguousarray(a, dtype=np.float32) for a in cols)
    if not want_intensity:
        inten = None
    if inten is not None:
        inten = np.ascontiguousarray(inten, dtype=np.float32)
    return x, y, z, inten


def _as_scan_id(scan_id, seq: int, taken) -> str:
    if scan_id is None:
        sid = f'scan_{seq:06d}'
        while sid in taken:
            sid += '_'
        return sid
    if isinstance(scan_id, bool) or not isinstance(scan_id, (str, int, np.integer)):
        raise MapperError('scan_id', scan_id, 'must be a string, an integer or None')
    sid = str(scan_id)
    if not sid or len(sid) > 200 or not sid.isprintable():
        raise MapperError('scan_id', scan_id, 'must be 1..200 printable characters')
    if sid in taken:
        raise MapperError('scan_id', scan_id, 'already used by an accepted scan')
    return sid


# -- the voxel hash table -------------------------------------------------------------------
class _VoxelTable:
    """Open-addressing int64 key -> int32 id table in numpy arrays (linear probing)."""

    def __init__(self, bits: int = 16):
        self._alloc(bits)
        self.n = 0

    def _alloc(self, bits: int):
        self.bits = bits
        self.keys = np.full(1 << bits, _EMPTY, dtype=np.int64)
        self.ids = np.zeros(1 << bits, dtype=np.int32)
        self._shift = np.uint64(64 - bits)
        self._mask = np.int64((1 << bits) - 1)

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.ids.nbytes

    def _home(self, keys: np.ndarray) -> np.ndarray:
        return ((keys.view(np.uint64) * _FIB) >> self._shift).view(np.int64)

    def reserve(self, n_total: int):
        """Grow so that `n_total` keys keep the load at or below 1/2."""
        bits = self.bits
        while (1 << bits) < 2 * n_total:
            bits += 1
        if bits == self.bits:
            return
        used = self.keys >= 0
        keys, ids = self.keys[used], self.ids[used]
        self._alloc(bits)
        self._place(keys, ids)

    def _place(self, keys: np.ndarray, ids: np.ndarray):
        """Insert distinct keys into the freshly allocated (empty) table, with their ids.
        In order of home slot, linear probing puts key i at max(home_i, pos_{i-1} + 1), a
        running maximum; keys that run past the end wrap and are probed from slot 0."""
        cap = 1 << self.bits
        home = self._home(keys)
        nb = max(1, int(keys.shape[0]).bit_length())
        if self.bits + nb <= 63:          # argsort by one plain (SIMD) sort of home|index
            packed = np.sort((home << nb) | np.arange(keys.shape[0], dtype=np.int64))
            order = packed & ((1 << nb) - 1)
            h = packed >> nb
        else:
            order = np.argsort(home)
            h = home[order]
        i = np.arange(h.shape[0])
        pos = np.maximum.accumulate(h - i) + i
        ok = pos < cap
        sel = order[ok]
        self.keys[pos[ok]] = keys[sel]
        self.ids[pos[ok]] = ids[sel]
        if not ok.all():
            rest = order[~ok]
            self._probe_place(keys[rest], ids[rest], np.zeros(rest.shape[0], np.int64))

    def _probe_place(self, keys: np.ndarray, ids: np.ndarray, slot: np.ndarray):
        """Insert distinct absent keys by vectorised probing from `slot`."""
        idx = np.arange(keys.shape[0])
        while idx.size:
            s = slot[idx]
            k = keys[idx]
            emp = self.keys[s] == _EMPTY
            es, ek = s[emp], k[emp]
            self.keys[es] = ek
            won = self.keys[es] == ek
            self.ids[es[won]] = ids[idx[emp][won]]
            done = np.zeros(idx.shape[0], dtype=bool)
            done[np.flatnonzero(emp)[won]] = True
            idx = idx[~done]
            slot[idx] = (slot[idx] + 1) & self._mask

    def lookup_insert(self, keys: np.ndarray) -> tuple[np.ndarray, int]:
        """Ids of `keys` (int64 >= 0, duplicates allowed); absent keys get new ids n, n+1, ...
        in order of first claim. Returns (ids int32, number of new keys)."""
        n0 = self.n
        self.reserve(n0 + keys.shape[0])
        out = np.empty(keys.shape[0], dtype=np.int32)
        tk, tid, mask = self.keys, self.ids, self._mask
        s = self._home(keys)
        k = keys
        idx = None                                   # None: all points still pending
        while True:
            cur = tk[s]
            hit = cur == k
            emp = cur == _EMPTY
            if idx is None:
                out[hit] = tid[s[hit]]
            else:
                out[idx[hit]] = tid[s[hit]]
            settled = hit
            if emp.any():
                pe = np.flatnonzero(emp)
                es, ek = s[pe], k[pe]
                tk[es] = ek                          # racing claims: one key wins a slot
                won = tk[es] == ek
                pw = pe[won]
                ws = es[won]
                tag = pw.astype(np.int32)            # one representative writer per slot
                tid[ws] = tag
                rep = tid[ws] == tag
                nrep = int(np.count_nonzero(rep))
                tid[ws[rep]] = np.arange(self.n, self.n + nrep, dtype=np.int32)
                self.n += nrep
                if idx is None:
                    out[pw] = tid[ws]
                else:
                    out[idx[pw]] = tid[ws]
                settled = settled.copy()
                settled[pw] = True
            if settled.all():
                break
            keep = np.flatnonzero(~settled)
            idx = keep if idx is None else idx[keep]
            k = k[keep]
            s = (s[keep] + 1) & mask
        return out, self.n - n0

    def items(self) -> tuple[np.ndarray, np.ndarray]:
        used = self.keys >= 0
        return self.keys[used], self.ids[used]


# -- the mapper -----------------------------------------------------------------------------
class Mapper:
    """Fuses laser scans at estimated poses into a voxel model and an occupancy grid."""

    def __init__(self, params: MapperParams | None = None, _resume: bool = False):
        p = params if params is not None else MapperParams()
        if not isinstance(p, MapperParams):
            raise MapperError('params', type(p).__name__, 'must be a MapperParams')
        self.params = p
        self._nx, self._ny, self._nz = _voxel_dims(p)
        v = p.voxel_size_m
        self._inv_v = 1.0 / v
        # voxel-unit bounds of the grid's horizontal extent and of the z range
        self._ux_max = np.float32(p.width * p.resolution / v)
        self._uy_max = np.float32(p.height * p.resolution / v)
        self._uz_max = np.float32((p.voxel_z_max_m - p.voxel_z_min_m) / v)
        self._band_lo = np.float32((p.z_min_m - p.voxel_z_min_m) / v)
        self._band_hi = np.float32((p.z_max_m - p.voxel_z_min_m) / v)
        self._same_cells = abs(v - p.resolution) < 1e-12
        # int32 keys (fast SIMD arithmetic) when the voxel volume allows, else int64
        self._key_dtype = np.int32 if self._nx * self._ny * self._nz < 2 ** 31 else np.int64
        self._table = _VoxelTable()
        self._cap = 0
        self._count = np.zeros(0, np.int32)
        self._sum = [np.zeros(0, np.float32) for _ in range(3)]
        self._ones = np.ones(0, np.int32)
        shape = (p.height, p.width)
        self._hit_points = np.zeros(shape, np.int32)
        self._hit_scans = np.zeros(shape, np.int32)
        self._free_scans = np.zeros(shape, np.int32)
        self._traversed = np.zeros(shape, bool)
        self._traversals: list[tuple[str, str]] = []       # (robot, goal_id) in order
        # cell-centre offsets from the grid origin (m), float64 for exact differences
        self._cx = p.origin_x + (np.arange(p.width) + 0.5) * p.resolution
        self._cy = p.origin_y + (np.arange(p.height) + 0.5) * p.resolution
        self._records: list[ScanRecord] = []
        self._ids: set[str] = set()
        self._seq = 0
        self._last_stamp = 0
        self._n_points = self._n_nan = self._n_out = 0
        self._scan_dir = None
        self._trav_dir = None
        if p.out_dir is not None:
            root = Path(p.out_dir)
            self._scan_dir = root / _SCANS_DIR
            self._trav_dir = root / _TRAVERSED_DIR
            if not _resume and self._scan_dir.is_dir() and any(
                    self._scan_dir.glob('scan_*.json')):
                raise MapperError('out_dir', str(root),
                                  'already holds scans; use Mapper.load to continue it')
            self._scan_dir.mkdir(parents=True, exist_ok=True)
            doc = {k: v for k, v in asdict(p).items() if k != 'out_dir'}
            _atomic_write_text(root / _PARAMS_FILE, json.dumps(doc, indent=1), p.fsync)

    # -- public API ------------------------------------------------------------------------
    @property
    def scan_records(self) -> list[ScanRecord]:
        """The accepted scans in order (a copy of the list)."""
        return list(self._records)

    @property
    def n_voxels(self) -> int:
        return self._table.n

    def stats(self) -> MapperStats:
        vb = self._table.nbytes + self._count.nbytes + sum(a.nbytes for a in self._sum)
        gb = self._hit_points.nbytes + self._hit_scans.nbytes + self._free_scans.nbytes \
            + self._traversed.nbytes
        return MapperStats(n_scans=len(self._records), n_points=self._n_points,
                           n_nan_dropped=self._n_nan, n_outside_dropped=self._n_out,
                           n_voxels=self._table.n, voxel_bytes=int(vb), grid_bytes=int(gb))

    def add_scan(self, points_laser, laser_pose_map, stamp_ns: int,
                 scan_id=None) -> ScanRecord:
        """Integrate one scan. `points_laser`: structured (x, y, z[, intensity]) or float
        (N, >=3) array in the levelled laser frame (m); `laser_pose_map`: (x, y, z, yaw) of the
        laser in `map` (m, rad); `stamp_ns`: scan time. NaN rows are dropped and counted;
        other bad input raises MapperError. The scan is on disk (out_dir set) before the
        call returns."""
        t0 = time.perf_counter()
        pose = _as_pose(laser_pose_map)
        stamp = _as_stamp(stamp_ns)
        x, y, z, inten = _as_points(points_laser, self._scan_dir is not None)
        x, y, z, inten, n_nan = _drop_nan(x, y, z, inten)
        sid = _as_scan_id(scan_id, self._seq, self._ids)
        t1 = time.perf_counter()
        path = None
        if self._scan_dir is not None:
            path = self._write_scan(self._seq, sid, pose, stamp, x, y, z, inten, n_nan)
        write_ms = (time.perf_counter() - t1) * 1e3 if self._scan_dir is not None else 0.0
        return self._integrate(sid, pose, stamp, x, y, z, n_nan, path,
                               (t1 - t0) * 1e3, write_ms, t0)

    def add_traversed(self, path_xy, robot: str = '', goal_id: str = '') -> int:
        """A robot drove `path_xy` ((N, 2+) map x, y in m, as commanded) to its end: the
        cells within `traversed_radius_m` of it that are not occupied now stay free from now
        on. Returns the number of cells newly marked; 0 when the radius is 0 or the path
        (robot, goal_id) was applied before. Bad input raises MapperError. The path is on
        disk (out_dir set) before it is applied."""
        xy = self._as_path(path_xy)
        key = (str(robot), str(goal_id))
        if self.params.traversed_radius_m <= 0 or (goal_id and key in self._traversals):
            return 0
        if self._trav_dir is not None:
            self._trav_dir.mkdir(parents=True, exist_ok=True)
            doc = {'format': _TRAVERSED_FORMAT, 'seq': len(self._traversals),
                   'after_scans': len(self._records), 'robot': key[0], 'goal_id': key[1],
                   'radius_m': self.params.traversed_radius_m, 'xy': xy.tolist()}
            _atomic_write_text(self._trav_dir / f'path_{len(self._traversals):06d}.json',
                               json.dumps(doc), self.params.fsync)
        return self._apply_traversed(xy, key)

    @property
    def traversals(self) -> list[tuple[str, str]]:
        """(robot, goal_id) of every traversed path applied, in order."""
        return list(self._traversals)

    def grid(self, stamp_ns: int | None = None) -> GridMap:
        """The occupancy grid (int8: -1 unknown, 0 free, 100 occupied); stamp = last scan's
        unless given. Rule in the module docstring."""
        p = self.params
        occ = self._occupied()
        data = np.full(occ.shape, UNKNOWN, dtype=np.int8)
        data[self._free_scans > 0] = FREE
        data[occ] = OCCUPIED
        data[self._traversed] = FREE
        return GridMap(data=data, resolution=p.resolution, origin_x=p.origin_x,
                       origin_y=p.origin_y, origin_yaw=0.0, frame_id=p.frame_id,
                       stamp_ns=self._last_stamp if stamp_ns is None else _as_stamp(stamp_ns))

    def cell_counts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the per-cell (hit_points, hit_scans, free_scans) counters, (h, w)."""
        return self._hit_points.copy(), self._hit_scans.copy(), self._free_scans.copy()

    def model_points(self, max_points: int | None = None, seed=0,
                     centres: bool = False) -> np.ndarray:
        """(N, 3) float32 map points, one per voxel: the centroid of its points (or, with
        `centres`, the voxel centre), in voxel id order; a uniform random subset of
        `max_points` (sorted by id) when there are more."""
        n = self._table.n
        if max_points is not None:
            if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) \
                    or max_points < 0:
                raise MapperError('max_points', max_points, 'must be an integer >= 0 or None')
        keys, ids = self._table.items()
        key_by_id = np.empty(n, np.int64)
        key_by_id[ids] = keys
        sel = None
        if max_points is not None and max_points < n:
            rng = np.random.default_rng(seed)
            sel = np.sort(rng.choice(n, size=int(max_points), replace=False))
            key_by_id = key_by_id[sel]
        ix = key_by_id % self._nx
        rest = key_by_id // self._nx
        iy = rest % self._ny
        iz = rest // self._ny
        p = self.params
        v = p.voxel_size_m
        base = (p.origin_x, p.origin_y, p.voxel_z_min_m)
        out = np.empty((key_by_id.shape[0], 3), np.float32)
        if centres:
            for k, ik in enumerate((ix, iy, iz)):
                out[:, k] = (ik + 0.5) * v + base[k]
        else:
            cnt = self._count[:n] if sel is None else self._count[sel]
            for k, ik in enumerate((ix, iy, iz)):
                sk = self._sum[k][:n] if sel is None else self._sum[k][sel]
                out[:, k] = (ik + sk / cnt) * v + base[k]
        return out

    def voxel_counts(self) -> np.ndarray:
        """(n_voxels,) int32 point count per voxel, in voxel id order."""
        return self._count[:self._table.n].copy()

    def export_ply(self, path) -> int:
        """Write the merged model (one point per voxel, centroids, with a float `count`
        attribute) as a binary PLY via open3d.t.io. Returns the number of points written."""
        import open3d as o3d

        pts = self.model_points()
        pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
        pcd.point['count'] = o3d.core.Tensor(
            self.voxel_counts().astype(np.float32).reshape(-1, 1))
        path = str(path)
        if not o3d.t.io.write_point_cloud(path, pcd, write_ascii=False, compressed=False):
            raise MapperError('path', path, 'open3d could not write the PLY file')
        return int(pts.shape[0])

    @classmethod
    def load(cls, out_dir, params: MapperParams | None = None) -> 'Mapper':
        """Rebuild a mapper from `out_dir` (its mapper.json, or `params`, and every scan with a
        sidecar, replayed in sequence order). New scans continue in the same directory."""
        import open3d as o3d

        root = Path(out_dir)
        if params is None:
            pf = root / _PARAMS_FILE
            try:
                doc = json.loads(pf.read_text())
            except (OSError, ValueError) as exc:
                raise MapperError('out_dir', str(root), f'cannot read {pf.name}: {exc}') \
                    from None
            known = {f.name for f in fields(MapperParams)}
            params = MapperParams(**{k: v for k, v in doc.items() if k in known})
        params = replace(params, out_dir=str(root))
        m = cls(params, _resume=True)
        side = [(int(meta['seq']), f, meta) for f, meta in
                _read_records(m._scan_dir, 'scan_*.json', _SCAN_FORMAT, 'scan sidecar')]
        side.sort(key=lambda t: t[0])
        trav = [(int(doc['seq']), int(doc['after_scans']), doc) for _, doc in
                _read_records(m._trav_dir, 'path_*.json', _TRAVERSED_FORMAT, 'traversed path')]
        trav.sort(key=lambda t: t[0])

        def replay_traversed(n_scans):
            while trav and trav[0][1] <= n_scans:
                doc = trav.pop(0)[2]
                m._apply_traversed(m._as_path(doc['xy']),
                                   (str(doc['robot']), str(doc['goal_id'])))

        for seq, f, meta in side:
            replay_traversed(len(m._records))
            n = int(meta['n_points'])
            pcd_path = None
            if n == 0:
                x = y = z = np.zeros(0, np.float32)
            else:
                pcd_path = m._scan_dir / str(meta['file'])
                xyz = _read_scan_pcd(pcd_path)
                if xyz is None:                              # not our layout: let open3d read
                    pcd = o3d.t.io.read_point_cloud(str(pcd_path))
                    xyz = pcd.point.positions.numpy() if 'positions' in pcd.point else None
                if xyz is None or xyz.shape[0] != n:
                    raise MapperError('scan file', str(pcd_path),
                                      f'missing or not {n} points as its sidecar says')
                x, y, z = (np.ascontiguousarray(xyz[:, k], np.float32) for k in range(3))
            pose = _as_pose(meta['pose'])
            stamp = _as_stamp(meta['stamp_ns'])
            sid = _as_scan_id(meta['scan_id'], seq, m._ids)
            m._seq = seq
            m._integrate(sid, pose, stamp, x, y, z, int(meta.get('n_nan_dropped', 0)),
                         None if pcd_path is None else str(pcd_path), 0.0, 0.0,
                         time.perf_counter())
        replay_traversed(math.inf)          # paths after the last scan on disk
        return m

    # -- internals -------------------------------------------------------------------------
    def _occupied(self) -> np.ndarray:
        """(h, w) bool: occupied by the counters (traversed cells not excluded)."""
        p = self.params
        occ = self._hit_points >= p.min_hits
        if p.clear_occupied:
            occ &= self._hit_scans >= self._free_scans
        return occ

    @staticmethod
    def _as_path(path_xy) -> np.ndarray:
        try:
            xy = np.asarray(path_xy, dtype=float)
        except (TypeError, ValueError):
            raise MapperError('path_xy', type(path_xy).__name__,
                              'must be an (N, 2) array of map x, y') from None
        if xy.ndim != 2 or xy.shape[0] < 1 or xy.shape[1] < 2:
            raise MapperError('path_xy', f'shape {xy.shape}', 'must be an (N >= 1, 2+) array')
        xy = np.ascontiguousarray(xy[:, :2])
        bad = ~np.isfinite(xy).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise MapperError(f'path_xy[{k}]', xy[k].tolist(), 'must be finite')
        return xy

    def _apply_traversed(self, xy: np.ndarray, key) -> int:
        """Mark the cells within the radius of the polyline `xy` (densified to a quarter
        cell; cell centres within the radius of those points) that are not occupied now."""
        from scipy.ndimage import distance_transform_edt
        from scipy.spatial import cKDTree

        p = self.params
        res = p.resolution
        self._traversals.append(key)
        seg = np.diff(xy, axis=0)
        n_seg = np.maximum(np.ceil(np.hypot(*seg.T) / (0.25 * res)).astype(int), 1) \
            if len(xy) > 1 else np.zeros(0, int)
        if n_seg.size:
            start = np.repeat(np.arange(seg.shape[0]), n_seg)
            frac = (np.arange(start.size) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)) \
                / np.repeat(n_seg, n_seg)
            pts = np.vstack([xy[start] + frac[:, None] * seg[start], xy[-1:]])
        else:
            pts = xy
        u = np.floor((pts[:, 0] - p.origin_x) / res).astype(np.int64)
        v = np.floor((pts[:, 1] - p.origin_y) / res).astype(np.int64)
        pad = int(math.ceil(p.traversed_radius_m / res)) + 1
        i0, j0 = max(int(u.min()) - pad, 0), max(int(v.min()) - pad, 0)
        i1, j1 = min(int(u.max()) + pad + 1, p.width), min(int(v.max()) + pad + 1, p.height)
        if i0 >= i1 or j0 >= j1:
            return 0
        inside = (u >= i0) & (u < i1) & (v >= j0) & (v < j1)
        seed = np.ones((j1 - j0, i1 - i0), bool)
        seed[v[inside] - j0, u[inside] - i0] = False
        # cells whose centre may be within the radius (EDT to the points' cells), then the
        # exact distance from those centres to the points (KD-tree)
        near = distance_transform_edt(seed) * res <= p.traversed_radius_m + res
        jj, ii = np.nonzero(near)
        cxy = np.column_stack([self._cx[ii + i0], self._cy[jj + j0]])
        d, _ = cKDTree(pts).query(cxy, distance_upper_bound=p.traversed_radius_m)
        near[jj[~np.isfinite(d)], ii[~np.isfinite(d)]] = False
        crop = (slice(j0, j1), slice(i0, i1))
        new = near & ~self._occupied()[crop] & ~self._traversed[crop]
        self._traversed[crop] |= new
        return int(new.sum())

    def _write_scan(self, seq, sid, pose, stamp, x, y, z, inten, n_nan) -> str | None:
        """Scan file (binary PCD; none for an empty scan) then its JSON sidecar, each written
        to a temporary name and renamed. Returns the PCD path."""
        import open3d as o3d

        stem = f'scan_{seq:06d}'
        d = self._scan_dir
        final = None
        if x.shape[0]:
            pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.stack([x, y, z], axis=1)))
            if inten is not None:
                pcd.point['intensity'] = o3d.core.Tensor(inten.reshape(-1, 1))
            tmp = d / f'{stem}.tmp.pcd'
            final = d / f'{stem}.pcd'
            if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False,
                                              compressed=False):
                raise MapperError('out_dir', str(self.params.out_dir),
                                  f'open3d could not write {tmp.name}')
            if self.params.fsync:
                _fsync_path(tmp)
            os.replace(tmp, final)
        meta = {'format': _SCAN_FORMAT, 'seq': seq, 'scan_id': sid, 'pose': list(pose),
                'stamp_ns': stamp, 'n_points': int(x.shape[0]), 'n_nan_dropped': n_nan,
                'file': None if final is None else final.name,
                'frame_id': self.params.frame_id,
                'points_frame': 'laser (levelled, yaw about z)'}
        _atomic_write_text(d / f'{stem}.json', json.dumps(meta), self.params.fsync)
        if self.params.fsync:
            _fsync_path(d)
        return None if final is None else str(final)

    def _ensure_capacity(self, n: int):
        if n <= self._cap:
            return
        cap = max(1024, self._cap)
        while cap < n:
            cap *= 2
        cnt = np.zeros(cap, np.int32)
        cnt[:self._cap] = self._count
        self._count = cnt
        for k in range(3):
            s = np.zeros(cap, np.float32)
            s[:self._cap] = self._sum[k]
            self._sum[k] = s
        self._cap = cap

    def _integrate(self, sid, pose, stamp, x, y, z, n_nan, path, validate_ms, write_ms,
                   t0) -> ScanRecord:
        p = self.params
        t2 = time.perf_counter()
        tx, ty, tz, yaw = pose
        n = x.shape[0]
        f32 = np.float32
        iv = self._inv_v
        c, s = math.cos(yaw), math.sin(yaw)
        # laser -> map in voxel units of the volume (origin = grid corner, voxel_z_min_m)
        ux = x * f32(c * iv)
        ux -= y * f32(s * iv)
        ux += f32((tx - p.origin_x) * iv)
        uy = x * f32(s * iv)
        uy += y * f32(c * iv)
        uy += f32((ty - p.origin_y) * iv)
        uz = z * f32(iv)
        uz += f32((tz - p.voxel_z_min_m) * iv)
        n_in = n
        if n and not (ux.min() >= 0 and ux.max() < self._ux_max and uy.min() >= 0
                      and uy.max() < self._uy_max and uz.min() >= 0
                      and uz.max() < self._uz_max):
            inside = (ux >= 0) & (ux < self._ux_max)
            inside &= (uy >= 0) & (uy < self._uy_max)
            inside &= (uz >= 0) & (uz < self._uz_max)
            n_in = int(np.count_nonzero(inside))
            ux, uy, uz = ux[inside], uy[inside], uz[inside]
        kt = self._key_dtype
        flx, fly, flz = np.floor(ux), np.floor(uy), np.floor(uz)
        ix, iy = flx.astype(kt), fly.astype(kt)
        key = flz.astype(kt)
        key *= kt(self._ny)
        key += iy
        key *= kt(self._nx)
        key += ix
        band = (uz >= self._band_lo) & (uz <= self._band_hi)
        if p.hit_depth_m > 0:
            # each in-band return marks the cell `hit_depth_m` behind it along its horizontal
            # ray: the material is behind the surface, so a wall face on a cell boundary
            # marks the wall's cell and not, by the sign of the range noise, the free one
            xl, yl = (x, y) if n_in == n else (x[inside], y[inside])
            xb, yb = xl[band], yl[band]
            dh = np.hypot(xb, yb)
            np.maximum(dh, f32(1e-6), out=dh)
            vx, vy = xb / dh, yb / dh                      # unit horizontal ray
            sc = f32(p.hit_depth_m * iv)
            r = f32(p.voxel_size_m / p.resolution)
            gdx, gdy = vx * f32(c) - vy * f32(s), vx * f32(s) + vy * f32(c)   # map frame
            bx = (ux[band] + gdx * sc) * r
            by = (uy[band] + gdy * sc) * r
            ci = np.clip(np.floor(bx), 0, p.width - 1).astype(np.int32)
            cj = np.clip(np.floor(by), 0, p.height - 1).astype(np.int32)
        elif self._same_cells:
            ci, cj = ix[band], iy[band]
        else:
            r = f32(p.voxel_size_m / p.resolution)
            ci = (ux[band] * r).astype(np.int32)
            cj = (uy[band] * r).astype(np.int32)
            np.minimum(ci, p.width - 1, out=ci)
            np.minimum(cj, p.height - 1, out=cj)
        ux -= flx                                          # offsets inside the voxel, [0, 1)
        uy -= fly
        uz -= flz
        # consecutive points in one voxel (an organised scan's rings) collapse to one run
        if n_in > 1:
            brk = np.empty(n_in, bool)
            brk[0] = True
            np.not_equal(key[1:], key[:-1], out=brk[1:])
            heads = np.flatnonzero(brk)
        else:
            heads = np.arange(n_in)
        use_runs = heads.shape[0] < 0.7 * n_in
        if use_runs:
            rkey = key[heads].astype(np.int64)
            rlen = np.diff(heads, append=n_in).astype(np.int32)
            last = np.append(heads[1:], n_in) - 1
            w = rlen.astype(np.float32) * f32(0.5)
            fr = [(u[heads] + u[last]) * w for u in (ux, uy, uz)]
        else:
            rkey = key.astype(np.int64)
            if self._ones.shape[0] < n_in:
                self._ones = np.ones(max(n_in, 2 * self._ones.shape[0]), np.int32)
            rlen = self._ones[:n_in]
            fr = [ux, uy, uz]
        t3 = time.perf_counter()
        ids, n_new = self._table.lookup_insert(rkey)
        self._ensure_capacity(self._table.n)
        np.add.at(self._count, ids, rlen)
        for k in range(3):
            np.add.at(self._sum[k], ids, fr[k])
        t4 = time.perf_counter()
        # in-band hits per cell, over the bounding window of the hit cells
        fwin = self._free_window(x, y, z, pose)
        if p.see_through_frees and p.see_through_next and p.hit_depth_m > 0 and \
                fwin is not None and ci.shape[0]:
            ci, cj = self._move_on(ci, cj, bx, by, gdx, gdy, fwin)
        t5 = time.perf_counter()
        if ci.shape[0]:
            i0, i1 = int(ci.min()), int(ci.max()) + 1
            j0, j1 = int(cj.min()), int(cj.max()) + 1
            flat = (cj - j0) * (i1 - i0)
            flat += ci - i0
            cnt = np.bincount(flat, minlength=(j1 - j0) * (i1 - i0)).reshape(j1 - j0, i1 - i0)
            hit = cnt > 0
            if fwin is not None:
                fi0, fi1, fj0, fj1, free = fwin
                a0, a1 = max(i0, fi0), min(i1, fi1)
                b0, b1 = max(j0, fj0), min(j1, fj1)
                if a1 > a0 and b1 > b0:
                    hs = (slice(b0 - j0, b1 - j0), slice(a0 - i0, a1 - i0))
                    fs = (slice(b0 - fj0, b1 - fj0), slice(a0 - fi0, a1 - fi0))
                    if p.see_through_frees:
                        # the scan saw through the cell's centre: its returns there are a
                        # grazing ray pushed past a corner or range noise, not material
                        sub = cnt[hs]
                        sub[free[fs]] = 0
                        hit = cnt > 0
                    else:
                        free[fs] &= ~hit[hs]           # occupied wins within a scan
            self._hit_points[j0:j1, i0:i1] += cnt.astype(np.int32)
            self._hit_scans[j0:j1, i0:i1] += hit
        if fwin is not None:
            fi0, fi1, fj0, fj1, free = fwin
            self._free_scans[fj0:fj1, fi0:fi1] += free
        t6 = time.perf_counter()
        self._n_points += n
        self._n_nan += n_nan
        self._n_out += n - n_in
        self._last_stamp = stamp
        times = StageTimesMs(validate_ms=validate_ms, write_ms=write_ms,
                             transform_ms=(t3 - t2) * 1e3, voxel_ms=(t4 - t3) * 1e3,
                             occupied_ms=(t6 - t5) * 1e3, free_ms=(t5 - t4) * 1e3,
                             total_ms=(t6 - t0) * 1e3)
        rec = ScanRecord(scan_id=sid, seq=self._seq, pose=pose, stamp_ns=stamp, n_points=n,
                         n_nan_dropped=n_nan, n_outside_dropped=n - n_in, n_new_voxels=n_new,
                         path=path, times=times)
        self._records.append(rec)
        self._ids.add(sid)
        self._seq += 1
        return rec

    def _move_on(self, ci, cj, bx, by, gdx, gdy, fwin):
        """`see_through_next`: the returns in cells whose centre the scan saw through move
        on along their rays (half a cell, then a cell) to the first cell it did not see
        through; those with none stay (`see_through_frees` drops them). A scan placed a few
        cm in front of a wall sees its face in the free cell before it, behind that cell's
        centre: the wall cell behind gets the return, and the wall no gap. A grazing ray
        pushed past a convex corner lands in the free space beyond it, which the scan's
        other rays saw through, and is dropped still."""
        p = self.params
        fi0, fi1, fj0, fj1, free = fwin

        def seen_through(a, b):
            ok = (a >= fi0) & (a < fi1) & (b >= fj0) & (b < fj1)
            out = np.zeros(a.shape, bool)
            out[ok] = free[b[ok] - fj0, a[ok] - fi0]
            return out

        t = np.flatnonzero(seen_through(ci, cj))
        if t.size == 0:
            return ci, cj
        ci, cj = ci.copy(), cj.copy()
        for step in (0.5, 1.0):
            ni = np.clip(np.floor(bx[t] + gdx[t] * step), 0, p.width - 1).astype(np.int32)
            nj = np.clip(np.floor(by[t] + gdy[t] * step), 0, p.height - 1).astype(np.int32)
            ok = ~seen_through(ni, nj)
            ci[t[ok]], cj[t[ok]] = ni[ok], nj[ok]
            t = t[~ok]
            if t.size == 0:
                break
        return ci, cj

    def _free_window(self, x, y, z, pose):
        """Polar free-range profile of the scan -> (i0, i1, j0, j1, free): the cells of that
        window whose centres the scan saw free (None when it saw nothing)."""
        p = self.params
        if x.shape[0] == 0:
            return None
        tx, ty, tz, yaw = pose
        f32 = np.float32
        nb = p.n_azimuth_bins
        k = nb / _TWO_PI
        d2 = x * x
        d2 += y * y                                        # squared horizontal distance
        a = np.arctan2(y, x)
        a *= f32(k)
        a += f32(nb)
        b = a.astype(np.int32)                             # in [nb/2, 3nb/2]
        hi_z = f32(p.z_max_m - tz)                         # band top, laser frame
        lo_z = f32(p.z_min_m - tz)
        above = z > hi_z
        cert2 = d2
        if above.any():                                    # up to where the ray leaves the band
            cert2 = d2.copy()
            cert2[above] *= (max(hi_z, f32(0)) / z[above]) ** 2
        acc_max = np.zeros(2 * nb + 1, np.float32)
        np.maximum.at(acc_max, b, cert2)
        inband = (z >= lo_z) & ~above
        acc_min = np.full(2 * nb + 1, np.inf, np.float32)
        np.minimum.at(acc_min, b[inband], d2[inband])
        prof_max = np.maximum(acc_max[:nb], acc_max[nb:2 * nb])
        prof_max[0] = max(prof_max[0], acc_max[2 * nb])
        prof_min = np.minimum(acc_min[:nb], acc_min[nb:2 * nb])
        prof_min[0] = min(prof_min[0], acc_min[2 * nb])
        prof2 = np.minimum(prof_max, prof_min)             # squared free range per bin
        rmax = min(math.sqrt(float(prof2.max())), p.free_max_range_m)
        if rmax <= 0:
            return None
        np.minimum(prof2, f32(rmax * rmax), out=prof2)
        prof2_ext = prof2[np.arange(2 * nb + 1) % nb]
        res = p.resolution
        i0 = max(0, int(math.floor((tx - rmax - p.origin_x) / res)))
        i1 = min(p.width, int(math.ceil((tx + rmax - p.origin_x) / res)) + 1)
        j0 = max(0, int(math.floor((ty - rmax - p.origin_y) / res)))
        j1 = min(p.height, int(math.ceil((ty + rmax - p.origin_y) / res)) + 1)
        if i1 <= i0 or j1 <= j0:
            return None
        dx = (self._cx[i0:i1] - tx).astype(np.float32)
        dy = (self._cy[j0:j1] - ty).astype(np.float32)
        d2 = dx[None, :] ** 2 + dy[:, None] ** 2
        ac = np.arctan2(dy[:, None], dx[None, :])
        ac -= f32(math.remainder(yaw, _TWO_PI))
        ac *= f32(k)
        ac += f32(nb)
        np.clip(ac, 0, 2 * nb, out=ac)
        free = d2 <= prof2_ext.take(ac.astype(np.int32))
        return i0, i1, j0, j1, free


def _drop_nan(x, y, z, inten):
    if x.shape[0] and np.isfinite(x + y + z).all():      # fast path: all finite
        return x, y, z, inten, 0
    ok = np.isfinite(x)
    ok &= np.isfinite(y)
    ok &= np.isfinite(z)
    if ok.all():
        return x, y, z, inten, 0
    bad = np.flatnonzero(~ok)
    nan = np.isnan(x[bad]) | np.isnan(y[bad]) | np.isnan(z[bad])
    if not nan.all():
        r = int(bad[np.flatnonzero(~nan)[0]])
        raise MapperError('points', f'row {r} = ({x[r]}, {y[r]}, {z[r]})',
                          'coordinates must be finite (NaN rows are dropped, inf is an error)')
    keep = np.flatnonzero(ok)
    inten = None if inten is None else inten[keep]
    return x[keep], y[keep], z[keep], inten, int(bad.shape[0])


def _read_scan_pcd(path) -> np.ndarray | None:
    """(N, 3) float32 x, y, z of a binary PCD as `_write_scan` writes it (float32 fields, one
    value each, x y z first), read with numpy (open3d's PCD reader is ~10x slower); None when
    the file has another layout."""
    try:
        with open(path, 'rb') as f:
            head = {}
            for _ in range(16):
                line = f.readline().decode('ascii', 'replace').strip()
                if line.startswith('#') or not line:
                    continue
                k, _, v = line.partition(' ')
                head[k] = v.split()
                if k == 'DATA':
                    break
            data = f.read()
    except OSError:
        return None
    names = head.get('FIELDS', [])
    ok = (head.get('DATA') == ['binary'] and names[:3] == ['x', 'y', 'z']
          and set(head.get('TYPE', [])) == {'F'} and set(head.get('SIZE', [])) == {'4'}
          and set(head.get('COUNT', [])) == {'1'} and len(head['TYPE']) == len(names))
    if not ok:
        return None
    n = int(head.get('POINTS', ['-1'])[0])
    rec = np.frombuffer(data, dtype='<f4')
    if n < 0 or rec.size != n * len(names):
        return None
    return rec.reshape(n, len(names))[:, :3]


def _read_records(folder: Path | None, pattern: str, fmt: str, what: str) -> list:
    """(file, document) of every JSON record `folder/pattern` of format `fmt`; a missing
    folder has none. An unreadable or foreign record raises MapperError naming the file."""
    out = []
    if folder is None or not folder.is_dir():
        return out
    for f in folder.glob(pattern):
        try:
            doc = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            raise MapperError(what, str(f), f'unreadable: {exc}') from None
        if not isinstance(doc, dict) or doc.get('format') != fmt:
            raise MapperError(what, str(f), 'unknown format')
        out.append((f, doc))
    return out


def _fsync_path(path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write_text(path: Path, text: str, fsync: bool):
    tmp = path.with_name(path.name + '.tmp')
    with open(tmp, 'w') as f:
        f.write(text)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
