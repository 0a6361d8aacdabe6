"""cps-campaign: run a whole simulated CPS-SLAM campaign, every node its own process.

    cps-campaign --world FILE --out DIR [--seed N] [--params YAML] [--children N]
                 [--max-scans K] [--parent-strategy S] [--child-strategy S]

Starts world, total station, laser scanner, localizer, mapper, planner and coordinator on an
isolated ROS_DOMAIN_ID (loopback discovery), prints progress (scan k, coverage, travel),
restarts a node that dies, stops everything with SIGINT, and writes into DIR: metrics.json,
report.png, model.ply, the raw scans (scans/), the node logs (logs/), the parameters used
(params.yaml) and campaign.mcap (the campaign's topics, readable by rosbags).
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import shutil
import signal
import sys
import threading
import time

import numpy as np
import yaml

from cps_msgs_py.topics import DEFAULT_N_CHILDREN

PACKAGE = 'cps_planner'
NODES = [   # (process name, module)
    ('world_node', 'cps_sim.nodes.world_node'),
    ('total_station_node', 'cps_sim.nodes.total_station_node'),
    ('laser_scanner_node', 'cps_sim.nodes.laser_scanner_node'),
    ('localizer_node', 'cps_planner.nodes.localizer_node'),
    ('mapper_node', 'cps_planner.nodes.mapper_node'),
    ('planner_node', 'cps_planner.nodes.planner_node'),
    ('coordinator_node', 'cps_planner.nodes.coordinator_node'),
]
# Eq. 1, G = clearance [m] + alpha / L [L in m] + beta * S [S in 0.1 m cells], weights or a
# rule. `paper` keeps the paper's numbers (there beta * S, thousands of cells, dominates and
# alpha / L is negligible). The variants are weighted so that each means what its name says:
# max_gain (paper's alpha = 0): beta = 0.01 so that S outweighs the clearance (1000 cells ->
# 10 against a clearance of 0.3-3 m); min_travel (paper's beta = 0): alpha = 100 m so that
# 1/L outweighs the clearance (L = 10 m -> 10); nearest_frontier: explore_lite's rule, the
# eligible candidate with the shortest geodesic travel, the same CPS constraints.
PARENT_STRATEGIES = {
    'paper': {'alpha': 0.01, 'beta': 0.001, 'rule': 'eq1'},
    'max_gain': {'alpha': 0.0, 'beta': 0.01, 'rule': 'eq1'},
    'min_travel': {'alpha': 100.0, 'beta': 0.0, 'rule': 'eq1'},
    'nearest_frontier': {'alpha': 0.01, 'beta': 0.0, 'rule': 'nearest_frontier'},
}


def config_dir() -> Path:
    """The package's config folder: the source tree, else the ament share folder."""
    here = Path(__file__).resolve().parents[1] / 'config'
    if here.is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / 'config'
    except Exception:  # not installed through ament either
        return here


def _deep_update(base: dict, extra: dict) -> dict:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = v
    return base


