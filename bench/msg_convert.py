"""numpy <-> ROS 2 message conversion times of the contract (`cps_msgs_py`).

A 1 M-point x, y, z, intensity float32 cloud (16 MB) each way: `create_cloud` from an
(N, 4) float32 array, `read_points` (zero-copy view), `xyz` (a new (N, 3) float64 array, and
float32 with dtype=None), plus rclpy serialise / deserialise of the same message; an 800x600
OccupancyGrid each way (`grid.to_msg` / `grid.from_msg`). Also the bare `msg.data = ...`
assignment options for the cloud bytes. Median of `--repeat` runs, ms. Usage:

    bench/msg_convert.py [--points N] [--repeat R] [--seed S]

Prints one line per operation and, last, one JSON object. Timings on a shared, loaded
2-core machine are pessimistic.
"""
from __future__ import annotations

import argparse
import array
import json
import time

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2

from cps_msgs_py import cloud, grid


def median_ms(fn, repeat: int) -> tuple[float, object]:
    out = fn()                                           # warm-up (and the result)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--points', type=int, default=1_000_000)
    ap.add_argument('--repeat', type=int, default=15)
    ap.add_argument('--seed', type=int, default=1)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    n, r = args.points, args.repeat

    pts = rng.normal(0, 20, size=(n, 4)).astype(np.float32)
    fields = ['x', 'y', 'z', 'intensity']
    res = {}
    res['create_cloud_ms'], msg = median_ms(
        lambda: cloud.create_cloud(pts, 'parent/laser', 0, fields), r)
    res['read_points_ms'], view = median_ms(lambda: cloud.read_points(msg), r)
    res['xyz_float64_ms'], xyz64 = median_ms(lambda: cloud.xyz(msg), r)
    res['xyz_float32_ms'], xyz32 = median_ms(lambda: cloud.xyz(msg, dtype=None), r)
    res['serialize_ms'], wire = median_ms(lambda: serialize_message(msg), r)
    res['deserialize_ms'], back = median_ms(lambda: deserialize_message(wire, PointCloud2), r)
    assert np.array_equal(xyz64, pts[:, :3]) and np.array_equal(xyz32, pts[:, :3])
    assert np.array_equal(cloud.read_points(back)['intensity'], pts[:, 3])
    assert view.base is not None

    # the ways to fill PointCloud2.data from a contiguous float32 array
    def set_bytes():
        PointCloud2().data = pts.tobytes()

    def set_array_from_bytes():
        PointCloud2().data = array.array('B', pts.tobytes())

    def set_array_frombytes():
        a = array.array('B')
        a.frombytes(pts.reshape(-1).view(np.uint8))
        PointCloud2().data = a

    def set_array_checked():                 # check_fields=True keeps the array.array as is
        a = array.array('B')
        a.frombytes(pts.reshape(-1).view(np.uint8))
        PointCloud2(check_fields=True).data = a

    # interleaved, so that the allocator's state favours none of them
    setters = {'data_bytes_ms': set_bytes, 'data_array_from_tobytes_ms': set_array_from_bytes,
               'data_array_frombytes_ms': set_array_frombytes,
               'data_array_check_fields_ms': set_array_checked}
    times = {k: [] for k in setters}
    for _ in range(r):
        for k, fn in setters.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    res.update({k: 1e3 * float(np.median(v)) for k, v in times.items()})

    data = rng.choice(np.array([-1, 0, 100], np.int8), size=(600, 800))
    g = grid.GridMap(data, 0.1, -40.0, -30.0)
    res['grid_to_msg_ms'], gmsg = median_ms(lambda: grid.to_msg(g), r)
    res['grid_from_msg_ms'], g2 = median_ms(lambda: grid.from_msg(gmsg), r)
    assert np.array_equal(g2.data, data)

    for k, v in res.items():
        print(f'{k:32s} {v:9.3f}')
    res = {k: round(v, 3) for k, v in res.items()}
    res.update(points=n, cloud_bytes=len(msg.data), repeat=r)
    print(json.dumps(res))
    return res


if __name__ == '__main__':
    main()
