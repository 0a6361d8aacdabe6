"""Every topic and service of the node suite: name, type, QoS profile and frame parameter.

Names are absolute; `{robot}` stands for any robot name, `{parent}` for the parent robot and
`{child}` for each child (robot names are the `parent_name` / `child_names` parameters,
default `parent`, `child1`, `child2`, `child3`). Use `Topic.name_for(...)` to fill them in.

The README's topic table is generated from `TOPICS` and `SERVICES` (`markdown_table()`), and a
test checks that the README holds the current table.

Frames (REP-103/105): world frame `map`; per robot `<robot>/base_link`; on the parent
`<parent>/laser` and `<parent>/total_station`. Frame ids are node parameters
(`map_frame`, `base_frame_suffix`, `laser_frame_suffix`, `total_station_frame_suffix`).
"""
from __future__ import annotations

from dataclasses import dataclass
import importlib

# -- frames (defaults of the frame parameters) ----------------------------------------------
MAP_FRAME = 'map'
BASE_FRAME_SUFFIX = 'base_link'
LASER_FRAME_SUFFIX = 'laser'
TOTAL_STATION_FRAME_SUFFIX = 'total_station'

DEFAULT_PARENT = 'parent'
# The default team: three children. Each is measured from both stations of a step, so a
# third one fixes the parent's heading better than two (willow_office: final error 34-57 mm
# over 7-9 km instead of 96 mm over 5 km), and that pose consistency is what lets the map keep
# 0.7 m doors open. Any number >= 2 works (`child_names`, `--children N`).
DEFAULT_N_CHILDREN = 3


def default_children(n: int = DEFAULT_N_CHILDREN) -> list[str]:
    return [f'child{k + 1}' for k in range(n)]


def robot_frame(robot: str, suffix: str = BASE_FRAME_SUFFIX) -> str:
    """`<robot>/<suffix>`, e.g. `parent/laser`."""
    return f'{robot}/{suffix}'


# -- measurement cloud layout (total station) ------------------------------------------------
# One sensor_msgs/PointCloud2 per measurement epoch, one point per target seen, in the frame
# `<parent>/total_station`. Angles in radians: azimuth counter-clockwise from the instrument's
# x axis, elevation up from its horizontal plane. Variances in m² and rad².
MEASUREMENT_FIELDS = (
    ('target', 'uint32'),        # index into the `child_names` parameter
    ('range', 'float64'),        # slope distance, m
    ('azimuth', 'float64'),      # rad
    ('elevation', 'float64'),    # rad
    ('var_range', 'float64'),
    ('var_azimuth', 'float64'),
    ('var_elevation', 'float64'),
)


@dataclass(frozen=True)
class Topic:
    name: str            # absolute name, may hold {robot} / {parent} / {child}
    type: str            # 'pkg/msg/Type'
    qos: str             # profile name in cps_msgs_py.qos
    frame: str           # frame id the header carries (parameter name in brackets)
    publisher: str       # node that publishes it
    description: str

    def name_for(self, **names) -> str:
        return self.name.format(**names)

    def msg_class(self):
        pkg, _, cls = self.type.split('/')
        return getattr(importlib.import_module(f'{pkg}.msg'), cls)

    def qos_profile(self):
        from cps_msgs_py import qos
        return qos.by_name(self.qos)


@dataclass(frozen=True)
class Service:
    name: str
    type: str            # 'pkg/srv/Type'
    server: str
    description: str

    def name_for(self, **names) -> str:
        return self.name.format(**names)

    def srv_class(self):
        pkg, _, cls = self.type.split('/')
        return getattr(importlib.import_module(f'{pkg}.srv'), cls)


