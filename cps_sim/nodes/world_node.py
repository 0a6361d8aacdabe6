"""world_node: ground truth and robot motion of the simulated team, and the simulated clock.

Subscribes `/{robot}/cmd_path` (nav_msgs/Path in the map frame: drive along it, stop at its last
pose; the goal id is the path's header stamp in ns); publishes `/{robot}/driver_status`
(DiagnosticStatus: state idle|moving|arrived|failed, goal_id, reason, travel_m), the truth on
`/sim/{robot}/true_pose` (metrics and hardware emulators only) and `/clock`. It is the clock
source, so it runs on wall time itself and stamps its messages with the simulated time.
"""
from __future__ import annotations

import math

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from cps_msgs_py import qos
from cps_msgs_py.node_utils import declare, Param, run
from cps_msgs_py.pose import ns_to_stamp, path_from_msg, pose_stamped, PoseError
from cps_msgs_py.topics import default_children, MAP_FRAME, topic
from cps_sim.robots import SimClock, Team
from cps_sim.world import load_world

PARAMS = [
    Param('world_file', '', 'world to simulate: polygon world YAML or map_server YAML'),
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots (>= 2)'),
    Param('start_x', float('nan'), 'parent start x in m (NaN: the world file start)'),
    Param('start_y', float('nan'), 'parent start y in m (NaN: the world file start)'),
    Param('start_yaw', 0.0, 'parent start heading in rad', (-math.pi, math.pi)),
    Param('child_spacing_m', 2.0, 'children start on a ring of this radius around the '
          'parent, where it sees them (in a narrow place on other rings, 1.4 m up to twice '
          'this)', (1.4, 20.0)),
    Param('robot_radius_m', 0.2, 'physical footprint radius in m (the planners keep 0.3 m: '
          'one cell of margin for walls the map places a cell off)',
          (0.05, 2.0)),
    Param('speed_mps', 1.0, 'driving speed in m/s', (0.01, 10.0)),
    Param('yaw_rate_radps', 1.0, 'turning rate in rad/s', (0.01, 10.0)),
    Param('marker_height_m', 0.6, 'child marker height above ground in m', (0.0, 10.0)),
    Param('robot_collisions', False, 'stop a robot that would touch another robot'),
    Param('flying_children', False, 'children fly (ignore 2D obstacles, keep line of sight)'),
    Param('sim_rate', 300.0, 'simulated seconds per wall second', (0.1, 1000.0)),
    Param('tick_hz', 75.0, 'wall-clock update rate in Hz (sim_rate / tick_hz simulated '
          'seconds per step)', (1.0, 1000.0)),
    Param('status_period_s', 1.0, 'wall period of status/truth republishing in s', (0.05, 60.0)),
]


class WorldNode(Node):
    def __init__(self):
        super().__init__('world_node')
        p = self.p = declare(self, PARAMS)
        if not p.world_file:
            raise SystemExit('world_node: parameter world_file is empty')
        self.world = load_world(p.world_file)
        self.team = Team.from_params(self.world.grid, p, self.world.start_xy)
        self.clock = SimClock(rate=p.sim_rate)
        self.clock_pub = self.create_publisher(Clock, '/clock', qos.CLOCK)
        self.status_pubs, self.truth_pubs = {}, {}
        for r in self.team.robots:
            self.status_pubs[r.name] = self.create_publisher(
                DiagnosticStatus, topic('/{robot}/driver_status').name_for(robot=r.name),
                qos.STATUS)
            self.truth_pubs[r.name] = self.create_publisher(
                PoseStamped, topic('/sim/{robot}/true_pose').name_for(robot=r.name), qos.POSE)
            self.create_subscription(
                Path, topic('/{robot}/cmd_path').name_for(robot=r.name),
                lambda msg, name=r.name: self.on_path(name, msg), qos.COMMAND)
        self._last_ns = self.clock.now_ns()
        self._since_status = 0.0
        self.create_timer(1.0 / p.tick_hz, self.tick)
        self.publish_all()
        self.get_logger().info(
            f'world {self.world.name!r} ({self.world.grid.width}x{self.world.grid.height} cells)'
            f' team {self.team.names} parent at ({self.team.parent.x:.2f}, '
            f'{self.team.parent.y:.2f}), '
            f'sim rate {p.sim_rate}x')

    # -- commands ---------------------------------------------------------------------------
    def on_path(self, name: str, msg: Path):
        robot = self.team.robot(name)
        goal_id = str(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        try:
            xy = path_from_msg(msg, expected_frame=self.p.map_frame)
            if xy.shape[0] == 0:
                raise PoseError('poses', 0, 'path is empty')
        except (PoseError, ValueError) as e:
            self.get_logger().error(f'{name}: rejected cmd_path goal {goal_id}: {e}')
            robot.fail(f'bad goal {goal_id}: {e}')
            robot.goal_id = goal_id
            self.publish_status(name)
            return
        final_yaw = float(xy[-1, 2]) if xy.shape[0] > 1 else None
        robot.follow(xy[:, :2], goal_id=goal_id, final_yaw=final_yaw)
        length = float(np.sum(np.hypot(*np.diff(xy[:, :2], axis=0).T))) if len(xy) > 1 else 0
        self.get_logger().info(f'{name}: goal {goal_id}: {len(xy)} poses, {length:.1f} m to '
                               f'({xy[-1, 0]:.2f}, {xy[-1, 1]:.2f})')
        self.publish_status(name)

    # -- simulation -------------------------------------------------------------------------
    def tick(self):
        now = self.clock.now_ns()
        dt = (now - self._last_ns) * 1e-9
        self._last_ns = now
        changed = self.team.step(dt) if dt > 0 else []
        msg = Clock()
        msg.clock = ns_to_stamp(now)
        self.clock_pub.publish(msg)
        moving = [r.name for r in self.team.robots if r.state == 'moving']
        for name in moving:
            self.publish_truth(name)
        for st in changed:
            self.publish_truth(st.name)
            self.publish_status(st.name)
            line = (f'{st.name}: {st.state} goal {st.goal_id} at ({st.x_m:.2f}, {st.y_m:.2f}) '
                    f'travel {st.travel_m:.1f} m {st.reason}')
            if st.state == 'failed':   # rclpy requires one severity per call site
                self.get_logger().warning(line)
            else:
                self.get_logger().info(line)
        self._since_status += 1.0 / self.p.tick_hz
        if self._since_status >= self.p.status_period_s:
            self._since_status = 0.0
            self.publish_all()

    def publish_all(self):
        for r in self.team.robots:
            self.publish_truth(r.name)
            self.publish_status(r.name)

    def publish_truth(self, name: str):
        x, y, yaw = self.team.robot(name).pose
        self.truth_pubs[name].publish(pose_stamped(x, y, 0.0, yaw, frame_id=self.p.map_frame,
                                                   stamp=self.clock.now_ns()))

    def publish_status(self, name: str):
        st = self.team.robot(name).status()
        msg = DiagnosticStatus()
        msg.name = name
        msg.hardware_id = f'sim/{name}'
        msg.level = DiagnosticStatus.ERROR if st.state == 'failed' else DiagnosticStatus.OK
        msg.message = st.state
        msg.values = [KeyValue(key=k, value=v) for k, v in st.values().items()]
        msg.values.append(KeyValue(key='stamp_ns', value=str(self.clock.now_ns())))
        self.status_pubs[name].publish(msg)


def main(args=None):
    return run(WorldNode, args)


if __name__ == '__main__':
    main()