def build_params(args, world, out: Path) -> dict:
    """Defaults from config/cps.yaml, then what this campaign sets, then --params."""
    doc = yaml.safe_load((config_dir() / 'cps.yaml').read_text())
    children = [f'child{k + 1}' for k in range(args.children)]
    start = world.start_xy
    g = world.grid
    x0, y0, x1, y1 = g.bounds_xy()
    margin = 2.0
    shared = {'parent_name': 'parent', 'child_names': children}
    per = {
        'world_node': {'world_file': str(Path(args.world).resolve()),
                       'start_x': float(start[0]), 'start_y': float(start[1])},
        'total_station_node': {'world_file': str(Path(args.world).resolve()),
                               'seed': int(args.seed) * 7 + 1},
        'laser_scanner_node': {'world_file': str(Path(args.world).resolve()),
                               'seed': int(args.seed) * 7 + 2},
        'localizer_node': {'initial_x': float(start[0]), 'initial_y': float(start[1]),
                           'initial_yaw': 0.0, 'state_file': str(out / 'localizer_state.npz')},
        'mapper_node': {'out_dir': str(out), 'origin_x': x0 - margin, 'origin_y': y0 - margin,
                        'width': int(math.ceil((x1 - x0 + 2 * margin) / g.resolution)),
                        'height': int(math.ceil((y1 - y0 + 2 * margin) / g.resolution)),
                        'resolution': float(g.resolution)},
        'parent_planner_node': {'seed': int(args.seed),
                                'parent_strategy': args.parent_strategy,
                                **{k: v for k, v in PARENT_STRATEGIES[args.parent_strategy]
                                   .items() if k != 'rule'}},
        'child_planner_node': {'seed': int(args.seed), 'child_strategy': args.child_strategy},
        'coordinator_node': {'max_scans': int(args.max_scans)},
    }
    _deep_update(doc.setdefault('/**', {}).setdefault('ros__parameters', {}), shared)
    for node, vals in per.items():
        _deep_update(doc.setdefault(node, {}).setdefault('ros__parameters', {}), vals)
    if args.params:
        _deep_update(doc, yaml.safe_load(Path(args.params).read_text()) or {})
    return doc


def check_team(args, world, params: dict):
    """Spawn the team as world_node will (its parameters from `params`), before any node
    starts: raises SimParamError (naming the field) when the start or the children's ring
    around it has no room."""
    from cps_planner.fast_campaign import node_parameters
    from cps_sim.robots import Team

    ns = node_parameters(world, str(Path(args.world).resolve()), int(args.seed),
                         int(args.children), int(args.max_scans), args.parent_strategy,
                         args.child_strategy, params)
    try:
        Team.from_params(world.grid, ns['world_node'], world.start_xy)
    except ValueError as e:
        w = ns['world_node']
        raise ValueError(f'{args.world}: the team does not fit at its start '
                         f'({w.start_x:.2f}, {w.start_y:.2f}): {e} (world_node parameters '
                         'start_x, start_y, child_spacing_m)') from e


