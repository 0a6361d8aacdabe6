"""localizer_node: total-station measurements -> CPS pose estimates of the whole team.

`/{parent}/total_station/points` (measure-points program) locates the children from the
parent's current estimate; `/{parent}/total_station/resection` resects the parent from the
children. After each accepted epoch it publishes `/{robot}/pose` (PoseWithCovarianceStamped,
the joint estimate's marginal, 6x6 covariance) and `/{robot}/pose_stamped` for every located
robot, stamped with the epoch's stamp. Estimates only: the node never sees the truth.

The joint state (with every cross-covariance) is saved to `state_file` after each epoch and
reloaded at start, so a restarted localizer continues where it stopped.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2

from cps_msgs_py import qos
from cps_msgs_py.measurements import measurements_from_msg, MeasurementError
from cps_msgs_py.node_utils import declare, Param, run
from cps_msgs_py.pose import pose_stamped, pose_to_msg, stamp_to_ns
from cps_msgs_py.topics import (default_children, MAP_FRAME, robot_frame, topic,
                                TOTAL_STATION_FRAME_SUFFIX)
from cps_planner.core.localizer import LocalizationError, Localizer

PARAMS = [
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots; target = index'),
    Param('total_station_frame_suffix', TOTAL_STATION_FRAME_SUFFIX,
          'measurements must come in <parent>/<suffix>'),
    Param('initial_x', 0.0, 'known first parent pose: x in m'),
    Param('initial_y', 0.0, 'known first parent pose: y in m'),
    Param('initial_z', 0.0, 'known first parent pose: z of the base in m'),
    Param('initial_yaw', 0.0, 'known first parent pose: yaw in rad', (-math.pi, math.pi)),
    Param('initial_sigma_xy_m', 0.0, 'its standard deviation in x and y, m', (0.0, 100.0)),
    Param('initial_sigma_yaw_rad', 0.0, 'its yaw standard deviation, rad', (0.0, 3.2)),
    Param('mode', '3d', "'3d' (x, y, z, yaw) or '2d' (x, y, yaw)"),
    Param('total_station_height_m', 1.2, 'instrument centre above the parent base, m',
          (0.0, 10.0)),
    Param('marker_height_m', 0.6, 'marker centre above the child base, m', (0.0, 10.0)),
    Param('state_file', '', 'where the joint state is saved after each epoch (empty: nowhere)'),
]


class LocalizerNode(Node):
    def __init__(self):
        super().__init__('localizer_node')
        p = self.p = declare(self, PARAMS)
        if p.mode not in ('2d', '3d'):
            raise SystemExit(f"localizer_node: parameter mode = {p.mode!r}: must be '2d' or '3d'")
        pose = (p.initial_x, p.initial_y, p.initial_z, p.initial_yaw)
        cov = np.diag([p.initial_sigma_xy_m ** 2, p.initial_sigma_xy_m ** 2, 0.0,
                       p.initial_sigma_yaw_rad ** 2])
        self.core = Localizer(len(p.child_names), initial_pose=pose, initial_cov=cov,
                              mode=p.mode, total_station_height_m=p.total_station_height_m,
                              marker_height_m=p.marker_height_m)
        self.frame = robot_frame(p.parent_name, p.total_station_frame_suffix)
        self.names = [p.parent_name, *p.child_names]
        self.stamp_ns = {n: 0 for n in self.names}
        # stamps of the epochs already processed: a transient-local replay is dropped
        self.seen = {'points': [], 'resection': []}
        self.epochs = 0
        restored = self._load()
        self.pose_pubs, self.stamped_pubs = {}, {}
        for n in self.names:
            self.pose_pubs[n] = self.create_publisher(
                PoseWithCovarianceStamped, topic('/{robot}/pose').name_for(robot=n), qos.POSE)
            self.stamped_pubs[n] = self.create_publisher(
                PoseStamped, topic('/{robot}/pose_stamped').name_for(robot=n), qos.POSE)
        self.status_pub = self.create_publisher(DiagnosticStatus, '/localizer/status',
                                                qos.STATUS)
        for program, cb in (('points', self.on_points), ('resection', self.on_resection)):
            self.create_subscription(
                PointCloud2,
                topic('/{parent}/total_station/' + program).name_for(parent=p.parent_name),
                cb, qos.MEASUREMENT)
        if not restored:
            self.stamp_ns[p.parent_name] = self.get_clock().now().nanoseconds
        self.publish(self.names)
        est = self.core.parent_pose()
        self.get_logger().info(
            f'localizer {"restored from " + p.state_file if restored else "started"}: parent '
            f'({est.x_m:.3f}, {est.y_m:.3f}, yaw {est.yaw_rad:.4f}), children located '
            f'{[n for n, ok in zip(p.child_names, self.core.located) if ok]}')

    # -- measurements -----------------------------------------------------------------------
    def _epoch(self, msg, program: str):
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp in self.seen[program]:
            self.get_logger().debug(f'{program} epoch at {stamp} already processed')
            return None
        self.seen[program] = (self.seen[program] + [stamp])[-200:]
        try:
            return measurements_from_msg(msg, expected_frame=self.frame)
        except (MeasurementError, ValueError) as e:
            self.get_logger().error(f'{program} epoch rejected: {e}')
            self.report(program, stamp, False, str(e))
            return None

    def report(self, program: str, stamp_ns: int, accepted: bool, reason: str = ''):
        """/localizer/status: the outcome of the latest epoch, so the coordinator need not
        wait for a pose that will not come."""
        msg = DiagnosticStatus(name='localizer', hardware_id=self.get_name(),
                               message='accepted' if accepted else 'rejected')
        msg.level = DiagnosticStatus.OK if accepted else DiagnosticStatus.WARN
        vals = {'program': program, 'epoch_stamp_ns': stamp_ns, 'accepted': accepted,
                'reason': reason, 'epochs': self.epochs}
        msg.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        self.status_pub.publish(msg)

    def on_points(self, msg):
        epoch = self._epoch(msg, 'points')
        if epoch is None or epoch.shape[0] == 0:
            if epoch is not None:
                self.get_logger().warning('points epoch holds no measurement: nothing located')
            return
        try:
            res = self.core.locate_children(epoch)
        except LocalizationError as e:
            self.get_logger().error(f'points epoch rejected: {e}')
            self.report('points', stamp_to_ns(msg.header.stamp), False, str(e))
            return
        stamp = stamp_to_ns(msg.header.stamp)
        names = [self.p.child_names[t] for t in res.targets]
        for n in names:
            self.stamp_ns[n] = stamp
        self.report('points', stamp, True)
        self._done(names, 'located ' + ', '.join(
            f'{n} ({q.x_m:.3f}, {q.y_m:.3f}) sd {math.sqrt(q.cov[0, 0] + q.cov[1, 1]) * 1e3:.1f}'
            ' mm' for n, q in zip(names, res.positions)))

    def on_resection(self, msg):
        epoch = self._epoch(msg, 'resection')
        if epoch is None:
            return
        try:
            res = self.core.resect_parent(epoch)
        except LocalizationError as e:
            self.get_logger().error(f'resection epoch rejected: {e}')
            self.report('resection', stamp_to_ns(msg.header.stamp), False, str(e))
            return
        self.stamp_ns[self.p.parent_name] = stamp_to_ns(msg.header.stamp)
        self.report('resection', self.stamp_ns[self.p.parent_name], True)
        q = res.pose
        sd = math.sqrt(q.cov[0, 0] + q.cov[1, 1]) * 1e3
        self._done([self.p.parent_name],
                   f'resected parent ({q.x_m:.3f}, {q.y_m:.3f}, yaw {q.yaw_rad:.5f}) sd {sd:.1f}'
                   f' mm, chi2 {res.chi2:.2f}/{res.dof}' + ('' if res.chi2_ok else ' (HIGH)'))

    def _done(self, names, text):
        self.epochs += 1
        self._save()
        self.publish(self.names)
        self.get_logger().info(f'epoch {self.epochs}: {text}')

    # -- output -----------------------------------------------------------------------------
    def publish(self, names):
        for n in names:
            if n == self.p.parent_name:
                e = self.core.parent_pose()
                x, y, z, yaw = e.x_m, e.y_m, e.z_m, e.yaw_rad
                cov = self.core.cov6('parent')
            else:
                k = self.p.child_names.index(n)
                if not self.core.located[k]:
                    continue
                e = self.core.child_position(k)
                x, y, z, yaw = e.x_m, e.y_m, e.z_m, 0.0
                cov = self.core.cov6(k)
            st = self.stamp_ns[n]
            self.pose_pubs[n].publish(pose_to_msg(x, y, z, yaw, cov, self.p.map_frame, st))
            self.stamped_pubs[n].publish(pose_stamped(x, y, z, yaw, self.p.map_frame, st))

    # -- persistence ------------------------------------------------------------------------
    def _save(self):
        if not self.p.state_file:
            return
        path = Path(self.p.state_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix('.tmp.npz')
        np.savez(tmp, state=self.core.state_, cov=self.core.cov_, located=self.core.located_,
                 stamps=np.array([self.stamp_ns[n] for n in self.names], dtype=np.int64),
                 seen_points=np.array(self.seen['points'], dtype=np.int64),
                 seen_resection=np.array(self.seen['resection'], dtype=np.int64),
                 epochs=self.epochs)
        os.replace(tmp, path)

    def _load(self) -> bool:
        if not self.p.state_file or not Path(self.p.state_file).exists():
            return False
        with np.load(self.p.state_file) as d:
            if d['state'].shape != self.core.state_.shape:
                self.get_logger().error(f'state_file {self.p.state_file} holds another team '
                                        f'(shape {d["state"].shape}): ignored')
                return False
            self.core.state_ = d['state'].copy()
            self.core.cov_ = d['cov'].copy()
            self.core.located_ = d['located'].copy()
            self.stamp_ns = dict(zip(self.names, (int(s) for s in d['stamps'])))
            self.epochs = int(d['epochs'])
            self.seen = {'points': d['seen_points'].tolist(),
                         'resection': d['seen_resection'].tolist()}
        return True


def main(args=None):
    return run(LocalizerNode, args)


if __name__ == '__main__':
    main()
