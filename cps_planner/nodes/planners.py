"""The two planner nodes (thin wrappers over `cps_planner.core.planner.CpsPlanner`).

parent_planner_node: `/map` + `/{parent}/pose` -> `/planner/parent_target` (Eq. 1),
  `/planner/ranked_targets` (eligible candidates best first; each pose's header stamp is the
  map's stamp), `/planner/candidates` markers, `/planner/timings`. Plans on every new map and
  on `/planner/replan`.
child_planner_node: `/map` + poses + `/planner/ranked_targets` -> `/planner/subgoals`,
  `/planner/{child}/target(s)`, `/planner/{robot}/path`, `/planner/and_region`,
  `/planner/visibility_graph`, `/planner/status`, `/planner/timings`; serves
  `/planner/get_plan` (Voronoi safe paths on the current map).
planner_node runs both in one process; the topics are the same as with two processes.
"""
from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid, Path
from nav_msgs.srv import GetPlan
import numpy as np
from rclpy.node import Node
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from cps_msgs_py import markers, qos
from cps_msgs_py.grid import from_msg, GridError
from cps_msgs_py.node_utils import declare, Param
from cps_msgs_py.pose import (ns_to_stamp, path_from_msg, path_to_msg, pose_from_msg,
                              pose_stamped, PoseError, stamp_to_ns)
from cps_msgs_py.topics import default_children, MAP_FRAME, SERVICES, topic
from cps_planner.core.child import ChildParams
from cps_planner.core.frontier import FrontierParams
from cps_planner.core.gain import GainParams
from cps_planner.core.maps import MapParams
from cps_planner.core.parent import ParentParams, PlanningError
from cps_planner.core.planner import CpsPlanner, PlannerParams
from cps_planner.core.subgoal import SubgoalParams
from cps_planner.core.visibility import check_blocked_lines, VisibilityParams

CHILD_STRATEGIES = {   # the paper's conditions of Section V-A-2, plus ours (Eq. 2 weights)
    'eq2': dict(alpha_c=1.0, beta_c=1.0, strategy='score'),            # (b) alpha_c = beta_c
    # (a) "randomly without Eq. (2) so that the positioning is valid for CPS": no angle
    # consideration beyond the least spread any plan may have (the 5 deg floor of the
    # planner's relaxation; the localizer refuses 1 deg)
    'random': dict(strategy='random', min_line_angle_rad=math.radians(5.0)),
    'angle_only': dict(alpha_c=1.0, beta_c=0.01, strategy='score'),    # (c) alpha_c >> beta_c
    'distance_only': dict(alpha_c=0.01, beta_c=1.0, strategy='score'),  # (d) alpha_c << beta_c
    'error_aware': dict(strategy='error_aware'),   # least predicted parent error (ours)
}
PARENT_RULE = {'paper': 'eq1', 'max_gain': 'eq1', 'min_travel': 'eq1',
               'nearest_frontier': 'nearest_frontier'}

