"""Write demonstration bags in-process (no DDS), in exactly the schema recorder_node records.

Same topics, types and QoS (nac_ros/bags/topics.py), same message contents (nac_ros/bags/schema.py), and the
timestamps the recorder would give them when it listens to the lock-step sim: each message is
stamped with the sim time at which it is published — observation and commands at t, the step's
reward and ``episode/step`` at t + 0.2 s, the latched track description at 0.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import schema, topics
from nac_ros.bags.crashsafe import CrashSafeWriter

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_ZERO = QosTime(0, 0)


def spec_qos(spec: topics.TopicSpec) -> Qos:
    """The QoS our publishers offer on ``spec``, as rosbag2 metadata."""
    best_effort = spec.qos == "sensor_data"
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=spec.depth,
        reliability=QosReliability.BEST_EFFORT if best_effort else QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if spec.qos == "latched" else QosDurability.VOLATILE,
        deadline=_ZERO,
        lifespan=_ZERO,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_ZERO,
        avoid_ros_namespace_conventions=False,
    )


class DemoBagWriter:
    """``with DemoBagWriter(path) as bag: bag.write_track(...); bag.write_observation(...); ...``"""

    def __init__(self, path: str | Path, storage: str = "mcap", compress: bool = True):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} already exists; refusing to overwrite it")
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.types = self.typestore.types
        # The recorder's writer: chunk CRCs (the reader checks them), a readable prefix after a crash.
        self.writer = CrashSafeWriter(self.path, version=9, storage_plugin=STORAGES[storage])
        if compress and storage == "mcap":
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self._last_clock_ns = -1
        self.connections = {
            spec.name: self.writer.add_connection(
                spec.absolute, spec.msgtype, typestore=self.typestore, offered_qos_profiles=[spec_qos(spec)]
            )
            for spec in (topics.TRACK_DESCRIPTION, topics.CLOCK, topics.IMAGE, topics.ODOM, topics.CMD_ACTION,
                         topics.CMD_VEL, topics.REWARD, topics.EPISODE_STEP)
        }  # fmt: skip

    def __enter__(self) -> "DemoBagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.writer.close()

    # --- messages ------------------------------------------------------------------------------
    def _write(self, spec: topics.TopicSpec, msg, t_ns: int) -> None:
        data = self.typestore.serialize_cdr(msg, spec.msgtype)
        self.writer.write(self.connections[spec.name], int(t_ns), data)

    def _header(self, t_ns: int, frame_id: str):
        sec, nanosec = schema.split_ns(t_ns)
        Time, Header = self.types["builtin_interfaces/msg/Time"], self.types["std_msgs/msg/Header"]
        return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def write_track(self, description: dict, t_ns: int = 0) -> None:
        String = self.types["std_msgs/msg/String"]
        self._write(topics.TRACK_DESCRIPTION, String(data=json.dumps(description, sort_keys=True)), t_ns)

    def write_clock(self, t_ns: int) -> None:
        """``/clock`` at ``t_ns``, once per value, as sim_node publishes it."""
        if t_ns == self._last_clock_ns:
            return
        self._last_clock_ns = t_ns
        sec, nanosec = schema.split_ns(t_ns)
        Clock, Time = self.types["rosgraph_msgs/msg/Clock"], self.types["builtin_interfaces/msg/Time"]
        self._write(topics.CLOCK, Clock(clock=Time(sec=sec, nanosec=nanosec)), t_ns)

    def write_observation(self, env, t_ns: int, frame=None) -> None:
        """``/clock``, ``camera/image_raw`` and ``odom`` of the env's current state at sim time ``t_ns``."""
        self.write_clock(t_ns)
        f = schema.image_fields(env.camera_image() if frame is None else frame)
        Image = self.types["sensor_msgs/msg/Image"]
        img = Image(header=self._header(t_ns, schema.CAMERA_FRAME), height=f.height, width=f.width,
                    encoding=f.encoding, is_bigendian=0, step=f.step, data=np.frombuffer(f.data, dtype=np.uint8))
        self._write(topics.IMAGE, img, t_ns)
        o = schema.odometry_fields(env)
        T = self.types
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=o.position[0], y=o.position[1], z=o.position[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=o.orientation[0], y=o.orientation[1],
                                                          z=o.orientation[2], w=o.orientation[3]),
        )
        twist = T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=o.linear[0], y=o.linear[1], z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=o.yaw_rate),
        )
        zeros = np.zeros(36, dtype=np.float64)
        odom = T["nav_msgs/msg/Odometry"](
            header=self._header(t_ns, schema.ODOM_FRAME), child_frame_id=schema.BASE_FRAME,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=zeros),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=zeros),
        )
        self._write(topics.ODOM, odom, t_ns)

    def write_command(self, action: int, linear_x: float, angular_z: float, t_ns: int) -> None:
        """``cmd_action`` then ``cmd_vel``, as teleop_node and policy_node send them."""
        T = self.types
        self._write(topics.CMD_ACTION, T["std_msgs/msg/UInt8"](data=int(action)), t_ns)
        twist = T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=float(linear_x), y=0.0, z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(angular_z)),
        )
        self._write(topics.CMD_VEL, twist, t_ns)

    def write_step(self, record: dict, t_ns: int) -> None:
        """``/clock`` advanced to ``t_ns``, then ``reward`` and ``episode/step`` of one control step."""
        T = self.types
        self.write_clock(t_ns)
        self._write(topics.REWARD, T["std_msgs/msg/Float32"](data=float(record["reward"])), t_ns)
        self._write(topics.EPISODE_STEP, T["std_msgs/msg/String"](data=json.dumps(record)), t_ns)
