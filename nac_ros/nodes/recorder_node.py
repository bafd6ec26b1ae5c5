"""recorder_node: record topics to a rosbag2 (MCAP by default, sqlite3 on request) through ``rosbags``.

Serialized CDR is passed through untouched (raw subscriptions). Each topic is subscribed as soon as
it appears in the graph, with a QoS compatible with all its publishers (like ``ros2 bag record``),
and their offered QoS profiles are written to the bag. The project's own topics (nac_ros/bags/topics.py)
have fixed types and QoS, so they are subscribed at start-up, before any publisher appears. Messages are stamped with the node clock at
receipt — sim time, since this node defaults to ``use_sim_time:=true`` (messages that arrive before
the first ``/clock`` are stamped 0).

Parameters:
  output (string, required)   bag folder to create; an existing path is refused, never overwritten
  storage (string, "mcap")    "mcap" or "sqlite3"
  topics (string[])           topics to record; default: everything training needs (nac_ros/bags/topics.py)
  discovery_period (double, 0.5)  seconds between graph scans for the topics not yet subscribed

Ctrl-C or SIGTERM closes the bag, which then reads back with any rosbag2 reader.
"""
from __future__ import annotations

import importlib
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import topics
from nac_ros.bags.writer import spec_qos
from nac_ros.nodes.common import NodeConfigError, run_node
from nac_ros.nodes.qos import profile, subscription_profile, to_rosbag_qos

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


def _message_class(msgtype: str):
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder_node")
        self.declare_parameter("output", "")
        self.declare_parameter("storage", "mcap")
        self.declare_parameter("topics", [spec.name for spec in topics.TRAINING_TOPICS])
        self.declare_parameter("discovery_period", 0.5)

        output = self.get_parameter("output").value
        storage = self.get_parameter("storage").value
        wanted = list(self.get_parameter("topics").get_parameter_value().string_array_value)
        if not output:
            raise NodeConfigError("recorder_node: parameter 'output' is required (the bag folder to create)")
        if storage not in STORAGES:
            raise NodeConfigError(f"recorder_node: parameter 'storage' must be one of {sorted(STORAGES)}, got {storage!r}")
        if not wanted:
            raise NodeConfigError("recorder_node: parameter 'topics' is empty")
        self.path = Path(output)
        if self.path.exists():
            raise NodeConfigError(f"recorder_node: output {self.path} already exists; refusing to overwrite it")

        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        try:
            self.writer.open()
        except WriterError as exc:
            raise NodeConfigError(f"recorder_node: cannot create bag {self.path}: {exc}") from exc
        self.wanted = {self.resolve_topic_name(name): name for name in wanted}
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self._raw_subscriptions = []
        self._closed = False
        # Graph scans run on the steady clock: with use_sim_time a timer would wait for /clock.
        self.create_timer(
            float(self.get_parameter("discovery_period").value),
            self._discover,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self._discover()
        self.get_logger().info(
            f"recording {sorted(self.wanted)} to {self.path} ({storage}, use_sim_time={self.get_parameter('use_sim_time').value})"
        )

    def _known_spec(self, topic: str) -> topics.TopicSpec | None:
        for spec in topics.ALL_TOPICS:
            if self.resolve_topic_name(spec.name) == topic:
                return spec
        return None

    def _discover(self) -> None:
        graph = None
        for topic in sorted(set(self.wanted) - set(self.connections)):
            spec = self._known_spec(topic)
            if spec is not None:
                # One of ours: type and QoS are fixed (nac_ros/bags/topics.py), so subscribe at once and
                # miss nothing a publisher sends after it matches.
                msgtype, offered, bag_qos = spec.msgtype, [profile(spec)], [spec_qos(spec)]
            else:
                graph = dict(self.get_topic_names_and_types()) if graph is None else graph
                publishers = self.get_publishers_info_by_topic(topic) if topic in graph else []
                if not publishers:
                    continue
                msgtype, offered = graph[topic][0], [info.qos_profile for info in publishers]
                bag_qos = [to_rosbag_qos(q) for q in offered]
            try:
                msg_class = _message_class(msgtype)
                connection = self.writer.add_connection(
                    topic,
                    msgtype,
                    typestore=self.typestore,
                    offered_qos_profiles=bag_qos,
                )
            except (ImportError, AttributeError, KeyError, WriterError) as exc:
                self.get_logger().error(f"cannot record {topic} ({msgtype}): {exc}")
                self.connections[topic] = None
                continue
            self.connections[topic] = connection
            self.counts[topic] = 0
            qos = subscription_profile(offered, depth=max(100, max(q.depth for q in offered)))
            self._raw_subscriptions.append(
                self.create_subscription(
                    msg_class, topic, lambda data, c=connection, t=topic: self._write(c, t, data), qos, raw=True
                )
            )
            self.get_logger().info(f"subscribed {topic} [{msgtype}]")

    def _write(self, connection, topic: str, data: bytes) -> None:
        if self._closed:
            return
        self.writer.write(connection, self.get_clock().now().nanoseconds, data)
        self.counts[topic] += 1
        if self.counts[topic] == 1:
            self.get_logger().info(f"first message on {topic}")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.writer.close()
        summary = ", ".join(f"{t}: {n}" for t, n in sorted(self.counts.items())) or "no messages"
        missing = sorted(set(self.wanted) - set(self.connections))
        print(f"recorder_node: closed {self.path} ({summary})" + (f"; never seen: {missing}" if missing else ""), flush=True)


def main(args=None) -> int:
    return run_node(RecorderNode, args, param_defaults={"use_sim_time": "true"}, on_shutdown=lambda n: n.close())


if __name__ == "__main__":
    raise SystemExit(main())