SHARED = [
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots'),
    Param('seed', 1, 'planning seed (candidate sampling, K-means, child sampling)',
          (0, 2 ** 31 - 1)),
    Param('free_thresh', 25, 'cell value <= this is free', (0, 100)),
    Param('occupied_thresh', 65, 'cell value >= this is occupied', (0, 100)),
    Param('robot_radius_m', 0.3, 'clearance every robot needs, m', (0.0, 5.0)),
    Param('narrow_radius_m', 0.25, 'when nothing is left to plan with robot_radius_m, '
          'plan with this clearance for every robot (doors the map draws a cell narrower '
          'on each side; 0: off), m', (0.0, 5.0)),
    Param('narrow_max_sigma_m', 0.1, 'narrow_radius_m only while the parent\'s position sigma is '
          'at most this (with three children the errors stay within it), m', (0.0, 100.0)),
]
PARENT = SHARED + [
    Param('parent_strategy', 'paper', 'paper | max_gain | min_travel | nearest_frontier'),
    Param('alpha', 0.01, 'Eq. 1 weight of 1/L (L in m)', (0.0, 1e6)),
    Param('beta', 0.001, 'Eq. 1 weight of S (S in cells)', (0.0, 1e6)),
    Param('min_gain_cells', 100.0, 'a candidate must expect at least this many new cells',
          (0.0, 1e9)),
    Param('scanner_range_m', 20.0, 'laser range used for S, m', (0.5, 1000.0)),
    Param('border_band_m', 1.5, 'candidates lie closer than this to the border, m',
          (0.1, 50.0)),
    Param('cluster_length_m', 5.0, 'one K-means cluster per this much border, m', (0.1, 1e4)),
    Param('k_max', 16, 'at most this many candidates', (1, 1000)),
    Param('rescan_radius_m', 0.5, 'candidates this close to a scanned station (the '
          'mapper\'s /mapper/scan_poses) are not chosen, m', (0.0, 100.0)),
    Param('final_k_max', 96, 'before "nothing left to see" with k_max clusters, the band is '
          'clustered again with up to this many', (1, 10000)),
    Param('min_candidates', 5, 'fewer eligible candidates than this with k_max clusters: the '
          'band is clustered again with up to final_k_max and the new candidates are offered '
          'after the others (0: never)', (0, 1000)),
    Param('min_fragment_m', 0.5, 'border fragments shorter than this are ignored, m',
          (0.0, 100.0)),
    Param('split_fragments', True, 'before "nothing left to see", every border fragment gets '
          'a candidate of its own (K-means clusters split by fragment; off: the paper\'s '
          'clustering only)'),
]
CHILD = SHARED + [
    Param('child_strategy', 'error_aware', "error_aware | eq2 | random | angle_only | "
          "distance_only (eq2: the paper's Eq. 2)"),
    Param('alpha_c', float('nan'), 'Eq. 2 angle weight (NaN: from child_strategy)'),
    Param('beta_c', float('nan'), 'Eq. 2 distance weight (NaN: from child_strategy)'),
    Param('min_line_angle_deg', float('nan'), 'least angle between the lines of sight to two '
          'children seen from the current and the target station (with more than two '
          'children, one such pair), degrees (NaN: from child_strategy, 5 for random, '
          'else 20)'),
    Param('d_target_m', 3.0, 'Eq. 2 target distance D_t, m', (0.0, 1000.0)),
    Param('theta_target_deg', 90.0, 'Eq. 2 target angle theta_t, degrees', (0.0, 180.0)),
    Param('min_separation_m', 1.0, 'least distance between two children, m', (0.0, 100.0)),
    Param('min_separation_last_m', 0.6, 'when nothing is reachable otherwise, the very last '
          'resort lets the children stand this close to each other (not below '
          'min_separation_m: off), m', (0.0, 100.0)),
    Param('ts_min_range_m', 1.3, 'total station shortest distance, m', (0.0, 100.0)),
    Param('ts_max_range_m', 30.0, 'total station working distance used for planning, m',
          (1.0, 3000.0)),
    Param('ts_range_margin_m', 0.2, 'children are planned this far inside the working '
          'distance, for arrival and pose errors, m', (0.0, 100.0)),
    Param('ts_range_margin_last_m', 0.1, 'when nothing is reachable otherwise, the last '
          'resort plans the children this far beyond the shortest distance (a parent in a '
          'small room near its door; not below ts_range_margin_m: off), m', (0.0, 100.0)),
    Param('unknown_blocks_sight', True, 'unknown cells block robot-to-robot sight'),
    Param('subgoal_step_m', 3.0, 'extra subgoal stations every this many m of path',
          (0.1, 100.0)),
    Param('max_target_tries', 5, 'candidates tried when one is unreachable with CPS',
          (1, 100)),
    Param('blocked_radius_m', 0.5, 'round a sight line the total station found blocked '
          '(/cps/blocked_sight), children are not placed this close to it again, m',
          (0.0, 100.0)),
    Param('retreat_tries', 8, 'when no candidate is reachable from where the parent '
          'stands, it moves (the children staying) to the most open cell that sees every '
          'child and plans again from there; this many such cells are tried (0: off)',
          (0, 100)),
    Param('retreat_radius_m', 1.0, 'a retreat moves at least this far, and none starts '
          'within this distance of an earlier retreat\'s start or end, m', (0.0, 100.0)),
    Param('markers_max_points', 4000, 'cap of points per marker', (10, 1000000)),
]


