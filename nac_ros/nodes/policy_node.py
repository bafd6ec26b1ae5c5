"""policy_node: drive with a trained checkpoint.

Pixel policies act on every new ``camera/image_raw`` (frames stacked as in training); state
policies act on every new ``odom``, rebuilding the state vector from it and the latched
``track/description`` exactly as training does (``sim.env.state_observation``). Each action goes
out as ``cmd_action`` (UInt8) and then ``cmd_vel`` (Twist), see sim/actions.py.

Robust to bad input: an image of another size or encoding is converted when that is sensible
(colour → grey, integer down-scaling, nearest-neighbour resize of square images); otherwise it is
dropped with a rate-limited warning. A repeated stamp (the lock-step sim re-sends its observation
while it waits) is not acted on twice, nor is the observation after an episode's last step (the sim
publishes it for recorders, then resets). The frame stack and speed set-point restart when
``episode/step`` reports an episode end; that message is subscribed first, so it is served before
an image that waits with it.

Parameters: checkpoint (string, required; a ``policy.pt`` written by nac-train), sample (bool,
false: greedy argmax Q; true: sample π_Q = softmax(Q/α)), seed (int, 0).
"""
from __future__ import annotations

import json
import math
from collections import deque

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String, UInt8

from nac_ros import topics
from nac_ros.checkpoint import CheckpointError
from nac_ros.images import ImageFormatError, convert_image
from nac_ros.nodes.common import NodeConfigError, run_node
from nac_ros.nodes.qos import profile
from nac_ros.policy import Policy
from sim import actions
from sim.env import state_observation
from sim.track import Track


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


class PolicyNode(Node):
    def __init__(self) -> None:
        super().__init__("policy_node")
        self.declare_parameter("checkpoint", "")
        self.declare_parameter("sample", False)
        self.declare_parameter("seed", 0)
        path = self.get_parameter("checkpoint").value
        if not path:
            raise NodeConfigError("policy_node: parameter 'checkpoint' is required (a policy.pt from nac-train)")
        try:
            self.policy = Policy.from_checkpoint(path, seed=int(self.get_parameter("seed").value))
        except (CheckpointError, ValueError, OSError) as exc:
            raise NodeConfigError(f"policy_node: cannot load checkpoint: {exc}") from exc
        self.sample = bool(self.get_parameter("sample").value)
        self.setpoint = 0.0
        self.last_stamp = -1
        self.track: Track | None = None
        self.final_stamps: deque[int] = deque(maxlen=16)

        self.pub_action = self.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
        self.pub_twist = self.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
        self.create_subscription(String, topics.EPISODE_STEP.name, self._on_episode_step, profile(topics.EPISODE_STEP))
        spec = self.policy.spec
        if spec.mode == "pixels":
            self.create_subscription(Image, topics.IMAGE.name, self._on_image, profile(topics.IMAGE))
        else:
            self.create_subscription(String, topics.TRACK_DESCRIPTION.name, self._on_track, profile(topics.TRACK_DESCRIPTION))
            self.create_subscription(Odometry, topics.ODOM.name, self._on_odom, profile(topics.ODOM))
        mode = "sampling π_Q" if self.sample else "greedy"
        self.get_logger().info(f"policy_node ready: {path} ({spec.mode} observations, {mode})")

    # --- inputs ----------------------------------------------------------------------------
    def _on_episode_step(self, msg: String) -> None:
        try:
            record = json.loads(msg.data)
            ended = bool(record.get("terminated")) or bool(record.get("truncated"))
        except (ValueError, AttributeError):
            self.get_logger().warn("ignoring an episode/step message that is not a JSON object", throttle_duration_sec=5.0)
            return
        if ended:
            # The observation after a final step is published for the bag, not to be acted on: the
            # sim has already reset, and a command for it would step the next episode.
            self.final_stamps.append(int(record.get("next_obs_stamp_ns", -1)))
            self.policy.start_episode()
            self.setpoint = 0.0

    def _on_track(self, msg: String) -> None:
        try:
            self.track = Track.from_description(json.loads(msg.data))
        except (ValueError, KeyError, TypeError) as exc:
            self.get_logger().error(f"cannot use track/description: {exc}", throttle_duration_sec=5.0)

    def _is_new(self, header) -> bool:
        stamp = _stamp_ns(header)
        if stamp <= self.last_stamp or stamp in self.final_stamps:
            return False
        self.last_stamp = stamp
        return True

    def _on_image(self, msg: Image) -> None:
        size = self.policy.spec.image_size
        try:
            frame = convert_image(msg.height, msg.width, msg.encoding, msg.step, msg.data, size=size, target="mono8")
        except ImageFormatError as exc:
            self.get_logger().warn(f"dropping camera image: {exc}", throttle_duration_sec=5.0)
            return
        if self._is_new(msg.header):
            self._act(frame)

    def _on_odom(self, msg: Odometry) -> None:
        if self.track is None:
            self.get_logger().warn("waiting for track/description before acting on odom", throttle_duration_sec=5.0)
            return
        if not self._is_new(msg.header):
            return
        q = msg.pose.pose.orientation
        yaw = _yaw_from_quaternion(q.x, q.y, q.z, q.w)
        pos = msg.pose.pose.position
        state = state_observation(self.track, pos.x, pos.y, yaw, msg.twist.twist.linear.x, self.setpoint)
        self._act(state)

    # --- output ------------------------------------------------------------------------------
    def _act(self, obs) -> None:
        action = self.policy.act(obs, sample=self.sample)
        twist = actions.action_to_twist(action, self.setpoint)
        self.setpoint = twist.linear_x
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(twist.linear_x), float(twist.angular_z)
        self.pub_action.publish(UInt8(data=action))  # the index first: the sim pairs it with the Twist
        self.pub_twist.publish(cmd)


def _yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def main(args=None) -> int:
    return run_node(PolicyNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
