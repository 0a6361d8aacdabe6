"""What every node of the suite shares: parameters declared from one table with descriptors,
a one-line-per-step logger, and the `main()` pattern (init -> spin -> clean shutdown).
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from types import SimpleNamespace
from typing import Any

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.executors import ExternalShutdownException


@dataclass(frozen=True)
class Param:
    """A node parameter: name, default, description (with its unit), optional range."""

    name: str
    default: Any
    description: str
    range: tuple | None = None       # (min, max), inclusive
    read_only: bool = False

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description,
                                read_only=self.read_only)
        if self.range is not None:
            lo, hi = self.range
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            elif isinstance(self.default, float):
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
        return d


def declare(node, params: list[Param]) -> SimpleNamespace:
    """Declare every parameter with its descriptor; returns their current values."""
    for p in params:
        node.declare_parameter(p.name, p.default, p.descriptor())
    node.add_on_set_parameters_callback(lambda ps: _validate(params, ps))
    return values(node, params)


def values(node, params: list[Param]) -> SimpleNamespace:
    out = {}
    for p in params:
        v = node.get_parameter(p.name).value
        out[p.name.replace('.', '_')] = list(v) if isinstance(v, (list, tuple)) or \
            type(v).__name__ == 'array' else v
    return SimpleNamespace(**out)


def _validate(params: list[Param], changed) -> SetParametersResult:
    table = {p.name: p for p in params}
    for c in changed:
        p = table.get(c.name)
        if p is None:
            continue
        v = c.value
        if isinstance(v, float) and not math.isfinite(v):
            return SetParametersResult(successful=False,
                                       reason=f'parameter {c.name} = {v} must be finite')
        if p.range is not None and isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = p.range
            if not lo <= v <= hi:
                return SetParametersResult(
                    successful=False, reason=f'parameter {c.name} = {v} outside [{lo}, {hi}]')
    return SetParametersResult(successful=True)


# how the emulated hardware's Trigger services begin a refusal that means "not ready yet"
# (inputs still connecting), as opposed to a failed scan or measurement
NOT_READY_PREFIXES = ('no clock yet', 'no pose yet', 'no parent pose yet')


def not_ready(message: str) -> bool:
    """True when a Trigger response's message says the device is not ready yet."""
    return str(message).startswith(NOT_READY_PREFIXES)


def clock_unset(node) -> str | None:
    """Why `node` cannot stamp data yet, or None: its clock reads 0, which under
    `use_sim_time` means that no /clock message has arrived (a stamp of 0 is "unset" in
    ROS; a consumer pairing data by time could never match it)."""
    if node.get_clock().now().nanoseconds > 0:
        return None
    sim = node.get_parameter('use_sim_time').value if node.has_parameter('use_sim_time') \
        else False
    return ('no clock yet: use_sim_time is true and no /clock message has arrived' if sim
            else 'no clock yet: the clock reads 0')


def spin_guarded(node, executor) -> None:
    """Spin until shutdown; an exception escaping a callback is logged with its traceback and
    the node keeps working (a node never dies on one bad message)."""
    import traceback

    executor.add_node(node)
    while rclpy.ok(context=executor.context):
        try:
            executor.spin_once(timeout_sec=0.5)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as e:  # noqa: BLE001 - the safety net of every node
            node.get_logger().error(
                f'callback failed, node continues: {e!r}\n{traceback.format_exc()}')


TEARDOWN_TIMEOUT_S = 8.0
TEARDOWN_HUNG = 'middleware teardown hung'   # the log line's marker (tests look for it)