def _strategy(p) -> str:
    s = getattr(p, 'parent_strategy', 'paper')
    if s not in PARENT_RULE:
        raise SystemExit(f'parameter parent_strategy = {s!r}: must be one of '
                         f'{sorted(PARENT_RULE)}')
    return s


def build_planner(p, child: bool) -> CpsPlanner:
    """A CpsPlanner from a node's parameter namespace."""
    m = MapParams(free_thresh=p.free_thresh, occupied_thresh=p.occupied_thresh,
                  robot_radius_m=p.robot_radius_m)
    parent = ParentParams(map=m)
    rule = 'eq1'
    if not child:
        rule = PARENT_RULE[_strategy(p)]
        parent = ParentParams(
            alpha=p.alpha, beta=p.beta, min_gain_cells=p.min_gain_cells, map=m,
            final_k_max=p.final_k_max, rescan_radius_m=p.rescan_radius_m,
            min_candidates=p.min_candidates, split_fragments=bool(p.split_fragments),
            frontier=FrontierParams(band_m=p.border_band_m, cluster_length_m=p.cluster_length_m,
                                    k_max=p.k_max, min_fragment_m=p.min_fragment_m),
            gain=GainParams(range_m=p.scanner_range_m))
    kw = {}
    if child:
        if p.child_strategy not in CHILD_STRATEGIES:
            raise SystemExit(f'parameter child_strategy = {p.child_strategy!r}: must be one of '
                             f'{sorted(CHILD_STRATEGIES)}')
        cs = dict(CHILD_STRATEGIES[p.child_strategy])
        if math.isfinite(p.alpha_c):
            cs['alpha_c'] = p.alpha_c
        if math.isfinite(p.beta_c):
            cs['beta_c'] = p.beta_c
        if math.isfinite(p.min_line_angle_deg):
            if not 0.0 <= p.min_line_angle_deg < 90.0:
                raise SystemExit(f'parameter min_line_angle_deg = {p.min_line_angle_deg!r}: '
                                 'must be in [0, 90)')
            cs['min_line_angle_rad'] = math.radians(p.min_line_angle_deg)
        kw = dict(
            child=ChildParams(d_target_m=p.d_target_m,
                              theta_target_rad=math.radians(p.theta_target_deg),
                              min_separation_m=p.min_separation_m,
                              blocked_radius_m=p.blocked_radius_m, **cs),
            visibility=VisibilityParams(min_range_m=p.ts_min_range_m + p.ts_range_margin_m,
                                        max_range_m=p.ts_max_range_m - p.ts_range_margin_m,
                                        unknown_blocks_sight=p.unknown_blocks_sight),
            subgoal=SubgoalParams(max_step_m=p.subgoal_step_m),
            max_target_tries=p.max_target_tries,
            min_separation_last_m=float(p.min_separation_last_m),
            retreat_tries=int(p.retreat_tries), retreat_radius_m=float(p.retreat_radius_m),
            close_min_range_m=(p.ts_min_range_m + p.ts_range_margin_last_m
                               if p.ts_range_margin_last_m < p.ts_range_margin_m else 0.0))
    return CpsPlanner(PlannerParams(parent=parent, parent_rule=rule,
                                    narrow_radius_m=float(p.narrow_radius_m),
                                    narrow_max_sigma_m=float(p.narrow_max_sigma_m), **kw),
                      seed=p.seed)


def timing_msg(node, name: str, stages: dict, plan_stamp_ns: int) -> DiagnosticArray:
    arr = DiagnosticArray()
    arr.header.stamp = ns_to_stamp(plan_stamp_ns)
    st = DiagnosticStatus(name=name, hardware_id=node.get_name(), message='stage times in ms')
    st.values = [KeyValue(key='plan_stamp_ns', value=str(plan_stamp_ns))] + [
        KeyValue(key=k if k.endswith('ms') else f'{k}_ms', value=f'{v:.3f}')
        for k, v in stages.items()]
    arr.status = [st]
    return arr


