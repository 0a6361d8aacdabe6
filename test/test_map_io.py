"""nav2 map_server files: reading (modes, negate, thresholds, alpha, colour), writing, errors."""
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
from PIL import Image
import pytest
import yaml

from cps_msgs_py.grid import GridMap
from cps_sim.map_io import MapFileError, read_map_server, write_map_server

MAPS = Path(__file__).resolve().parents[2] / 'shared' / 'maps'
# (width, height) per /work/shared/maps/SOURCES.md
EXPECTED_SIZES = {
    'simple_building_yard': (222, 200),
    'small_house': (206, 200),
    'willow_office': (515, 564),
    'freiburg_campus': (984, 872),
    'nav2_warehouse': (302, 503),
    'rmf_clinic': (546, 482),
}

# image rows as stored (row 0 = top = highest y)
PIXELS_3X2 = [[0, 254, 205],
              [50, 230, 100]]


def _write_yaml(path: Path, **keys):
    doc = {'image': 'm.pgm', 'mode': 'trinary', 'resolution': 0.5, 'origin': [-1.5, 2.0, 0.0],
           'negate': 0, 'occupied_thresh': 0.65, 'free_thresh': 0.196}
    doc.update(keys)
    doc = {k: v for k, v in doc.items() if v is not None}
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.fixture
def map_3x2(tmp_path):
    """A 3 x 2 binary PGM written byte by byte, plus a YAML factory."""
    body = bytes(v for row in PIXELS_3X2 for v in row)
    (tmp_path / 'm.pgm').write_bytes(b'P5\n# hand made\n3 2\n255\n' + body)

    def make(**keys):
        return _write_yaml(tmp_path / 'm.yaml', **keys)
    return make


# -- the shared maps ------------------------------------------------------------------------
@pytest.mark.parametrize('name', sorted(EXPECTED_SIZES))
def test_shared_map_loads_and_round_trips(name, tmp_path):
    if not MAPS.is_dir():
        pytest.skip(f'{MAPS} not present')
    grid = read_map_server(MAPS / f'{name}.yaml')
    assert (grid.width, grid.height) == EXPECTED_SIZES[name]
    assert grid.resolution == pytest.approx(0.1)
    assert set(np.unique(grid.data)) == {0, 100}
    # the outermost ring is occupied (SOURCES.md): checks the orientation is not garbled
    assert (grid.data[0] == 100).all() and (grid.data[-1] == 100).all()
    out = write_map_server(grid, tmp_path / f'{name}.yaml')
    assert (tmp_path / f'{name}.pgm').read_bytes()[:2] == b'P5'
    back = read_map_server(out)
    np.testing.assert_array_equal(back.data, grid.data)
    assert (back.resolution, back.origin_x, back.origin_y, back.origin_yaw) == \
        (grid.resolution, grid.origin_x, grid.origin_y, grid.origin_yaw)


def test_shared_map_image_is_flipped():
    if not MAPS.is_dir():
        pytest.skip(f'{MAPS} not present')
    grid = read_map_server(MAPS / 'small_house.yaml')
    with Image.open(MAPS / 'small_house.pgm') as img:
        pix = np.asarray(img)
    np.testing.assert_array_equal(grid.data[0] == 100, pix[-1] == 0)
    np.testing.assert_array_equal(grid.data == 100, pix[::-1] == 0)


# -- a hand-made 3 x 2 map ------------------------------------------------------------------
def test_cell_convention(map_3x2):
    grid = read_map_server(map_3x2(mode='raw'))      # raw: cell value = pixel value
    assert grid.shape == (2, 3)
    assert (grid.origin_x, grid.origin_y, grid.resolution) == (-1.5, 2.0, 0.5)
    # the bottom image row [50, 230, 100] is grid row 0
    assert grid.data.tolist() == [[50, -1, 100], [0, -1, -1]]
    x, y = grid.cell_to_world(1, 0)
    assert (float(x), float(y)) == (-0.75, 2.25)
    # a world point over the bottom-right pixel (value 100) is in cell (2, 0)
    i, j = grid.world_to_cell(-0.3, 2.4)
    assert (int(i), int(j)) == (2, 0)
    assert grid.value_at(-0.3, 2.4)[()] == 100
    assert grid.value_at(-1.45, 2.05)[()] == 50      # bottom-left pixel
    assert grid.value_at(-1.45, 2.95)[()] == 0       # top-left pixel
    assert grid.value_at(-1.45, 3.05)[()] == -1      # off the grid


