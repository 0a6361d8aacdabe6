"""In-process campaign engine: the `cps-campaign` campaign with the same cores, no DDS.

    python -m cps_planner.fast_campaign --world FILE [--seed N] [--children N]
        [--max-scans K] [--parent-strategy S] [--child-strategy S] [--params YAML]
        [--out DIR] [--report]

One process, one thread, no clock: the truth (`cps_sim.robots.Team`), the total station and
the laser scanner (`cps_sim`), the localizer, the mapper and the planner
(`cps_planner.core`) are called in the order the coordinator node calls them over ROS, with
the parameters the nodes would declare (their own `Param` tables, the values `cps-campaign`
sets, then `params`). The CPS cycle is `cps_planner.core.cps_cycle.cycle_actions`; failures
are handled as `coordinator_node` handles them (the robots not located again return to
where they were last located, the planner is asked again, at most `max_retries` times in a
row). Same seed, same campaign: every metric except the wall-clock ones is reproduced.

What differs from the DDS campaign by construction: robots are stepped until all of them
have settled before a failed drive is handled (over DDS the others are recalled while still
moving); a drive deadline uses the longest of the robots' paths; replans with unchanged
inputs reuse the last plan (the planner is deterministic); only the plans the coordinator
uses are timed (`cps-campaign` also times the plan each new map triggers before the
coordinator asks for one).

Units: m, rad, s (ms for plan times). Prints progress lines; the CLI's last line is the
metrics as JSON (without the per-scan history, which metrics.json holds).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace
import json
import math
from pathlib import Path
import sys
import time
from types import SimpleNamespace

import numpy as np

from cps_msgs_py.errors import FieldError
from cps_msgs_py.topics import DEFAULT_N_CHILDREN
from cps_planner.campaign import PARENT_STRATEGIES
from cps_planner.core.cps_cycle import (cycle_actions, Drive, Measure, PlanStep,
                                         plan_outcome, recovery_actions, retrace, Scan)

TIMING_KEYS = ('wall_s', 'plan_ms_p50', 'plan_ms_p95', 'time_s')   # differ run to run
NODES = ('world_node', 'total_station_node', 'laser_scanner_node', 'localizer_node',
         'mapper_node', 'parent_planner_node', 'child_planner_node', 'coordinator_node')
IGNORED_PARAMS = {'use_sim_time'}
GRID_MARGIN_M = 2.0            # the mapper's grid: world bounds + this (as cps-campaign)
COVERAGE_RADIUS_M = 0.3       # cps-campaign's robot radius for coverage unless '/**' sets one
TRACK_STEP_M = 0.05            # tracks keep a point when the robot moved more than this


class FastCampaignError(FieldError):
    """Bad engine input; the message names the field and its value."""

    template = 'invalid {field} = {value!r}: {reason}'


# -- results --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScanState:
    """The team after scan `scan` (map frame, m, rad): the parent's truth and CPS estimate,
    predicted sigmas (sqrt(var_x + var_y), sqrt(var_yaw)), actual error, coverage of the map
    after this scan and the parent's travel so far."""

    scan: int
    true_xy: tuple[float, float]
    true_yaw_rad: float
    est_xy: tuple[float, float]
    est_yaw_rad: float
    predicted_sigma_m: float
    predicted_sigma_yaw_rad: float
    error_m: float
    coverage: float
    parent_travel_m: float

    def as_dict(self) -> dict:
        return {'scan': self.scan, 'true_xy': list(self.true_xy),
                'true_yaw_rad': self.true_yaw_rad, 'est_xy': list(self.est_xy),
                'est_yaw_rad': self.est_yaw_rad, 'predicted_sigma_m': self.predicted_sigma_m,
                'predicted_sigma_yaw_rad': self.predicted_sigma_yaw_rad,
                'error_m': self.error_m, 'coverage': self.coverage,
                'parent_travel_m': self.parent_travel_m}