class Observer:
    """The launcher's own ROS participant: records the campaign and keeps what metrics need."""

    def __init__(self, domain: int, params: dict, out: Path, record: bool = True):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from cps_msgs_py import qos, topics
        from cps_planner.recorder import McapRecorder

        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('campaign_observer', context=self.ctx)
        shared = params['/**']['ros__parameters']
        self.parent = shared['parent_name']
        self.children = list(shared['child_names'])
        self.robots = [self.parent, *self.children]
        self.latest: dict[str, object] = {}
        self.timings: list[dict] = []
        self.tracks: dict[str, list] = {}     # topic -> [(x, y)] as the poses changed
        self._lock = threading.Lock()
        import diagnostic_msgs.msg as dm
        import geometry_msgs.msg as gm
        import nav_msgs.msg as nm
        subs = [('/cps/state', dm.DiagnosticStatus, qos.STATUS),
                ('/mapper/status', dm.DiagnosticStatus, qos.STATUS),
                ('/planner/status', dm.DiagnosticStatus, qos.STATUS),
                ('/map', nm.OccupancyGrid, qos.MAP)]
        for r in self.robots:
            subs += [(f'/sim/{r}/true_pose', gm.PoseStamped, qos.POSE),
                     (f'/{r}/pose', gm.PoseWithCovarianceStamped, qos.POSE),
                     (f'/{r}/driver_status', dm.DiagnosticStatus, qos.STATUS)]
        for name, cls, q in subs:
            self.node.create_subscription(cls, name, lambda m, n=name: self._keep(n, m), q)
        self.node.create_subscription(dm.DiagnosticArray, '/planner/timings', self._timing,
                                      qos.STATUS)
        self.recorder = None
        if record:
            rec = []
            skip = {'/clock', '/mapper/model', '/{parent}/laser/points'}
            for t in topics.TOPICS.values():
                if t.name in skip:
                    continue
                for name in self._expand(t.name):
                    rec.append((name, t.type, t.qos_profile()))
            self.recorder = McapRecorder(self.node, out / 'campaign.mcap', rec)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _expand(self, name: str) -> list[str]:
        if '{robot}' in name:
            return [name.format(robot=r) for r in self.robots]
        if '{child}' in name:
            return [name.format(child=c) for c in self.children]
        if '{parent}' in name:
            return [name.format(parent=self.parent)]
        return [name]

    def _spin(self):
        while not self._stop and self.ctx.ok():
            try:
                self.ex.spin_once(timeout_sec=0.05)
            except Exception:
                if self._stop:
                    return
                raise

    def _keep(self, name, msg):
        with self._lock:
            self.latest[name] = msg
            if name.startswith('/sim/') or name.endswith('/pose'):
                p = msg.pose.pose.position if hasattr(msg.pose, 'pose') else msg.pose.position
                tr = self.tracks.setdefault(name, [])
                if not tr or math.hypot(p.x - tr[-1][0], p.y - tr[-1][1]) > 0.05:
                    tr.append((p.x, p.y))

    def _timing(self, msg):
        row = {}
        for st in msg.status:
            for kv in st.values:
                try:
                    row[kv.key] = float(kv.value)
                except ValueError:
                    pass
        with self._lock:
            self.timings.append(row)

    def get(self, name):
        with self._lock:
            return self.latest.get(name)

    def values(self, name) -> dict:
        m = self.get(name)
        return {} if m is None else {kv.key: kv.value for kv in m.values}

    def call(self, srv_type, name: str, timeout_s: float = 30.0):
        cli = self.node.create_client(srv_type, name)
        t0 = time.monotonic()
        while not cli.service_is_ready():
            if time.monotonic() - t0 > timeout_s:
                return None
            time.sleep(0.05)
        fut = cli.call_async(srv_type.Request())
        while not fut.done():
            if time.monotonic() - t0 > timeout_s:
                return None
            time.sleep(0.05)
        return fut.result()

    def close(self):
        self._stop = True
        self.thread.join(timeout=5)
        if self.recorder is not None:
            self.recorder.close()
        self.ex.shutdown(timeout_sec=1)
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def coverage(world, reachable: np.ndarray, grid_msg) -> float:
    """Fraction of the truly reachable free cells the final map has observed (known)."""
    if grid_msg is None:
        return 0.0
    from cps_msgs_py.grid import from_msg
    m = from_msg(grid_msg)
    jj, ii = np.nonzero(reachable)
    x, y = world.grid.cell_to_world(ii, jj)
    vals = m.value_at(x, y)
    return float(np.mean(vals >= 0)) if vals.size else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='cps-campaign', description=__doc__.split('\n\n')[0])
    ap.add_argument('--world', required=True, help='world file (polygon YAML or map_server)')
    ap.add_argument('--out', required=True, help='output folder (replaced)')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--params', help='YAML of parameter overrides (node: ros__parameters:)')
    ap.add_argument('--children', type=int, default=DEFAULT_N_CHILDREN)
    ap.add_argument('--max-scans', type=int, default=0, help='0: until the planner is done')
    ap.add_argument('--parent-strategy', default='paper', choices=sorted(PARENT_STRATEGIES))
    ap.add_argument('--child-strategy', default='error_aware',
                    choices=['eq2', 'random', 'angle_only', 'distance_only', 'error_aware'])
    ap.add_argument('--timeout-s', type=float, default=0.0,
                    help='wall-clock limit, s (0: none; --stall-s ends a campaign that stops)')
    ap.add_argument('--stall-s', type=float, default=300.0,
                    help='end the campaign (phase "stalled") when the coordinator\'s state and '
                         'the robots\' travel have not changed for this long, s (0: never)')
    ap.add_argument('--no-record', action='store_true', help='do not write campaign.mcap')
    ap.add_argument('--kill', default='', metavar='NODE:SCAN',
                    help='testing: SIGKILL NODE once SCAN scans are merged (it is restarted)')
    args = ap.parse_args(argv)
    if args.children < 2:
        ap.error(f'--children {args.children}: CPS needs at least 2 children')
    for name in ('timeout_s', 'stall_s'):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            ap.error(f'--{name.replace("_", "-")} {v}: must be a finite number >= 0 s')

    import domain_coordinator

    from cps_planner.launcher import Launcher, NodeSpec
    from cps_sim.world import load_world

    t_start = time.monotonic()
    out = Path(args.out)
    try:
        world = load_world(args.world)
        params = build_params(args, world, out)
        check_team(args, world, params)
    except ValueError as e:        # WorldFileError, MapFileError, SimParamError (FieldError)
        # a world the team cannot start in is not worth four restarts of world_node
        print(f'cps-campaign: error: {e}', file=sys.stderr, flush=True)
        return 2
    if out.exists():
        shutil.rmtree(out)
    (out / 'logs').mkdir(parents=True)
    params_file = out / 'params.yaml'
    params_file.write_text(yaml.safe_dump(params, sort_keys=False))
    radius = float(params['/**']['ros__parameters'].get('robot_radius_m', 0.3))
    reachable = world.free_reachable(world.start_xy, robot_radius_m=radius)
    print(f'[campaign] world {world.name!r} {world.grid.width}x{world.grid.height} cells, '
          f'start {world.start_xy}, {args.children} children, seed {args.seed}, out {out}',
          flush=True)
    kill_node, kill_at = (args.kill.split(':') + [''])[:2] if args.kill else ('', '')
    specs = [NodeSpec(name=n, module=m, params_files=[str(params_file)],
                      rename=(n != 'planner_node')) for n, m in NODES]
    stop = {'flag': False}
    signal.signal(signal.SIGINT, lambda *a: stop.__setitem__('flag', True))
    signal.signal(signal.SIGTERM, lambda *a: stop.__setitem__('flag', True))
    result = {'phase': 'aborted', 'reason': ''}
    with domain_coordinator.domain_id() as dom:
        os.environ['ROS_DOMAIN_ID'] = str(dom)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        launcher = Launcher(specs, dom, out / 'logs', max_restarts=3,
                            log=lambda s: print(s, flush=True))
        obs = Observer(dom, params, out, record=not args.no_record)
        launcher.start()
        last_line, killed = '', False
        progress, t_progress = None, time.monotonic()
        try:
            while not stop['flag']:
                time.sleep(0.25)
                launcher.poll()
                st = obs.values('/cps/state')
                now = time.monotonic()
                sig = (tuple(sorted(st.items())),
                       tuple(obs.values(f'/{r}/driver_status').get('travel_m', '')
                             for r in obs.robots))
                if sig != progress:
                    progress, t_progress = sig, now
                phase = st.get('phase', 'starting')
                scans = int(st.get('scans', 0) or 0)
                if kill_node and not killed and scans >= int(kill_at or 1):
                    print(f'[campaign] --kill: SIGKILL {kill_node} after scan {scans}',
                          flush=True)
                    launcher.nodes[kill_node].signal(signal.SIGKILL)
                    killed = True
                line = f'scan {scans} cycle {st.get("cycle", 0)} {phase}'
                if line != last_line:
                    cov = coverage(world, reachable, obs.get('/map'))
                    travel = float(obs.values(f'/{obs.parent}/driver_status').get(
                        'travel_m', 0) or 0)
                    print(f'[campaign] {line}: coverage {cov:.3f}, parent travel '
                          f'{travel:.1f} m, {time.monotonic() - t_start:.0f} s', flush=True)
                    last_line = line
                if phase in ('finished', 'failed'):
                    result = {'phase': phase, 'reason': st.get('reason', '')}
                    break
                if args.timeout_s and now - t_start > args.timeout_s:
                    result = {'phase': 'timeout', 'reason': f'{args.timeout_s:g} s wall limit'}
                    break
                if args.stall_s and now - t_progress > args.stall_s:
                    result = {'phase': 'stalled',
                              'reason': f'no progress for {args.stall_s:g} s: the coordinator '
                                        f'state ({line}) and the robots\' travel unchanged'}
                    print(f'[campaign] stalled: {result["reason"]}', flush=True)
                    break
            from std_srvs.srv import Trigger
            res = obs.call(Trigger, '/mapper/save', 60.0)
            if res is None or not res.success:
                print(f'[campaign] mapper save failed: {res and res.message}', flush=True)
            metrics = collect_metrics(args, world, reachable, obs, result, out,
                                      time.monotonic() - t_start, launcher)
        finally:
            obs.close()
            codes = launcher.stop()
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    metrics['exit_codes'] = codes
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2))
    try:
        from cps_planner.report import write_report
        write_report(out, world, metrics)
    except Exception as e:  # the report must not hide the metrics
        print(f'[campaign] report failed: {e!r}', flush=True)
    print(f'[campaign] {result["phase"]}: {metrics["scans"]} scans, coverage '
          f'{metrics["coverage"]:.3f}, parent travel {metrics["parent_travel_m"]:.1f} m, '
          f'final error {metrics["final_parent_error_m"] * 1e3:.1f} mm '
          f'({metrics["error_pct_of_travel"]:.4f} % of travel), {metrics["wall_s"]:.0f} s; '
          f'outputs in {out}', flush=True)
    if bad:
        print(f'[campaign] nodes exited with errors: {bad}', flush=True)
    return 0 if result['phase'] == 'finished' and not bad else 1


