"""ros2 launch cps_planner cps_campaign.launch.py world_file:=<world.yaml> [sim:=true]

Starts the cps_planner node suite on an installed ROS 2 Jazzy system: the planner, localizer,
mapper and coordinator, and - with sim:=true (default) - the simulated hardware (world,
total station, laser scanner). With sim:=false, real CPS-VII/VIII drivers offer the same
topics and services instead (see the README's topic table). Parameters come from
share/cps_planner/config/cps.yaml unless params_file:= names another file. (On machines
without ros2 launch, `cps-campaign` starts the same set of processes.)
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

HARDWARE = ('world_node', 'total_station_node', 'laser_scanner_node')
PLANNING = ('localizer_node', 'mapper_node', 'planner_node', 'coordinator_node')


def generate_launch_description():
    params = LaunchConfiguration('params_file')
    world = LaunchConfiguration('world_file')
    sim = LaunchConfiguration('sim')
    args = [
        DeclareLaunchArgument('params_file', default_value=PathJoinSubstitution(
            [FindPackageShare('cps_planner'), 'config', 'cps.yaml'])),
        DeclareLaunchArgument('world_file', default_value=PathJoinSubstitution(
            [FindPackageShare('cps_planner'), 'worlds', 'default_campus.yaml'])),
        DeclareLaunchArgument('sim', default_value='true'),
        DeclareLaunchArgument('out_dir', default_value='cps_campaign_out'),
    ]
    nodes = []
    for exe in HARDWARE:
        nodes.append(Node(package='cps_planner', executable=exe, name=exe, output='screen',
                          parameters=[params, {'world_file': world}],
                          condition=IfCondition(sim)))
    for exe in PLANNING:
        extra = {'out_dir': LaunchConfiguration('out_dir')} if exe == 'mapper_node' else {}
        # planner_node holds two nodes (parent_planner_node, child_planner_node): no rename
        kw = {} if exe == 'planner_node' else {'name': exe}
        nodes.append(Node(package='cps_planner', executable=exe, output='screen',
                          parameters=[params, extra] if extra else [params], **kw))
    return LaunchDescription(args + nodes)