@dataclass(frozen=True)
class CampaignResult:
    """One finished campaign. phase: 'finished' | 'failed'; stations: (scan, x, y) of the
    estimated scan stations; plan_ms: total time of every plan computed; time_s: wall seconds
    per part (setup, plan, paths, drive_sim, measure, laser, mapper, coverage, other);
    failures: every failure reason in order; sim_time_s: simulated driving time; tracks:
    '/sim/<robot>/true_pose' and '/<robot>/pose' -> [(x, y)] (as cps-campaign records them);
    grid: the final map."""

    world: str
    seed: int
    phase: str
    reason: str
    scans: int
    coverage: float
    parent_travel_m: float
    child_travel_m: tuple
    subgoal_retrievals: int
    cycles: int
    retries_last: int
    final_parent_error_m: float
    predicted_sigma_m: float
    plan_ms: tuple
    wall_s: float
    parent_strategy: str
    child_strategy: str
    children: int
    stations: tuple
    history: tuple
    failures: tuple
    sim_time_s: float
    time_s: dict
    tracks: dict = field(repr=False)
    grid: object = field(repr=False, compare=False)
    resection_angles_deg: tuple = field(default=(), repr=False)

    @property
    def scans_to_coverage(self) -> dict:
        """Coverage level -> the first scan whose map reached it (None if never)."""
        out = {}
        for level in (0.9, 0.95, 0.99):
            out[level] = next((h.scan for h in self.history if h.coverage >= level), None)
        return out

    @property
    def error_pct_of_travel(self) -> float:
        p = self.parent_travel_m
        return 100.0 * self.final_parent_error_m / p if p > 0 else 0.0

    def metrics(self, history: bool = True, tracks: bool = False) -> dict:
        """The keys of cps-campaign's metrics.json (`scans_on_disk`, `restarts` and
        `exit_codes` have no meaning here), plus `history` (one entry per scan), `time_s`,
        `failures`, `sim_time_s` and `engine`; `tracks` only when asked."""
        pm = list(self.plan_ms)
        m = {
            'world': self.world, 'seed': self.seed, 'phase': self.phase, 'reason': self.reason,
            'scans': self.scans, 'coverage': self.coverage,
            'parent_travel_m': self.parent_travel_m,
            'child_travel_m': list(self.child_travel_m),
            'subgoal_retrievals': self.subgoal_retrievals, 'cycles': self.cycles,
            'retries_last': self.retries_last,
            'final_parent_error_m': self.final_parent_error_m,
            'error_pct_of_travel': self.error_pct_of_travel,
            'predicted_sigma_m': self.predicted_sigma_m,
            'plan_ms_p50': float(np.percentile(pm, 50)) if pm else float('nan'),
            'plan_ms_p95': float(np.percentile(pm, 95)) if pm else float('nan'),
            'plans': len(pm), 'wall_s': self.wall_s,
            'parent_strategy': self.parent_strategy, 'child_strategy': self.child_strategy,
            'children': self.children, 'stations': [list(s) for s in self.stations],
            'failures': list(self.failures), 'sim_time_s': self.sim_time_s,
            'time_s': dict(self.time_s), 'engine': 'fast_campaign',
            'resection_angles_deg': [list(a) for a in self.resection_angles_deg],
        }
        if history:
            m['history'] = [h.as_dict() for h in self.history]
        if tracks:
            m['tracks'] = {k: [[round(x, 3), round(y, 3)] for x, y in v]
                           for k, v in self.tracks.items()}
        return m


# -- parameters -----------------------------------------------------------------------------
def param_tables() -> dict:
    """node name -> its `Param` table (the nodes' own declarations; imports rclpy)."""
    from cps_planner.nodes import coordinator_node, localizer_node, mapper_node, planners
    from cps_sim.nodes import laser_scanner_node, total_station_node, world_node

    return {'world_node': world_node.PARAMS,
            'total_station_node': total_station_node.PARAMS,
            'laser_scanner_node': laser_scanner_node.PARAMS,
            'localizer_node': localizer_node.PARAMS, 'mapper_node': mapper_node.PARAMS,
            'parent_planner_node': planners.PARENT, 'child_planner_node': planners.CHILD,
            'coordinator_node': coordinator_node.PARAMS}


def _coerce(where: str, param, value):
    """`value` checked against the declared type and range of `param` (as rclpy would)."""
    d = param.default
    if isinstance(d, bool):
        ok = isinstance(value, (bool, np.bool_))
        value = bool(value) if ok else value
    elif isinstance(d, int):
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
        value = int(value) if ok else value
    elif isinstance(d, float):
        ok = isinstance(value, (int, float, np.integer, np.floating)) and \
            not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(d, str):
        ok = isinstance(value, str)
    elif isinstance(d, list):
        ok = isinstance(value, (list, tuple))
        value = list(value) if ok else value
    else:
        ok = True
    if not ok:
        raise FastCampaignError(where, value, f'must be of the type of {d!r}')
    if param.range is not None and not isinstance(d, bool):
        lo, hi = param.range
        if not (lo <= value <= hi):
            raise FastCampaignError(where, value, f'must be within [{lo}, {hi}]')
    return value


