"""coordinator_node: runs the CPS campaign.

Cycle: plan (from planner_node's topics) -> for each step: children drive (Voronoi paths from
`/planner/get_plan`), the total station locates them, the parent drives to the station and
resects itself from them -> at the target the laser scans -> the mapper's new map -> plan again.
It finishes when the planner reports `done` (no candidate with enough expected new area), or at
`max_scans`. A goal not reached or a measurement missing: the robot concerned returns to its last
known position and the planner is asked again, at most `max_retries` times in a row. A child
the total station did not measure is published as a blocked sight line (/cps/blocked_sight),
so that the deterministic planner does not plan the same placement again.

All waiting is done in a steady-clock state machine (no blocking calls in callbacks); driving
deadlines follow the simulated clock (`use_sim_time`), service deadlines the wall clock.
"""
from __future__ import annotations

import json
import math
import re
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Path
from nav_msgs.srv import GetPlan
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.node_utils import declare, not_ready, Param, run
from cps_msgs_py.pose import path_from_msg, path_to_msg, pose_from_msg, pose_stamped, \
    PoseError, stamp_to_ns
from cps_msgs_py.topics import default_children, MAP_FRAME, SERVICES, topic
from cps_planner.core.cps_cycle import (cycle_actions, Drive, Measure, PlanStep,
                                         plan_outcome, recovery_actions, retrace, Scan)

PARAMS = [
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots'),
    Param('max_scans', 0, 'stop after this many scans (0: until the planner is done)',
          (0, 10000)),
    Param('max_retries', 4, 'replans in a row after failures before giving up', (0, 100)),
    Param('speed_mps', 1.0, 'robot speed, for drive deadlines, m/s', (0.01, 10.0)),
    Param('drive_slack_s', 60.0, 'simulated seconds allowed beyond length/speed', (1.0, 1e5)),
    Param('service_timeout_s', 20.0, 'wall seconds to wait for a service or its effect',
          (0.5, 600.0)),
    Param('plan_timeout_s', 60.0, 'wall seconds to wait for a plan', (1.0, 3600.0)),
    Param('stay_tol_m', 0.05, 'a child target closer than this to the child means: stay',
          (0.0, 5.0)),
    Param('tick_hz', 50.0, 'state-machine rate, Hz', (1.0, 200.0)),
]


def _values(msg) -> dict:
    return {kv.key: kv.value for kv in msg.values}


def _retrace(xy: np.ndarray, driver: dict) -> np.ndarray:
    """`retrace` from where the driver reports the robot (its odometry; x_m/y_m in the
    driver status); the whole path reversed when the status has no position."""
    try:
        q = (float(driver['x_m']), float(driver['y_m']))
    except (KeyError, ValueError):
        return xy[::-1].copy()
    return retrace(xy, q)


