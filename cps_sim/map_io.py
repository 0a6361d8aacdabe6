"""nav2 map_server map files (YAML + image): read into a `GridMap`, write back.

Facts of nav2's `map_io` that this module follows (no code taken from it):

- YAML keys: `image` (path; relative paths are relative to the YAML file's folder),
  `resolution` (m/cell), `origin` [x, y, yaw] (pose of the lower-left pixel's corner; m, rad),
  `negate` (0/1 or bool), `occupied_thresh`, `free_thresh` (both required), `mode`
  (optional: `trinary` (default), `scale` or `raw`). Other keys are ignored.
- Each pixel's shade in [0, 1] is the mean of its R, G, B channels divided by the maximum
  value (a gray image counts its gray value three times). In trinary mode an image with an
  alpha channel also averages the alpha (opaque = 1) into the shade.
- Occupancy p = 1 - shade (p = shade with `negate`).
  trinary: p > occupied_thresh -> 100, p < free_thresh -> 0, otherwise -1.
  scale:   a pixel that is not fully opaque -> -1; p > occupied_thresh -> 100,
           p < free_thresh -> 0; otherwise rint(100 (p - free) / (occupied - free)).
  raw:     v = round(255 shade) (negate is ignored); 0 <= v <= 100 -> v, otherwise -1.
- Image row 0 is the top of the map (highest y): grid row j = image row (height - 1 - j).

Writing follows nav2's map_saver: trinary writes an 8-bit PGM with free (value <= free_thresh
in percent) -> 254, occupied (>= occupied_thresh) -> 0, anything else -> 205; scale writes a PNG
with gray (100 - v)/100 and unknown cells transparent; raw writes the cell value as the gray
level (unknown -> 255). The YAML written with the image reads back to the same grid, here and in
map_server. Thresholds written: trinary/raw 0.65 / 0.196 (ROS map_saver's values); scale
1.0 / 0.0 so every value 0..100 survives the round trip (override with the arguments).

Errors are `MapFileError` (a ValueError) naming the key and its value. No rclpy.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image
import yaml

from cps_msgs_py.grid import GridMap

MODES = ('trinary', 'scale', 'raw')
REQUIRED_KEYS = ('image', 'resolution', 'origin', 'negate', 'occupied_thresh', 'free_thresh')
SAVER_OCCUPIED_THRESH = 0.65
SAVER_FREE_THRESH = 0.196
TRINARY_FREE_PIXEL = 254
TRINARY_OCCUPIED_PIXEL = 0
TRINARY_UNKNOWN_PIXEL = 205


class MapFileError(ValueError):
    """A map_server YAML or image is malformed; the message names the key and its value."""

    def __init__(self, key: str, value, reason: str, path=None):
        self.key = key
        self.value = value
        self.path = None if path is None else str(path)
        where = f'{self.path}: ' if self.path else ''
        super().__init__(f'{where}invalid map key {key!r} = {value!r}: {reason}')


# -- reading --------------------------------------------------------------------------------
def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_map_yaml(yaml_path) -> dict:
    """Parse and validate a map_server YAML. Returns a dict with `image_path` (absolute Path),
    `resolution`, `origin` (3 floats), `negate` (bool), `occupied_thresh`, `free_thresh`,
    `mode`, and `extra` (the other keys, untouched)."""
    path = Path(yaml_path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise MapFileError('yaml_path', str(path), f'cannot read: {exc}') from exc
    except yaml.YAMLError as exc:
        raise MapFileError('yaml_path', str(path), f'not valid YAML: {exc}') from exc
    return parse_map_yaml(doc, path)


def parse_map_yaml(doc, yaml_path) -> dict:
    """Validate an already parsed map_server YAML document (see `read_map_yaml`)."""
    path = Path(yaml_path)
    if not isinstance(doc, dict):
        raise MapFileError('yaml', type(doc).__name__, 'top level must be a mapping', path)
    for key in REQUIRED_KEYS:
        if key not in doc:
            raise MapFileError(key, None, 'required key is missing', path)
    image = doc['image']
    if not isinstance(image, str) or not image.strip():
        raise MapFileError('image', image, 'must be a non-empty file name', path)
    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    res = doc['resolution']
    if not _is_number(res) or res <= 0:
        raise MapFileError('resolution', res, 'must be a finite number > 0 (m/cell)', path)
    origin = doc['origin']
    if (not isinstance(origin, (list, tuple)) or len(origin) != 3
            or not all(_is_number(v) for v in origin)):
        raise MapFileError('origin', origin, 'must be 3 finite numbers [x, y, yaw]', path)
    negate = doc['negate']
    if isinstance(negate, bool):
        negate = bool(negate)
    elif isinstance(negate, int) and negate in (0, 1):
        negate = bool(negate)
    else:
        raise MapFileError('negate', negate, 'must be 0, 1, true or false', path)
    thr = {}
    for key in ('occupied_thresh', 'free_thresh'):
        v = doc[key]
        if not _is_number(v) or not 0.0 <= v <= 1.0:
            raise MapFileError(key, v, 'must be a number in [0, 1]', path)
        thr[key] = float(v)
    if thr['free_thresh'] >= thr['occupied_thresh']:
        raise MapFileError('free_thresh', thr['free_thresh'],
                           f'must be < occupied_thresh = {thr["occupied_thresh"]}', path)
    mode = doc.get('mode', 'trinary')
    if mode is None:
        mode = 'trinary'
    if mode not in MODES:
        raise MapFileError('mode', mode, f'must be one of {MODES}', path)
    extra = {k: v for k, v in doc.items() if k not in REQUIRED_KEYS and k != 'mode'}
    return {'image_path': image_path, 'resolution': float(res),
            'origin': tuple(float(v) for v in origin), 'negate': negate,
            'occupied_thresh': thr['occupied_thresh'], 'free_thresh': thr['free_thresh'],
            'mode': mode, 'extra': extra}


def _image_channels(img: Image.Image, path):
    """Gray shade source: (rgb_mean in [0, 1] (h, w), alpha in [0, 1] (h, w) or None)."""
    mode = img.mode
    if mode == '1':
        img = img.convert('L')
    elif mode in ('P', 'PA'):
        has_alpha = mode == 'PA' or 'transparency' in img.info
        img = img.convert('RGBA' if has_alpha else 'RGB')
    elif mode in ('La',):
        img = img.convert('LA')
    elif mode in ('RGBa',):
        img = img.convert('RGBA')
    elif mode in ('CMYK', 'YCbCr', 'LAB', 'HSV'):
        img = img.convert('RGB')
    mode = img.mode
    a = np.asarray(img)
    if mode == 'L':
        return a.astype(np.float64) / 255.0, None
    if mode == 'LA':
        return a[..., 0].astype(np.float64) / 255.0, a[..., 1].astype(np.float64) / 255.0
    if mode == 'RGB':
        return a.astype(np.float64).sum(axis=2) / (3 * 255.0), None
    if mode == 'RGBA':
        return (a[..., :3].astype(np.float64).sum(axis=2) / (3 * 255.0),
                a[..., 3].astype(np.float64) / 255.0)
    if mode.startswith('I;16') or mode == 'I':
        return np.clip(a.astype(np.float64) / 65535.0, 0.0, 1.0), None
    raise MapFileError('image', str(path), f'unsupported image mode {mode!r}')


def load_image_occupancy(image_path, mode: str = 'trinary', negate: bool = False,
                         occupied_thresh: float = 0.65, free_thresh: float = 0.25) -> np.ndarray:
    """Cell values int8 (height, width) of a map image, already flipped so row 0 is the bottom
    (lowest y), with map_server's semantics for `mode`, `negate` and the thresholds."""
    path = Path(image_path)
    if not path.is_file():
        raise MapFileError('image', str(path), 'image file not found')
    try:
        with Image.open(path) as img:
            img.load()
            gray, alpha = _image_channels(img, path)
    except MapFileError:
        raise
    except (OSError, SyntaxError, ValueError) as exc:
        raise MapFileError('image', str(path), f'cannot read image: {exc}') from exc
    if mode == 'trinary' and alpha is not None:
        shade = (3.0 * gray + alpha) / 4.0
    else:
        shade = gray
    occ = shade if negate else 1.0 - shade
    if mode == 'trinary':
        out = np.full(shade.shape, -1, dtype=np.int8)
        out[occ > occupied_thresh] = 100
        out[occ < free_thresh] = 0
    elif mode == 'scale':
        mid = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        out = np.clip(mid, 0, 100).astype(np.int8)
        out[occ > occupied_thresh] = 100
        out[occ < free_thresh] = 0
        if alpha is not None:
            out[alpha < 1.0] = -1
    elif mode == 'raw':
        v = np.round(shade * 255.0)
        out = np.where((v >= 0) & (v <= 100), v, -1).astype(np.int8)
    else:
        raise MapFileError('mode', mode, f'must be one of {MODES}')
    return np.ascontiguousarray(out[::-1])