def node_parameters(world, world_file: str, seed: int = 1, children: int = DEFAULT_N_CHILDREN,
                    max_scans: int = 0, parent_strategy: str = 'paper',
                    child_strategy: str = 'error_aware', params: dict | None = None,
                    tables: dict | None = None) -> dict:
    """node name -> SimpleNamespace of its parameter values: the nodes' defaults, then what
    cps-campaign's `build_params` sets, then `params`.

    `params` is either flat (name -> value; applied to every node that declares the name)
    or by node like a `--params` YAML (node name -> {name: value}, optionally wrapped in
    'ros__parameters'; '/**' for every node); both may be mixed.
    """
    tables = tables or param_tables()
    vals = {n: {p.name: (list(p.default) if isinstance(p.default, list) else p.default)
                for p in tables[n]} for n in NODES}
    names = [f'child{k + 1}' for k in range(children)]
    x0, y0, x1, y1 = world.grid.bounds_xy()
    res = world.grid.resolution
    start = world.start_xy
    per = {
        '/**': {'parent_name': 'parent', 'child_names': names},
        'world_node': {'world_file': world_file, 'start_x': float(start[0]),
                       'start_y': float(start[1])},
        'total_station_node': {'world_file': world_file, 'seed': int(seed) * 7 + 1},
        'laser_scanner_node': {'world_file': world_file, 'seed': int(seed) * 7 + 2},
        'localizer_node': {'initial_x': float(start[0]), 'initial_y': float(start[1]),
                           'initial_yaw': 0.0},
        'mapper_node': {'origin_x': x0 - GRID_MARGIN_M, 'origin_y': y0 - GRID_MARGIN_M,
                        'width': int(math.ceil((x1 - x0 + 2 * GRID_MARGIN_M) / res)),
                        'height': int(math.ceil((y1 - y0 + 2 * GRID_MARGIN_M) / res)),
                        'resolution': float(res)},
        'parent_planner_node': {'seed': int(seed), 'parent_strategy': parent_strategy,
                                **{k: v for k, v in PARENT_STRATEGIES[parent_strategy].items()
                                   if k != 'rule'}},
        'child_planner_node': {'seed': int(seed), 'child_strategy': child_strategy},
        'coordinator_node': {'max_scans': int(max_scans)},
    }
    by_name = {n: {p.name: p for p in tables[n]} for n in NODES}
    shared: dict = {}                 # what '/**' (or a flat key) set, as cps-campaign keeps it

    def put(node, key, value, strict):
        if key in IGNORED_PARAMS:
            return
        targets = NODES if node == '/**' else (node,)
        hit = False
        for n in targets:
            if key in by_name[n]:
                vals[n][key] = _coerce(f'{n}.{key}', by_name[n][key], value)
                hit = True
        if node == '/**' and hit:
            shared[key] = value
        if strict and not hit:
            raise FastCampaignError(f'params[{node!r}][{key!r}]' if node != '/**' else
                                    f'params[{key!r}]', value, 'no node declares it')

    for node, kv in per.items():
        for k, v in kv.items():
            put(node, k, v, strict=False)
    for key, value in (params or {}).items():
        if isinstance(value, dict) and (key in NODES or key == '/**'):
            inner = value.get('ros__parameters', value)
            if not isinstance(inner, dict):
                raise FastCampaignError(f'params[{key!r}]', inner, 'must be a mapping')
            for k, v in inner.items():
                put(key, k, v, strict=key != '/**')
        elif isinstance(value, dict):
            raise FastCampaignError(f'params[{key!r}]', value, f'not a node of {NODES}')
        else:
            put('/**', key, value, strict=True)
    out = {n: SimpleNamespace(**{k.replace('.', '_'): v for k, v in vals[n].items()})
           for n in NODES}
    out['/**'] = SimpleNamespace(**shared)
    return out


def build_cps_planner(parent_ns, child_ns):
    """One `CpsPlanner` holding both halves exactly as the two planner nodes build them
    (`cps_planner.nodes.planners.build_planner` on each node's namespace)."""
    from cps_planner.core.planner import CpsPlanner
    from cps_planner.nodes.planners import build_planner, CHILD_STRATEGIES, PARENT_RULE

    if parent_ns.parent_strategy not in PARENT_RULE:
        raise FastCampaignError('parent_strategy', parent_ns.parent_strategy,
                                f'must be one of {sorted(PARENT_RULE)}')
    if child_ns.child_strategy not in CHILD_STRATEGIES:
        raise FastCampaignError('child_strategy', child_ns.child_strategy,
                                f'must be one of {sorted(CHILD_STRATEGIES)}')
    if parent_ns.seed != child_ns.seed:
        raise FastCampaignError('child_planner_node.seed', child_ns.seed,
                                f'must equal parent_planner_node.seed ({parent_ns.seed}): one '
                                'CpsPlanner runs both halves here')
    if child_ns.robot_radius_m != parent_ns.robot_radius_m or \
            child_ns.free_thresh != parent_ns.free_thresh or \
            child_ns.occupied_thresh != parent_ns.occupied_thresh or \
            child_ns.narrow_radius_m != parent_ns.narrow_radius_m or \
            child_ns.narrow_max_sigma_m != parent_ns.narrow_max_sigma_m:
        raise FastCampaignError('child_planner_node map parameters',
                                (child_ns.robot_radius_m, child_ns.free_thresh,
                                 child_ns.occupied_thresh, child_ns.narrow_radius_m,
                                 child_ns.narrow_max_sigma_m),
                                'must equal the parent planner\'s: both halves share one map '
                                'analysis here')
    parent = build_planner(parent_ns, child=False).params
    child = build_planner(child_ns, child=True).params
    pp = replace(child, parent=parent.parent, parent_rule=parent.parent_rule)
    return CpsPlanner(pp, seed=int(parent_ns.seed))