class CoordinatorNode(Node):
    def __init__(self):
        super().__init__('coordinator_node')
        p = self.p = declare(self, PARAMS)
        self.parent = p.parent_name
        self.children = list(p.child_names)
        self.robots = [self.parent, *self.children]
        self.est: dict[str, tuple] = {}           # name -> (x, y, yaw, stamp_ns)
        self.driver: dict[str, dict] = {}
        self.planner_status: dict | None = None
        self.mapper_status: dict | None = None
        self.subgoals = None                      # latest Path message
        self.child_targets: dict[str, Path] = {}
        for r in self.robots:
            self.create_subscription(PoseWithCovarianceStamped,
                                     topic('/{robot}/pose').name_for(robot=r),
                                     lambda m, r=r: self._on_pose(r, m), qos.POSE)
            self.create_subscription(DiagnosticStatus,
                                     topic('/{robot}/driver_status').name_for(robot=r),
                                     lambda m, r=r: self.driver.__setitem__(r, _values(m)),
                                     qos.STATUS)
        for c in self.children:
            self.create_subscription(Path, topic('/planner/{child}/targets').name_for(child=c),
                                     lambda m, c=c: self.child_targets.__setitem__(c, m),
                                     qos.PLAN)
        self.create_subscription(Path, '/planner/subgoals',
                                 lambda m: setattr(self, 'subgoals', m), qos.PLAN)
        self.create_subscription(DiagnosticStatus, '/planner/status',
                                 lambda m: setattr(self, 'planner_status', _values(m)),
                                 qos.STATUS)
        self.localizer_status: dict | None = None
        self.create_subscription(DiagnosticStatus, '/localizer/status',
                                 lambda m: setattr(self, 'localizer_status', _values(m)),
                                 qos.STATUS)
        self.create_subscription(DiagnosticStatus, '/mapper/status',
                                 lambda m: setattr(self, 'mapper_status', _values(m)),
                                 qos.STATUS)
        self.cmd = {r: self.create_publisher(Path, topic('/{robot}/cmd_path').name_for(robot=r),
                                             qos.COMMAND) for r in self.robots}
        self.state_pub = self.create_publisher(DiagnosticStatus, '/cps/state', qos.STATUS)
        sv = {k: s.name_for(parent=self.parent) for k, s in SERVICES.items()}
        self.cli = {
            'points': self.create_client(Trigger, sv['/{parent}/total_station/measure_points']),
            'resection': self.create_client(
                Trigger, sv['/{parent}/total_station/measure_resection']),
            'scan': self.create_client(Trigger, sv['/{parent}/laser/trigger']),
            'replan': self.create_client(Trigger, sv['/planner/replan']),
            'get_plan': self.create_client(GetPlan, sv['/planner/get_plan']),
        }
        # campaign state
        self.phase = 'starting'
        self.queue: list = []
        self.action = None
        self.wait = None                 # callable -> True when the action is complete
        self.deadline = None             # (clock, t) pair
        self.scans = 0
        self.cycle = 0
        self.retries = 0
        self.subgoal_retrievals = 0
        self.reason = ''
        self.last_plan_ns = -1
        self.last_fix = {}               # robot -> (x, y, yaw) where it was last located
        self.stale: set[str] = set()     # robots moved but not yet located again
        self.pending = {}                # futures of the current action
        self.goal_ids = {}
        self.goal_seq = 0
        self.last_paths = {}             # robot -> the (N, 3) path it was last sent along
        self.history = []                # (scan, x, y) of the scan stations (estimates)
        self.blocked = []                # ((station x, y), (child x, y)) not seen from there
        self.blocked_pub = self.create_publisher(PoseArray, '/cps/blocked_sight', qos.MAP)
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0 / p.tick_hz, self.tick, clock=self.steady)
        self.publish_state()
        self.get_logger().info(f'coordinator ready: parent {self.parent}, children '
                               f'{self.children}, max_scans {p.max_scans or "unlimited"}')

    # -- inputs -----------------------------------------------------------------------------
    def _on_pose(self, robot: str, msg):
        try:
            e = pose_from_msg(msg, expected_frame=self.p.map_frame)
        except PoseError as err:
            self.get_logger().error(f'pose of {robot} rejected: {err}')
            return
        self.est[robot] = (e.x_m, e.y_m, e.yaw_rad, stamp_to_ns(msg.header.stamp))

    # -- helpers ----------------------------------------------------------------------------
    def now_wall(self) -> float:
        return time.monotonic()

    def set_deadline(self, seconds: float, sim: bool = False):
        if sim:
            self.deadline = ('sim', self.get_clock().now().nanoseconds + int(seconds * 1e9))
        else:
            self.deadline = ('wall', self.now_wall() + seconds)

    def extend_sim_deadline(self, seconds: float):
        """A sim-time deadline `seconds` from now, or the current sim-time deadline if that
        is later: robots driving together all get their time (the longest path decides)."""
        t = self.get_clock().now().nanoseconds + int(seconds * 1e9)
        if self.deadline is not None and self.deadline[0] == 'sim':
            t = max(t, self.deadline[1])
        self.deadline = ('sim', t)

    def expired(self) -> bool:
        if self.deadline is None:
            return False
        kind, t = self.deadline
        return (self.get_clock().now().nanoseconds > t) if kind == 'sim' else \
            (self.now_wall() > t)

    def publish_state(self):
        msg = DiagnosticStatus()
        msg.name = 'cps_campaign'
        msg.hardware_id = 'coordinator_node'
        msg.level = DiagnosticStatus.ERROR if self.phase == 'failed' else DiagnosticStatus.OK
        msg.message = self.phase
        vals = {'phase': self.phase, 'scans': self.scans, 'cycle': self.cycle,
                'retries': self.retries, 'subgoal_retrievals': self.subgoal_retrievals,
                'reason': self.reason, 'action': type(self.action).__name__ if self.action
                else '', 'stations': json.dumps(self.history)}
        msg.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        self.state_pub.publish(msg)

    def log(self, text: str, warn: bool = False):
        line = f'[scan {self.scans} cycle {self.cycle}] {text}'
        # rclpy requires one severity per call site
        if warn:
            self.get_logger().warning(line)
        else:
            self.get_logger().info(line)

    # -- the state machine ------------------------------------------------------------------
    def tick(self):
        try:
            self._tick()
        except Exception as e:  # a bug must not kill the campaign silently
            self.get_logger().error(f'coordinator error in phase {self.phase}: {e!r}')
            self.failure(f'internal error: {e!r}')

    def _tick(self):
        if self.phase in ('finished', 'failed'):
            return
        if self.phase == 'starting':
            ready = (self.parent in self.est and all(r in self.driver for r in self.robots)
                     and all(c.service_is_ready() for c in self.cli.values()))
            if ready:
                self.last_fix[self.parent] = self.est[self.parent][:3]
                self.stale = set(self.children)
                self.queue = [Measure('points', -1), Scan(-1)]
                self.phase = 'running'
                self.log('team ready: locating the children from the known start, then scan 1')
                self.publish_state()
            return
        if self.phase == 'planning':
            self.poll_plan()
            return
        # running: one action at a time
        if self.action is None:
            if not self.queue:
                self.start_planning()
                return
            self.action = self.queue.pop(0)
            self.begin(self.action)
            self.publish_state()
            return
        if self.wait():
            self.action = None
            self.deadline = None
        elif self.expired():
            self.failure(f'{type(self.action).__name__} timed out')

    # -- actions ----------------------------------------------------------------------------
    def begin(self, a):
        if isinstance(a, Drive):
            self.begin_drive(a, back=a.step == -2)
        elif isinstance(a, Measure):
            self.begin_measure(a)
        elif isinstance(a, Scan):
            self.begin_scan()

    def begin_drive(self, a: Drive, back: bool = False):
        self.pending = {}
        if back:
            # a robot that was not located again does not know where it stands: it drives
            # back along the path it came (reversed), which is known to be safe
            for robot, goal in a.goals.items():
                xy = self.last_paths.get(robot)
                if xy is None or len(xy) < 2:
                    continue
                rev = _retrace(xy, self.driver.get(robot, {}))
                rev[:, 2] = goal[2]
                self.pending[robot] = ('send', rev, goal)
            self.set_deadline(self.p.service_timeout_s)
            self.wait = self.wait_drive
            self.log('drive back along the last paths: ' + ', '.join(self.pending))
            return
        for robot, goal in a.goals.items():
            e = self.est.get(robot)
            if e is not None and robot not in self.stale and \
                    math.hypot(goal[0] - e[0], goal[1] - e[1]) <= self.p.stay_tol_m:
                continue       # already there (and located): nothing to drive
            req = GetPlan.Request()
            x, y, yaw, _ = self.est.get(robot, (*self.last_fix.get(robot, (0, 0, 0)), 0))
            req.start = pose_stamped(x, y, 0.0, yaw, self.p.map_frame,
                                     self.get_clock().now())
            req.goal = pose_stamped(goal[0], goal[1], 0.0, goal[2], self.p.map_frame,
                                    self.get_clock().now())
            self.pending[robot] = ('plan', self.cli['get_plan'].call_async(req), goal)
        self.set_deadline(self.p.service_timeout_s)
        self.wait = self.wait_drive
        self.log('drive ' + ', '.join(f'{r} -> ({g[0]:.2f}, {g[1]:.2f})'
                                      for r, g in a.goals.items()))

    def wait_drive(self) -> bool:
        done = True
        for robot, entry in list(self.pending.items()):
            kind = entry[0]
            if kind in ('plan', 'send'):
                if kind == 'plan':
                    fut, goal = entry[1], entry[2]
                    if not fut.done():
                        done = False
                        continue
                    path = fut.result().plan
                    xy = path_from_msg(path) if len(path.poses) else np.zeros((0, 3))
                else:
                    xy, goal = entry[1], entry[2]
                if xy.shape[0] == 0:
                    self.failure(f'no safe path for {robot} to ({goal[0]:.2f}, {goal[1]:.2f})',
                                 robot=robot)
                    return False
                self.last_paths[robot] = xy
                self.goal_seq += 1
                stamp = self.get_clock().now().nanoseconds + self.goal_seq
                msg = path_to_msg(xy, frame_id=self.p.map_frame, stamp=stamp)
                self.goal_ids[robot] = str(stamp)
                self.cmd[robot].publish(msg)
                self.stale.add(robot)
                length = float(np.sum(np.hypot(*np.diff(xy[:, :2], axis=0).T)))
                self.pending[robot] = ('drive', length)
                self.extend_sim_deadline(max(length, 1.0) / self.p.speed_mps * 2.0
                                         + self.p.drive_slack_s)
                done = False
            elif kind == 'drive':
                st = self.driver.get(robot, {})
                if st.get('goal_id') != self.goal_ids[robot]:
                    done = False
                    continue
                if st.get('state') == 'failed':
                    self.failure(f'{robot} failed: {st.get("reason", "")}', robot=robot)
                    return False
                if st.get('state') != 'arrived':
                    done = False
        return done

    def begin_measure(self, a: Measure):
        who = [self.parent] if a.program == 'resection' else sorted(
            set(self.children) & self.stale) or list(self.children)
        self.pending = {'who': who, 'before': {r: self.est.get(r, (0, 0, 0, -1))[3]
                                               for r in who},
                        'fut': self.cli[a.program].call_async(Trigger.Request())}
        self.set_deadline(self.p.service_timeout_s)
        self.wait = lambda: self.wait_measure(a)
        self.log(f'measure ({a.program}) {who}')

    def wait_measure(self, a: Measure) -> bool:
        fut = self.pending['fut']
        if not fut.done():
            return False
        res = fut.result()
        if not res.success and not_ready(res.message):
            # the total station is still connecting to its inputs (truth poses, /clock): ask
            # again every 0.5 s until the deadline, then count a failure (as for a scan)
            if self.expired():
                self.failure(f'measurement {a.program}: {res.message}')
            elif self.now_wall() >= self.pending.setdefault('retry_at', self.now_wall() + 0.5):
                self.pending['fut'] = self.cli[a.program].call_async(Trigger.Request())
                self.pending.pop('retry_at')
            return False
        if 'not measured' in res.message:
            self.add_blocked(a.program, res.message.split('not measured', 1)[1])
        if not res.success or 'not measured' in res.message:
            if a.program == 'points' or not res.success:
                self.failure(f'measurement {a.program}: {res.message}')
                return False
        stamp = re.search(r'stamp_ns=(\d+)', res.message)
        ls = self.localizer_status or {}
        if stamp and ls.get('epoch_stamp_ns') == stamp.group(1) and \
                ls.get('accepted') == 'False':
            seen = res.message if 'not measured' in res.message else ''
            self.failure(f'localizer refused the {a.program} epoch: {ls.get("reason", "")}'
                         + (f' ({seen})' if seen else ''))
            return False
        who = self.pending['who']
        if all(self.est.get(r, (0, 0, 0, -1))[3] > self.pending['before'][r] for r in who):
            for r in who:
                self.last_fix[r] = self.est[r][:3]
                self.stale.discard(r)
            if a.program == 'resection':
                x, y, yaw, _ = self.est[self.parent]
                self.log(f'parent located at ({x:.3f}, {y:.3f}, yaw {yaw:.4f})')
            return True
        return False

    def add_blocked(self, program: str, rejected: str):
        """The children the total station did not measure (named in `rejected`) give sight
        lines the planner does not plan again (/cps/blocked_sight): for measure-points the
        parent's known station and where the child was sent, for a resection the station
        the parent was sent to and the child's known position."""
        added = []
        for child in self.children:
            if f"'{child}'" not in rejected:
                continue
            if program == 'points':
                s, c = self.est.get(self.parent), self.last_paths.get(child)
                c = None if c is None or not len(c) else c[-1]
            else:
                s, c = self.last_paths.get(self.parent), self.est.get(child)
                s = None if s is None or not len(s) else s[-1]
            if s is None or c is None:
                continue
            self.blocked.append(((float(s[0]), float(s[1])), (float(c[0]), float(c[1]))))
            added.append(child)
        if not added:
            return
        msg = PoseArray()
        msg.header.frame_id = self.p.map_frame
        msg.header.stamp = self.get_clock().now().to_msg()
        for pair in self.blocked:
            for x, y in pair:
                q = Pose()
                q.position.x, q.position.y = x, y
                q.orientation.w = 1.0
                msg.poses.append(q)
        self.blocked_pub.publish(msg)
        self.log(f'sight lines found blocked: {", ".join(added)} ({len(self.blocked)} in all); '
                 'the planner does not place children there again')

    def begin_scan(self):
        before = int((self.mapper_status or {}).get('scans', 0))
        self.pending = {'before': before, 'fut': self.cli['scan'].call_async(Trigger.Request()),
                        'tries': 1}
        self.set_deadline(self.p.service_timeout_s)
        self.wait = self.wait_scan
        self.log(f'scan {before + 1} at the target')

    def wait_scan(self) -> bool:
        fut = self.pending['fut']
        if not fut.done():
            return False
        if not fut.result().success:
            # the scanner may still be connecting to its inputs: ask again every 0.5 s until
            # the deadline, then count a failure
            if self.expired():
                self.failure(f'scan refused: {fut.result().message}')
            elif self.now_wall() >= self.pending.setdefault('retry_at', self.now_wall() + 0.5):
                self.pending['fut'] = self.cli['scan'].call_async(Trigger.Request())
                self.pending.pop('retry_at')
            return False
        scans = int((self.mapper_status or {}).get('scans', 0))
        if scans > self.pending['before']:
            self.scans = scans
            self.retries = 0
            x, y, _, _ = self.est[self.parent]
            self.history.append([self.scans, round(x, 3), round(y, 3)])
            self.log(f'scan {scans} merged by the mapper')
            return True
        if self.expired() and self.pending['tries'] < 3:
            # the mapper may have been restarting: take the same scan again (the parent has
            # not moved), the mapper keeps each scan once
            self.pending['tries'] += 1
            self.pending['fut'] = self.cli['scan'].call_async(Trigger.Request())
            self.set_deadline(self.p.service_timeout_s)
            self.log(f'no map update for scan {self.pending["before"] + 1}: scanning again '
                     f'(try {self.pending["tries"]})', warn=True)
        return False

    # -- planning ---------------------------------------------------------------------------
    def start_planning(self):
        """Ask for a plan on the current map and poses. A plan is taken when its status names
        the mapper's latest map and it is newer than every plan seen before the request."""
        if self.p.max_scans and self.scans >= self.p.max_scans:
            self.finish(f'max_scans {self.p.max_scans} reached')
            return
        self.phase = 'planning'
        self.plan_seen_before = max(self.last_plan_ns, int(
            (self.planner_status or {}).get('plan_stamp_ns', -1)))
        self.plan_map_stamp = (self.mapper_status or {}).get('map_stamp_ns')
        self.cli['replan'].call_async(Trigger.Request())
        self.set_deadline(self.p.plan_timeout_s)
        self.log('waiting for a plan')
        self.publish_state()

    def poll_plan(self):
        st = self.planner_status
        if self.expired():
            self.failure('no plan in time')
            return
        if st is None or st.get('map_stamp_ns') != self.plan_map_stamp:
            return
        plan_ns = int(st.get('plan_stamp_ns', -1))
        if plan_ns <= self.plan_seen_before:
            return
        outcome, why = plan_outcome(st.get('state'), st.get('reason', ''), self.stale)
        if outcome != 'run':
            self.last_plan_ns = plan_ns
            (self.finish if outcome == 'finish' else self.failure)(why)
            return
        sub = self.subgoals
        if sub is None or stamp_to_ns(sub.header.stamp) != plan_ns or any(
                stamp_to_ns(self.child_targets[c].header.stamp) != plan_ns
                for c in self.children if c in self.child_targets) or \
                len(self.child_targets) < len(self.children):
            return   # the plan's topics have not all arrived yet
        stations = path_from_msg(sub, expected_frame=self.p.map_frame)
        targets = {c: path_from_msg(self.child_targets[c]) for c in self.children}
        steps = [PlanStep((float(s[0]), float(s[1])), {c: (float(targets[c][k, 0]),
                                                            float(targets[c][k, 1]))
                                                        for c in self.children}, float(s[2]))
                 for k, s in enumerate(stations)]
        self.last_plan_ns = plan_ns
        if st.get('subgoal_retrieval') == 'True':
            self.subgoal_retrievals += 1
        now_children = {c: self.est[c][:2] for c in self.children if c in self.est}
        self.queue = cycle_actions(steps, now_children, self.parent, self.p.stay_tol_m)
        self.cycle += 1
        self.phase = 'running'
        self.deadline = None
        t = stations[-1]
        self.log(f'plan: {len(steps)} step(s) to target ({t[0]:.2f}, {t[1]:.2f}), candidate '
                 f'rank {st.get("rank", "?")}'
                 + (' (a retreat: the children stay)' if st.get('rank') == '-1' else '')
                 + (' with subgoal retrieval'
                                                   if len(steps) > 1 else ''))
        self.publish_state()

    # -- endings ----------------------------------------------------------------------------
    def failure(self, reason: str, robot: str | None = None):
        self.retries += 1
        self.reason = reason
        self.log(f'{reason}; retry {self.retries}/{self.p.max_retries}', warn=True)
        failed = self.action
        self.action, self.wait, self.pending, self.deadline = None, None, {}, None
        if self.retries > self.p.max_retries:
            self.phase = 'failed'
            self.get_logger().error(f'campaign failed after {self.scans} scans: {reason}')
            self.publish_state()
            return
        # robots that moved and were not located again go back to where they were last
        # located (visible from the parent's current station by construction), then replan
        self.queue = recovery_actions(self.stale, self.last_fix, self.parent)
        if self.queue:
            self.phase = 'running'
            back = [r for r in sorted(self.stale) if r in self.last_fix]
            self.log('returning ' + ', '.join(back) + ' to their last known positions')
        elif isinstance(failed, Scan):
            # nobody moved: the parent stands at the target, take the scan again
            self.queue = [Scan(failed.step)]
            self.phase = 'running'
        elif self.scans == 0 and int((self.mapper_status or {}).get('scans', 0)) == 0:
            # nothing scanned yet, so there is no map to plan on: the start sequence again
            self.queue = [Measure('points', -1), Scan(-1)]
            self.phase = 'running'
            self.log('no scan yet: locating the children from the known start again')
        else:
            self.start_planning()
        self.publish_state()

    def finish(self, reason: str):
        self.phase = 'finished'
        self.reason = reason
        self.log(f'campaign finished: {reason}')
        self.publish_state()


def main(args=None):
    return run(CoordinatorNode, args)


if __name__ == '__main__':
    main()
