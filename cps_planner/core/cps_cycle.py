"""The CPS procedure as data: a plan (parent stations with the children's positions for each)
becomes the ordered list of actions the coordinator carries out. Pure; no rclpy.

For each step k (station S_k, children positions C_k):
  1. the children whose position changes drive there (the parent stands),
  2. the parent's total station measures them from its current, known station (locates them),
  3. the parent drives to S_k (the children stand),
  4. it measures them again from S_k (resection: locates the parent).
After the last step (the target T) the parent scans. A step where no child moves skips 1-2;
the children are then already known from the previous resection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlanStep:
    """One CPS step: the parent's next station and every child's position for it (map, m)."""

    station_xy: tuple[float, float]
    children_xy: dict            # child name -> (x, y)
    station_yaw: float = 0.0


@dataclass(frozen=True)
class Drive:
    goals: dict                  # robot name -> (x, y, yaw)
    step: int


@dataclass(frozen=True)
class Measure:
    program: str                 # 'points' (locate children) or 'resection' (locate parent)
    step: int


@dataclass(frozen=True)
class Scan:
    step: int


def cycle_actions(steps: list[PlanStep], children_now: dict, parent_name: str = 'parent',
                  stay_tol_m: float = 0.05) -> list:
    """The actions of one CPS cycle ending with a scan at the last station."""
    if not steps:
        raise ValueError('steps: a plan needs at least one step (the target)')
    actions: list = []
    where = {k: tuple(v) for k, v in children_now.items()}
    for k, s in enumerate(steps):
        moves = {}
        for name, xy in s.children_xy.items():
            cur = where.get(name)
            if cur is None or np.hypot(xy[0] - cur[0], xy[1] - cur[1]) > stay_tol_m:
                moves[name] = (float(xy[0]), float(xy[1]), 0.0)
                where[name] = tuple(xy)
        if moves:
            actions.append(Drive(moves, k))
            actions.append(Measure('points', k))
        actions.append(Drive({parent_name: (float(s.station_xy[0]), float(s.station_xy[1]),
                                            float(s.station_yaw))}, k))
        actions.append(Measure('resection', k))
    actions.append(Scan(len(steps) - 1))
    return actions


def retrace(xy: np.ndarray, robot_xy) -> np.ndarray:
    """The path `xy` (N, 2+) reversed from the point on it nearest to `robot_xy` (where the
    robot's odometry puts it) back to the path's start: the way back a robot takes when it
    was not located again after a move, known to be safe because it came that way."""
    xy = np.asarray(xy, dtype=float)
    q = np.asarray(robot_xy, dtype=float)[:2]
    a, b = xy[:-1, :2], xy[1:, :2]
    d = b - a
    t = np.clip(np.einsum('ij,ij->i', q - a, d) / np.maximum(np.einsum('ij,ij->i', d, d),
                                                            1e-12), 0.0, 1.0)
    foot = a + t[:, None] * d
    k = int(np.argmin(np.hypot(*(foot - q).T)))
    tail = np.array(xy[k]).copy()
    tail[:2] = foot[k]
    head = np.concatenate([xy[:k + 1], tail[None, :]])
    return head[::-1].copy()


def recovery_actions(stale, last_fix: dict, parent_name: str = 'parent') -> list:
    """After a failed action: the robots in `stale` (moved, not located again since) that
    have a last fix in `last_fix` (robot -> (x, y, yaw)) drive back there along their last
    paths (Drive step -2) and are located again - the children first (measure-points from
    the parent's station, which saw them there), then the parent (resection). Empty when
    nobody needs to move."""
    back = {r: last_fix[r] for r in sorted(stale) if r in last_fix}
    kids = {r: g for r, g in back.items() if r != parent_name}
    out = []
    if kids:
        out += [Drive(kids, -2), Measure('points', -1)]
    if parent_name in back:
        out += [Drive({parent_name: back[parent_name]}, -2), Measure('resection', -1)]
    return out


def plan_outcome(state: str, reason: str, stale) -> tuple[str, str]:
    """What the coordinator does with a planner answer: ('run', '') for 'planned';
    ('finish', why) for 'done', and for 'unreachable' when every robot has been located
    where it stands (`stale` empty): the planner is deterministic, so the same inputs give
    the same answer and nothing left to scan can be reached with the CPS constraints;
    ('fail', why) otherwise (a robot not located again is brought back first, then the
    planner asked again)."""
    if state == 'planned':
        return 'run', ''
    if state == 'done':
        return 'finish', f'planner done: {reason or "nothing left to scan"}'
    if state == 'unreachable' and not stale:
        return 'finish', f'planner done: nothing left to scan is reachable: {reason}'
    return 'fail', f'planner: {state}: {reason}'