# -- the engine -----------------------------------------------------------------------------
class _Engine:
    """The coordinator's state machine over direct calls (one action at a time)."""

    def __init__(self, world, world_label: str, ns: dict, progress):
        from cps_planner.core.localizer import Localizer
        from cps_planner.core.mapper import Mapper, MapperParams
        from cps_sim.laser import LaserScanner
        from cps_sim.robots import Team
        from cps_sim.total_station import TotalStation

        self.t_start = time.perf_counter()
        self.time_s = dict.fromkeys(('setup', 'plan', 'paths', 'drive_sim', 'measure', 'laser',
                                     'mapper', 'coverage'), 0.0)
        self.world, self.label, self.ns, self.progress = world, world_label, ns, progress
        w, co = ns['world_node'], ns['coordinator_node']
        self.parent = w.parent_name
        self.children = list(w.child_names)
        self.co = co
        # simulated seconds per step: what world_node advances per tick (sim_rate / tick_hz);
        # without robot-robot collisions the truth does not depend on it
        self.drive_dt_s = w.sim_rate / w.tick_hz
        # the hardware as world_node, total_station_node and laser_scanner_node build it
        self.team = Team.from_params(world.grid, w, world.start_xy)
        self.ts = TotalStation.from_params(world, ns['total_station_node'])
        self.laser = LaserScanner.from_params(world, ns['laser_scanner_node'])
        lo = ns['localizer_node']
        if lo.mode not in ('2d', '3d'):
            raise FastCampaignError('localizer_node.mode', lo.mode, "must be '2d' or '3d'")
        cov = np.diag([lo.initial_sigma_xy_m ** 2, lo.initial_sigma_xy_m ** 2, 0.0,
                       lo.initial_sigma_yaw_rad ** 2])
        self.loc = Localizer(len(self.children),
                             initial_pose=(lo.initial_x, lo.initial_y, lo.initial_z,
                                           lo.initial_yaw),
                             initial_cov=cov, mode=lo.mode,
                             total_station_height_m=lo.total_station_height_m,
                             marker_height_m=lo.marker_height_m)
        m = self.mp = ns['mapper_node']
        self.mapper = Mapper(MapperParams(
            origin_x=m.origin_x, origin_y=m.origin_y, width=m.width, height=m.height,
            resolution=m.resolution, frame_id=m.map_frame, voxel_size_m=m.voxel_size_m,
            z_min_m=m.z_min_m, z_max_m=m.z_max_m, min_hits=m.min_hits,
            clear_occupied=m.clear_occupied, n_azimuth_bins=m.n_azimuth_bins,
            free_max_range_m=m.free_max_range_m, traversed_radius_m=m.traversed_radius_m,
            hit_depth_m=m.hit_depth_m, see_through_frees=m.see_through_frees,
            see_through_next=m.see_through_next))
        self.planner = build_cps_planner(ns['parent_planner_node'], ns['child_planner_node'])
        # coverage as cps-campaign counts it: cells reachable with the shared robot_radius_m
        # (0.3 m unless set for every node), not the simulated footprint
        radius = float(getattr(ns['/**'], 'robot_radius_m', COVERAGE_RADIUS_M))
        reach = world.free_reachable(self.team.parent.pose[:2], robot_radius_m=radius)
        jj, ii = np.nonzero(reach)
        self.reach_xy = world.grid.cell_to_world(ii, jj)
        self.grid = self.mapper.grid(stamp_ns=0)
        # the map cells of the reachable truth cells (the map's geometry is fixed), as
        # cps-campaign's coverage looks them up on the received map
        gi, gj = self.plan_grid().world_to_cell(*self.reach_xy)
        inside = self.grid.in_bounds(gi, gj)
        self.reach_cells = (gj[inside], gi[inside])
        self.reach_n = int(ii.size)
        # campaign state (names as in coordinator_node)
        self.phase, self.reason = 'running', ''
        self.queue: list = []
        self.scans = self.cycle = self.retries = self.subgoal_retrievals = 0
        self.drives = 0
        self.last_fix: dict = {}
        self.last_paths: dict = {}     # robot -> the (N, 2) path it was last sent along
        self.stale: set = set()
        self.stations: list = []
        self.history: list = []
        self.failures: list = []
        self.plan_ms: list = []
        self.resection_angles: list = []   # per accepted resection: pairwise angles, deg
        self.sim_s = 0.0
        self.stamp_ns = 0
        self.map_version = 0
        self.analysis = None          # (map_version, MapAnalysis) for the safe paths
        self.last_plan = None         # (inputs key, CyclePlan)
        self.blocked: list = []       # as coordinator_node's /cps/blocked_sight: (S, C) pairs
        self.tracks: dict = {}
        for r in self.team.robots:
            self._track(f'/sim/{r.name}/true_pose', r.x, r.y)
        self._track_estimates()
        self.time_s['setup'] = time.perf_counter() - self.t_start

    # -- estimates and tracks ----------------------------------------------------------------
    def est(self, robot: str):
        """(x, y, yaw) of the robot's CPS estimate, None for a child never located."""
        if robot == self.parent:
            e = self.loc.parent_pose()
            return e.x_m, e.y_m, e.yaw_rad
        k = self.children.index(robot)
        if not self.loc.located[k]:
            return None
        e = self.loc.child_position(k)
        return e.x_m, e.y_m, 0.0

    def _track(self, key: str, x: float, y: float):
        tr = self.tracks.setdefault(key, [])
        if not tr or math.hypot(x - tr[-1][0], y - tr[-1][1]) > TRACK_STEP_M:
            tr.append((float(x), float(y)))

    def _track_estimates(self):
        for r in [self.parent, *self.children]:
            e = self.est(r)
            if e is not None:
                self._track(f'/{r}/pose', e[0], e[1])

    def coverage(self, grid) -> float:
        """Fraction of the truly reachable free cells that `grid` knows (cps-campaign's
        definition; cells off the map count as unknown)."""
        t0 = time.perf_counter()
        known = int(np.count_nonzero(grid.data[self.reach_cells] >= 0))
        self.time_s['coverage'] += time.perf_counter() - t0
        return known / self.reach_n if self.reach_n else 0.0

    def say(self, text: str):
        if self.progress is not None:
            self.progress(f'[fast] {text}')

    # -- the loop -----------------------------------------------------------------------------
    def run(self) -> CampaignResult:
        self.last_fix[self.parent] = self.est(self.parent)
        self.stale = set(self.children)
        self.queue = [Measure('points', -1), Scan(-1)]
        self.say(f'world {self.world.name!r} {self.world.grid.width}x{self.world.grid.height} '
                 f'cells, start {self.team.parent.pose[:2]}, {len(self.children)} children, '
                 f'setup {self.time_s["setup"]:.1f} s')
        while self.phase == 'running':
            if not self.queue:
                self.plan_cycle()
                continue
            a = self.queue.pop(0)
            if isinstance(a, Drive):
                self.drive(a)
            elif isinstance(a, Measure):
                self.measure(a)
            elif isinstance(a, Scan):
                self.scan()
        return self.result()

    def failure(self, reason: str):
        """As coordinator_node.failure: count, give up after max_retries, else send the
        robots not located since they moved back to where they were last located."""
        self.retries += 1
        self.reason = reason
        self.failures.append(f'scan {self.scans} cycle {self.cycle}: {reason}')
        self.say(f'{reason}; retry {self.retries}/{self.co.max_retries}')
        self.queue = []
        if self.retries > self.co.max_retries:
            self.phase = 'failed'
            return
        self.queue = recovery_actions(self.stale, self.last_fix, self.parent)

    def finish(self, reason: str):
        self.phase, self.reason = 'finished', reason

    # -- planning ----------------------------------------------------------------------------
    def plan_grid(self):
        """The map as the planner nodes receive it: OccupancyGrid carries a float32
        resolution."""
        return replace(self.grid, resolution=float(np.float32(self.grid.resolution)),
                       meta={})

    def plan_cycle(self):
        from cps_planner.core.parent import PlanningError

        if self.co.max_scans and self.scans >= self.co.max_scans:
            self.finish(f'max_scans {self.co.max_scans} reached')
            return
        kids = [self.est(c) for c in self.children]
        if any(k is None for k in kids):
            self.failure('no plan in time: a child was never located')
            return
        px, py, _ = self.est(self.parent)
        kxy = np.array([k[:2] for k in kids], dtype=float)
        key = (self.map_version, px, py, tuple(kxy.ravel().tolist()), len(self.blocked))
        if self.last_plan is not None and self.last_plan[0] == key:
            cp = self.last_plan[1]          # deterministic: the same inputs, the same plan
        else:
            t0 = time.perf_counter()
            grid = self.plan_grid()
            try:
                scanned = np.array([s[1:3] for s in self.stations], dtype=float)
                cp = self.planner.plan(grid, (px, py), kxy, self.children,
                                       parent_cov=self.loc.parent_pose().cov,
                                       scanned_xy=scanned,
                                       blocked_lines=np.array(self.blocked).reshape(-1, 2, 2))
            except PlanningError as e:
                self.time_s['plan'] += time.perf_counter() - t0
                # as over DDS: the planner's status is 'error' (parent or child half),
                # which the coordinator counts as a failure (bounded retries), not 'done'
                self.failure(f'planner: error: {e}')
                return
            self.time_s['plan'] += time.perf_counter() - t0
            self.plan_ms.append(float(cp.stages_ms['total_ms']))
            self.last_plan = (key, cp)
        outcome, why = plan_outcome(cp.state, cp.reason, self.stale)
        if outcome != 'run':
            (self.finish if outcome == 'finish' else self.failure)(why)
            return
        if cp.parent.analysis is not None:
            # the configured one, as child_planner_node's get_plan has it (a narrow move
            # falls back to the narrow clearance there, as here)
            self.analysis = (self.map_version, self.planner.conf_analysis)
        st = cp.stations_xy
        yaw = np.zeros(len(st))         # station headings as path_to_msg gives them
        if len(st) >= 2:
            seg = np.arctan2(np.diff(st[:, 1]), np.diff(st[:, 0]))
            yaw[:-1], yaw[-1] = seg, seg[-1]
        steps = [PlanStep((float(s.parent_xy[0]), float(s.parent_xy[1])),
                          {c: (float(s.children_xy[k][0]), float(s.children_xy[k][1]))
                           for k, c in enumerate(self.children)}, float(yaw[i]))
                 for i, s in enumerate(cp.steps)]
        if cp.subgoal_retrieval:
            self.subgoal_retrievals += 1
        now_children = {c: k[:2] for c, k in zip(self.children, kids)}
        self.queue = cycle_actions(steps, now_children, self.parent, self.co.stay_tol_m)
        self.cycle += 1
        t = cp.target_xy
        self.say(f'scan {self.scans} cycle {self.cycle}: plan {len(steps)} step(s) to '
                 f'({t[0]:.2f}, {t[1]:.2f}) in {cp.stages_ms["total_ms"]:.0f} ms'
                 + (' with subgoal retrieval' if cp.subgoal_retrieval else '')
                 + (' (retreat: no candidate reachable from here; the children stay)'
                    if cp.target_rank == -1 else ''))

    def current_analysis(self):
        if self.analysis is None or self.analysis[0] != self.map_version:
            self.analysis = (self.map_version, self.planner.analyze(self.plan_grid()))
        return self.analysis[1]

    # -- actions -----------------------------------------------------------------------------
    def drive(self, a: Drive):
        from cps_planner.core.parent import PlanningError

        t0 = time.perf_counter()
        ana = self.current_analysis()
        commanded, limit_s = [], 0.0
        for robot, goal in a.goals.items():
            if a.step == -2:
                # as coordinator_node: a robot not located again drives back along the path
                # it came, from where its odometry (the truth here) puts it
                last = self.last_paths.get(robot)
                if last is None or len(last) < 2:
                    continue
                rb = self.team.robot(robot)
                xy = retrace(last, (rb.x, rb.y))
                rb.follow(xy, goal_id=str(len(commanded)), final_yaw=float(goal[2]))
                self.last_paths[robot] = xy
                self.stale.add(robot)
                commanded.append(robot)
                length = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
                limit_s = max(limit_s, max(length, 1.0) / self.co.speed_mps * 2.0
                              + self.co.drive_slack_s)
                continue
            start = self.est(robot) or self.last_fix.get(robot) or (0.0, 0.0, 0.0)
            try:
                sp = self.planner.safe_path(ana, start[:2], goal[:2])
            except PlanningError as e:
                self.time_s['paths'] += time.perf_counter() - t0
                for r in commanded:          # they were sent; nothing moved yet
                    self.team.robot(r).stop('replaced')
                self.failure(f'no safe path for {robot} to ({goal[0]:.2f}, {goal[1]:.2f}): '
                             f'{e}')
                return
            xy = np.asarray(sp.xy, dtype=float)
            self.last_paths[robot] = xy
            self.team.robot(robot).follow(xy, goal_id=str(len(commanded)),
                                          final_yaw=float(goal[2]) if len(xy) > 1 else None)
            self.stale.add(robot)
            commanded.append(robot)
            length = float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0
            limit_s = max(limit_s, max(length, 1.0) / self.co.speed_mps * 2.0
                          + self.co.drive_slack_s)
        t1 = time.perf_counter()
        self.time_s['paths'] += t1 - t0
        used = 0.0
        team = self.team
        while not team.all_settled and used < limit_s:
            team.step(self.drive_dt_s)
            used += self.drive_dt_s
            for r in commanded:
                rb = team.robot(r)
                self._track(f'/sim/{r}/true_pose', rb.x, rb.y)
        self.sim_s += used
        self.time_s['drive_sim'] += time.perf_counter() - t1
        self.drives += 1
        for r in commanded:                  # as mapper_node on each driver's 'arrived'
            if team.robot(r).state == 'arrived':
                self.mapper.add_traversed(self.last_paths[r], robot=r, goal_id=str(self.drives))
        if not team.all_settled:
            for r in commanded:
                team.robot(r).stop('timed out')
            self.failure('Drive timed out')
            return
        for r in commanded:
            rb = team.robot(r)
            if rb.state == 'failed':
                self.failure(f'{r} failed: {rb.reason}')
                return

    def measure(self, a: Measure):
        from cps_planner.core.localizer import LocalizationError

        t0 = time.perf_counter()
        try:
            self._measure(a, LocalizationError)
        finally:
            self.time_s['measure'] += time.perf_counter() - t0

    def _measure(self, a: Measure, loc_error):
        team = self.team
        who = [self.parent] if a.program == 'resection' else sorted(
            set(self.children) & self.stale) or list(self.children)
        targets = {k: c.pose[:2] for k, c in enumerate(team.children)}
        epoch = self.ts.measure(team.parent.pose, targets)
        seen = [self.children[t] for t in epoch.targets]
        rejected = {self.children[t]: why for t, why in epoch.rejected.items()}
        message = f'measured {seen}' + (f'; not measured {rejected}' if rejected else '')
        err = None
        if seen:
            try:
                if a.program == 'points':
                    self.loc.locate_children(epoch.points)
                else:
                    self.loc.resect_parent(epoch.points)
            except loc_error as e:
                err = e
            self._track_estimates()
        if rejected:
            self._blocked_lines(a.program, rejected)
        if not seen or (a.program == 'points' and rejected):
            self.failure(f'measurement {a.program}: {message}')
            return
        if err is not None:
            self.failure(f'localizer refused the {a.program} epoch: {err}'
                         + (f' (not measured {rejected})' if rejected else ''))
            return
        for r in who:
            self.last_fix[r] = self.est(r)
            self.stale.discard(r)
        if a.program == 'resection':
            self.resection_angles.append(self._angles_deg(team, epoch.targets))

    def _blocked_lines(self, program: str, rejected: dict):
        """As coordinator_node: a child the total station did not measure gives a sight
        line (station, child) the planner does not plan again: for measure-points the
        parent's known station and the position the child was sent to, for a resection the
        station the parent was sent to and the child's known position."""
        for child in rejected:
            if program == 'points':
                s, c = self.est(self.parent), self.last_paths.get(child)
                c = None if c is None else c[-1]
            else:
                s, c = self.last_paths.get(self.parent), self.est(child)
                s = None if s is None else s[-1]
            if s is not None and c is not None:
                self.blocked.append(((float(s[0]), float(s[1])), (float(c[0]), float(c[1]))))

    @staticmethod
    def _angles_deg(team, targets) -> tuple:
        """Angles (deg, [0, 180]) between every pair of measured children seen from the
        parent's true position."""
        px, py, _ = team.parent.pose
        b = [math.atan2(team.children[t].pose[1] - py, team.children[t].pose[0] - px)
             for t in targets]
        out = []
        for i in range(len(b)):
            for j in range(i + 1, len(b)):
                d = abs(b[i] - b[j]) % (2 * math.pi)
                out.append(round(math.degrees(min(d, 2 * math.pi - d)), 2))
        return tuple(out)

    def scan(self):
        from cps_planner.core.mapper import MapperError

        t0 = time.perf_counter()
        pts = self.laser.scan(self.team.parent.pose)
        t1 = time.perf_counter()
        self.time_s['laser'] += t1 - t0
        e = self.loc.parent_pose()
        self.stamp_ns = max(self.stamp_ns + 1, int(round(self.sim_s * 1e9)))
        try:
            self.mapper.add_scan(pts, (e.x_m, e.y_m, e.z_m + self.mp.laser_height_m, e.yaw_rad),
                                 self.stamp_ns, scan_id=f'{self.stamp_ns:020d}')
        except MapperError as err:
            self.time_s['mapper'] += time.perf_counter() - t1
            self.failure(f'Scan timed out: the mapper rejected the scan ({err})')
            return
        self.grid = self.mapper.grid(stamp_ns=self.stamp_ns)
        self.time_s['mapper'] += time.perf_counter() - t1
        self.map_version += 1
        self.scans += 1
        self.retries = 0
        self.stations.append((self.scans, round(e.x_m, 3), round(e.y_m, 3)))
        tx, ty, tyaw = self.team.parent.pose
        sigma = math.sqrt(max(e.cov[0, 0] + e.cov[1, 1], 0.0))
        err = math.hypot(e.x_m - tx, e.y_m - ty)
        cov = self.coverage(self.grid)
        travel = self.team.parent.travel_m
        self.history.append(ScanState(
            scan=self.scans, true_xy=(tx, ty), true_yaw_rad=tyaw, est_xy=(e.x_m, e.y_m),
            est_yaw_rad=e.yaw_rad, predicted_sigma_m=sigma,
            predicted_sigma_yaw_rad=math.sqrt(max(e.cov[3, 3], 0.0)), error_m=err,
            coverage=cov, parent_travel_m=travel))
        self.say(f'scan {self.scans} cycle {self.cycle}: coverage {cov:.3f}, parent travel '
                 f'{travel:.1f} m, error {err * 1e3:.1f} mm (sigma {sigma * 1e3:.1f} mm), '
                 f'{time.perf_counter() - self.t_start:.1f} s')

    # -- result ------------------------------------------------------------------------------
    def result(self) -> CampaignResult:
        e = self.loc.parent_pose()
        tx, ty, _ = self.team.parent.pose
        wall = time.perf_counter() - self.t_start
        ts = {k: round(v, 4) for k, v in self.time_s.items()}
        ts['other'] = round(max(wall - sum(self.time_s.values()), 0.0), 4)
        return CampaignResult(
            world=self.label, seed=int(self.ns['parent_planner_node'].seed), phase=self.phase,
            reason=self.reason, scans=self.scans, coverage=self.coverage(self.grid),
            parent_travel_m=float(self.team.parent.travel_m),
            child_travel_m=tuple(float(c.travel_m) for c in self.team.children),
            subgoal_retrievals=self.subgoal_retrievals, cycles=self.cycle,
            retries_last=self.retries,
            final_parent_error_m=float(math.hypot(e.x_m - tx, e.y_m - ty)),
            predicted_sigma_m=float(math.sqrt(max(e.cov[0, 0] + e.cov[1, 1], 0.0))),
            plan_ms=tuple(self.plan_ms), wall_s=wall,
            parent_strategy=self.ns['parent_planner_node'].parent_strategy,
            child_strategy=self.ns['child_planner_node'].child_strategy,
            children=len(self.children), stations=tuple(self.stations),
            history=tuple(self.history), failures=tuple(self.failures),
            sim_time_s=self.sim_s, time_s=ts, tracks=self.tracks, grid=self.grid,
            resection_angles_deg=tuple(self.resection_angles))