class _NativeTimers:
    """libc one-shot timers whose expiry runs a libc function in a thread of its own
    (POSIX `timer_create` with SIGEV_THREAD): they fire while the interpreter is blocked
    inside a C call that keeps the GIL, where no Python thread or signal handler can run.
    That is how Fast DDS hangs in `destroy_node` (seen in CI: the localizer's main thread in
    `Node.destroy_when_not_in_use` for 10 s, the 8 s Python timer of the guard never woke).
    Linux (glibc) only; `available()` says whether it loaded."""

    SIGEV_THREAD = 2
    CLOCK_MONOTONIC = 1

    def __init__(self):
        import ctypes
        import ctypes.util

        self.ct = ctypes
        self.timers = []
        self.keep = []                      # the strings a timer's function reads
        self.libc = None
        for name in (None, ctypes.util.find_library('c'), ctypes.util.find_library('rt')):
            try:
                lib = ctypes.CDLL(name, use_errno=True)
                lib.timer_create, lib.timer_settime, lib.timer_delete  # noqa: B018
            except (OSError, AttributeError):
                continue
            self.libc = lib
            break
        if self.libc is None:
            return
        c = ctypes

        class SigEvent(c.Structure):      # struct sigevent: 64 bytes on Linux
            _fields_ = [('value', c.c_void_p), ('signo', c.c_int), ('notify', c.c_int),
                        ('function', c.c_void_p), ('attributes', c.c_void_p),
                        ('pad', c.c_char * 32)]

        class TimeSpec(c.Structure):
            _fields_ = [('sec', c.c_long), ('nsec', c.c_long)]

        class ITimerSpec(c.Structure):
            _fields_ = [('interval', TimeSpec), ('value', TimeSpec)]

        self.SigEvent, self.TimeSpec, self.ITimerSpec = SigEvent, TimeSpec, ITimerSpec
        self.libc.timer_create.argtypes = [c.c_int, c.POINTER(SigEvent),
                                           c.POINTER(c.c_void_p)]
        self.libc.timer_settime.argtypes = [c.c_void_p, c.c_int, c.POINTER(ITimerSpec),
                                            c.c_void_p]
        self.libc.timer_delete.argtypes = [c.c_void_p]

    def available(self) -> bool:
        return self.libc is not None

    def has(self, function: str) -> bool:
        return self.libc is not None and hasattr(self.libc, function)

    def call_later(self, delay_s: float, function: str, arg) -> bool:
        """In `delay_s`, call libc `function(arg)` (arg: an int, or bytes passed as a char *)
        in a new thread. False when the timer could not be set."""
        c = self.ct
        if isinstance(arg, bytes):
            buf = c.create_string_buffer(arg)
            self.keep.append(buf)
            value = c.cast(buf, c.c_void_p).value
        else:
            value = int(arg)
        ev = self.SigEvent(value=value, signo=0, notify=self.SIGEV_THREAD,
                           function=c.cast(getattr(self.libc, function), c.c_void_p).value)
        tid = c.c_void_p()
        if self.libc.timer_create(self.CLOCK_MONOTONIC, c.byref(ev), c.byref(tid)) != 0:
            return False
        sec = int(delay_s)
        spec = self.ITimerSpec(value=self.TimeSpec(sec, int(round((delay_s - sec) * 1e9))))
        if self.libc.timer_settime(tid, 0, c.byref(spec), None) != 0:
            self.libc.timer_delete(tid)
            return False
        self.timers.append(tid)
        return True

    def cancel(self):
        for tid in self.timers:
            self.libc.timer_delete(tid)
        self.timers = []


class _TeardownGuard:
    def __init__(self, native, timer):
        self.native, self.timer = native, timer

    def cancel(self):
        import faulthandler

        if self.native is not None:
            self.native.cancel()
            faulthandler.cancel_dump_traceback_later()
        if self.timer is not None:
            self.timer.cancel()


def guard_teardown(name: str, timeout_s: float = TEARDOWN_TIMEOUT_S):
    """Arm a guard for the middleware's teardown (destroy_node, shutdown), which runs after
    the node's own `close()` has put its data away. Should it not return within
    `timeout_s` - Fast DDS can block there, e.g. after a peer process was SIGKILLed, and it
    does so inside a C call that holds the GIL - the guard prints an error line and every
    thread's stack and ends the process with code 0: the node's work ended cleanly, and a
    launcher waiting for it would otherwise kill it. On Linux the guard runs outside the
    interpreter (libc timers and faulthandler's watchdog thread, see `_NativeTimers`);
    elsewhere it is a Python timer, which a hang holding the GIL defeats. Returns an object
    whose `cancel()` disarms it (call it when the teardown returned)."""
    import faulthandler
    import os
    import sys
    import threading

    line = (f'[ERROR] [{name}]: {TEARDOWN_HUNG}: destroy_node/shutdown did not return '
            f'within {timeout_s:g} s after close(); stacks follow, the process exits now '
            '(code 0)')
    native = _NativeTimers()
    if native.available():
        sys.stderr.flush()
        # warnx(fmt) writes "<program>: <line>" and a newline to stderr, unbuffered ('%'
        # doubled: the line is its format); perror would add ": Success" (errno 0)
        fn, arg = ('warnx', line.replace('%', '%%')) if native.has('warnx') else ('perror', line)
        if native.call_later(timeout_s, fn, arg.encode()):
            faulthandler.dump_traceback_later(timeout_s + 0.2, repeat=False,
                                              file=sys.stderr, exit=False)
            if native.call_later(timeout_s + 0.7, '_exit', 0):
                return _TeardownGuard(native, None)
            faulthandler.cancel_dump_traceback_later()
        native.cancel()

    def fire():
        sys.stderr.write(line + '\n')
        sys.stderr.flush()
        faulthandler.dump_traceback(all_threads=True)
        os._exit(0)

    t = threading.Timer(timeout_s, fire)
    t.daemon = True
    t.start()
    return _TeardownGuard(None, t)


def run(node_factory, args=None, executor_factory=None):
    """The main() of every node: init, spin (guarded), shut down cleanly on SIGINT/SIGTERM.
    The middleware teardown after `close()` is guarded by `guard_teardown`."""
    import faulthandler
    import signal

    from rclpy.executors import SingleThreadedExecutor

    # SIGUSR1 prints every thread's Python stack: the launcher sends it to a node that does not
    # exit after SIGINT, before it kills it, so the log says where the node hung.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    rclpy.init(args=args)
    node = None
    try:
        node = node_factory()
        ex = executor_factory() if executor_factory is not None else SingleThreadedExecutor()
        spin_guarded(node, ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                try:
                    close()
                except Exception as e:  # a failing close must not hide the shutdown
                    node.get_logger().error(f'close failed: {e!r}')
        guard = guard_teardown(node.get_name() if node is not None else 'node')
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        guard.cancel()
    return 0
