"""Record topics to an MCAP file (ros2msg/cdr), readable by `rosbags`' AnyReader and by
Foxglove. Messages arrive serialised (raw subscriptions), so nothing is deserialised on the way.
"""
from __future__ import annotations

import threading

from mcap.writer import CompressionType, Writer
from rclpy.qos import QoSProfile


def _msgdef(type_name: str) -> str:
    """The `.msg` text of a type with its dependencies, in the ros2msg schema layout."""
    from rosbags.typesys import get_typestore, Stores

    store = _msgdef.store = getattr(_msgdef, 'store', None) or get_typestore(Stores.ROS2_JAZZY)
    text, _ = store.generate_msgdef(type_name, ros_version=2)
    return text


class McapRecorder:
    """Subscribes (raw) to `topics` on `node` and writes every message to `path`."""

    def __init__(self, node, path, topics: list[tuple[str, str, QoSProfile]]):
        self._file = open(path, 'wb')
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile='ros2', library='cps_planner')
        self._lock = threading.Lock()
        self._channels = {}
        self._subs = []
        self.counts: dict[str, int] = {}
        self._closed = False
        for name, type_name, qos in topics:
            self._add(node, name, type_name, qos)

    def _add(self, node, name: str, type_name: str, qos):
        import importlib

        pkg, _, cls = type_name.split('/')
        msg_cls = getattr(importlib.import_module(f'{pkg}.msg'), cls)
        schema = self._writer.register_schema(name=type_name, encoding='ros2msg',
                                              data=_msgdef(type_name).encode())
        ch = self._writer.register_channel(topic=name, message_encoding='cdr', schema_id=schema)
        self._channels[name] = ch
        self.counts[name] = 0

        def cb(data: bytes, name=name, ch=ch):
            self.write(name, ch, data, node.get_clock().now().nanoseconds)
        self._subs.append(node.create_subscription(msg_cls, name, cb, qos, raw=True))

    def write(self, name, channel, data: bytes, t_ns: int):
        with self._lock:
            if self._closed:
                return
            self._writer.add_message(channel_id=channel, log_time=t_ns, publish_time=t_ns,
                                     data=data, sequence=self.counts[name])
            self.counts[name] += 1

    def close(self):
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()