@pytest.mark.parametrize('keys, expected', [
    # trinary, p = (255 - v) / 255; p > 0.65 -> 100, p < 0.196 -> 0, else -1
    ({}, [[100, 0, -1], [100, 0, -1]]),
    # negate: p = v / 255
    ({'negate': 1}, [[-1, 100, -1], [0, 100, 100]]),
    ({'negate': True}, [[-1, 100, -1], [0, 100, 100]]),
    # thresholds are strict: p(205) = 0.19608 > 0.196 is not free, < 0.2 is
    ({'free_thresh': 0.2}, [[100, 0, -1], [100, 0, 0]]),
    ({'occupied_thresh': 0.6}, [[100, 0, 100], [100, 0, -1]]),
    # scale: rint(100 (p - free) / (occ - free)) in between
    ({'mode': 'scale', 'free_thresh': 0.25, 'occupied_thresh': 0.75},
     [[100, 0, 72], [100, 0, 0]]),
    # raw: the pixel value itself, > 100 unknown; negate does not apply
    ({'mode': 'raw'}, [[50, -1, 100], [0, -1, -1]]),
    ({'mode': 'raw', 'negate': 1}, [[50, -1, 100], [0, -1, -1]]),
])
def test_modes_negate_thresholds(map_3x2, keys, expected):
    assert read_map_server(map_3x2(**keys)).data.tolist() == expected


def test_mode_defaults_to_trinary(map_3x2):
    path = map_3x2(mode=None)
    assert 'mode' not in yaml.safe_load(path.read_text())
    assert read_map_server(path).data.tolist() == [[100, 0, -1], [100, 0, -1]]


def test_alpha_rules(tmp_path):
    # gray/alpha pairs, one row: opaque free, transparent free, transparent black, half alpha
    la = np.array([[[254, 255], [254, 0], [0, 0], [128, 128]]], dtype=np.uint8)
    Image.fromarray(la, mode='LA').save(tmp_path / 'm.png')
    tri = read_map_server(_write_yaml(tmp_path / 'm.yaml', image='m.png'))
    # trinary averages alpha in: (3*254 + 0) / 4 / 255 -> p = 0.253 -> unknown;
    # (3*128 + 128) / 4 / 255 -> p = 0.498 -> unknown
    assert tri.data.tolist() == [[0, -1, 100, -1]]
    sca = read_map_server(_write_yaml(tmp_path / 'm.yaml', image='m.png', mode='scale'))
    # scale: any pixel not fully opaque is unknown
    assert sca.data.tolist() == [[0, -1, -1, -1]]


def test_colour_is_channel_mean(tmp_path):
    # green: mean 85 -> p = 0.667 -> occupied (luminance 150 would give unknown);
    # yellow: mean 170 -> p = 0.333 -> unknown (luminance 226 would give free)
    rgb = np.array([[[0, 255, 0], [255, 255, 0], [255, 255, 255]]], dtype=np.uint8)
    for ext in ('png', 'bmp'):
        Image.fromarray(rgb, mode='RGB').save(tmp_path / f'c.{ext}')
        grid = read_map_server(_write_yaml(tmp_path / 'c.yaml', image=f'c.{ext}'))
        assert grid.data.tolist() == [[100, -1, 0]]


def test_absolute_image_path(tmp_path, map_3x2):
    other = tmp_path / 'sub'
    other.mkdir()
    path = _write_yaml(other / 'abs.yaml', image=str(tmp_path / 'm.pgm'))
    assert read_map_server(path).shape == (2, 3)


# -- writing --------------------------------------------------------------------------------
def _grid(data, **kw):
    return GridMap(data=np.asarray(data, dtype=np.int8), resolution=kw.pop('res', 0.05), **kw)


def test_origin_yaw_round_trips(tmp_path):
    g = _grid([[0, 100, -1], [100, 0, 0]], origin_x=-3.25e-7, origin_y=1.0e-5,
              origin_yaw=0.7, res=0.025)
    back = read_map_server(write_map_server(g, tmp_path / 'yaw.yaml'))
    assert (back.origin_x, back.origin_y, back.origin_yaw, back.resolution) == \
        (-3.25e-7, 1.0e-5, 0.7, 0.025)
    np.testing.assert_array_equal(back.data, g.data)


