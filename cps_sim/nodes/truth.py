"""Truth subscriptions shared by the hardware emulators (they read the simulator's
`/sim/{robot}/true_pose`; no planning node ever does)."""
from __future__ import annotations

from geometry_msgs.msg import PoseStamped

from cps_msgs_py import qos
from cps_msgs_py.pose import pose_from_msg, PoseError
from cps_msgs_py.topics import topic


class TruthCache:
    """Latest true pose (x, y, yaw) of each named robot."""

    def __init__(self, node, names, map_frame: str):
        self.node = node
        self.map_frame = map_frame
        self.poses: dict[str, tuple[float, float, float]] = {}
        for name in names:
            node.create_subscription(
                PoseStamped, topic('/sim/{robot}/true_pose').name_for(robot=name),
                lambda msg, name=name: self._on(name, msg), qos.POSE)

    def _on(self, name: str, msg):
        try:
            p = pose_from_msg(msg, expected_frame=self.map_frame)
        except PoseError as e:
            self.node.get_logger().error(f'true pose of {name} rejected: {e}')
            return
        self.poses[name] = (p.x_m, p.y_m, p.yaw_rad)

    def missing(self, names) -> list[str]:
        return [n for n in names if n not in self.poses]