def read_map_server(yaml_path) -> GridMap:
    """Load a nav2 map_server map (YAML + image) as a `GridMap` in frame `map`.

    `origin` [x, y, yaw] becomes origin_x, origin_y, origin_yaw; `meta` holds the YAML's mode,
    negate, thresholds, image path and any extra keys (`meta['extra']`).
    """
    params = read_map_yaml(yaml_path)
    data = load_image_occupancy(params['image_path'], params['mode'], params['negate'],
                                params['occupied_thresh'], params['free_thresh'])
    ox, oy, oyaw = params['origin']
    grid = GridMap(data=data, resolution=params['resolution'], origin_x=ox, origin_y=oy,
                   origin_yaw=oyaw, frame_id='map')
    grid.meta.update({'source': str(Path(yaml_path)), 'image_path': str(params['image_path']),
                      'mode': params['mode'], 'negate': params['negate'],
                      'occupied_thresh': params['occupied_thresh'],
                      'free_thresh': params['free_thresh'], 'extra': params['extra']})
    return grid


# -- writing --------------------------------------------------------------------------------
def encode_image(data: np.ndarray, mode: str = 'trinary',
                 occupied_thresh: float = SAVER_OCCUPIED_THRESH,
                 free_thresh: float = SAVER_FREE_THRESH) -> Image.Image:
    """Pixels of a grid (int8 (h, w), row 0 = bottom) as map_saver writes them; the returned
    image has row 0 at the top. Trinary/raw: mode 'L'; scale: mode 'LA'."""
    d = np.asarray(data)[::-1].astype(np.int16)
    unknown = (d < 0) | (d > 100)
    if mode == 'trinary':
        free_int = int(np.rint(free_thresh * 100.0))
        occ_int = int(np.rint(occupied_thresh * 100.0))
        px = np.full(d.shape, TRINARY_UNKNOWN_PIXEL, dtype=np.uint8)
        px[~unknown & (d <= free_int)] = TRINARY_FREE_PIXEL
        px[~unknown & (d >= occ_int)] = TRINARY_OCCUPIED_PIXEL
        return Image.fromarray(px, mode='L')
    if mode == 'scale':
        gray = np.rint((100.0 - np.clip(d, 0, 100)) / 100.0 * 255.0).astype(np.uint8)
        gray[unknown] = 128
        alpha = np.where(unknown, 0, 255).astype(np.uint8)
        return Image.fromarray(np.stack([gray, alpha], axis=2), mode='LA')
    if mode == 'raw':
        px = np.where(unknown, 255, d).astype(np.uint8)
        return Image.fromarray(px, mode='L')
    raise MapFileError('mode', mode, f'must be one of {MODES}')


