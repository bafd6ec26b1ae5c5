"""recorder_node: record topics to a rosbag2 (MCAP by default, sqlite3 on request) through ``rosbags``.

Serialized CDR is passed through untouched (raw subscriptions). Each topic is subscribed as soon as
it appears in the graph, with a QoS compatible with all its publishers (like ``ros2 bag record``),
and their offered QoS profiles are written to the bag. The project's own topics (nac_ros/bags/topics.py)
have fixed types and QoS, so they are subscribed at start-up, before any publisher appears. Messages are
stamped with the node clock at receipt — sim time, since this node defaults to ``use_sim_time:=true``
(messages that arrive before the first ``/clock`` are stamped 0). Each publisher that connects logs
``publisher matched on TOPIC (N now)``: from then on its messages reach the bag (nac-loop drive --record
starts the drive once each of the sim's topics has one).

Usage: recorder_node --ros-args -p output:=bags/NAME [-p storage:=sqlite3] [-p topics:="[a, b]"]

Parameters (read at start-up; set_parameters on a running node refuses them):
  output (string, required)   bag folder to create; an existing path is refused, never overwritten
  storage (string, "mcap")    "mcap" or "sqlite3"
  topics (string[])           topics to record; default: everything training needs (nac_ros/bags/topics.py)
  discovery_period (double, 0.5)  seconds between graph scans for the topics not yet subscribed

Ctrl-C or SIGTERM closes the bag, which then reads back with any rosbag2 reader. The writer is
nac_ros/bags/crashsafe.py's: what was received is on disk within about a second (MCAP chunks with
CRCs, or sqlite3 commits), so a SIGKILL or a power-less stop loses at most the last second; such a
bag lacks metadata.yaml until ``nac-bag reindex BAG`` repairs it (which refuses while this node still
records it). When the disk fills, by this node or any other process (or the file-size limit is
reached), recording stops with one line, the bag is closed in the room reserved for closing it and
stays readable with the messages it holds (the line counts those), and the node exits with status 1.
An output that exists (or appears while starting: two recorders on one path), a read-only folder or
a file where a folder should be is one line and exit status 2. The recording itself is
:class:`BagRecorder`, which cockpit_node uses too (same topics, QoS metadata and closing).
"""
from __future__ import annotations

import importlib
import os
import threading
from collections.abc import Callable
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rosbags.rosbag2 import StoragePlugin, WriterError
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import topics
from nac_ros.bags.crashsafe import CHUNK_SECONDS, CrashSafeWriter, DiskFullError
from nac_ros.bags.writer import spec_qos
from nac_ros.nodes.common import NodeConfigError, reject_fixed_parameters, run_node
from nac_ros.nodes.qos import profile, subscription_profile, to_rosbag_qos

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
DEFAULT_TOPICS = tuple(spec.name for spec in topics.TRAINING_TOPICS)
MATCHED_LINE = "publisher matched on"  # logged with the topic each time a publisher connects


class RecorderError(ValueError):
    """A recording that cannot start (bad storage, existing output, unwritable folder); names the path."""


