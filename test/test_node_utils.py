"""The shutdown guard every node's main() arms after its own close(): a middleware teardown
that hangs ends the process (code 0) with an error line and every thread's stack; one that
returns cancels the guard. Real subprocesses, real timers."""
from pathlib import Path
import subprocess
import sys
import time

from cps_msgs_py.node_utils import TEARDOWN_HUNG

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = '''
import sys, time
from cps_msgs_py.node_utils import guard_teardown
g = guard_teardown('demo_node', timeout_s=0.5)
def stuck_in_teardown():
    if sys.argv[2] == 'gil':
        # a C call that keeps the GIL, as Fast DDS's destroy_node does when it hangs:
        # ctypes.PyDLL does not release it, so no Python thread runs meanwhile
        import ctypes
        ctypes.PyDLL(None).sleep(int(float(sys.argv[1])))
    else:
        time.sleep(float(sys.argv[1]))
stuck_in_teardown()
g.cancel()
time.sleep(1.0)       # longer than the guard: it must not fire once cancelled
sys.exit(3)
'''


def _run(hang_s: float, how: str = 'sleep'):
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, '-c', SCRIPT, str(hang_s), how], capture_output=True,
                       text=True, timeout=30, cwd=ROOT)
    return p, time.monotonic() - t0


def test_a_hung_teardown_ends_the_process_with_its_stacks():
    p, wall = _run(20.0)
    assert p.returncode == 0
    assert wall < 10.0                              # not the 20 s the teardown would take
    assert TEARDOWN_HUNG in p.stderr and '[demo_node]' in p.stderr
    assert 'stuck_in_teardown' in p.stderr          # the hung frame is in the stack dump


def test_a_teardown_hung_in_c_with_the_gil_held_ends_the_process_too():
    """CI: the localizer's main thread hung in rclpy's `Node.destroy_when_not_in_use` for
    10 s and the guard's Python timer never ran, so the launcher killed it (exit -9)."""
    p, wall = _run(20.0, 'gil')
    assert p.returncode == 0, p.stderr
    assert wall < 10.0
    assert TEARDOWN_HUNG in p.stderr and '[demo_node]' in p.stderr
    assert 'stuck_in_teardown' in p.stderr          # faulthandler's dump, taken in C
    line = next(x for x in p.stderr.splitlines() if TEARDOWN_HUNG in x)
    assert line.endswith('(code 0)'), line          # the whole line, no errno text after it


def test_a_teardown_that_returns_cancels_the_guard():
    p, _ = _run(0.0)
    assert p.returncode == 3
    assert TEARDOWN_HUNG not in p.stderr


HUNG_NODE = '''
import faulthandler, signal, time
faulthandler.register(signal.SIGUSR1, all_threads=True)     # as node_utils.run does
signal.signal(signal.SIGINT, signal.SIG_IGN)                # a node that will not stop
print('ready', flush=True)
def wedged_in_a_callback():
    while True:
        time.sleep(0.05)
wedged_in_a_callback()
'''


def test_the_launcher_takes_the_stacks_of_a_node_it_has_to_kill(tmp_path):
    import os
    import signal

    from cps_planner.launcher import NodeProcess, NodeSpec

    (tmp_path / 'hung_node.py').write_text(HUNG_NODE)
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    p = NodeProcess(NodeSpec('hung_node', 'hung_node', rename=False), env, tmp_path / 'logs')
    p.start()
    deadline = time.monotonic() + 20
    while 'ready' not in p.log_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert 'ready' in p.log_text()
    code = p.stop(timeout_s=1.0)                # SIGINT ignored -> SIGUSR1, then SIGKILL
    assert code == -signal.SIGKILL
    assert 'wedged_in_a_callback' in p.log_text()