def collect_metrics(args, world, reachable, obs, result, out: Path, wall_s: float, launcher):
    from cps_msgs_py.pose import pose_from_msg

    def travel(r):
        return float(obs.values(f'/{r}/driver_status').get('travel_m', 0) or 0)
    est, truth = obs.get(f'/{obs.parent}/pose'), obs.get(f'/sim/{obs.parent}/true_pose')
    err, sigma = float('nan'), float('nan')
    if est is not None and truth is not None:
        e, t = pose_from_msg(est), pose_from_msg(truth)
        err = float(math.hypot(e.x_m - t.x_m, e.y_m - t.y_m))
        sigma = float(math.sqrt(max(e.cov[0, 0] + e.cov[1, 1], 0.0)))
    st = obs.values('/cps/state')
    # one plan cycle = the parent planner's and the child planner's parts of one plan stamp
    cycles: dict[float, float] = {}
    for t in obs.timings:
        if 'total_ms' in t and 'plan_stamp_ns' in t:
            cycles[t['plan_stamp_ns']] = cycles.get(t['plan_stamp_ns'], 0.0) + t['total_ms']
    plan_ms = list(cycles.values())
    ptravel = travel(obs.parent)
    scans_on_disk = len(list((out / 'scans').glob('*.json'))) if (out / 'scans').exists() else 0
    return {
        'world': str(args.world), 'seed': int(args.seed), 'phase': result['phase'],
        'reason': result['reason'], 'scans': int(st.get('scans', 0) or 0),
        'scans_on_disk': scans_on_disk,
        'coverage': coverage(world, reachable, obs.get('/map')),
        'parent_travel_m': ptravel, 'child_travel_m': [travel(c) for c in obs.children],
        'subgoal_retrievals': int(st.get('subgoal_retrievals', 0) or 0),
        'cycles': int(st.get('cycle', 0) or 0), 'retries_last': int(st.get('retries', 0) or 0),
        'final_parent_error_m': err,
        'error_pct_of_travel': (100.0 * err / ptravel) if ptravel > 0 else 0.0,
        'predicted_sigma_m': sigma,
        'plan_ms_p50': float(np.percentile(plan_ms, 50)) if plan_ms else float('nan'),
        'plan_ms_p95': float(np.percentile(plan_ms, 95)) if plan_ms else float('nan'),
        'plans': len(plan_ms), 'wall_s': wall_s,
        'parent_strategy': args.parent_strategy, 'child_strategy': args.child_strategy,
        'children': int(args.children),
        'stations': json.loads(st.get('stations', '[]') or '[]'),
        'restarts': {n: p.restarts for n, p in launcher.nodes.items() if p.restarts},
        'tracks': {k: [[round(x, 3), round(y, 3)] for x, y in v]
                   for k, v in obs.tracks.items()},
    }


if __name__ == '__main__':
    sys.exit(main())