_T = Topic
TOPICS: dict[str, Topic] = {t.name: t for t in (
    # hardware side (cps_sim today, real drivers tomorrow)
    _T('/clock', 'rosgraph_msgs/msg/Clock', 'CLOCK', '-', 'world_node',
       'simulated time, faster than real time; nodes run with use_sim_time'),
    _T('/{robot}/cmd_path', 'nav_msgs/msg/Path', 'COMMAND', 'map (map_frame)', 'coordinator_node',
       'driver goal: drive along this path and stop at its last pose'),
    _T('/{robot}/driver_status', 'diagnostic_msgs/msg/DiagnosticStatus', 'STATUS', '-',
       'world_node', 'driver state: values state=idle|moving|arrived|failed, goal_id, reason'),
    _T('/sim/{robot}/true_pose', 'geometry_msgs/msg/PoseStamped', 'POSE', 'map (map_frame)',
       'world_node', 'ground truth, for metrics only; no planning node subscribes'),
    _T('/{parent}/total_station/points', 'sensor_msgs/msg/PointCloud2', 'MEASUREMENT',
       '<parent>/total_station (total_station_frame_suffix)', 'total_station_node',
       'measure-points program: range/azimuth/elevation + variances to each child seen, '
       'taken from a known station (locates the children)'),
    _T('/{parent}/total_station/resection', 'sensor_msgs/msg/PointCloud2', 'MEASUREMENT',
       '<parent>/total_station (total_station_frame_suffix)', 'total_station_node',
       'resection program: the same fields, taken from a new station to children at known '
       'positions (locates the parent)'),
    _T('/{parent}/laser/points', 'sensor_msgs/msg/PointCloud2', 'SCAN',
       '<parent>/laser (laser_frame_suffix)', 'laser_scanner_node',
       'one omnidirectional 3D scan (float32 x, y, z, intensity) per trigger'),
    # localisation and mapping
    _T('/{robot}/pose', 'geometry_msgs/msg/PoseWithCovarianceStamped', 'POSE',
       'map (map_frame)', 'localizer_node', 'CPS estimate with 6x6 covariance (never the truth)'),
    _T('/localizer/status', 'diagnostic_msgs/msg/DiagnosticStatus', 'STATUS', '-',
       'localizer_node', 'outcome of the latest epoch: program, epoch_stamp_ns, accepted, reason'),
    _T('/{robot}/pose_stamped', 'geometry_msgs/msg/PoseStamped', 'POSE', 'map (map_frame)',
       'localizer_node', 'the same estimate without covariance, for viewers'),
    _T('/map', 'nav_msgs/msg/OccupancyGrid', 'MAP', 'map (map_frame)', 'mapper_node',
       '2D occupancy grid from all scans so far (-1 unknown, 0 free, 100 occupied)'),
    _T('/mapper/scan_poses', 'geometry_msgs/msg/PoseArray', 'MAP', 'map (map_frame)',
       'mapper_node', 'the laser pose (estimate at scan time) of every merged scan, in order, '
       'stamped with the map they go with; the parent planner does not choose a target again '
       'where a scan was taken, and plans a newer `/map` only once they have caught up with '
       'it (stamp 0: not tied to a map)'),
    _T('/mapper/model', 'sensor_msgs/msg/PointCloud2', 'MAP', 'map (map_frame)', 'mapper_node',
       'downsampled merged 3D model for viewers'),
    _T('/mapper/status', 'diagnostic_msgs/msg/DiagnosticStatus', 'STATUS', '-', 'mapper_node',
       'scans merged, voxels, scan files on disk'),
    # planning
    _T('/planner/parent_target', 'geometry_msgs/msg/PoseStamped', 'PLAN', 'map (map_frame)',
       'planner_node (parent planner)', 'next scan position T of the parent (Eq. 1)'),
    _T('/planner/candidates', 'visualization_msgs/msg/MarkerArray', 'MARKERS', 'map (map_frame)',
       'planner_node (parent planner)', 'candidate points, border cells and their scores'),
    _T('/planner/subgoals', 'nav_msgs/msg/Path', 'PLAN', 'map (map_frame)',
       'planner_node (child planner)', 'parent stations current -> S1 -> ... -> T'),
    _T('/planner/{child}/target', 'geometry_msgs/msg/PoseStamped', 'PLAN', 'map (map_frame)',
       'planner_node (child planner)', "child's position for the first CPS step (Eq. 2)"),
    _T('/planner/{child}/targets', 'nav_msgs/msg/Path', 'PLAN', 'map (map_frame)',
       'planner_node (child planner)', "child's position for every CPS step along the subgoals"),
    _T('/planner/{robot}/path', 'nav_msgs/msg/Path', 'PLAN', 'map (map_frame)',
       'planner_node (child planner)', "robot's Voronoi path for its first CPS step"),
    _T('/planner/and_region', 'visualization_msgs/msg/MarkerArray', 'MARKERS', 'map (map_frame)',
       'planner_node (child planner)', 'AND region cells of the first step'),
    _T('/planner/visibility_graph', 'visualization_msgs/msg/MarkerArray', 'MARKERS',
       'map (map_frame)', 'planner_node (child planner)', 'visibility graph and shortest path'),
    _T('/planner/status', 'diagnostic_msgs/msg/DiagnosticStatus', 'STATUS', '-', 'planner_node',
       'plan state: planned|done|unreachable|waiting|error, plan_stamp_ns, map_stamp_ns, steps, '
       'subgoal_retrieval, target, gain'),
    _T('/planner/timings', 'diagnostic_msgs/msg/DiagnosticArray', 'STATUS', '-', 'planner_node',
       'per-stage planning time in ms'),
    # campaign
    _T('/cps/state', 'diagnostic_msgs/msg/DiagnosticStatus', 'STATUS', '-', 'coordinator_node',
       'campaign state: phase, scan count, cycle, retries'),
    _T('/cps/blocked_sight', 'geometry_msgs/msg/PoseArray', 'MAP', 'map (map_frame)',
       'coordinator_node', 'sight lines the total station found blocked, poses in pairs '
       '(station, child position it did not measure); the child planner does not place a '
       'child there again'),
)}

