"""mapper_node: laser scans + the parent's CPS estimate at scan time -> the occupancy grid.

Each scan on `/{parent}/laser/points` (frame `<parent>/laser`) is placed with the parent's
latest estimate (`/{parent}/pose`) stamped no later than the scan, by algebra alone (no ICP),
written to `out_dir/scans/` before it is merged, and merged into the voxel model and the 2D grid.
Publishes `/map` (MAP QoS, stamped with the scan's stamp), `/mapper/model` (downsampled voxel
centres) and `/mapper/status` (scans, map_stamp_ns, voxels). `/mapper/save` writes
`model.ply` and `map.yaml`/`map.pgm` to `out_dir`. A restarted mapper reloads every scan from
disk; a scan replayed by the transient-local topic is recognised by its stamp and kept once.

Traversed space: the mapper follows every robot's `/{robot}/cmd_path` and
`/{robot}/driver_status`; when a driver reports `arrived` for a goal, the cells within
`traversed_radius_m` of that goal's path that are not occupied then stay free in every later
map (`Mapper.add_traversed`: a static world, so later hits there are scans placed a little off,
which would otherwise close the doors the team came through). The path is written to
`out_dir/traversed/` first and replayed on restart; it shows in the map published with the
next scan. A scan waits (up to `driver_wait_s`, wall time) until every goal commanded before
its stamp has a final driver status (arrived, failed, idle, or a newer goal), so the paths the
team drove before it are in the map before the scan, in every run: DDS delivers the scan and
the statuses on different topics, in an order that depends on timing, and the map (and every
plan on it) used to depend on that order.
"""
from __future__ import annotations

import math
from pathlib import Path
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid, Path as PathMsg
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import CloudError, create_cloud, xyz
from cps_msgs_py.grid import to_msg
from cps_msgs_py.node_utils import declare, Param, run
from cps_msgs_py.pose import ns_to_stamp, path_from_msg, pose_from_msg, PoseError, stamp_to_ns
from cps_msgs_py.topics import (default_children, LASER_FRAME_SUFFIX, MAP_FRAME, robot_frame,
                                SERVICES, topic)
from cps_planner.core.mapper import Mapper, MapperError, MapperParams
from cps_sim.map_io import write_map_server

PARAMS = [
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots'),
    Param('laser_frame_suffix', LASER_FRAME_SUFFIX, 'scans must come in <parent>/<suffix>'),
    Param('laser_height_m', 1.0, 'scanner origin above the parent base, m', (0.0, 10.0)),
    Param('origin_x', 0.0, 'grid corner x, m'),
    Param('origin_y', 0.0, 'grid corner y, m'),
    Param('width', 800, 'grid width, cells', (1, 100000)),
    Param('height', 600, 'grid height, cells', (1, 100000)),
    Param('resolution', 0.1, 'grid cell size, m', (0.01, 10.0)),
    Param('voxel_size_m', 0.1, 'voxel edge of the 3D model, m', (0.005, 10.0)),
    Param('z_min_m', 0.15, 'obstacle band bottom above the ground, m', (-10.0, 100.0)),
    Param('z_max_m', 2.5, 'obstacle band top above the ground, m', (-10.0, 100.0)),
    Param('min_hits', 2, 'in-band points a cell needs to be occupied', (1, 10000)),
    Param('clear_occupied', False, 'later scans may free occupied cells (majority vote; off: '
          'a static world, and grazing rays would free true wall cells)'),
    Param('n_azimuth_bins', 1800, 'free-range profile bins per scan', (8, 100000)),
    Param('free_max_range_m', 30.0, 'cells farther from the scanner are not freed, m',
          (0.1, 1000.0)),
    Param('traversed_radius_m', 0.4, 'cells this close to a path a robot drove to its end '
          'stay free, unless occupied when it drove (0: off), m', (0.0, 10.0)),
    Param('hit_depth_m', 0.02, 'an in-band return marks the cell this far behind it along '
          'its ray (a wall face on a cell boundary marks the wall cell), m', (0.0, 1.0)),
    Param('see_through_frees', True, "a scan's in-band returns in a cell whose centre the "
          'same scan saw through are dropped (grazing rays pushed past a convex corner, range '
          'noise; a scan placed cm off keeps its wall with see_through_next); off: occupied '
          'wins within a scan'),
    Param('see_through_next', True, 'with see_through_frees, a return in a cell the '
          'scan saw through marks the next cell along its ray (half a cell, then a cell on) '
          'that it did not see through, instead of being dropped: a scan placed a few cm in '
          "front of a wall marks the wall's cell, and the wall keeps no gap"),
    Param('driver_wait_s', 5.0, 'wall seconds a scan waits for the drivers to report the '
          'goals commanded before it (their traversed paths go in first)', (0.0, 600.0)),
    Param('out_dir', '', 'folder for scans/, model.ply and map.yaml (empty: memory only)'),
    Param('model_max_points', 200000, 'points in the /mapper/model preview', (0, 10000000)),
]


