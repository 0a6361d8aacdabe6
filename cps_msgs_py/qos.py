"""QoS profiles of the contract. Publishers and subscribers import the same profile, so a
reliability/durability mismatch (which never connects and says nothing) cannot happen.

| name        | reliability | durability      | history      | for |
|-------------|-------------|-----------------|--------------|-----|
| MAP         | reliable    | transient_local | keep_last 1  | OccupancyGrid, model cloud (late joiners get it) |
| PLAN        | reliable    | transient_local | keep_last 1  | parent/child targets, subgoals, robot paths |
| SCAN        | reliable    | transient_local | keep_last 10 | laser scans: a stop-and-scan campaign may lose none |
| MEASUREMENT | reliable    | transient_local | keep_last 50 | total-station measurement epochs |
| POSE        | reliable    | transient_local | keep_last 1  | localised poses (a restarted node recovers them) |
| MARKERS     | reliable    | transient_local | keep_last 1  | MarkerArray for RViz / Foxglove |
| COMMAND     | reliable    | volatile        | keep_last 10 | driver goals, campaign state events |
| STATUS      | reliable    | transient_local | keep_last 1  | driver status, timings, campaign state |
| CLOCK       | best effort | volatile        | keep_last 1  | /clock (as rosgraph's own clock QoS) |

SCAN and MEASUREMENT are transient_local as well: a subscriber that matched late (discovery takes
0.4-0.7 s) or restarted still receives the recent epochs and scans. Consumers therefore drop
what they have already processed (by header stamp), so a replay is harmless.
"""
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)


def _profile(depth: int, reliable: bool = True, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


MAP = _profile(1, latched=True)
PLAN = _profile(1, latched=True)
SCAN = _profile(10, latched=True)
MEASUREMENT = _profile(50, latched=True)
POSE = _profile(1, latched=True)
MARKERS = _profile(1, latched=True)
COMMAND = _profile(10)
STATUS = _profile(1, latched=True)
CLOCK = _profile(1, reliable=False)

PROFILES = {
    'MAP': MAP, 'PLAN': PLAN, 'SCAN': SCAN, 'MEASUREMENT': MEASUREMENT, 'POSE': POSE,
    'MARKERS': MARKERS, 'COMMAND': COMMAND, 'STATUS': STATUS, 'CLOCK': CLOCK,
}


def by_name(name: str) -> QoSProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f'unknown QoS profile {name!r}; known: {sorted(PROFILES)}') from None
