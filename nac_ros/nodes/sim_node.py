"""sim_node: the PyBullet track world (sim/env.py) on the ROS graph.

Publishes ``camera/image_raw``, ``odom``, ``/clock``, ``reward``, ``episode/step`` and the latched
``track/description`` (nac_ros/bags/topics.py has names, types and QoS); subscribes ``cmd_vel`` (and
``cmd_action``: an index received with a Twist that it matches is recorded in ``episode/step``
as the step's action; otherwise the action is decoded from the Twist by sim/actions.py's rule. In
lock-step mode, when some node publishes ``cmd_action``, a Twist that arrives first waits up to
20 ms for its index). Offers the
``reset`` service (std_srvs/Trigger).

Modes (parameter ``mode``):
  * ``realtime`` — one control step every 1/rate_hz wall seconds (5 Hz, for human teleop) with the
    latest command. With no command for ``command_timeout`` s the car holds its speed set-point;
    after twice that it brakes one SPEED_STEP per step until it stops.
  * ``lockstep`` — one control step per received ``cmd_vel``, as fast as the commands come.

After each step it publishes, in this order: ``/clock``, ``reward``, ``episode/step``, then the new
``camera/image_raw`` and ``odom`` stamped with the new sim time (also after the last step of an
episode). When an episode ends the env is reset at once and the first observation of the next episode
follows, one control period (0.2 s) of sim time later: sim time keeps increasing across episodes and
every observation has a stamp of its own.

Parameters: seed (int 0), mode ("realtime"), rate_hz (5.0), image_size (84), image_encoding
("mono8" | "rgb8"), reward ("lane" | "speed2"), n_obstacles (int, -1 = the track's default),
time_limit (int steps, 0 = the env's default), command_timeout (1.0 s), camera_frame ("camera"),
republish_period (0.5 s, lock-step only: while no command comes, the last observation is sent again
with its original stamps, so consumers must treat a repeated stamp as the same observation).
"""
from __future__ import annotations

import json
import math

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image
from std_msgs.msg import Float32, String, UInt8
from std_srvs.srv import Trigger

from nac_ros.bags import schema, topics
from nac_ros.nodes.common import NodeConfigError, run_node
from nac_ros.nodes.qos import profile
from sim import actions
from sim.env import TrackEnv
from sim.track import TrackConfig

MODES = ("realtime", "lockstep")
INDEX_WAIT_S = 0.02  # lock-step: how long a Twist waits for its cmd_action index