def _fmt(v: float) -> str:
    """Shortest text that YAML 1.1 (PyYAML, yaml-cpp) reads back as the same float."""
    text = repr(float(v))
    if 'e' in text and '.' not in text.split('e')[0]:
        mantissa, exponent = text.split('e')
        text = f'{mantissa}.0e{exponent}'
    return text


def write_map_server(grid: GridMap, yaml_path, mode: str = 'trinary',
                     occupied_thresh: float | None = None, free_thresh: float | None = None,
                     image_format: str | None = None) -> Path:
    """Write `grid` as `<yaml stem>.<pgm|png>` plus the YAML at `yaml_path`; returns the YAML
    path. `image_format` defaults to pgm (trinary, raw) or png (scale: needs alpha for unknown
    cells). Thresholds default to 0.65 / 0.196 (trinary, raw) and 1.0 / 0.0 (scale)."""
    if mode not in MODES:
        raise MapFileError('mode', mode, f'must be one of {MODES}')
    grid.validate()
    if occupied_thresh is None:
        occupied_thresh = 1.0 if mode == 'scale' else SAVER_OCCUPIED_THRESH
    if free_thresh is None:
        free_thresh = 0.0 if mode == 'scale' else SAVER_FREE_THRESH
    for key, v in (('occupied_thresh', occupied_thresh), ('free_thresh', free_thresh)):
        if not _is_number(v) or not 0.0 <= v <= 1.0:
            raise MapFileError(key, v, 'must be a number in [0, 1]')
    if free_thresh >= occupied_thresh:
        raise MapFileError('free_thresh', free_thresh,
                           f'must be < occupied_thresh = {occupied_thresh}')
    fmt = (image_format or ('png' if mode == 'scale' else 'pgm')).lower().lstrip('.')
    if fmt not in ('pgm', 'png', 'bmp'):
        raise MapFileError('image_format', image_format, "must be 'pgm', 'png' or 'bmp'")
    if mode == 'scale' and fmt != 'png':
        raise MapFileError('image_format', image_format,
                           'scale mode needs an alpha channel for unknown cells: use png')
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_suffix('.' + fmt)
    img = encode_image(grid.data, mode, occupied_thresh, free_thresh)
    img.save(image_path, format={'pgm': 'PPM', 'png': 'PNG', 'bmp': 'BMP'}[fmt])
    text = (f'image: {image_path.name}\n'
            f'mode: {mode}\n'
            f'resolution: {_fmt(grid.resolution)}\n'
            f'origin: [{_fmt(grid.origin_x)}, {_fmt(grid.origin_y)}, '
            f'{_fmt(grid.origin_yaw)}]\n'
            f'negate: 0\n'
            f'occupied_thresh: {_fmt(occupied_thresh)}\n'
            f'free_thresh: {_fmt(free_thresh)}\n')
    yaml_path.write_text(text)
    return yaml_path
