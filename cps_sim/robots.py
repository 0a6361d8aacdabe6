"""Simulated robot team: true poses, path following, collisions, driver states, sim time.

One parent and N >= 2 children (`parent`, `child1`, `child2`, ...). Each robot is a disc of
`radius_m` on the ground with a true pose (x, y, yaw) in `map`. A commanded path is followed
turn-then-drive: the robot turns in place towards the next waypoint at `yaw_rate_radps`, then
drives straight to it at `speed_mps`. Moves are checked against the truth grid (the robot's
footprint disc against occupied cells, through the clearance field of
`cps_planner.core.maps.analyze`) and, optionally, against the other robots' discs; a move
that would collide stops the robot at its last safe point with state `failed`.

Flying children (`flying=True`) ignore the 2D obstacles and the other robots (they stay inside
the map) and carry their marker at `flight_height_m`.

Units: m, s, rad. Pure numpy/scipy, no rclpy: `cps_sim/nodes/` wraps this.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np
from scipy import ndimage

from cps_msgs_py.errors import FieldError
from cps_msgs_py.grid import GridMap
from cps_planner.core.maps import analyze, MapParams

STATES = ('idle', 'moving', 'arrived', 'failed')
_EPS_M = 1e-9
_EPS_RAD = 1e-9


class SimParamError(FieldError):
    """A simulator parameter or input is invalid; the message names the field and its value."""

    template = 'invalid {field} = {value!r}: {reason}'


def check_positive(name: str, value, allow_inf: bool = False) -> float:
    """`value` as a float > 0 (finite unless `allow_inf`), else SimParamError naming `name`."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SimParamError(name, value, 'must be a number') from None
    if math.isnan(v) or v <= 0 or (math.isinf(v) and not allow_inf):
        raise SimParamError(name, value, 'must be > 0' + ('' if allow_inf else ' and finite'))
    return v


def check_finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SimParamError(name, value, 'must be a number') from None
    if not math.isfinite(v):
        raise SimParamError(name, value, 'must be finite')
    return v


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


# -- simulated time -------------------------------------------------------------------------
class SimClock:
    """Simulated time running `rate` times faster than the wall clock (`time_fn`, seconds).

    Pure: the world node publishes /clock from `now_ns()`. `pause()` freezes it, `advance()`
    jumps it forward (stepped runs), `set_rate()` changes the speed without a jump.
    """

    def __init__(self, rate: float = 10.0, start_s: float = 0.0, paused: bool = False,
                 time_fn=time.monotonic):
        self._rate = check_positive('rate', rate)
        self._time_fn = time_fn
        self._sim0 = check_finite('start_s', start_s)
        self._wall0 = time_fn()
        self._running = not paused

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def running(self) -> bool:
        return self._running

    def now_s(self) -> float:
        """Simulated time in seconds."""
        if not self._running:
            return self._sim0
        return self._sim0 + self._rate * (self._time_fn() - self._wall0)

    def now_ns(self) -> int:
        return int(round(self.now_s() * 1e9))

    def _reanchor(self):
        now = self.now_s()
        self._wall0 = self._time_fn()
        self._sim0 = now

    def set_rate(self, rate: float):
        rate = check_positive('rate', rate)
        self._reanchor()
        self._rate = rate

    def pause(self):
        self._reanchor()
        self._running = False

    def resume(self):
        self._reanchor()
        self._running = True

    def advance(self, dt_s: float):
        """Jump simulated time forward by `dt_s` seconds (>= 0)."""
        dt = check_finite('dt_s', dt_s)
        if dt < 0:
            raise SimParamError('dt_s', dt_s, 'must be >= 0')
        self._sim0 += dt

    def wall_period_s(self, sim_period_s: float) -> float:
        """Wall-clock seconds that span `sim_period_s` of simulated time."""
        return check_positive('sim_period_s', sim_period_s) / self._rate


