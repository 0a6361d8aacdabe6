"""Helpers for integration tests: nodes as real subprocesses on their own ROS domain, and a
test-side client (own rclpy Context, spun in a thread) that waits on conditions with deadlines.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
import signal
import threading
import time
import warnings
import weakref

import domain_coordinator
import rclpy
from rclpy.executors import SingleThreadedExecutor

from cps_msgs_py.node_utils import TEARDOWN_HUNG
from cps_planner.launcher import NodeProcess, NodeSpec, ros_env

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
SHARED_MAPS = ROOT.parent / 'shared' / 'maps'


def wait_for(pred, timeout_s: float, what: str, period_s: float = 0.02):
    """Poll `pred` until it is truthy or the deadline passes (then AssertionError)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    raise AssertionError(f'timed out after {timeout_s:.1f} s waiting for {what}')


@contextlib.contextmanager
def ros_domain():
    """Reserve a free ROS_DOMAIN_ID for the test; loopback discovery only."""
    with domain_coordinator.domain_id() as d:
        old = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}
        os.environ['ROS_DOMAIN_ID'] = str(d)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        try:
            yield int(d)
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


class Client:
    """The test's own ROS participant."""

    def __init__(self, domain: int, name: str = 'test_client'):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        self.received: dict[str, list] = {}
        self._lock = threading.Lock()

    def _spin(self):
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down under us at teardown
                if self._stop:
                    return
                raise

    def subscribe(self, topic: str, msg_type, qos):
        self.received.setdefault(topic, [])

        def cb(msg, topic=topic):
            with self._lock:
                self.received[topic].append(msg)
        return self.node.create_subscription(msg_type, topic, cb, qos)

    def messages(self, topic: str) -> list:
        with self._lock:
            return list(self.received.get(topic, []))

    def wait_message(self, topic: str, timeout_s: float = 20.0, count: int = 1, pred=None):
        def ok():
            msgs = self.messages(topic)
            if pred is not None:
                msgs = [m for m in msgs if pred(m)]
            return msgs if len(msgs) >= count else None
        return wait_for(ok, timeout_s, f'{count} message(s) on {topic}')[-1]

    def publisher(self, topic: str, msg_type, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_subscribers(self, pub, n: int = 1, timeout_s: float = 20.0):
        wait_for(lambda: pub.get_subscription_count() >= n, timeout_s,
                 f'{n} subscriber(s) on {pub.topic_name}')

    def call(self, srv_type, name: str, request=None, timeout_s: float = 30.0):
        cli = self.node.create_client(srv_type, name)
        wait_for(lambda: cli.service_is_ready(), timeout_s, f'service {name}')
        fut = cli.call_async(request or srv_type.Request())
        wait_for(lambda: fut.done(), timeout_s, f'response of {name}')
        self.node.destroy_client(cli)
        return fut.result()

    def call_until(self, srv_type, name: str, timeout_s: float = 30.0, request=None):
        """Call a Trigger-like service until it answers success (a node may still be
        connecting to its inputs); returns the last response."""
        deadline = time.monotonic() + timeout_s
        while True:
            res = self.call(srv_type, name, request, timeout_s=max(1.0, deadline -
                                                                     time.monotonic()))
            if res.success or time.monotonic() > deadline:
                return res
            time.sleep(0.2)

    def close(self):
        self._stop = True
        self.thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


LIVE = weakref.WeakSet()    # every Nodes set: conftest.py adds their logs to a failure's report


class Nodes:
    """Nodes under test as subprocesses; at teardown SIGINT and exit code 0 is checked."""

    def __init__(self, domain: int, log_dir: Path):
        self.env = ros_env(domain)
        self.log_dir = Path(log_dir)
        self.procs: list[NodeProcess] = []
        LIVE.add(self)

    def start(self, name: str, module: str, params: dict | None = None,
              params_files=(), args=()) -> NodeProcess:
        spec = NodeSpec(name=name, module=module, params=params or {},
                        params_files=[str(p) for p in params_files], args=list(args))
        p = NodeProcess(spec, self.env, self.log_dir).start()
        self.procs.append(p)
        return p

    def stop_all(self, check: bool = True) -> dict[str, int | None]:
        for p in self.procs:
            p.signal(signal.SIGINT)
        codes = {p.spec.name: p.stop(timeout_s=15, interrupt=False) for p in self.procs}
        for p in self.procs:        # exited by the teardown guard: code 0, but said aloud
            if TEARDOWN_HUNG in p.log_text():
                warnings.warn(f'{p.spec.name}: {TEARDOWN_HUNG} (its log: {p.log_path})')
        if check:
            bad = {k: v for k, v in codes.items() if v != 0}
            logs = '\n'.join(f'--- {p.spec.name}\n{p.log_text()[-3000:]}' for p in self.procs
                             if p.spec.name in bad)
            assert not bad, f'nodes did not exit cleanly: {bad}\n{logs}'
        return codes

    def logs(self) -> str:
        return '\n'.join(f'--- {p.spec.name}\n{p.log_text()}' for p in self.procs)
