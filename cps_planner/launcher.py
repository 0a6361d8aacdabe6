"""A small process launcher (no ros2 launch on this machine): each node its own process, on an
isolated ROS domain, restarted when it dies, stopped with SIGINT then SIGKILL.

Pure Python (no rclpy). Used by `cps-campaign` and by the integration tests.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import time


@dataclass
class NodeSpec:
    """One node process: `python -m <module> --ros-args ...`."""

    name: str
    module: str
    params_files: list[str] = field(default_factory=list)
    params: dict = field(default_factory=dict)      # -p name:=value overrides
    args: list[str] = field(default_factory=list)   # extra arguments before --ros-args
    restart: bool = True
    rename: bool = True       # -r __node:=name (not for a process holding several nodes)

    def command(self) -> list[str]:
        cmd = [sys.executable, '-m', self.module, *self.args, '--ros-args']
        if self.rename:
            cmd += ['-r', f'__node:={self.name}']
        for f in self.params_files:
            cmd += ['--params-file', str(f)]
        for k, v in self.params.items():
            cmd += ['-p', f'{k}:={_ros_value(v)}']
        return cmd


def _ros_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(_ros_value(x) if not isinstance(x, str) else f"'{x}'"
                              for x in v) + ']'
    return str(v)


def ros_env(domain_id: int, base: dict | None = None) -> dict:
    """Environment for nodes on one isolated, loopback-only domain."""
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('RCUTILS_CONSOLE_OUTPUT_FORMAT', '[{severity}] [{time}] [{name}]: {message}')
    return env


class NodeProcess:
    """A running node: its own process group, output to a log file."""

    def __init__(self, spec: NodeSpec, env: dict, log_dir: Path):
        self.spec = spec
        self.env = env
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.restarts = 0
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def log_path(self) -> Path:
        return self.log_dir / f'{self.spec.name}.log'

    def start(self):
        self._log = open(self.log_path, 'ab')
        self._log.write(f'--- start {time.strftime("%H:%M:%S")} '
                        f'{" ".join(self.spec.command())}\n'.encode())
        self._log.flush()
        self.proc = subprocess.Popen(self.spec.command(), env=self.env, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def returncode(self):
        return None if self.proc is None else self.proc.poll()

    def signal(self, sig):
        if self.alive():
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float = 20.0, interrupt: bool = True) -> int | None:
        """SIGINT to the group (unless already sent: a second SIGINT during shutdown kills a
        node uncleanly), wait, then SIGKILL. Returns the exit code."""
        if self.proc is None:
            return None
        if self.alive():
            if interrupt:
                self.signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGUSR1)       # the node's stacks into its log first
                time.sleep(1.0)
                self.signal(signal.SIGKILL)
                self.proc.wait(timeout=5)
        if self._log:
            self._log.close()
            self._log = None
        return self.proc.returncode

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors='replace')
        except FileNotFoundError:
            return ''


class Launcher:
    """Starts a set of nodes; `poll()` restarts those that died (up to `max_restarts`)."""

    def __init__(self, specs: list[NodeSpec], domain_id: int, log_dir, max_restarts: int = 3,
                 log=print):
        self.env = ros_env(domain_id)
        self.domain_id = domain_id
        self.nodes = {s.name: NodeProcess(s, self.env, Path(log_dir)) for s in specs}
        self.max_restarts = max_restarts
        self.log = log
        self.events: list[str] = []

    def start(self):
        for n in self.nodes.values():
            n.start()
            self.log(f'[launcher] started {n.spec.name} (pid {n.pid}) on domain {self.domain_id}')
        return self

    def poll(self) -> list[str]:
        """Restart dead nodes; returns the names restarted now. Raises when one died too often."""
        restarted = []
        for n in self.nodes.values():
            if n.proc is not None and not n.alive():
                code = n.returncode()
                if not n.spec.restart:
                    continue
                if n.restarts >= self.max_restarts:
                    raise RuntimeError(f'node {n.spec.name} died {n.restarts + 1} times '
                                       f'(last exit {code}); see {n.log_path}')
                n.restarts += 1
                msg = (f'[launcher] {n.spec.name} exited with {code}; restart '
                       f'{n.restarts}/{self.max_restarts}')
                self.log(msg)
                self.events.append(msg)
                n.stop()
                n.start()
                restarted.append(n.spec.name)
        return restarted

    def stop(self, timeout_s: float = 20.0) -> dict[str, int | None]:
        for n in self.nodes.values():
            n.signal(signal.SIGINT)
        codes = {}
        for name, n in self.nodes.items():
            codes[name] = n.stop(timeout_s, interrupt=False)
        return codes

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