# -- robots ---------------------------------------------------------------------------------
START_TOL_M = 0.5      # a path's first waypoint this close to the robot is where it stands
@dataclass(frozen=True)
class DriverStatus:
    """Driver state of one robot (what /<robot>/driver_status carries), with its true pose."""

    name: str
    state: str          # idle | moving | arrived | failed
    goal_id: str
    reason: str
    x_m: float
    y_m: float
    yaw_rad: float
    travel_m: float

    def values(self) -> dict[str, str]:
        """Key/value pairs of the DiagnosticStatus message."""
        return {'state': self.state, 'goal_id': self.goal_id, 'reason': self.reason,
                'travel_m': f'{self.travel_m:.3f}'}


SPAWN_RING_FACTORS = (1.0, 1.25, 1.5, 2.0, 0.75)   # Team.spawn: rings tried, x spacing_m
SPAWN_MIN_RING_M = 1.4   # ... but none below this (the total station measures from 1.3 m)


class Robot:
    """One robot's truth and driver. Poses in `map` (m, rad)."""

    def __init__(self, name: str, x: float, y: float, yaw: float = 0.0, radius_m: float = 0.3,
                 speed_mps: float = 1.0, yaw_rate_radps: float = 1.0,
                 marker_height_m: float = 0.6, flying: bool = False,
                 flight_height_m: float = 3.0):
        if not isinstance(name, str) or not name:
            raise SimParamError('name', name, 'must be a non-empty string')
        self.name = name
        self.x = check_finite('x', x)
        self.y = check_finite('y', y)
        self.yaw = float(wrap_angle(check_finite('yaw', yaw)))
        self.radius_m = check_positive('radius_m', radius_m)
        self.speed_mps = check_positive('speed_mps', speed_mps)
        self.yaw_rate_radps = check_positive('yaw_rate_radps', yaw_rate_radps, allow_inf=True)
        self.marker_height_m = check_finite('marker_height_m', marker_height_m)
        self.flying = bool(flying)
        self.flight_height_m = check_positive('flight_height_m', flight_height_m)
        self.state = 'idle'
        self.goal_id = ''
        self.reason = ''
        self.travel_m = 0.0
        self.rotation_rad = 0.0
        self._path = np.empty((0, 2))
        self._next = 0
        self._leg_from = (self.x, self.y)    # where the current leg started
        self._final_yaw: float | None = None

    # -- pose ------------------------------------------------------------------------------
    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw

    @property
    def marker_xyz(self) -> tuple[float, float, float]:
        """Marker centre in `map`: at marker height, or at flight height when flying."""
        z = self.flight_height_m if self.flying else self.marker_height_m
        return self.x, self.y, z

    def teleport(self, x: float, y: float, yaw: float | None = None):
        """Set the true pose (no travel counted); the driver goes idle."""
        self.x = check_finite('x', x)
        self.y = check_finite('y', y)
        if yaw is not None:
            self.yaw = float(wrap_angle(check_finite('yaw', yaw)))
        self._clear('idle', '', '')

    # -- commands --------------------------------------------------------------------------
    def follow(self, path_xy, goal_id: str = '', final_yaw: float | None = None):
        """Drive along the waypoints `path_xy` (M, 2) in `map` and stop at the last one, then
        turn to `final_yaw` if given. A first waypoint at the current position is skipped.

        A path of two or more waypoints whose first one lies within `START_TOL_M` of the
        robot starts where the robot stands: planners start a path at the robot's estimated
        position, which is off the truth by the localisation error, and a driver does not
        drive to where it believes it already is (driving there could take it into a wall the
        estimate keeps clear of)."""
        p = np.asarray(path_xy, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
            raise SimParamError('path_xy', f'shape {p.shape}', 'must be (M >= 1, 2)')
        if not np.isfinite(p).all():
            raise SimParamError('path_xy', 'non-finite waypoint', 'must be finite')
        if final_yaw is not None:
            final_yaw = float(wrap_angle(check_finite('final_yaw', final_yaw)))
        self._path = p.copy()
        self._next = 0
        self._leg_from = (self.x, self.y)
        if p.shape[0] >= 2 and math.hypot(p[0, 0] - self.x, p[0, 1] - self.y) <= START_TOL_M:
            self._next = 1
        self._final_yaw = final_yaw
        self.goal_id = str(goal_id)
        self.state = 'moving'
        self.reason = ''

    def stop(self, reason: str = 'stopped'):
        """Cancel the current path; the driver goes idle."""
        self._clear('idle', self.goal_id, reason)

    def _clear(self, state: str, goal_id: str, reason: str):
        self._path = np.empty((0, 2))
        self._next = 0
        self._final_yaw = None
        self.state, self.goal_id, self.reason = state, goal_id, reason

    def fail(self, reason: str):
        self._clear('failed', self.goal_id, reason)

    def status(self) -> DriverStatus:
        return DriverStatus(name=self.name, state=self.state, goal_id=self.goal_id,
                            reason=self.reason, x_m=self.x, y_m=self.y, yaw_rad=self.yaw,
                            travel_m=self.travel_m)

    @property
    def remaining_path_xy(self) -> np.ndarray:
        """Waypoints not yet reached, (K, 2)."""
        return self._path[self._next:].copy()

    # -- motion ----------------------------------------------------------------------------
    def _turn_towards(self, target_yaw: float, t: float) -> float:
        """Turn in place towards `target_yaw` for at most `t` s; returns the time left."""
        dyaw = float(wrap_angle(target_yaw - self.yaw))
        if abs(dyaw) <= _EPS_RAD:
            self.yaw = target_yaw
            return t
        need = abs(dyaw) / self.yaw_rate_radps
        if need <= t:
            self.yaw = target_yaw
            self.rotation_rad += abs(dyaw)
            return t - need
        turn = math.copysign(self.yaw_rate_radps * t, dyaw)
        self.yaw = float(wrap_angle(self.yaw + turn))
        self.rotation_rad += abs(turn)
        return 0.0

    def advance(self, dt_s: float, check_move) -> None:
        """Move along the path for `dt_s` seconds. `check_move(robot, p0, p1)` returns
        (p_stop, reason) with reason '' when the straight move p0 -> p1 is free."""
        t = float(dt_s)
        while self.state == 'moving' and t > 0.0:
            if self._next < len(self._path):
                tx, ty = self._path[self._next]
                dx, dy = tx - self.x, ty - self.y
                dist = math.hypot(dx, dy)
                if dist <= _EPS_M:
                    # on the waypoint, exactly: where a robot stops must not depend on how
                    # the wall-clock ticks cut its drive (the truth differed by 1e-12 m and
                    # 1e-10 rad, and plans came out different run to run)
                    self.x, self.y = float(tx), float(ty)
                    self._leg_from = (self.x, self.y)
                    self._next += 1
                    continue
                # the heading of the leg, not of where the last tick left the robot on it
                lx, ly = self._leg_from
                heading = math.atan2(ty - ly, tx - lx) if math.hypot(tx - lx, ty - ly) > \
                    _EPS_M else math.atan2(dy, dx)
                t = self._turn_towards(heading, t)
                if t <= 0.0:
                    break
                reach = self.speed_mps * t >= dist
                p0 = np.array([self.x, self.y])
                if reach:
                    p1 = np.array([tx, ty])
                    t -= dist / self.speed_mps
                else:
                    p1 = p0 + np.array([dx, dy]) * (self.speed_mps * t / dist)
                    t = 0.0
                p_stop, reason = check_move(self, p0, p1)
                self.travel_m += float(np.hypot(*(p_stop - p0)))
                self.x, self.y = float(p_stop[0]), float(p_stop[1])
                if reason:
                    self.fail(reason)
                    return
                if reach:
                    self._leg_from = (self.x, self.y)
                    self._next += 1
            elif self._final_yaw is not None and abs(
                    float(wrap_angle(self._final_yaw - self.yaw))) > _EPS_RAD:
                t = self._turn_towards(self._final_yaw, t)
            else:
                self._arrive()
        if self.state == 'moving' and self._next >= len(self._path) and (
                self._final_yaw is None
                or abs(float(wrap_angle(self._final_yaw - self.yaw))) <= _EPS_RAD):
            self._arrive()

    def _arrive(self):
        """At the last waypoint (exactly, see `advance`) and heading: the final yaw exactly."""
        if self._final_yaw is not None:
            self.yaw = self._final_yaw
        self._clear('arrived', self.goal_id, '')


# -- team -----------------------------------------------------------------------------------
class Team:
    """The robots and the truth they move in.

    `grid` is the truth GridMap (occupied >= 65 blocks; unknown cells block too). Robots are
    stepped in order; a robot that started closer to an obstacle (or robot) than allowed may
    move as long as it does not get closer.
    """

    def __init__(self, grid: GridMap, robots: list[Robot], robot_collisions: bool = True,
                 check_spacing_m: float | None = None):
        if len(robots) < 3:
            raise SimParamError('robots', len(robots), 'need one parent and >= 2 children')
        names = [r.name for r in robots]
        if len(set(names)) != len(names):
            raise SimParamError('robots', names, 'names must be unique')
        self.grid = grid
        self.robots = list(robots)
        self.robot_collisions = bool(robot_collisions)
        self.analysis_ = analyze(grid, MapParams(robot_radius_m=robots[0].radius_m,
                                                 edge_is_obstacle=False))
        clear = self.analysis_.clearance_m
        self._clearance = np.where(np.isfinite(clear), clear, 1e9)
        self.check_spacing_m = (0.5 * grid.resolution if check_spacing_m is None
                                else check_positive('check_spacing_m', check_spacing_m))
        self._by_name = {r.name: r for r in self.robots}

    @classmethod
    def from_params(cls, grid: GridMap, p, default_start_xy) -> 'Team':
        """The team world_node spawns from its parameters `p` (any namespace with its names:
        start_x/start_y (NaN: `default_start_xy`), start_yaw, parent_name, child_names,
        child_spacing_m, robot_radius_m, speed_mps, yaw_rate_radps, marker_height_m,
        flying_children, robot_collisions)."""
        start = (p.start_x, p.start_y)
        if not all(math.isfinite(v) for v in start):
            start = default_start_xy
        return cls.spawn(grid, start, n_children=len(p.child_names), start_yaw=p.start_yaw,
                         parent_name=p.parent_name, spacing_m=p.child_spacing_m,
                         radius_m=p.robot_radius_m, speed_mps=p.speed_mps,
                         yaw_rate_radps=p.yaw_rate_radps, marker_height_m=p.marker_height_m,
                         flying=p.flying_children, robot_collisions=p.robot_collisions,
                         child_names=list(p.child_names))

    @classmethod
    def spawn(cls, grid: GridMap, start_xy, n_children: int = 2, start_yaw: float = 0.0,
              parent_name: str = 'parent', child_prefix: str = 'child',
              spacing_m: float = 2.0, radius_m: float = 0.3, speed_mps: float = 1.0,
              yaw_rate_radps: float = 1.0, marker_height_m: float = 0.6,
              flying: bool = False, flight_height_m: float = 3.0,
              robot_collisions: bool = True, child_names=None) -> 'Team':
        """Parent at `start_xy`; children on a ring of `spacing_m` around it (left, right,
        behind, ...) at the first free spots clear of each other that the parent sees; in a
        narrow place, on other rings (`SPAWN_RING_FACTORS`, none below `SPAWN_MIN_RING_M`)
        where it sees them; a spot on the
        first ring that it does not see only when none is left. Raises SimParamError when
        the start or the ring has no room."""
        if int(n_children) != n_children or n_children < 2:
            raise SimParamError('n_children', n_children, 'must be an integer >= 2')
        if child_names is None:
            child_names = [f'{child_prefix}{k + 1}' for k in range(int(n_children))]
        if len(child_names) != n_children:
            raise SimParamError('child_names', child_names, f'need {n_children} names')
        sx, sy = check_finite('start_xy[0]', start_xy[0]), check_finite('start_xy[1]',
                                                                          start_xy[1])
        kw = dict(radius_m=radius_m, speed_mps=speed_mps, yaw_rate_radps=yaw_rate_radps,
                  marker_height_m=marker_height_m)
        parent = Robot(parent_name, sx, sy, start_yaw, **kw)
        clear = analyze(grid, MapParams(robot_radius_m=radius_m,
                                        edge_is_obstacle=False)).clearance_m
        if _clearance_at(grid, clear, [[sx, sy]])[0] < radius_m:
            raise SimParamError('start_xy', (sx, sy), 'the parent does not fit there')
        rel = np.deg2rad([90, -90, 180, 135, -135, 45, -45, 0, 157.5, -157.5, 112.5, -112.5,
                          67.5, -67.5, 22.5, -22.5])
        radii = [spacing_m * f for f in SPAWN_RING_FACTORS
                 if f == 1.0 or spacing_m * f >= SPAWN_MIN_RING_M]
        ang = np.tile(start_yaw + rel, len(radii))
        dist = np.repeat(np.asarray(radii), len(rel))
        ring = np.stack([sx + dist * np.cos(ang), sy + dist * np.sin(ang)], axis=1)
        ok = _clearance_at(grid, clear, ring) >= radius_m
        # spots the parent sees come first (a child across a wall could not be measured, and
        # the first epoch locates the children): the straight line at least half a cell from
        # every obstacle, sampled every half cell. Then, in a narrow place, the parent's line
        # of sight on the wider rings; a spot it does not see only when none is left
        step = 0.5 * grid.resolution
        ns = max(2, int(math.ceil(dist.max() / step)) + 1)
        s_ = np.linspace(0.0, 1.0, ns)
        seg = np.array([sx, sy])[None, None, :] + \
            s_[None, :, None] * (ring - np.array([sx, sy]))[:, None, :]
        seen = (_clearance_at(grid, clear, seg.reshape(-1, 2)).reshape(len(ring), ns)
                >= step).all(axis=1)
        first = np.arange(len(ring)) < len(rel)
        order = np.concatenate([np.flatnonzero(ok & seen), np.flatnonzero(ok & ~seen & first)])
        ring, ok = ring[order], ok[order]
        placed = [np.array([sx, sy])]
        robots = [parent]
        for k in range(int(n_children)):
            for p, good in zip(ring, ok):
                if good and all(np.hypot(*(p - q)) >= 2 * radius_m + 0.1 for q in placed):
                    placed.append(p)
                    robots.append(Robot(child_names[k], p[0], p[1], start_yaw,
                                        flying=flying, flight_height_m=flight_height_m, **kw))
                    break
            else:
                raise SimParamError('spacing_m', spacing_m,
                                    f'no free spot for {child_names[k]} on the ring')
        return cls(grid, robots, robot_collisions=robot_collisions)

    # -- access ----------------------------------------------------------------------------
    @property
    def parent(self) -> Robot:
        return self.robots[0]

    @property
    def children(self) -> list[Robot]:
        return self.robots[1:]

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.robots]

    def robot(self, name: str) -> Robot:
        try:
            return self._by_name[name]
        except KeyError:
            raise SimParamError('robot name', name, f'not one of {self.names}') from None

    def poses(self) -> dict[str, tuple[float, float, float]]:
        return {r.name: r.pose for r in self.robots}

    def markers(self) -> dict[int, tuple[float, float, float]]:
        """Children's marker centres keyed by child index (the measurement `target` field)."""
        return {k: c.marker_xyz for k, c in enumerate(self.children)}

    def statuses(self) -> dict[str, DriverStatus]:
        return {r.name: r.status() for r in self.robots}

    def travel_m(self) -> dict[str, float]:
        return {r.name: r.travel_m for r in self.robots}

    @property
    def all_settled(self) -> bool:
        """True when no robot is moving."""
        return all(r.state != 'moving' for r in self.robots)

    # -- stepping --------------------------------------------------------------------------
    def step(self, dt_s: float) -> list[DriverStatus]:
        """Advance every moving robot by `dt_s` seconds; returns the statuses that changed
        state in this step."""
        dt = check_finite('dt_s', dt_s)
        if dt < 0:
            raise SimParamError('dt_s', dt_s, 'must be >= 0')
        changed = []
        for r in self.robots:
            if r.state != 'moving':
                continue
            r.advance(dt, self._check_move)
            if r.state != 'moving':
                changed.append(r.status())
        return changed

    def run_until_settled(self, dt_s: float = 0.1, max_time_s: float = 3600.0) -> float:
        """Step until no robot moves (or `max_time_s`); returns the simulated seconds used."""
        t = 0.0
        while not self.all_settled and t < max_time_s:
            self.step(dt_s)
            t += dt_s
        return t

    def _check_move(self, robot: Robot, p0: np.ndarray, p1: np.ndarray):
        """(p_stop, reason): the last safe point of the straight move p0 -> p1 and why it
        stopped ('' if it did not)."""
        length = float(np.hypot(*(p1 - p0)))
        n = max(2, int(math.ceil(length / self.check_spacing_m)) + 1)
        s = np.linspace(0.0, 1.0, n)
        pts = p0[None, :] + s[:, None] * (p1 - p0)[None, :]
        bad = np.zeros(n, dtype=bool)
        g = self.grid
        u, v = g.world_to_cell_float(pts[:, 0], pts[:, 1])
        outside = (u < 0) | (v < 0) | (u >= g.width) | (v >= g.height)
        bad |= outside
        clear = None
        if not robot.flying:
            clear = _clearance_at(g, self._clearance, pts, finite=True)
            # the clearance field is interpolated from cell-centre distances: it is exact
            # only to about half a cell, so a move is refused when it comes closer than the
            # radius by more than that; a robot already that close may only move away
            tol = 0.5 * g.resolution
            bad |= (clear < robot.radius_m - tol) & (clear < clear[0] - 1e-9)
        others = [o for o in self.robots
                  if o is not robot and self.robot_collisions and not robot.flying
                  and not o.flying]
        gap = None
        if others:
            oc = np.array([[o.x, o.y] for o in others])
            orad = np.array([o.radius_m for o in others])
            dist = np.hypot(pts[:, None, 0] - oc[None, :, 0], pts[:, None, 1] - oc[None, :, 1])
            touch = (dist < robot.radius_m + orad[None, :]) & (dist < dist[0:1] - 1e-9)
            gap = touch
            bad |= touch.any(axis=1)
        if not bad.any():
            return p1, ''
        k = int(np.argmax(bad))
        stop = pts[max(k - 1, 0)]
        at = f'({stop[0]:.2f}, {stop[1]:.2f})'
        if outside[k]:
            why = f'{robot.name} stopped at {at}: the path leaves the map'
        elif clear is not None and clear[k] < robot.radius_m and clear[k] < clear[0] - 1e-9:
            hit = pts[k]
            why = (f'{robot.name} stopped at {at}: collision with an obstacle at '
                   f'({hit[0]:.2f}, {hit[1]:.2f}) (clearance {clear[k]:.2f} m < radius '
                   f'{robot.radius_m:.2f} m)')
        else:
            j = int(np.argmax(gap[k]))
            why = f'{robot.name} stopped at {at}: collision with robot {others[j].name}'
        return stop, why


def _clearance_at(grid: GridMap, clearance: np.ndarray, pts_xy,
                  finite: bool = False) -> np.ndarray:
    """Clearance (m) at world points, bilinear between cell centres; 0 off the grid.
    `finite`: the field holds no inf (skips a whole-grid copy per call)."""
    p = np.asarray(pts_xy, dtype=float).reshape(-1, 2)
    u, v = grid.world_to_cell_float(p[:, 0], p[:, 1])
    c = clearance if finite else np.where(np.isfinite(clearance), clearance, 1e9)
    out = ndimage.map_coordinates(c, [v - 0.5, u - 0.5], order=1, mode='nearest')
    off = (u < 0) | (v < 0) | (u >= grid.width) | (v >= grid.height)
    out[off] = 0.0
    return out