class _MapInput:
    """Latest map (validated) and estimated poses, shared by both planner nodes."""

    def _pose_array_xy(self, msg, what: str):
        """(N, 2) x, y of a PoseArray in the map frame, or None (logged, naming `what`) when
        its header.frame_id is another frame."""
        if msg.header.frame_id != self.p.map_frame:
            self.get_logger().error(f'{what} rejected: header.frame_id '
                                    f'{msg.header.frame_id!r}, expected {self.p.map_frame!r}')
            return None
        return np.array([(q.position.x, q.position.y) for q in msg.poses],
                        dtype=float).reshape(-1, 2)

    def _init_inputs(self, robots):
        self.grid = None
        self.map_stamp_ns = None
        self.poses: dict[str, tuple] = {}
        self.covs: dict[str, np.ndarray] = {}     # robot -> ROS (6, 6) pose covariance
        self.create_subscription(OccupancyGrid, '/map', self._on_map, qos.MAP)
        for r in robots:
            self.create_subscription(PoseWithCovarianceStamped,
                                     topic('/{robot}/pose').name_for(robot=r),
                                     lambda m, r=r: self._on_pose(r, m), qos.POSE)

    def _on_map(self, msg):
        try:
            g = from_msg(msg)
        except GridError as e:
            self.get_logger().error(f'map rejected: {e}')
            return
        if g.frame_id != self.p.map_frame:
            self.get_logger().error(f'map rejected: header.frame_id {g.frame_id!r}, expected '
                                    f'{self.p.map_frame!r}')
            return
        self.grid = g
        self.map_stamp_ns = stamp_to_ns(msg.header.stamp)
        self.on_inputs('map')

    def _on_pose(self, robot, msg):
        try:
            e = pose_from_msg(msg, expected_frame=self.p.map_frame)
        except PoseError as err:
            self.get_logger().error(f'pose of {robot} rejected: {err}')
            return
        self.poses[robot] = (e.x_m, e.y_m, e.yaw_rad)
        self.covs[robot] = np.asarray(e.cov, dtype=float)
        self.on_inputs('pose')