SERVICES: dict[str, Service] = {s.name: s for s in (
    Service('/{parent}/total_station/measure_points', 'std_srvs/srv/Trigger',
            'total_station_node', 'measure every child from the current (known) station'),
    Service('/{parent}/total_station/measure_resection', 'std_srvs/srv/Trigger',
            'total_station_node', 'measure every child from a new station (resection)'),
    Service('/{parent}/laser/trigger', 'std_srvs/srv/Trigger', 'laser_scanner_node',
            'take one scan now; published on /{parent}/laser/points'),
    Service('/mapper/save', 'std_srvs/srv/Trigger', 'mapper_node',
            'write the merged model (model.ply) and the current grid to the output folder'),
    Service('/planner/replan', 'std_srvs/srv/Trigger', 'planner_node',
            'plan again now from the latest map and poses'),
    Service('/planner/get_plan', 'nav_msgs/srv/GetPlan', 'planner_node',
            'safe (Voronoi) path between two poses on the current map'),
)}


def topic(name: str) -> Topic:
    try:
        return TOPICS[name]
    except KeyError:
        raise KeyError(f'{name!r} is not a topic of the contract') from None


def markdown_table() -> str:
    """The README's topic and service tables."""
    rows = ['| topic | type | QoS | frame | publisher | what |', '|---|---|---|---|---|---|']
    for t in TOPICS.values():
        rows.append(f'| `{t.name}` | `{t.type}` | {t.qos} | {t.frame} | {t.publisher} | '
                    f'{t.description} |')
    rows += ['', '| service | type | server | what |', '|---|---|---|---|']
    for s in SERVICES.values():
        rows.append(f'| `{s.name}` | `{s.type}` | {s.server} | {s.description} |')
    return '\n'.join(rows)


README_BEGIN = '<!-- topics:begin (generated by: python -m cps_msgs_py.topics README.md) -->'
README_END = '<!-- topics:end -->'


def update_readme(path: str) -> bool:
    """Rewrite the generated table in `path`; returns True when it changed."""
    from pathlib import Path

    p = Path(path)
    text = p.read_text()
    a, b = text.index(README_BEGIN) + len(README_BEGIN), text.index(README_END)
    new = text[:a] + '\n' + markdown_table() + '\n' + text[b:]
    if new != text:
        p.write_text(new)
        return True
    return False


if __name__ == '__main__':
    import sys

    changed = update_readme(sys.argv[1] if len(sys.argv) > 1 else 'README.md')
    print('updated' if changed else 'unchanged')