def run_campaign(world_path_or_world, seed: int = 1, children: int = DEFAULT_N_CHILDREN,
                 max_scans: int = 0,
                 parent_strategy: str = 'paper', child_strategy: str = 'error_aware',
                 params: dict | None = None, out_dir=None, progress=print,
                 report: bool = False) -> CampaignResult:
    """Run one whole campaign in this process and return its result.

    world_path_or_world: a world file (polygon YAML or map_server YAML) or a loaded
    `cps_sim.world.World`. seed: as `cps-campaign --seed` (planner seed; total station
    seed*7+1, laser seed*7+2). max_scans: 0 = until the planner is done. params: parameter
    overrides, see `node_parameters`. out_dir: when given, metrics.json (with the per-scan
    history and the tracks) and the final map (map.yaml/map.pgm) are written there, and
    report.png with `report`. progress: called with each progress line (None: quiet).
    Raises FastCampaignError (a ValueError) for bad arguments.
    """
    from cps_sim.world import load_world, World

    t0 = time.perf_counter()
    if isinstance(world_path_or_world, World):
        world = world_path_or_world
        label = world.source or world.name
        world_file = world.source
    elif isinstance(world_path_or_world, (str, Path)):
        world_file = str(Path(world_path_or_world).resolve())
        label = str(world_path_or_world)
        world = load_world(world_path_or_world)
    else:
        raise FastCampaignError('world_path_or_world', type(world_path_or_world).__name__,
                                'must be a path or a cps_sim.world.World')
    for name, v, lo in (('seed', seed, 0), ('children', children, 2),
                        ('max_scans', max_scans, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise FastCampaignError(name, v, f'must be an integer >= {lo}')
    if parent_strategy not in PARENT_STRATEGIES:
        raise FastCampaignError('parent_strategy', parent_strategy,
                                f'must be one of {sorted(PARENT_STRATEGIES)}')
    if world.start_xy is None:
        raise FastCampaignError('world.start_xy', None, 'the world has no start position')
    ns = node_parameters(world, world_file, int(seed), int(children), int(max_scans),
                         parent_strategy, child_strategy, params)
    from cps_sim.robots import SimParamError
    try:
        engine = _Engine(world, label, ns, progress)
    except SimParamError as e:
        raise FastCampaignError('world', label, f'the team does not fit at its start: {e}') \
            from e
    engine.time_s['setup'] += engine.t_start - t0
    engine.t_start = t0
    res = engine.run()
    if progress is not None:
        progress(f'[fast] {res.phase}: {res.scans} scans, coverage {res.coverage:.3f}, parent '
                 f'travel {res.parent_travel_m:.1f} m, final error '
                 f'{res.final_parent_error_m * 1e3:.1f} mm ({res.error_pct_of_travel:.4f} % of '
                 f'travel), {res.wall_s:.1f} s ({res.reason})')
    if out_dir is not None:
        write_outputs(res, world, out_dir, report=report)
    return res


def write_outputs(res: CampaignResult, world, out_dir, report: bool = False) -> Path:
    """metrics.json (history and tracks included) and map.yaml/map.pgm into `out_dir`;
    report.png too with `report`."""
    from cps_sim.map_io import write_map_server

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = res.metrics(history=True, tracks=True)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2))
    write_map_server(res.grid, out / 'map.yaml')
    if report:
        from cps_planner.report import write_report
        write_report(out, world, metrics, grid=res.grid)
    return out


