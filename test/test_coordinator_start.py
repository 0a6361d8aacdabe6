"""The coordinator's start: a total station that is not ready yet is asked again, not counted
as a failure; a failure before the first scan repeats the start sequence instead of asking for
a plan on a map without scans. (Under load, the campaign once failed at scan 0: the station's
"no pose yet" counted as a failure, the coordinator then asked for plans on an empty map and
spent its retries on "parent in an unknown cell".) The node is driven in this process."""
from concurrent.futures import Future

import rclpy
from std_srvs.srv import Trigger

from cps_msgs_py.node_utils import not_ready
from cps_planner.core.cps_cycle import Measure, Scan
from cps_planner.nodes.coordinator_node import CoordinatorNode
from ros_util import ros_domain


def _done(success: bool, message: str) -> Future:
    f = Future()
    f.set_result(Trigger.Response(success=success, message=message))
    return f


def test_not_ready_is_retried_and_a_failure_before_the_first_scan_restarts():
    assert not_ready('no pose yet for [0, 1]') and not_ready('no clock yet: ...')
    assert not not_ready("epoch 3 stamp_ns=5: measured []; not measured {'child1': 'x'}")
    with ros_domain() as dom:
        rclpy.init(domain_id=dom)
        node = CoordinatorNode()
        try:
            node.est = {'parent': (6.0, 12.0, 0.0, 1)}
            node.last_fix = {'parent': (6.0, 12.0, 0.0)}
            node.stale = set(node.children)
            a = Measure('points', -1)
            node.action, node.phase = a, 'running'
            node.pending = {'who': list(node.children), 'before': {c: -1 for c in node.children},
                            'fut': _done(False, "no pose yet for ['parent', 'child1']")}
            node.set_deadline(30.0)
            # not ready: no failure, asked again after 0.5 s
            assert node.wait_measure(a) is False and node.retries == 0
            first = node.pending['fut']
            node.pending['retry_at'] = node.now_wall() - 1.0
            assert node.wait_measure(a) is False and node.retries == 0
            assert node.pending['fut'] is not first          # a new request went out
            # a real failure before any scan: the start sequence again, not a plan request
            node.pending['fut'] = _done(False, 'total station fault')
            assert node.wait_measure(a) is False
            assert node.retries == 1 and node.phase == 'running'
            assert node.queue == [Measure('points', -1), Scan(-1)]
            # the same failure once a scan exists: plan again
            node.scans = 1
            node.action = a
            node.failure('measurement points: total station fault')
            assert node.phase == 'planning' and node.retries == 2
        finally:
            node.destroy_node()
            rclpy.shutdown()