def _message_class(msgtype: str):
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class BagRecorder:
    """Records ``topic_names`` seen by ``node`` into a new bag at ``path`` until :meth:`close`.

    Subscriptions, the discovery timer and the writer belong to this object, so a node can start
    and stop several recordings (cockpit_node) or one for its lifetime (recorder_node). Writes and
    close are serialised by a lock: a close from another thread never cuts a message in half, and
    the bag is closed (readable) whenever close() returns.
    """

    def __init__(self, node: Node, path: str | Path, storage: str = "mcap",
                 topic_names=DEFAULT_TOPICS, discovery_period: float = 0.5,
                 on_failure: Callable[[str], None] | None = None) -> None:
        self.node = node
        self.path = Path(path)
        self.storage = storage
        if storage not in STORAGES:
            raise RecorderError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        if not topic_names:
            raise RecorderError("no topics to record")
        _check_output(self.path)
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        try:
            self.writer = CrashSafeWriter(self.path, version=9, storage_plugin=STORAGES[storage])
            self.writer.open()
        except FileExistsError as exc:  # another recorder created it between the check and here
            raise RecorderError(f"output {self.path} already exists; refusing to overwrite it") from exc
        except WriterError as exc:
            raise RecorderError(f"output {self.path} already exists; refusing to overwrite it"
                                if "exists already" in str(exc) else f"cannot create bag {self.path}: {exc}") from exc
        except OSError as exc:
            raise RecorderError(f"cannot create bag {self.path}: {exc.strerror or exc}") from exc
        self.on_failure = on_failure
        self.failure: str | None = None  # why recording stopped early (a full disk), once it has
        self.wanted = {node.resolve_topic_name(name): name for name in topic_names}
        self._resolved = {name: resolved for resolved, name in self.wanted.items()}  # count() makes no rcl call
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self._subscriptions = []
        self._lock = threading.Lock()
        self._closed = False
        # Graph scans run on the steady clock: with use_sim_time a timer would wait for /clock.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = node.create_timer(discovery_period, self._discover, clock=steady)
        # A quiet topic's last messages reach the disk within CHUNK_SECONDS too, not only at the next write.
        self._flush_timer = node.create_timer(CHUNK_SECONDS, self._flush, clock=steady)
        self._discover()

    @property
    def closed(self) -> bool:
        return self._closed

    def count(self, topic: str) -> int:
        """Messages written so far on ``topic`` (a name as given to the constructor, or resolved);
        safe to call from any thread."""
        return self.counts.get(self._resolved.get(topic, topic), 0)

    def _known_spec(self, topic: str) -> topics.TopicSpec | None:
        for spec in topics.ALL_TOPICS:
            if self.node.resolve_topic_name(spec.name) == topic:
                return spec
        return None

    def _discover(self) -> None:
        if self._closed:
            return
        graph = None
        for topic in sorted(set(self.wanted) - set(self.connections)):
            spec = self._known_spec(topic)
            if spec is not None:
                # One of ours: type and QoS are fixed (nac_ros/bags/topics.py), so subscribe at once and
                # miss nothing a publisher sends after it matches.
                msgtype, offered, bag_qos = spec.msgtype, [profile(spec)], [spec_qos(spec)]
            else:
                graph = dict(self.node.get_topic_names_and_types()) if graph is None else graph
                publishers = self.node.get_publishers_info_by_topic(topic) if topic in graph else []
                if not publishers:
                    continue
                msgtype, offered = graph[topic][0], [info.qos_profile for info in publishers]
                bag_qos = [to_rosbag_qos(q) for q in offered]
            try:
                msg_class = _message_class(msgtype)
                with self._lock:
                    connection = self.writer.add_connection(topic, msgtype, typestore=self.typestore,
                                                            offered_qos_profiles=bag_qos)
            except (ImportError, AttributeError, KeyError, WriterError) as exc:
                self.node.get_logger().error(f"cannot record {topic} ({msgtype}): {exc}")
                self.connections[topic] = None
                continue
            self.connections[topic] = connection
            self.counts[topic] = 0
            qos = subscription_profile(offered, depth=max(100, max(q.depth for q in offered)))
            self._subscriptions.append(self.node.create_subscription(
                msg_class, topic, lambda data, c=connection, t=topic: self._write(c, t, data), qos, raw=True,
                event_callbacks=SubscriptionEventCallbacks(matched=lambda info, t=topic: self._matched(t, info))))
            self.node.get_logger().info(f"subscribed {topic} [{msgtype}]")

    def _matched(self, topic: str, info) -> None:
        # A publisher that matches is one whose messages reach the bag from now on (volatile topics send
        # nothing earlier): nac-loop waits for this line before the drive starts.
        if info.current_count_change > 0:
            self.node.get_logger().info(f"{MATCHED_LINE} {topic} ({info.current_count} now)")

    def _write(self, connection, topic: str, data: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            try:
                self.writer.write(connection, self.node.get_clock().now().nanoseconds, data)
            except OSError as exc:
                self._stop_on_error(exc, in_flight=1)
                return
            self.counts[topic] += 1
        if self.counts[topic] == 1:
            self.node.get_logger().info(f"first message on {topic}")

    def _flush(self) -> None:
        with self._lock:
            if self._closed:
                return
            try:
                self.writer.flush()
            except OSError as exc:
                self._stop_on_error(exc, in_flight=0)

    def _stop_on_error(self, exc: OSError, in_flight: int) -> None:
        """A full disk (or any write error): close the bag in the room kept free, say so once, and tell
        the owner (recorder_node exits; cockpit_node stays up). Called with the lock held."""
        reason = exc.strerror if isinstance(exc, DiskFullError) else f"cannot write {self.path}: {exc.strerror or exc}"
        received = sum(self.counts.values()) + in_flight  # and the message being written, if any
        try:
            self._close_writer()
            kept = sum(self.kept().values())
            outcome = (f"closed {self.path}, readable, with the {kept} messages written before "
                       f"(the last {received - kept} received did not fit)")
        except OSError as close_exc:
            outcome = (f"{self.path} could not be closed ({close_exc.strerror or close_exc}): free some space "
                       f"and run `nac-bag reindex {self.path}`")
        self.failure = f"stopped recording: {reason}; {outcome}"
        self.node.get_logger().error(self.failure)
        if self.on_failure is not None:
            self.on_failure(self.failure)

    def _close_writer(self) -> None:
        self._closed = True
        self.node.destroy_timer(self._timer)
        self.node.destroy_timer(self._flush_timer)
        for sub in self._subscriptions:
            self.node.destroy_subscription(sub)
        self._subscriptions = []
        self.writer.close()

    def close(self) -> str:
        """Stop recording and close the bag; returns a one-line summary (the same text every call)."""
        with self._lock:
            if not self._closed:
                try:
                    self._close_writer()
                except OSError as exc:  # the disk filled while closing: what reached it is repairable
                    self.failure = (f"{self.path} could not be closed ({exc.strerror or exc}): free some space "
                                    f"and run `nac-bag reindex {self.path}`")
                    self.node.get_logger().error(self.failure)
        if self.failure is not None:
            return self.failure
        kept = self.kept()
        summary = ", ".join(f"{t}: {n}" for t, n in sorted(kept.items())) or "no messages"
        lost = sum(self.counts.values()) - sum(kept.values())
        missing = sorted(set(self.wanted) - set(self.connections))
        return (f"closed {self.path} ({summary})"
                + (f"; {lost} messages received did not reach the disk" if lost else "")
                + (f"; never seen: {missing}" if missing else ""))

    def kept(self) -> dict[str, int]:
        """Messages per topic that the bag holds: the writer's count of what reached the disk (after a
        failed chunk or transaction, fewer than were received)."""
        return {t: self.writer.counts.get(c.id, 0) for t, c in self.connections.items() if c is not None}


def _check_output(path: Path) -> None:
    """One clear reason why a bag cannot be created at ``path`` (RecorderError), before touching it."""
    if path.exists() or path.is_symlink():
        raise RecorderError(f"output {path} already exists; refusing to overwrite it")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent  # the first existing ancestor: the bag's missing parents are created
    if not parent.is_dir():
        raise RecorderError(f"cannot create bag {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RecorderError(f"cannot create bag {path}: folder {parent} is not writable")


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder_node")
        self.declare_parameter("output", "")
        self.declare_parameter("storage", "mcap")
        self.declare_parameter("topics", list(DEFAULT_TOPICS))
        self.declare_parameter("discovery_period", 0.5)
        reject_fixed_parameters(self, ("output", "storage", "topics", "discovery_period"))

        output = self.get_parameter("output").value
        storage = self.get_parameter("storage").value
        wanted = list(self.get_parameter("topics").get_parameter_value().string_array_value)
        if not output:
            raise NodeConfigError("recorder_node: parameter 'output' is required (the bag folder to create)")
        if storage not in STORAGES:
            raise NodeConfigError(f"recorder_node: parameter 'storage' must be one of {sorted(STORAGES)}, got {storage!r}")
        if not wanted:
            raise NodeConfigError("recorder_node: parameter 'topics' is empty")
        try:
            self.recorder = BagRecorder(self, output, storage, wanted, float(self.get_parameter("discovery_period").value),
                                        on_failure=self._on_failure)
        except RecorderError as exc:
            raise NodeConfigError(f"recorder_node: {exc}") from exc
        self.path = self.recorder.path
        self.get_logger().info(
            f"recording {sorted(self.recorder.wanted)} to {self.path} ({storage}, "
            f"use_sim_time={self.get_parameter('use_sim_time').value})"
        )

    def _on_failure(self, reason: str) -> None:
        self.exit_status = 1  # run_node returns it once spin ends
        self.context.try_shutdown()

    def close(self) -> None:
        summary = self.recorder.close()
        if self.recorder.failure is None or summary != self.recorder.failure:  # logged once already
            print(f"recorder_node: {summary}", flush=True)


def main(args=None) -> int:
    return run_node(RecorderNode, args, param_defaults={"use_sim_time": "true"}, on_shutdown=lambda n: n.close())


if __name__ == "__main__":
    raise SystemExit(main())
