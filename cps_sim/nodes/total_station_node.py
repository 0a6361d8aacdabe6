"""total_station_node: the parent's emulated total station (TOPCON GPT-9005A, Table I).

Two measurement programs, as a real instrument offers them: `measure_points` (from a known
station, locates the children) publishes on `/{parent}/total_station/points`, and
`measure_resection` (from a new station, locates the parent) on
`/{parent}/total_station/resection`. Each is a std_srvs/Trigger; every epoch is one PointCloud2
(fields of `topics.MEASUREMENT_FIELDS`) in `<parent>/total_station`. A child out of sight or out
of range is left out and the reason logged and returned in the response.
"""
from __future__ import annotations

from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cps_msgs_py import qos
from cps_msgs_py.measurements import measurements_to_msg
from cps_msgs_py.node_utils import clock_unset, declare, Param, run
from cps_msgs_py.topics import (default_children, MAP_FRAME, robot_frame, SERVICES, topic,
                                TOTAL_STATION_FRAME_SUFFIX)
from cps_sim.nodes.truth import TruthCache
from cps_sim.total_station import TotalStation
from cps_sim.world import load_world

PARAMS = [
    Param('world_file', '', 'world whose mesh decides line of sight'),
    Param('map_frame', MAP_FRAME, 'world frame id'),
    Param('parent_name', 'parent', 'name of the parent robot'),
    Param('child_names', default_children(), 'names of the child robots; target = index'),
    Param('total_station_frame_suffix', TOTAL_STATION_FRAME_SUFFIX,
          'instrument frame is <parent>/<suffix>'),
    Param('instrument_height_m', 1.2, 'instrument centre above the parent base in m',
          (0.0, 10.0)),
    Param('marker_height_m', 0.6, 'marker centre above the child base in m', (0.0, 10.0)),
    Param('min_range_m', 1.3, 'shortest measurable distance in m', (0.0, 100.0)),
    Param('max_range_m', 3000.0, 'longest measurable distance in m', (1.0, 10000.0)),
    Param('sigma_range_const_m', 0.002, 'distance noise, constant part in m', (0.0, 1.0)),
    Param('sigma_range_ppm', 2.0, 'distance noise, proportional part in ppm', (0.0, 1000.0)),
    Param('sigma_angle_arcsec', 1.0, 'horizontal and vertical angle noise in arcsec',
          (0.0, 3600.0)),
    Param('centring_sigma_m', 0.0, 'extra marker-centring noise per axis in m', (0.0, 1.0)),
    Param('seed', 1, 'noise seed', (0, 2 ** 31 - 1)),
]


class TotalStationNode(Node):
    def __init__(self):
        super().__init__('total_station_node')
        p = self.p = declare(self, PARAMS)
        if not p.world_file:
            raise SystemExit('total_station_node: parameter world_file is empty')
        world = load_world(p.world_file)
        self.instrument = TotalStation.from_params(world, p)
        self.frame = robot_frame(p.parent_name, p.total_station_frame_suffix)
        self.names = [p.parent_name, *p.child_names]
        self.truth = TruthCache(self, self.names, p.map_frame)
        self.pubs = {}
        self.epochs = 0
        for program in ('points', 'resection'):
            name = topic('/{parent}/total_station/' + program).name_for(parent=p.parent_name)
            self.pubs[program] = self.create_publisher(PointCloud2, name, qos.MEASUREMENT)
            srv = SERVICES['/{parent}/total_station/measure_' + program]
            self.create_service(Trigger, srv.name_for(parent=p.parent_name),
                                lambda req, res, program=program: self.measure(program, res))
        self.get_logger().info(f'total station on {p.parent_name} ready: {len(p.child_names)}'
                               f' targets, world {world.name!r}')

    def measure(self, program: str, res):
        missing = self.truth.missing(self.names)
        if missing:
            res.success = False
            res.message = f'no pose yet for {missing}'
            self.get_logger().error(f'measure_{program}: {res.message}')
            return res
        why = clock_unset(self)
        if why is not None:        # an epoch stamped 0 could never be paired in time
            res.success, res.message = False, why
            self.get_logger().error(f'measure_{program}: {why}')
            return res
        parent = self.truth.poses[self.p.parent_name]
        targets = {k: self.truth.poses[n][:2] for k, n in enumerate(self.p.child_names)}
        epoch = self.instrument.measure(parent, targets)
        self.epochs += 1
        stamp = self.get_clock().now()
        msg = measurements_to_msg(epoch.points, self.frame, stamp=stamp)
        self.pubs[program].publish(msg)
        seen = [self.p.child_names[t] for t in epoch.targets]
        rejected = {self.p.child_names[t]: why for t, why in epoch.rejected.items()}
        res.success = len(seen) > 0
        res.message = f'epoch {self.epochs} stamp_ns={stamp.nanoseconds}: measured {seen}' + (
            f'; not measured {rejected}' if rejected else '')
        if rejected:   # rclpy requires one severity per call site
            self.get_logger().warning(f'measure_{program}: {res.message}')
        else:
            self.get_logger().info(f'measure_{program}: {res.message}')
        return res


def main(args=None):
    return run(TotalStationNode, args)


if __name__ == '__main__':
    main()