def main(argv=None) -> int:
    from cps_planner.nodes.planners import CHILD_STRATEGIES

    ap = argparse.ArgumentParser(prog='fast_campaign', description=__doc__.split('\n\n')[0])
    ap.add_argument('--world', required=True, help='world file (polygon YAML or map_server)')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--children', type=int, default=DEFAULT_N_CHILDREN)
    ap.add_argument('--max-scans', type=int, default=0, help='0: until the planner is done')
    ap.add_argument('--parent-strategy', default='paper', choices=sorted(PARENT_STRATEGIES))
    ap.add_argument('--child-strategy', default='error_aware', choices=sorted(CHILD_STRATEGIES))
    ap.add_argument('--params', help='YAML of parameter overrides (node: ros__parameters:)')
    ap.add_argument('--out', help='folder for metrics.json and map.yaml')
    ap.add_argument('--report', action='store_true', help='also write report.png to --out')
    args = ap.parse_args(argv)
    if args.children < 2:
        ap.error(f'--children {args.children}: CPS needs at least 2 children')
    params = None
    if args.params:
        import yaml
        params = yaml.safe_load(Path(args.params).read_text()) or {}
    try:
        res = run_campaign(args.world, seed=args.seed, children=args.children,
                           max_scans=args.max_scans, parent_strategy=args.parent_strategy,
                           child_strategy=args.child_strategy, params=params,
                           out_dir=args.out, progress=lambda s: print(s, flush=True),
                           report=args.report)
    except ValueError as e:        # FastCampaignError, WorldFileError, MapFileError
        print(f'fast_campaign: error: {e}', file=sys.stderr, flush=True)
        return 2
    print(json.dumps(res.metrics(history=False)), flush=True)
    return 0 if res.phase == 'finished' else 1


if __name__ == '__main__':
    sys.exit(main())