class MapperNode(Node):
    def __init__(self):
        super().__init__('mapper_node')
        p = self.p = declare(self, PARAMS)
        mp = MapperParams(origin_x=p.origin_x, origin_y=p.origin_y, width=p.width,
                          height=p.height, resolution=p.resolution, frame_id=p.map_frame,
                          voxel_size_m=p.voxel_size_m, z_min_m=p.z_min_m, z_max_m=p.z_max_m,
                          min_hits=p.min_hits, clear_occupied=p.clear_occupied,
                          n_azimuth_bins=p.n_azimuth_bins,
                          free_max_range_m=p.free_max_range_m,
                          traversed_radius_m=p.traversed_radius_m,
                          hit_depth_m=p.hit_depth_m, see_through_frees=p.see_through_frees,
                          see_through_next=p.see_through_next,
                          out_dir=p.out_dir or None)
        self.out = Path(p.out_dir) if p.out_dir else None
        resumed = self.out is not None and any((self.out / 'scans').glob('scan_*.json'))
        self.core = Mapper.load(self.out, mp) if resumed else Mapper(mp)
        self.laser_frame = robot_frame(p.parent_name, p.laser_frame_suffix)
        self.poses: list[tuple[int, tuple]] = []       # (stamp_ns, (x, y, z, yaw)) estimates
        self.pending: list = []                        # scans waiting for a pose estimate
        self.map_stamp_ns = max((r.stamp_ns for r in self.core.scan_records), default=0)
        self.map_pub = self.create_publisher(OccupancyGrid, '/map', qos.MAP)
        self.model_pub = self.create_publisher(PointCloud2, '/mapper/model', qos.MAP)
        self.poses_pub = self.create_publisher(PoseArray, '/mapper/scan_poses', qos.MAP)
        self.status_pub = self.create_publisher(DiagnosticStatus, '/mapper/status', qos.STATUS)
        self.create_subscription(PoseWithCovarianceStamped,
                                 topic('/{robot}/pose').name_for(robot=p.parent_name),
                                 self.on_pose, qos.POSE)
        self.create_subscription(PointCloud2,
                                 topic('/{parent}/laser/points').name_for(parent=p.parent_name),
                                 self.on_scan, qos.SCAN)
        self.goal_paths: dict = {}                     # robot -> {goal_id: (N, 3) path}
        # robot -> {goal id (ns): wall time its cmd_path came} with no final driver status
        # yet: a scan stamped after such a goal waits for it (see `integrate`)
        self.outstanding: dict = {}
        self.held_since: dict = {}                     # scan id -> when it began to wait
        for r in [p.parent_name, *p.child_names]:
            self.goal_paths[r] = {}
            self.outstanding[r] = {}
            self.create_subscription(PathMsg, topic('/{robot}/cmd_path').name_for(robot=r),
                                     lambda msg, r=r: self.on_cmd_path(r, msg), qos.COMMAND)
            self.create_subscription(DiagnosticStatus,
                                     topic('/{robot}/driver_status').name_for(robot=r),
                                     lambda msg, r=r: self.on_driver(r, msg), qos.STATUS)
        self.create_service(Trigger, SERVICES['/mapper/save'].name, self.on_save)
        self.create_timer(0.25, self.retry_pending)
        self.publish()
        n = len(self.core.scan_records)
        self.get_logger().info(
            f'mapper {"resumed with " + str(n) + " scans from " + str(self.out) if resumed else "started"}: '
            f'{p.width}x{p.height} cells at {p.resolution} m, origin ({p.origin_x:.2f}, '
            f'{p.origin_y:.2f}), out_dir {p.out_dir or "(none)"}')

    # -- inputs -----------------------------------------------------------------------------
    def on_pose(self, msg):
        try:
            e = pose_from_msg(msg, expected_frame=self.p.map_frame)
        except PoseError as err:
            self.get_logger().error(f'parent pose rejected: {err}')
            return
        self.poses.append((stamp_to_ns(msg.header.stamp), (e.x_m, e.y_m, e.z_m, e.yaw_rad)))
        self.poses = self.poses[-1000:]
        if self.pending:
            waiting, self.pending = self.pending, []
            for scan in waiting:
                self.integrate(*scan)

    def on_scan(self, msg):
        stamp = stamp_to_ns(msg.header.stamp)
        scan_id = f'{stamp:020d}'
        if any(r.scan_id == scan_id for r in self.core.scan_records) or any(
                q[0] == scan_id for q in self.pending):
            self.get_logger().info(f'scan {scan_id} already merged or held (replay): kept '
                                   'once')
            return
        if msg.header.frame_id != self.laser_frame:
            self.get_logger().error(f'scan {scan_id} rejected: header.frame_id '
                                    f'{msg.header.frame_id!r}, expected {self.laser_frame!r}')
            return
        if stamp == 0:
            # "unset" in ROS (a sim-time sender before its first /clock): no estimate can be
            # stamped at or before it, so it would wait for ever
            self.get_logger().error(f'scan {scan_id} rejected: header.stamp is 0 (the sender '
                                    'has no clock yet)')
            return
        try:
            pts = xyz(msg, dtype=np.float32)
        except (CloudError, ValueError) as err:
            self.get_logger().error(f'scan {scan_id} rejected: {err}')
            return
        self.integrate(scan_id, stamp, pts)

    def on_cmd_path(self, robot: str, msg):
        goal_id = str(stamp_to_ns(msg.header.stamp))
        try:
            xy = path_from_msg(msg, expected_frame=self.p.map_frame)
        except (PoseError, ValueError) as err:
            self.get_logger().error(f'{robot}: cmd_path goal {goal_id} not kept as traversed '
                                    f'space: {err}')
            return
        paths = self.goal_paths[robot]
        paths[goal_id] = xy
        while len(paths) > 20:                         # the latest goals of each robot
            paths.pop(next(iter(paths)))
        self.outstanding[robot][int(goal_id)] = time.monotonic()
        self.get_logger().info(f'{robot}: goal {goal_id} commanded ({len(xy)} poses); kept '
                               'as traversed space when its driver reports it arrived')

    def on_driver(self, robot: str, msg):
        v = {kv.key: kv.value for kv in msg.values}
        goal_id = v.get('goal_id', '')
        self.settle_goals(robot, goal_id, v.get('state', ''))
        if v.get('state') != 'arrived' or (robot, goal_id) in self.core.traversals:
            self.retry_pending()
            return
        xy = self.goal_paths[robot].pop(goal_id, None)
        if xy is None or len(xy) == 0:
            return
        try:
            n = self.core.add_traversed(xy, robot=robot, goal_id=goal_id)
        except MapperError as err:
            self.get_logger().error(f'{robot}: goal {goal_id} not kept as traversed space: '
                                    f'{err}')
            return
        self.get_logger().info(f'{robot} arrived (goal {goal_id}): {len(xy)} poses, {n} cells '
                               f'within {self.p.traversed_radius_m} m kept free')
        self.retry_pending()

    def settle_goals(self, robot: str, goal_id: str, state: str):
        """A driver status: the goals it supersedes (older ids) are over, and its own goal
        too when the state is final (arrived, failed, idle)."""
        try:
            g = int(goal_id)
        except ValueError:
            return
        out = self.outstanding[robot]
        for k in [k for k in out if k < g or (k == g and state in ('arrived', 'failed',
                                                                    'idle'))]:
            del out[k]

    def waiting_goals(self, stamp: int, since: float) -> list:
        """(robot, goal id) commanded before `stamp` whose driver has not reported its end;
        when the scan has waited (since `since`, monotonic s) longer than driver_wait_s,
        they are given up (logged)."""
        now = time.monotonic()
        out = []
        for robot, goals in self.outstanding.items():
            for g, t in list(goals.items()):
                if g >= stamp:
                    continue
                if now - since > self.p.driver_wait_s:
                    del goals[g]
                    self.get_logger().warning(
                        f'{robot}: no final driver status for goal {g} within '
                        f'{self.p.driver_wait_s} s; scans after it are merged without its '
                        'traversed path')
                    continue
                out.append((robot, g))
        return out

    def retry_pending(self):
        if self.pending:
            waiting, self.pending = self.pending, []
            for scan in waiting:
                self.integrate(*scan, quiet=True)

    def pose_at(self, stamp_ns: int):
        best = None
        for t, pose in self.poses:
            if t <= stamp_ns and (best is None or t >= best[0]):
                best = (t, pose)
        return None if best is None else best[1]

    def integrate(self, scan_id: str, stamp: int, pts, quiet: bool = False):
        pose = self.pose_at(stamp)
        if pose is None:
            self.pending.append((scan_id, stamp, pts))
            if not quiet:
                self.get_logger().warning(
                    f'scan {scan_id}: no parent estimate stamped at or before {stamp} yet; '
                    f'holding it ({len(self.pending)} waiting)')
            return
        # the drivers' final statuses of the goals commanded before the scan first: their
        # traversed paths then go into the map before the scan, whatever order DDS
        # delivers the topics in (the map, and every plan on it, is the same run to run)
        since = self.held_since.setdefault(scan_id, time.monotonic())
        goals = self.waiting_goals(stamp, since)
        if goals:
            self.pending.append((scan_id, stamp, pts))
            if not quiet:
                self.get_logger().info(
                    f'scan {scan_id}: holding it until the drivers report the end of goals '
                    f'{goals}')
            return
        self.held_since.pop(scan_id, None)
        x, y, z, yaw = pose
        try:
            rec = self.core.add_scan(pts, (x, y, z + self.p.laser_height_m, yaw), stamp,
                                     scan_id=scan_id)
        except MapperError as err:
            self.get_logger().error(f'scan {scan_id} rejected: {err}')
            return
        self.map_stamp_ns = max(self.map_stamp_ns, stamp)
        t0 = time.perf_counter()
        self.publish()
        self.get_logger().info(
            f'scan {len(self.core.scan_records)} merged at ({x:.3f}, {y:.3f}, yaw {yaw:.4f}): '
            f'{rec.n_points} points, {rec.n_new_voxels} new voxels ({self.core.n_voxels} total),'
            f' {rec.times.total_ms:.0f} ms + publish {(time.perf_counter() - t0) * 1e3:.0f} ms')

    # -- outputs ----------------------------------------------------------------------------
    def publish(self):
        g = self.core.grid(stamp_ns=self.map_stamp_ns)
        # the scan poses first: a planner woken by the map finds them there
        poses = self.scan_poses_msg()
        self.poses_pub.publish(poses)
        self.map_pub.publish(to_msg(g))
        if self.p.model_max_points > 0 and self.core.n_voxels:
            pts = self.core.model_points(max_points=self.p.model_max_points)
            self.model_pub.publish(create_cloud(pts, self.p.map_frame, stamp=self.map_stamp_ns))
        st = self.core.stats()
        msg = DiagnosticStatus()
        msg.name = 'mapper'
        msg.hardware_id = 'mapper_node'
        msg.message = f'{st.n_scans} scans'
        vals = {'scans': st.n_scans, 'map_stamp_ns': self.map_stamp_ns, 'voxels': st.n_voxels,
                'points': st.n_points, 'dropped_nan': st.n_nan_dropped,
                'dropped_outside': st.n_outside_dropped, 'pending': len(self.pending),
                'traversed_paths': len(self.core.traversals),
                'out_dir': self.p.out_dir}
        msg.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        self.status_pub.publish(msg)
        # and once more after the burst of the map and the model cloud: over loopback the
        # first one was at times lost in it and repaired only at the writer's next heartbeat
        # (the parent planner waited 0.3-2 s for it after 9 of the 26 scans of the default
        # world, 15 s of its 62 s)
        self.poses_pub.publish(poses)

    def scan_poses_msg(self) -> PoseArray:
        msg = PoseArray()
        msg.header.frame_id = self.p.map_frame
        msg.header.stamp = ns_to_stamp(self.map_stamp_ns)
        for r in self.core.scan_records:
            x, y, z, yaw = r.pose
            q = Pose()
            q.position.x, q.position.y, q.position.z = float(x), float(y), float(z)
            q.orientation.z, q.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
            msg.poses.append(q)
        return msg

    def on_save(self, req, res):
        if self.out is None:
            res.success, res.message = False, 'out_dir is not set'
            return res
        n = self.core.export_ply(self.out / 'model.ply')
        write_map_server(self.core.grid(stamp_ns=self.map_stamp_ns), self.out / 'map.yaml')
        res.success = True
        res.message = f'model.ply ({n} points) and map.yaml written to {self.out}'
        self.get_logger().info(res.message)
        return res


def main(args=None):
    return run(MapperNode, args)


if __name__ == '__main__':
    main()