class ParentPlannerNode(_MapInput, Node):
    def __init__(self, name: str = 'parent_planner_node', **kw):
        super().__init__(name, **kw)
        p = self.p = declare(self, PARENT)
        self.core = build_planner(p, child=False)
        self._init_inputs([p.parent_name])
        self.scanned_xy = np.zeros((0, 2))        # stations scanned so far (mapper)
        # the stamp of the map those stations go with (None: no /mapper/scan_poses yet, or
        # stamped 0; a mapper without them is planned for without). A map newer than them waits for them:
        # the mapper sends both for each map, and DDS may deliver the map first
        self.scan_poses_stamp_ns = None
        self.waiting_poses = False
        self.create_subscription(PoseArray, '/mapper/scan_poses', self._on_scan_poses, qos.MAP)
        self.target_pub = self.create_publisher(PoseStamped, '/planner/parent_target', qos.PLAN)
        self.ranked_pub = self.create_publisher(Path, '/planner/ranked_targets', qos.PLAN)
        self.cand_pub = self.create_publisher(MarkerArray, '/planner/candidates', qos.MARKERS)
        self.timing_pub = self.create_publisher(DiagnosticArray, '/planner/timings', qos.STATUS)
        self.create_service(Trigger, SERVICES['/planner/replan'].name, self.on_replan)
        # the parent planner reports its own errors (the child planner reports the rest)
        self.status_pub = self.create_publisher(DiagnosticStatus, '/planner/status', qos.STATUS)
        self.planned_map = None
        self.last_plan_ns = 0
        self.get_logger().info(f'parent planner ready: strategy {p.parent_strategy}, alpha '
                               f'{p.alpha}, beta {p.beta}, range {p.scanner_range_m} m')

    def _on_scan_poses(self, msg):
        xy = self._pose_array_xy(msg, 'scan poses')
        if xy is None:
            return
        bad = ~np.isfinite(xy).all(axis=1) if len(xy) else np.zeros(0, bool)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            self.get_logger().error(f'scan poses rejected: poses[{k}].position '
                                    f'{xy[k].tolist()} must be finite')
            return
        stamp = stamp_to_ns(msg.header.stamp)
        again = stamp and stamp == self.scan_poses_stamp_ns and \
            np.array_equal(xy.reshape(-1, 2), self.scanned_xy)   # the mapper sends each twice
        self.scanned_xy = xy.reshape(-1, 2)
        self.scan_poses_stamp_ns = stamp or None    # stamp 0: not tied to a map, never waited
        if not again:
            self.get_logger().info(f'scan poses: {len(self.scanned_xy)} station(s) scanned, '
                                   f'not chosen again within {self.p.rescan_radius_m} m')
        if self.waiting_poses and not self.poses_behind():
            self.waiting_poses = False
            if self.grid is not None and self.p.parent_name in self.poses:
                self.plan()

    def poses_behind(self) -> bool:
        """Whether the map is newer than the scan stations known (a plan on it could pick
        the station just scanned again)."""
        return (self.scan_poses_stamp_ns is not None and self.map_stamp_ns is not None
                and self.scan_poses_stamp_ns < self.map_stamp_ns)

    def _wait_poses(self) -> str:
        self.waiting_poses = True
        why = (f'map {self.map_stamp_ns} is newer than the scan poses '
               f'({self.scan_poses_stamp_ns}): waiting for them')
        self.get_logger().info(f'parent plan deferred: {why}')
        return why

    def on_inputs(self, why):
        if self.grid is None or (why == 'pose' and self.planned_map is not None) or \
                self.p.parent_name not in self.poses:
            return
        if self.poses_behind():
            self._wait_poses()
            return
        self.plan()

    def on_replan(self, req, res):
        if self.grid is None or self.p.parent_name not in self.poses:
            res.success, res.message = False, 'no map or no parent pose yet'
            return res
        if self.poses_behind():             # planned as soon as they arrive
            res.success, res.message = True, self._wait_poses()
            return res
        ok, msg = self.plan()
        res.success, res.message = ok, msg
        return res

    def plan(self):
        x, y, _ = self.poses[self.p.parent_name]
        stamp = max(self.get_clock().now().nanoseconds, self.last_plan_ns + 1)
        self.last_plan_ns = stamp
        self.planned_map = self.map_stamp_ns
        t0 = time.perf_counter()
        try:
            pp, ranked = self.core.plan_parent(self.grid, (x, y), self.scanned_xy,
                                               self.covs.get(self.p.parent_name))
        except PlanningError as e:
            self.get_logger().error(f'parent planning failed: {e}')
            msg = DiagnosticStatus(name='planner', hardware_id=self.get_name(), message='error')
            msg.level = DiagnosticStatus.WARN
            vals = {'state': 'error', 'reason': f'parent planner: {e}', 'plan_stamp_ns': stamp,
                    'map_stamp_ns': self.map_stamp_ns if self.map_stamp_ns is not None else -1,
                    'steps': 0, 'subgoal_retrieval': False, 'target': '', 'rank': ''}
            msg.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
            self.status_pub.publish(msg)
            return False, str(e)
        ms = (time.perf_counter() - t0) * 1e3
        path = path_to_msg(np.c_[ranked, np.zeros(len(ranked))] if len(ranked) else
                           np.zeros((0, 3)), self.p.map_frame, stamp)
        for ps in path.poses:
            ps.header.stamp = ns_to_stamp(self.map_stamp_ns)
        if not len(path.poses):
            # no candidate: an empty Path whose header frame carries the map stamp in its
            # stamp-less form; the child planner reads the reason from the log line only
            path.header.frame_id = self.p.map_frame
        self.ranked_pub.publish(path)
        if pp.target_xy is not None:
            self.target_pub.publish(pose_stamped(pp.target_xy[0], pp.target_xy[1], 0.0, 0.0,
                                                 self.p.map_frame, stamp))
        self.cand_pub.publish(self.candidate_markers(pp, stamp))
        self.timing_pub.publish(timing_msg(self, 'parent_planner', dict(pp.stages_ms,
                                                                        total_ms=ms), stamp))
        if pp.done:
            self.get_logger().info(f'parent plan: done ({pp.reason}) in {ms:.0f} ms')
            return True, f'done: {pp.reason}'
        t = pp.target
        r = pp.params.map.robot_radius_m
        narrow = f', with the narrow clearance {r:g} m' if r < self.p.robot_radius_m else ''
        self.get_logger().info(
            f'parent plan: target ({t.x_m:.2f}, {t.y_m:.2f}) of {len(pp.candidates_xy)} '
            f'candidates ({int(pp.eligible.sum())} eligible{narrow}; {len(ranked)} ranked): '
            f'S {t.new_cells:.0f} cells, '
            f'L {t.travel_m:.1f} m, clearance {t.clearance_m:.2f} m, G {t.score:.3f} in '
            f'{ms:.0f} ms')
        return True, 'planned'

    def candidate_markers(self, pp, stamp):
        f = self.p.map_frame
        ms = []
        if len(pp.candidates_xy):
            cols = markers.colormap(pp.score, 'viridis')
            ms.append(markers.points_marker('candidates', 0, pp.candidates_xy, f,
                                            (1, 1, 1, 1), 0.5, stamp, colors=cols))
        border = pp.border_xy()
        if len(border):
            ms.append(markers.points_marker('border', 1, border, f, (0, 1, 1, 1), 0.1, stamp,
                                            max_points=4000))
        walls = pp.walls_xy()
        if len(walls):
            ms.append(markers.points_marker('walls', 2, walls, f, (1, 0, 0, 1), 0.1, stamp,
                                            max_points=4000))
        if pp.target_xy is not None:
            ms.append(markers.points_marker('target', 3, np.array([pp.target_xy]), f,
                                            (1, 0.5, 0, 1), 0.8, stamp))
        return markers.marker_array(ms, clear_first=True)


