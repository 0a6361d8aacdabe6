"""ament_python package setup for cps_planner (also installable with plain pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cps_planner'

# executable name -> module:function; every one is a `ros2 run cps_planner <exe>` target
EXECUTABLES = {
    'world_node': 'cps_sim.nodes.world_node:main',
    'total_station_node': 'cps_sim.nodes.total_station_node:main',
    'laser_scanner_node': 'cps_sim.nodes.laser_scanner_node:main',
    'localizer_node': 'cps_planner.nodes.localizer_node:main',
    'mapper_node': 'cps_planner.nodes.mapper_node:main',
    'parent_planner_node': 'cps_planner.nodes.parent_planner_node:main',
    'child_planner_node': 'cps_planner.nodes.child_planner_node:main',
    'planner_node': 'cps_planner.nodes.planner_node:main',
    'coordinator_node': 'cps_planner.nodes.coordinator_node:main',
    'cps-campaign': 'cps_planner.campaign:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.py')),
        ('share/' + PACKAGE + '/worlds', glob('worlds/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='cps_planner developers',
    maintainer_email='cps-planner@example.com',
    description='Automatic laser-scan planning for CPS-SLAM robot teams',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [f'{exe} = {target}' for exe, target in EXECUTABLES.items()],
    },
)
