"""bench/closed_passages.py on a hand-made campaign output: two rooms joined by a 0.7 m
door, and final maps that draw the door as it is or a cell narrower. Loaded by path, as the
bench is a script."""
import importlib.util
import json
from pathlib import Path
import sys

import numpy as np

from cps_msgs_py.grid import GridMap
from cps_sim.map_io import write_map_server

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    name = 'bench_closed_passages'
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name,
                                                      ROOT / 'bench' / 'closed_passages.py')
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def _rooms() -> np.ndarray:
    data = np.full((60, 110), 100, np.int8)
    data[5:55, 5:50] = 0
    data[5:55, 60:105] = 0
    data[26:33, 50:60] = 0                      # the door: rows 26-32, 7 cells = 0.7 m
    return data


def _campaign(tmp_path: Path, drawn: np.ndarray, name: str) -> Path:
    world = tmp_path / 'world.yaml'
    if not world.exists():
        write_map_server(GridMap(_rooms(), 0.1, 0.0, 0.0), world)
        doc = world.read_text() + 'start: [2.0, 3.0]\n'
        world.write_text(doc)
    out = tmp_path / name
    out.mkdir()
    # the map is the campaign's own grid: another origin and extent than the truth's
    pad = np.full((70, 120), -1, np.int8)
    pad[5:65, 5:115] = drawn
    write_map_server(GridMap(pad, 0.1, -0.5, -0.5), out / 'map.yaml')
    (out / 'metrics.json').write_text(json.dumps({
        'world': str(world), 'coverage': 0.5, 'stations': [[1, 2.0, 3.0]]}))
    return out


def test_a_door_drawn_a_cell_narrow_leaves_the_far_room_out(tmp_path):
    cp = _bench()
    narrow = _rooms()
    narrow[26, 50:60] = 100                     # the lower jamb drawn a cell into the door
    s, _ = cp.analyse(_campaign(tmp_path, narrow, 'narrow'))
    assert s['truly_reachable'] > 0
    (r,) = [r for r in s['regions'] if r['cells'] > 100]
    assert 6.0 < r['centre'][0] < 10.5          # the far room (x 6.0-10.5 m)
    assert 4.5 < r['gate'][0] < 6.5             # its gate: the door (x 5.0-6.0 m)
    # the drawn jamb's cells lie one cell from the true wall, in free space
    assert r['blockers'] > 0 and set(r['blockers_by_wall_distance']) == {'1'}
    assert s['drawn_walls']['1'] == 10
    assert r['unobserved'] == 0                 # the map saw the room; it only closed the door


def test_a_door_drawn_as_it_is_leaves_nothing_out(tmp_path):
    cp = _bench()
    s, layers = cp.analyse(_campaign(tmp_path, _rooms(), 'as_is'))
    assert s['left_out'] == 0 and s['regions'] == []
    assert s['drawn_walls']['1'] == 0 and s['drawn_walls']['0'] > 0
    assert s['map_reachable'] == s['truly_reachable']


def test_the_figure_is_written(tmp_path):
    cp = _bench()
    narrow = _rooms()
    narrow[32, 50:60] = 100                     # the upper jamb, this time
    out = _campaign(tmp_path, narrow, 'fig')
    s, layers = cp.analyse(out)
    cp.draw(s, layers, tmp_path / 'regions.png')
    assert (tmp_path / 'regions.png').stat().st_size > 10_000