class ChildPlannerNode(_MapInput, Node):
    def __init__(self, name: str = 'child_planner_node', **kw):
        super().__init__(name, **kw)
        import networkx  # noqa: F401  (the subgoal planner's; ~0.14 s, now, not in a cycle)

        p = self.p = declare(self, CHILD)
        self.core = build_planner(p, child=True)
        self.children = list(p.child_names)
        self._init_inputs([p.parent_name, *self.children])
        self.analysis = None
        self.analysis_stamp = None
        self.ranked = None
        self.create_subscription(Path, '/planner/ranked_targets', self._on_ranked, qos.PLAN)
        self.blocked = np.zeros((0, 2, 2))     # sight lines found blocked (coordinator)
        self.create_subscription(PoseArray, '/cps/blocked_sight', self._on_blocked, qos.MAP)
        self.sub_pub = self.create_publisher(Path, '/planner/subgoals', qos.PLAN)
        self.target_pubs = {c: self.create_publisher(
            PoseStamped, topic('/planner/{child}/target').name_for(child=c), qos.PLAN)
            for c in self.children}
        self.targets_pubs = {c: self.create_publisher(
            Path, topic('/planner/{child}/targets').name_for(child=c), qos.PLAN)
            for c in self.children}
        self.path_pubs = {r: self.create_publisher(
            Path, topic('/planner/{robot}/path').name_for(robot=r), qos.PLAN)
            for r in [p.parent_name, *self.children]}
        self.and_pub = self.create_publisher(MarkerArray, '/planner/and_region', qos.MARKERS)
        self.vg_pub = self.create_publisher(MarkerArray, '/planner/visibility_graph',
                                            qos.MARKERS)
        self.status_pub = self.create_publisher(DiagnosticStatus, '/planner/status', qos.STATUS)
        self.timing_pub = self.create_publisher(DiagnosticArray, '/planner/timings', qos.STATUS)
        self.create_service(GetPlan, SERVICES['/planner/get_plan'].name, self.on_get_plan)
        self.publish_status('waiting', 'no plan yet', -1, -1)
        self.get_logger().info(f'child planner ready: strategy {p.child_strategy}, children '
                               f'{self.children}, working distance {p.ts_max_range_m} m')

    def on_inputs(self, why):
        self.try_plan()

    def _on_blocked(self, msg):
        """/cps/blocked_sight: poses in pairs (station, child position it did not see)."""
        xy = self._pose_array_xy(msg, 'blocked sight lines')
        if xy is None:
            return
        if len(xy) % 2:
            self.get_logger().error(f'blocked sight lines rejected: {len(xy)} poses, expected '
                                    'pairs (station, child)')
            return
        try:
            lines = check_blocked_lines('poses', xy.reshape(-1, 2, 2))
        except PlanningError as e:
            self.get_logger().error(f'blocked sight lines rejected: {e}')
            return
        self.blocked = lines
        self.get_logger().info(f'blocked sight lines: {len(lines)}; no child is placed within '
                               f'{self.p.blocked_radius_m} m of them from those stations')

    def _on_ranked(self, msg):
        self.ranked = msg
        self.try_plan()

    def ensure_analysis(self):
        if self.analysis_stamp != self.map_stamp_ns:
            self.analysis = self.core.analyze(self.grid)
            self.analysis_stamp = self.map_stamp_ns

    def try_plan(self):
        r = self.ranked
        if r is None or self.grid is None:
            return
        plan_ns = stamp_to_ns(r.header.stamp)
        if getattr(self, 'done_plan_ns', None) == plan_ns:
            return
        map_ns = stamp_to_ns(r.poses[0].header.stamp) if r.poses else self.map_stamp_ns
        if map_ns != self.map_stamp_ns:
            return          # wait for the map the parent planner used
        names = [self.p.parent_name, *self.children]
        if any(n not in self.poses for n in names):
            return
        self.done_plan_ns = plan_ns
        self.plan(plan_ns, path_from_msg(r)[:, :2] if r.poses else np.zeros((0, 2)))

    def plan(self, plan_ns: int, ranked: np.ndarray):
        t0 = time.perf_counter()
        map_ns = self.map_stamp_ns
        if not len(ranked):
            self.publish_status('done', 'no candidate expects enough new area', plan_ns, map_ns)
            self.get_logger().info('child plan: nothing to do (parent planner found no '
                                   'eligible candidate)')
            return
        self.ensure_analysis()
        px, py, _ = self.poses[self.p.parent_name]
        kids = np.array([self.poses[c][:2] for c in self.children])
        try:
            state, reason, sub, target, rank, steps, paths, stages = self.core.plan_team(
                self.analysis, (px, py), kids, ranked, self.children,
                parent_cov=self.covs.get(self.p.parent_name), blocked_lines=self.blocked)
        except PlanningError as e:
            self.get_logger().error(f'child planning failed: {e}')
            self.publish_status('error', str(e), plan_ns, map_ns)
            return
        stages['analysis_and_team_ms'] = (time.perf_counter() - t0) * 1e3
        self.timing_pub.publish(timing_msg(self, 'child_planner', dict(
            stages, total_ms=stages['analysis_and_team_ms']), plan_ns))
        f = self.p.map_frame
        if state != 'planned':
            self.publish_status(state, reason, plan_ns, map_ns)
            self.get_logger().warning(f'child plan: {state}: {reason}')
            return
        st = np.array([s.parent_xy for s in steps])
        self.sub_pub.publish(path_to_msg(st, f, plan_ns))
        for k, c in enumerate(self.children):
            xy = np.array([s.children_xy[k] for s in steps])
            self.targets_pubs[c].publish(path_to_msg(np.c_[xy, np.zeros(len(xy))], f, plan_ns))
            self.target_pubs[c].publish(pose_stamped(xy[0, 0], xy[0, 1], 0.0, 0.0, f, plan_ns))
        for name, sp in paths.items():
            robot = self.p.parent_name if name == 'parent' else name
            self.path_pubs[robot].publish(path_to_msg(sp.xy, f, plan_ns))
        self.publish_markers(sub, plan_ns)
        cp = steps[0].child_plan
        self.publish_status('planned', '', plan_ns, map_ns, steps=len(steps),
                            subgoal_retrieval=sub.used_subgoals, target=target, rank=rank)
        ang = np.degrees(cp.min_angle_rad) if np.isfinite(cp.min_angle_rad) else float('nan')
        narrow = f' with the narrow clearance {self.p.narrow_radius_m:g} m' \
            if 'narrow_team_ms' in stages else ''
        retreat = ' (retreat: no candidate is reachable from here; the children stay)' \
            if rank == -1 else ''
        self.get_logger().info(
            f'child plan: {len(steps)} step(s) to ({target[0]:.2f}, {target[1]:.2f}) (rank '
            f'{rank}){retreat}{" via subgoals" if sub.used_subgoals else ""}{narrow}; first '
            f'step children {np.round(steps[0].children_xy, 2).tolist()}, angle {ang:.0f} deg, in '
            f'{stages["analysis_and_team_ms"]:.0f} ms')

    def publish_markers(self, sub, stamp):
        f = self.p.map_frame
        cp = sub.steps[0].child_plan
        region = cp.and_region
        ms = []
        if region is not None and getattr(region, 'count', 0):
            ms.append(markers.points_marker('and_region', 0, region.xy, f, (0.2, 0.9, 0.2, 0.6),
                                            0.1, stamp, max_points=self.p.markers_max_points))
        self.and_pub.publish(markers.marker_array(ms, clear_first=True))
        vg = []
        if sub.path_xy is not None and len(sub.path_xy) > 1:
            vg.append(markers.line_strip_marker('shortest_path', 0, sub.path_xy, f,
                                                (1, 0, 0, 1), 0.1, stamp))
        g = sub.graph
        if g is not None and g.number_of_edges():
            seg = [(a, b) for a, b in g.edges()]
            pos = getattr(sub, 'stats', {})
            del pos
        self.vg_pub.publish(markers.marker_array(vg, clear_first=True))

    def publish_status(self, state, reason, plan_ns, map_ns, steps=0, subgoal_retrieval=False,
                       target=None, rank=None):
        msg = DiagnosticStatus(name='planner', hardware_id=self.get_name(), message=state)
        msg.level = DiagnosticStatus.OK if state in ('planned', 'done', 'waiting') else \
            DiagnosticStatus.WARN
        vals = {'state': state, 'reason': reason, 'plan_stamp_ns': plan_ns,
                'map_stamp_ns': map_ns if map_ns is not None else -1, 'steps': steps,
                'subgoal_retrieval': bool(subgoal_retrieval),
                'target': '' if target is None else f'{target[0]:.3f},{target[1]:.3f}',
                'rank': '' if rank is None else rank}
        msg.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        self.status_pub.publish(msg)

    def on_get_plan(self, req, res):
        res.plan = Path()
        res.plan.header.frame_id = self.p.map_frame
        if self.grid is None:
            self.get_logger().error('get_plan refused: no map yet')
            return res
        try:
            a = pose_from_msg(req.start, expected_frame=self.p.map_frame)
            b = pose_from_msg(req.goal, expected_frame=self.p.map_frame)
            self.ensure_analysis()
            sp = self.core.safe_path(self.analysis, (a.x_m, a.y_m), (b.x_m, b.y_m))
        except (PlanningError, PoseError) as e:
            self.get_logger().error(f'get_plan: no safe path: {e}')
            return res
        xy = np.c_[sp.xy, np.zeros(len(sp.xy))]
        xy[-1, 2] = b.yaw_rad
        res.plan = path_to_msg(xy, self.p.map_frame, self.get_clock().now())
        self.get_logger().info(f'get_plan: ({a.x_m:.2f}, {a.y_m:.2f}) -> ({b.x_m:.2f}, '
                               f'{b.y_m:.2f}): {len(sp.xy)} poses, {sp.length_m:.1f} m, '
                               f'clearance {sp.min_clearance_m:.2f} m')
        return res