def test_trinary_writes_map_saver_pixels(tmp_path):
    g = _grid([[0, 100, -1, 10, 20, 21, 64, 65, 99]])
    write_map_server(g, tmp_path / 't.yaml')
    with Image.open(tmp_path / 't.pgm') as img:
        assert img.mode == 'L'
        pix = np.asarray(img).tolist()
    assert pix == [[254, 0, 205, 254, 254, 205, 205, 0, 0]]
    doc = yaml.safe_load((tmp_path / 't.yaml').read_text())
    assert doc == {'image': 't.pgm', 'mode': 'trinary', 'resolution': 0.05,
                   'origin': [0.0, 0.0, 0.0], 'negate': 0, 'occupied_thresh': 0.65,
                   'free_thresh': 0.196}
    assert read_map_server(tmp_path / 't.yaml').data.tolist() == \
        [[0, 100, -1, 0, 0, -1, -1, 100, 100]]


@pytest.mark.parametrize('mode', ['scale', 'raw'])
def test_scale_and_raw_keep_every_value(tmp_path, mode):
    values = np.arange(-1, 101, dtype=np.int8).reshape(6, 17)
    path = write_map_server(_grid(values, origin_x=2.0), tmp_path / f'{mode}.yaml', mode=mode)
    assert yaml.safe_load(path.read_text())['mode'] == mode
    np.testing.assert_array_equal(read_map_server(path).data, values)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 12), st.integers(1, 12), st.integers(0, 2 ** 32 - 1),
       st.floats(0.01, 1.0), st.floats(-100, 100), st.floats(-100, 100),
       st.floats(-3.14, 3.14))
def test_trinary_round_trip_property(tmp_path_factory, h, w, seed, res, ox, oy, yaw):
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([-1, 0, 100], dtype=np.int8), size=(h, w))
    g = _grid(data, res=res, origin_x=ox, origin_y=oy, origin_yaw=yaw)
    back = read_map_server(write_map_server(g, tmp_path_factory.mktemp('p') / 'p.yaml'))
    np.testing.assert_array_equal(back.data, data)
    assert (back.resolution, back.origin_x, back.origin_y, back.origin_yaw) == \
        (g.resolution, g.origin_x, g.origin_y, g.origin_yaw)


def test_write_rejects_bad_arguments(tmp_path):
    g = _grid([[0]])
    with pytest.raises(MapFileError, match="'mode'"):
        write_map_server(g, tmp_path / 'x.yaml', mode='fancy')
    with pytest.raises(MapFileError, match="'image_format'"):
        write_map_server(g, tmp_path / 'x.yaml', mode='scale', image_format='pgm')
    with pytest.raises(MapFileError, match="'free_thresh'"):
        write_map_server(g, tmp_path / 'x.yaml', free_thresh=0.7)


# -- errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize('keys, key', [
    ({'image': None}, 'image'),
    ({'resolution': None}, 'resolution'),
    ({'origin': None}, 'origin'),
    ({'negate': None}, 'negate'),
    ({'occupied_thresh': None}, 'occupied_thresh'),
    ({'free_thresh': None}, 'free_thresh'),
    ({'image': ''}, 'image'),
    ({'image': 'missing.pgm'}, 'image'),
    ({'resolution': 0}, 'resolution'),
    ({'resolution': -0.1}, 'resolution'),
    ({'resolution': 'fine'}, 'resolution'),
    ({'origin': [0.0, 0.0]}, 'origin'),
    ({'origin': [0.0, 0.0, 0.0, 0.0]}, 'origin'),
    ({'origin': [0.0, 'a', 0.0]}, 'origin'),
    ({'occupied_thresh': 1.5}, 'occupied_thresh'),
    ({'free_thresh': -0.1}, 'free_thresh'),
    ({'free_thresh': 0.65}, 'free_thresh'),
    ({'free_thresh': 0.7}, 'free_thresh'),
    ({'negate': 2}, 'negate'),
    ({'mode': 'fuzzy'}, 'mode'),
    ({'mode': 'Trinary'}, 'mode'),
])
def test_errors_name_the_key(map_3x2, keys, key):
    with pytest.raises(MapFileError) as err:
        read_map_server(map_3x2(**keys))
    assert err.value.key == key
    assert repr(key) in str(err.value)
    assert isinstance(err.value, ValueError)


def test_unreadable_image_is_a_map_file_error(tmp_path):
    (tmp_path / 'm.pgm').write_bytes(b'not an image')
    with pytest.raises(MapFileError, match="'image'"):
        read_map_server(_write_yaml(tmp_path / 'm.yaml'))


def test_yaml_that_is_not_a_mapping(tmp_path):
    (tmp_path / 'l.yaml').write_text('- 1\n- 2\n')
    with pytest.raises(MapFileError):
        read_map_server(tmp_path / 'l.yaml')