def _stamp(msg_stamp, t_ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = schema.split_ns(t_ns)


# Parameters with their defaults (the module docstring says what each means).
PARAMETERS = {
    "seed": 0, "mode": "realtime", "rate_hz": 5.0, "image_size": 84, "image_encoding": "mono8",
    "reward": "lane", "n_obstacles": -1, "time_limit": 0, "command_timeout": 1.0,
    "camera_frame": schema.CAMERA_FRAME, "republish_period": 0.5,
}  # fmt: skip


def make_env(p: dict) -> TrackEnv:
    """The pixels env the parameters describe; a bad value is a NodeConfigError naming it."""
    track_kwargs = {"seed": int(p["seed"])}
    if int(p["n_obstacles"]) >= 0:
        track_kwargs["n_obstacles"] = int(p["n_obstacles"])
    env_kwargs = {"time_limit": int(p["time_limit"])} if int(p["time_limit"]) > 0 else {}
    try:
        return TrackEnv(obs_mode="pixels", track_config=TrackConfig(**track_kwargs), reward=p["reward"],
                        image_size=int(p["image_size"]), image_encoding=p["image_encoding"], **env_kwargs)
    except ValueError as exc:
        raise NodeConfigError(f"sim_node: {exc}") from exc


class SimNode(Node):
    def __init__(self) -> None:
        super().__init__("sim_node")
        p = self._read_parameters()
        self.mode = p["mode"]
        self.camera_frame = p["camera_frame"]
        self.command_timeout = float(p["command_timeout"])
        self.seed = int(p["seed"])
        self.reward_kind = p["reward"]
        self.env = make_env(p)
        self._create_interfaces()
        self._init_state()
        self.pub_track.publish(String(data=json.dumps(self.env.description(), sort_keys=True)))
        self._reset_episode()
        self._start_timers(float(p["rate_hz"]), float(p["republish_period"]))
        self.get_logger().info(f"sim_node ready: mode={self.mode}, seed={self.seed}, reward={self.reward_kind}")

    def _read_parameters(self) -> dict:
        for name, default in PARAMETERS.items():
            self.declare_parameter(name, default)
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        if p["mode"] not in MODES:
            raise NodeConfigError(f"sim_node: parameter 'mode' must be one of {MODES}, got {p['mode']!r}")
        if p["rate_hz"] <= 0 or p["command_timeout"] <= 0:
            raise NodeConfigError("sim_node: parameters 'rate_hz' and 'command_timeout' must be > 0")
        return p

    def _create_interfaces(self) -> None:
        self.pub_image = self.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
        self.pub_odom = self.create_publisher(Odometry, topics.ODOM.name, profile(topics.ODOM))
        self.pub_clock = self.create_publisher(ClockMsg, topics.CLOCK.name, profile(topics.CLOCK))
        self.pub_reward = self.create_publisher(Float32, topics.REWARD.name, profile(topics.REWARD))
        self.pub_step = self.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
        self.pub_track = self.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
        # cmd_action first: senders publish the index before the Twist, and when both wait the executor
        # serves subscriptions in creation order, so the index is there when the Twist triggers a step.
        self.create_subscription(UInt8, topics.CMD_ACTION.name, self._on_cmd_action, profile(topics.CMD_ACTION))
        self.create_subscription(Twist, topics.CMD_VEL.name, self._on_cmd_vel, profile(topics.CMD_VEL))
        self.create_service(Trigger, "reset", self._on_reset)

    def _init_state(self) -> None:
        self.episode = -1
        self.time_offset_ns = 0  # sim time of earlier episodes, so /clock never goes back
        self.last_twist: tuple[float, float] | None = None
        self.last_command_wall = None
        self.pending_action: int | None = None
        self.waiting_twist: tuple[float, float] | None = None
        self.waiting_since = None
        self.last_observation = None
        self.last_clock_ns = -1
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)

    def _start_timers(self, rate_hz: float, republish_period: float) -> None:
        if self.mode == "realtime":
            self.create_timer(1.0 / rate_hz, self._on_realtime_tick, clock=self.steady)
            return
        # Lock-step waits for a command after each observation; a subscriber that joined after it
        # was sent would wait forever, so while idle the same observation (same stamps) is sent again.
        self.steps_at_last_check = -1
        self.create_timer(republish_period, self._on_idle_check, clock=self.steady)
        self.create_timer(INDEX_WAIT_S / 2, self._on_index_wait, clock=self.steady)

    # --- time and publishing -------------------------------------------------------------
    def now_ns(self) -> int:
        return self.time_offset_ns + int(round(self.env.sim_time * 1e9))

    def _on_idle_check(self) -> None:
        total = (self.episode, self.step_index)
        if total == self.steps_at_last_check and self.last_observation is not None:
            for publisher, msg in zip((self.pub_clock, self.pub_image, self.pub_odom), self.last_observation):
                publisher.publish(msg)
        self.steps_at_last_check = total

    def _publish_clock(self, t_ns: int) -> ClockMsg:
        """``/clock`` at ``t_ns``, published once per value (a step advances it before its reward)."""
        clock = ClockMsg()
        _stamp(clock.clock, t_ns)
        if t_ns != self.last_clock_ns:
            self.pub_clock.publish(clock)
            self.last_clock_ns = t_ns
        return clock

    def _publish_observation(self) -> int:
        t_ns = self.now_ns()
        clock = self._publish_clock(t_ns)

        fields = schema.image_fields(self.env.camera_image())
        img = Image()
        _stamp(img.header.stamp, t_ns)
        img.header.frame_id = self.camera_frame
        img.height, img.width, img.encoding, img.step = fields.height, fields.width, fields.encoding, fields.step
        img.is_bigendian = 0
        img.data = fields.data
        self.pub_image.publish(img)

        o = schema.odometry_fields(self.env)
        odom = Odometry()
        _stamp(odom.header.stamp, t_ns)
        odom.header.frame_id, odom.child_frame_id = schema.ODOM_FRAME, schema.BASE_FRAME
        pos, ori = odom.pose.pose.position, odom.pose.pose.orientation
        pos.x, pos.y, pos.z = o.position
        ori.x, ori.y, ori.z, ori.w = o.orientation
        odom.twist.twist.linear.x, odom.twist.twist.linear.y = o.linear
        odom.twist.twist.angular.z = o.yaw_rate
        self.pub_odom.publish(odom)
        self.last_observation = (clock, img, odom)
        return t_ns

    def _reset_episode(self) -> None:
        if self.episode >= 0:
            # A reset takes one control period of sim time, so the new episode's first observation
            # never shares a stamp with the last one of the episode before.
            self.time_offset_ns = self.now_ns() + schema.CONTROL_PERIOD_NS
        self.episode += 1
        self.env.reset(seed=self.seed + self.episode)
        self.step_index = 0
        self.setpoint = 0.0
        self.last_twist = None
        self.pending_action = None
        self.waiting_twist = None  # a command for the episode before must not step this one
        self.obs_stamp_ns = self._publish_observation()

    # --- commands --------------------------------------------------------------------------
    def _on_cmd_action(self, msg: UInt8) -> None:
        if msg.data >= actions.NUM_ACTIONS:
            self.get_logger().warn(f"ignoring cmd_action {msg.data}: not an action index 0..8", throttle_duration_sec=5.0)
            return
        self.pending_action = int(msg.data)
        if self.waiting_twist is not None:  # its Twist came first and waits for it
            twist, self.waiting_twist = self.waiting_twist, None
            self._step(twist)

    def _on_cmd_vel(self, msg: Twist) -> None:
        twist = (float(msg.linear.x), float(msg.angular.z))
        if not all(math.isfinite(v) for v in twist):
            self.get_logger().warn(f"ignoring non-finite cmd_vel {twist}", throttle_duration_sec=5.0)
            return
        self.last_twist = twist
        self.last_command_wall = self.steady.now()
        if self.mode != "lockstep":
            return
        if self.pending_action is None and self.count_publishers(topics.CMD_ACTION.name) > 0:
            # The sender also publishes the index, on another topic with no ordering against this
            # one: give it INDEX_WAIT_S to arrive, then step with the Twist decoded.
            self.waiting_twist = twist
            self.waiting_since = self.steady.now()
            return
        self._step(twist)

    def _on_index_wait(self) -> None:
        if self.waiting_twist is not None and (self.steady.now() - self.waiting_since).nanoseconds > INDEX_WAIT_S * 1e9:
            twist, self.waiting_twist = self.waiting_twist, None
            self._step(twist)

    def _on_realtime_tick(self) -> None:
        if self.last_twist is None:
            twist = (self.setpoint, 0.0)
        else:
            idle = (self.steady.now() - self.last_command_wall).nanoseconds * 1e-9
            if idle < self.command_timeout:
                twist = self.last_twist
            elif idle < 2 * self.command_timeout:
                twist = (self.setpoint, 0.0)  # hold speed
            else:
                twist = (max(0.0, self.setpoint - actions.SPEED_STEP), 0.0)  # then brake
        self._step(twist)

    def _step(self, twist: tuple[float, float]) -> None:
        linear_x, angular_z = twist
        decoded = actions.twist_to_action(linear_x, angular_z, self.setpoint)
        action = decoded
        if self.pending_action is not None:
            expected = actions.action_to_twist(self.pending_action, self.setpoint)
            if math.isclose(expected.linear_x, linear_x, abs_tol=1e-6) and math.isclose(expected.angular_z, angular_z, abs_tol=1e-6):
                action = self.pending_action  # lossless: the sender told us its index
        self.pending_action = None
        _, reward, terminated, truncated, info = self.env.step_twist(linear_x, angular_z)
        self.setpoint = float(info["speed_setpoint"])
        next_stamp = self.now_ns()
        self._publish_clock(next_stamp)
        self.pub_reward.publish(Float32(data=float(reward)))
        record = schema.step_record(
            episode=self.episode, step=self.step_index, obs_stamp_ns=self.obs_stamp_ns, next_obs_stamp_ns=next_stamp,
            action=action, linear_x=linear_x, angular_z=angular_z, reward=reward, reward_kind=self.reward_kind,
            info=info, terminated=terminated, truncated=truncated,
        )
        self.pub_step.publish(String(data=json.dumps(record)))
        self.step_index += 1
        # The observation after the step is published even when the episode ended: a truncated
        # transition bootstraps from it.
        self.obs_stamp_ns = self._publish_observation()
        if terminated or truncated:
            self._reset_episode()

    def _on_reset(self, request, response):
        self._reset_episode()
        response.success = True
        response.message = f"episode {self.episode} started"
        return response

    def close(self) -> None:
        self.env.close()


def main(args=None) -> int:
    return run_node(SimNode, args, on_shutdown=lambda n: n.close())


if __name__ == "__main__":
    raise SystemExit(main())
