"""laser_scanner_node: the parent's emulated omnidirectional 3D laser scanner.

`/{parent}/laser/trigger` (std_srvs/Trigger) takes one scan from the parent's true pose with
Open3D ray casting against the world mesh and publishes it on `/{parent}/laser/points`
(PointCloud2, float32 x, y, z, intensity in `<parent>/laser`, SCAN QoS: reliable).
"""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.cloud import create_cloud
from cps_msgs_py.node_utils import clock_unset, declare, Param, run
from cps_msgs_py.topics import LASER_FRAME_SUFFIX, MAP_FRAME, robot_frame, SERVICES, topic
from cps_sim.laser import LaserScanner
from cps_sim.nodes.truth import TruthCache
from cps_sim.world import load_world

PARAMS = [
    Param('world_file', '', 'world whose mesh the scanner sees'),
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('laser_frame_suffix', LASER_FRAME_SUFFIX, 'scanner frame is <parent>/<suffix>'),
    Param('n_azimuth', 3600, 'rays per revolution', (16, 36000)),
    Param('n_elevation', 64, 'rays per column', (1, 2048)),
    Param('elevation_min_deg', -30.0, 'lowest ray elevation in degrees', (-90.0, 90.0)),
    Param('elevation_max_deg', 30.0, 'highest ray elevation in degrees', (-90.0, 90.0)),
    Param('max_range_m', 20.0, 'maximum range in m', (0.5, 1000.0)),
    Param('range_sigma_m', 0.005, 'range noise (1 sigma) in m', (0.0, 1.0)),
    Param('laser_height_m', 1.0, 'scanner origin above the parent base in m', (0.0, 10.0)),
    Param('seed', 2, 'noise seed', (0, 2 ** 31 - 1)),
]


class LaserScannerNode(Node):
    def __init__(self):
        super().__init__('laser_scanner_node')
        p = self.p = declare(self, PARAMS)
        if not p.world_file:
            raise SystemExit('laser_scanner_node: parameter world_file is empty')
        self.world = load_world(p.world_file)
        self.scanner = LaserScanner.from_params(self.world, p)
        self.frame = robot_frame(p.parent_name, p.laser_frame_suffix)
        self.truth = TruthCache(self, [p.parent_name], p.map_frame)
        self.pub = self.create_publisher(
            PointCloud2, topic('/{parent}/laser/points').name_for(parent=p.parent_name),
            qos.SCAN)
        self.create_service(Trigger, SERVICES['/{parent}/laser/trigger'].name_for(
            parent=p.parent_name), self.trigger)
        self.scans = 0
        self.get_logger().info(f'laser scanner on {p.parent_name} ready: '
                               f'{p.n_azimuth}x{p.n_elevation} rays, {p.max_range_m} m')

    def trigger(self, req, res):
        pose = self.truth.poses.get(self.p.parent_name)
        if pose is None:
            res.success, res.message = False, 'no parent pose yet'
            self.get_logger().error(f'scan refused: {res.message}')
            return res
        why = clock_unset(self)
        if why is not None:        # a cloud stamped 0 could never be paired with a pose
            res.success, res.message = False, why
            self.get_logger().error(f'scan refused: {why}')
            return res
        t0 = time.perf_counter()
        pts = self.scanner.scan(pose)
        msg = create_cloud(pts, self.frame, stamp=self.get_clock().now())
        self.pub.publish(msg)
        self.scans += 1
        ms = (time.perf_counter() - t0) * 1e3
        res.success = True
        res.message = f'scan {self.scans}: {pts.shape[0]} points'
        self.get_logger().info(f'{res.message} in {ms:.0f} ms')
        return res


def main(args=None):
    return run(LaserScannerNode, args)


if __name__ == '__main__':
    main()
