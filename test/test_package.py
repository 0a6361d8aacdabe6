"""The ament_python package: colcon builds it into the layout `ros2 run` expects, the launch
file names only executables the package installs, and config/cps.yaml is current."""
import ast
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest
import yaml

from cps_planner import config_gen
from ros_util import ROOT

sys.path.insert(0, str(ROOT))


def _executables():
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == 'EXECUTABLES':
            return ast.literal_eval(node.value)
    raise AssertionError('EXECUTABLES not found in setup.py')


def test_config_is_generated_from_the_parameter_tables():
    text = (ROOT / 'config' / 'cps.yaml').read_text()
    assert text == config_gen.generate(), 'run: python -m cps_planner.config_gen config/cps.yaml'
    doc = yaml.safe_load(text)
    for node, params in config_gen.tables().items():
        section = doc[node]['ros__parameters']
        shared = doc['/**']['ros__parameters']
        for p in params:
            assert p.name in section or p.name in shared, f'{node}.{p.name} missing'


def test_every_executable_module_has_main():
    import importlib
    for exe, target in _executables().items():
        mod, func = target.split(':')
        assert callable(getattr(importlib.import_module(mod), func)), exe


def test_launch_file_names_installed_executables():
    src = (ROOT / 'launch' / 'cps_campaign.launch.py').read_text()
    tree = ast.parse(src)
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') in (
                'HARDWARE', 'PLANNING'):
            names |= set(ast.literal_eval(node.value))
    assert names and names <= set(_executables())
    assert 'generate_launch_description' in src


@pytest.mark.skipif(shutil.which('colcon', path=str(Path(sys.executable).parent)) is None,
                    reason='colcon not installed')
def test_colcon_build_installs_executables_and_index(tmp_path):
    ws = tmp_path / 'ws'
    (ws / 'src').mkdir(parents=True)
    # the package as a user would check it out: tracked sources only
    files = subprocess.run(['git', 'ls-files'], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    for f in files:
        dst = ws / 'src' / 'cps_planner' / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst)
    env = dict(os.environ)
    colcon = str(Path(sys.executable).parent / 'colcon')
    r = subprocess.run([colcon, 'build', '--packages-select', 'cps_planner'], cwd=ws, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    inst = ws / 'install' / 'cps_planner'
    for exe in _executables():
        assert (inst / 'lib' / 'cps_planner' / exe).exists(), exe
    assert (inst / 'share' / 'ament_index' / 'resource_index' / 'packages' /
            'cps_planner').exists()
    for f in ('package.xml', 'config/cps.yaml', 'launch/cps_campaign.launch.py',
              'worlds/default_campus.yaml'):
        assert (inst / 'share' / 'cps_planner' / f).exists(), f
