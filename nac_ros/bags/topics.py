"""Topic names, message types and QoS of the nac_ros graph — the one place that fixes them.

Plain data (no rclpy import) so that the bag reader, the recorder and the nodes agree. Names are
relative (they resolve under the node's namespace) except ``/clock``. The QoS kinds map to rclpy
profiles in ``nac_ros/nodes/qos.py`` and to rosbag2 ``offered_qos_profiles`` in the recorder.

| topic | type | QoS | who publishes |
|---|---|---|---|
| ``camera/image_raw`` | sensor_msgs/msg/Image | sensor data (best effort, keep last 5, volatile) | sim_node |
| ``camera/image_raw/compressed`` | sensor_msgs/msg/CompressedImage | sensor data | a real camera (read, never published here) |
| ``odom`` | nav_msgs/msg/Odometry | reliable, keep last 10, volatile | sim_node |
| ``/clock`` | rosgraph_msgs/msg/Clock | reliable, keep last 10 (as ``ros2 bag play --clock``) | sim_node |
| ``reward`` | std_msgs/msg/Float32 | reliable, keep last 100 | sim_node, once per control step |
| ``episode/step`` | std_msgs/msg/String (JSON) | reliable, keep last 100 | sim_node, once per control step |
| ``track/description`` | std_msgs/msg/String (JSON) | reliable, transient local, keep last 1 (latched) | sim_node |
| ``cmd_vel`` | geometry_msgs/msg/Twist | reliable, keep last 10 | teleop_node, policy_node |
| ``cmd_action`` | std_msgs/msg/UInt8 | reliable, keep last 10 | teleop_node, policy_node |

``episode/step`` carries, as JSON, what a bag needs to rebuild transitions losslessly: the episode
and step index, the stamp of the image the step started from, the action applied, the reward, its
terms, ``terminated`` / ``truncated`` and the termination reason (see ``EPISODE_STEP_FIELDS``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

QosKind = Literal["sensor_data", "reliable", "latched"]


@dataclass(frozen=True)
class TopicSpec:
    name: str
    msgtype: str  # ROS 2 type name as rosbag2 writes it, e.g. "sensor_msgs/msg/Image"
    qos: QosKind
    depth: int

    @property
    def absolute(self) -> str:
        """The name as a bag recorded in the root namespace holds it (``/odom``)."""
        return "/" + self.name.lstrip("/")


IMAGE = TopicSpec("camera/image_raw", "sensor_msgs/msg/Image", "sensor_data", 5)
# image_transport's "compressed" transport of the same camera (JPEG/PNG): policy_node with
# image_transport:=compressed, and the bag reader when its image topic has this type (e.g. real cameras' bags)
IMAGE_COMPRESSED = TopicSpec("camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", "sensor_data", 5)
ODOM = TopicSpec("odom", "nav_msgs/msg/Odometry", "reliable", 10)
CLOCK = TopicSpec("/clock", "rosgraph_msgs/msg/Clock", "reliable", 10)
REWARD = TopicSpec("reward", "std_msgs/msg/Float32", "reliable", 100)
EPISODE_STEP = TopicSpec("episode/step", "std_msgs/msg/String", "reliable", 100)
TRACK_DESCRIPTION = TopicSpec("track/description", "std_msgs/msg/String", "latched", 1)
CMD_VEL = TopicSpec("cmd_vel", "geometry_msgs/msg/Twist", "reliable", 10)
CMD_ACTION = TopicSpec("cmd_action", "std_msgs/msg/UInt8", "reliable", 10)
# Who sent the next command, while coaching (JSON: {"actor": "person"|"policy", "action": k, "policy_action":
# j|null}): published before cmd_action; sim_node puts it in the step record the command makes.
CMD_ACTOR = TopicSpec("cmd_actor", "std_msgs/msg/String", "reliable", 10)
# What policy_node would do, when it does not drive itself (drive:=false; JSON, nac_ros/bags/schema.py
# advice_record): the coach forwards it as the command unless the person holds a key.
POLICY_ACTION = TopicSpec("policy/action", "std_msgs/msg/String", "reliable", 10)

ALL_TOPICS = (IMAGE, ODOM, CLOCK, REWARD, EPISODE_STEP, TRACK_DESCRIPTION, CMD_VEL, CMD_ACTION)
# What sim_node publishes (cmd_vel and cmd_action come from the driver).
SIM_TOPICS = (IMAGE, ODOM, CLOCK, REWARD, EPISODE_STEP, TRACK_DESCRIPTION)
# What training needs, i.e. what recorder_node records by default.
TRAINING_TOPICS = (IMAGE, ODOM, REWARD, EPISODE_STEP, TRACK_DESCRIPTION, CMD_VEL, CMD_ACTION)

EPISODE_STEP_FIELDS = (
    "episode",  # int, counts resets since the sim started
    "step",  # int, index of this control step within the episode (0-based)
    "obs_stamp_ns",  # int, header stamp of the camera image / odom the step started from
    "next_obs_stamp_ns",  # int, stamp of the image / odom published after the step
    "action",  # int 0..8, the action applied (decoded from Twist if no index was sent)
    "linear_x",  # float, the commanded speed set-point (m/s)
    "angular_z",  # float, the commanded yaw rate (rad/s)
    "reward",  # float, the reward of the sim's configured kind
    "reward_kind",  # "lane" | "speed2"
    "reward_terms",  # dict of the reward's terms (cos, sin, lane_ratio, speed, damage)
    "damage",  # float 0/1
    "terminated",  # bool
    "truncated",  # bool
    "termination_reason",  # null | "crash" | "off_road" | "wrong_way" | "stuck" | "time_limit"
    # optional: "behaviour_prob" — μ(a|s) of the action, written by nac-demos (the scripted
    # demonstrator knows its policy); absent when a human or another policy drove
    # optional: "actor" — "person" | "policy", who sent the command (coaching: nac-loop coach), and
    # "policy_action" — the action the policy would have taken (int 0..8, or null when it had none)
)

