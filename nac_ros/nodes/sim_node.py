"""sim_node: the PyBullet track world (sim/env.py) on the ROS graph.

Usage: sim_node [--ros-args -p mode:=realtime|lockstep -p seed:=N ...]

Topics (names, types, QoS: nac_ros/bags/topics.py)
    Publishes ``camera/image_raw``, ``odom``, ``/clock``, ``reward``, ``episode/step`` and the latched
    ``track/description``; subscribes ``cmd_vel`` and ``cmd_action`` (an index that matches the Twist
    it came with is the step's action, else the Twist is decoded by sim/actions.py's rule), and
    ``cmd_actor`` (who sends the next command, while coaching: the step record's ``actor`` and
    ``policy_action`` when it names the step's action). A Twist
    outside the Twist semantics (0..4 m/s, ±1.2 rad/s) is acted on and recorded clamped
    (``clamp_twist``, a rate-limited warning); a non-finite one is ignored.
    After each step, in this order: ``/clock``, ``reward``, ``episode/step``, then ``camera/image_raw``
    and ``odom`` stamped with the new sim time (also after an episode's last step). A reset takes one
    control period of sim time, so every observation has a stamp of its own. The camera renders only
    while it has a subscriber. Each episode end logs one line: episode, steps, return, reason.

Services
    ``reset`` (std_srvs/Trigger: a new episode, answered ``episode N started``) and ``pause``
    (std_srvs/SetBool). Served one at a time in arrival order; up to ``SERVICE_QUEUE`` (256) may wait.

Modes (``mode``)
    realtime    one step every 1/rate_hz s (5 Hz, for people) with the latest command, but only while a
                driver is active: it waits (no step, sim time stands still) while no ``cmd_vel`` came
                within ``command_timeout`` s, while the car stands and the command keeps it standing,
                or while paused. Standing idle is never recorded.
    lockstep    one step per ``cmd_vel``, as fast as commands come (a burst steps once each, in order;
                up to ``CMD_QUEUE`` (100) unread). For policy_node: it acts once per observation.
    While waiting, the last observation is re-sent every ``republish_period`` s with its original
    stamps, so late subscribers get the current picture.

Parameters (only command_timeout and camera_frame can change on a running node)
    seed (int, 0)              the track's; episode k resets with sim.env.episode_seed(seed, k)
    mode (string, realtime)    realtime | lockstep
    rate_hz (double, 5.0), image_size (int, 84), image_encoding (mono8 | rgb8), reward (lane | speed2)
    n_obstacles (int, -1: the track's default), time_limit (int steps, 0: the env's default)
    command_timeout (double, 1.0 s), camera_frame (string, camera), republish_period (double, 0.5 s)
"""
from __future__ import annotations

import json
import math

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image
from std_msgs.msg import Float32, String, UInt8
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import schema, topics
from nac_ros.nodes.common import NodeConfigError, reject_fixed_parameters, run_node
from nac_ros.nodes.qos import profile
from sim import actions
from sim.env import TrackEnv, episode_seed
from sim.track import TrackConfig

MODES = ("realtime", "lockstep")
INDEX_WAIT_S = 0.02  # lock-step: how long a Twist waits for its cmd_action index
SERVICE_QUEUE = 256  # requests that may wait for reset/pause (the default depth of 10 dropped the rest)
CMD_QUEUE = 100  # unread commands the lock-step sim keeps (one step each)


def _stamp(msg_stamp, t_ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = schema.split_ns(t_ns)


# Parameters with their defaults (the module docstring says what each means).
PARAMETERS = {
    "seed": 0, "mode": "realtime", "rate_hz": 5.0, "image_size": 84, "image_encoding": "mono8",
    "reward": "lane", "n_obstacles": -1, "time_limit": 0, "command_timeout": 1.0,
    "camera_frame": schema.CAMERA_FRAME, "republish_period": 0.5,
}  # fmt: skip
RUNTIME_PARAMETERS = {  # name -> check of a new value (error text or None); applied at once
    "command_timeout": lambda v: None if isinstance(v, (int, float)) and v > 0 else f"must be > 0, got {v!r}",
    "camera_frame": lambda v: None if isinstance(v, str) and v else f"must be a non-empty string, got {v!r}",
}


def realtime_command(last_twist: tuple[float, float] | None, idle_s: float, command_timeout: float,
                     setpoint: float, speed: float, paused: bool) -> tuple[float, float] | None:
    """The Twist a real-time tick steps with, or None when the sim waits (rule: module docstring)."""
    if paused or last_twist is None or idle_s >= command_timeout:
        return None  # paused, or no driver
    if actions.waits_standing(speed, setpoint, last_twist[0]):
        return None  # standing still and told to stay still: stepping would only record idle time
    return last_twist


def make_env(p: dict) -> TrackEnv:
    """The env the parameters describe; a bad value is a NodeConfigError naming it. Its observations are
    state vectors (cheap); the node renders the camera itself, only while someone subscribes to it."""
    track_kwargs = {"seed": int(p["seed"])}
    if int(p["n_obstacles"]) >= 0:
        track_kwargs["n_obstacles"] = int(p["n_obstacles"])
    env_kwargs = {"time_limit": int(p["time_limit"])} if int(p["time_limit"]) > 0 else {}
    try:
        return TrackEnv(obs_mode="state", track_config=TrackConfig(**track_kwargs), reward=p["reward"],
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
        for name in ("rate_hz", "command_timeout", "republish_period"):
            if not p[name] > 0:
                raise NodeConfigError(f"sim_node: parameter '{name}' must be > 0, got {p[name]!r}")
        # Registered after the declarations (which run these callbacks too).
        reject_fixed_parameters(self, set(PARAMETERS) - set(RUNTIME_PARAMETERS), RUNTIME_PARAMETERS)
        self.add_post_set_parameters_callback(self._apply_parameters)
        return p

    def _apply_parameters(self, params) -> None:
        for p in params:
            if p.name == "command_timeout":
                self.command_timeout = float(p.value)
            elif p.name == "camera_frame":
                self.camera_frame = str(p.value)

    def _create_interfaces(self) -> None:
        self.pub_image = self.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
        self.pub_odom = self.create_publisher(Odometry, topics.ODOM.name, profile(topics.ODOM))
        self.pub_clock = self.create_publisher(ClockMsg, topics.CLOCK.name, profile(topics.CLOCK))
        self.pub_reward = self.create_publisher(Float32, topics.REWARD.name, profile(topics.REWARD))
        self.pub_step = self.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
        self.pub_track = self.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
        # cmd_action first: senders publish the index before the Twist, and when both wait the executor
        # serves subscriptions in creation order, so the index is there when the Twist triggers a step.
        # A deeper reader queue than the senders' (compatible): a lock-step burst is stepped, not dropped.
        deep = {name: QoSProfile(depth=CMD_QUEUE, reliability=ReliabilityPolicy.RELIABLE)
                for name in (topics.CMD_ACTION.name, topics.CMD_VEL.name)}
        self.create_subscription(String, topics.CMD_ACTOR.name, self._on_cmd_actor, deep[topics.CMD_ACTION.name])
        self.create_subscription(UInt8, topics.CMD_ACTION.name, self._on_cmd_action, deep[topics.CMD_ACTION.name])
        self.create_subscription(Twist, topics.CMD_VEL.name, self._on_cmd_vel, deep[topics.CMD_VEL.name])
        services = QoSProfile(depth=SERVICE_QUEUE, reliability=ReliabilityPolicy.RELIABLE)
        self.create_service(Trigger, "reset", self._on_reset, qos_profile=services)
        self.create_service(SetBool, "pause", self._on_pause, qos_profile=services)

    def _init_state(self) -> None:
        self.episode = -1
        self.time_offset_ns = 0  # sim time of earlier episodes, so /clock never goes back
        self.last_twist: tuple[float, float] | None = None
        self.last_command_wall = None
        self.pending_action: int | None = None
        self.pending_actor: dict | None = None  # a cmd_actor message: it goes with the next Twist
        self.last_actor: dict | None = None  # the one that came with last_twist
        self.waiting_twist: tuple[float, float] | None = None
        self.waiting_since = None
        self.held_twist: tuple[float, float] | None = None  # lock-step: the command that came while paused
        self.paused = False
        self.last_observation = None
        self.last_clock_ns = -1
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)

    def _start_timers(self, rate_hz: float, republish_period: float) -> None:
        # Both modes wait at times (real time: no driver; lock-step: between commands), and a subscriber
        # that joined after the last observation would see nothing, so while idle it is sent again.
        self.steps_at_last_check = -1
        self.create_timer(republish_period, self._on_idle_check, clock=self.steady)
        if self.mode == "realtime":
            self.create_timer(1.0 / rate_hz, self._on_realtime_tick, clock=self.steady)
        else:
            self.create_timer(INDEX_WAIT_S / 2, self._on_index_wait, clock=self.steady)

    # --- time and publishing -------------------------------------------------------------
    def now_ns(self) -> int:
        return self.time_offset_ns + int(round(self.env.sim_time * 1e9))

    def _on_idle_check(self) -> None:
        total = (self.episode, self.step_index)
        if total == self.steps_at_last_check and self.last_observation is not None:
            clock, img, odom = self.last_observation
            if img is None and self.pub_image.get_subscription_count() > 0:
                img = self._camera_message(self.obs_stamp_ns)  # idle: the world is where it was observed
                self.last_observation = (clock, img, odom)
            for publisher, msg in zip((self.pub_clock, self.pub_image, self.pub_odom), (clock, img, odom)):
                if msg is not None:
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

    def _camera_message(self, t_ns: int) -> Image:
        fields = schema.image_fields(self.env.camera_image())
        img = Image()
        _stamp(img.header.stamp, t_ns)
        img.header.frame_id = self.camera_frame
        img.height, img.width, img.encoding, img.step = fields.height, fields.width, fields.encoding, fields.step
        img.is_bigendian = 0
        img.data = fields.data
        return img

    def _publish_observation(self) -> int:
        t_ns = self.now_ns()
        clock = self._publish_clock(t_ns)

        # Rendering is half of a step's cost: a frame nobody subscribes to (a state policy's loop) is not
        # made. One who subscribes later gets it with the idle re-send (the world has not moved since).
        img = None
        if self.pub_image.get_subscription_count() > 0:
            img = self._camera_message(t_ns)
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

    def _log_episode_end(self, reason: str) -> None:
        self.get_logger().info(f"episode {self.episode} ended: {self.step_index} steps, "
                               f"return {self.episode_return:.2f}, reason {reason}")

    def _reset_episode(self) -> None:
        if self.episode >= 0:
            # A reset takes one control period of sim time, so the new episode's first observation
            # never shares a stamp with the last one of the episode before.
            self.time_offset_ns = self.now_ns() + schema.CONTROL_PERIOD_NS
        self.episode += 1
        self.env.reset(seed=episode_seed(self.seed, self.episode))  # as nac-train's fine-tuning resets episode k
        self.step_index = 0
        self.episode_return = 0.0
        self.setpoint = 0.0
        self.last_twist = None
        self.pending_action = None
        self.waiting_twist = None  # a command for the episode before must not step this one
        self.held_twist = None
        self.obs_stamp_ns = self._publish_observation()

    # --- commands --------------------------------------------------------------------------
    def _on_cmd_action(self, msg: UInt8) -> None:
        if msg.data >= actions.NUM_ACTIONS:
            self.get_logger().warn(f"ignoring cmd_action {msg.data}: not an action index 0..8", throttle_duration_sec=5.0)
            return
        self.pending_action = int(msg.data)
        if self.waiting_twist is not None:  # its Twist came first and waits for it
            twist, self.waiting_twist = self.waiting_twist, None
            self._lockstep_command(twist)

    def _on_cmd_actor(self, msg: String) -> None:
        try:
            self.pending_actor = schema.parse_actor_record(msg.data)
        except schema.RecordError as exc:
            self.get_logger().warn(f"ignoring a cmd_actor message: {exc}", throttle_duration_sec=5.0)

    def _on_cmd_vel(self, msg: Twist) -> None:
        received = (float(msg.linear.x), float(msg.angular.z))
        if not all(math.isfinite(v) for v in received):
            self.get_logger().warn(f"ignoring non-finite cmd_vel {received}", throttle_duration_sec=5.0)
            return
        self.last_actor, self.pending_actor = self.pending_actor, None
        # Acted on and recorded clamped to the Twist semantics (sim/actions.py's one rule), so no bag of
        # ours holds a command outside them (linear.x 5000 used to be recorded as such).
        twist = tuple(actions.clamp_twist(*received))
        if twist != received:
            self.get_logger().warn(
                f"cmd_vel (linear.x {received[0]:.6g}, angular.z {received[1]:.6g}) is outside the Twist semantics "
                f"(0..{actions.MAX_SPEED:g} m/s, ±{actions.YAW_RATE:g} rad/s): acting on and recording "
                f"({twist[0]:g}, {twist[1]:g})", throttle_duration_sec=10.0)
        self.last_twist = twist
        self.last_command_wall = self.steady.now()
        if self.mode != "lockstep":
            return
        if self.waiting_twist is not None:  # the one before never got its index: it steps first, decoded
            earlier, self.waiting_twist = self.waiting_twist, None
            self._lockstep_command(earlier)
        if self.pending_action is None and self.count_publishers(topics.CMD_ACTION.name) > 0:
            # The sender also publishes the index, on another topic with no ordering against this
            # one: give it INDEX_WAIT_S to arrive, then step with the Twist decoded.
            self.waiting_twist = twist
            self.waiting_since = self.steady.now()
            return
        self._lockstep_command(twist)

    def _on_index_wait(self) -> None:
        if self.waiting_twist is not None and (self.steady.now() - self.waiting_since).nanoseconds > INDEX_WAIT_S * 1e9:
            twist, self.waiting_twist = self.waiting_twist, None
            self._lockstep_command(twist)

    def _lockstep_command(self, twist: tuple[float, float]) -> None:
        if self.paused:
            self.held_twist = twist  # the latest one wins; applied on resume
        else:
            self._step(twist)

    def _on_realtime_tick(self) -> None:
        idle = math.inf if self.last_command_wall is None else (self.steady.now() - self.last_command_wall).nanoseconds * 1e-9
        speed = math.hypot(*self.env.car_velocity()[:2])
        twist = realtime_command(self.last_twist, idle, self.command_timeout, self.setpoint, speed, self.paused)
        if twist is not None:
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
        # Who sent the command, if they said so and for this very action (a stale message is not its actor).
        actor = self.last_actor if self.last_actor is not None and self.last_actor["action"] == action else None
        _, reward, terminated, truncated, info = self.env.step_twist(linear_x, angular_z, observe=False)
        self.setpoint = float(info["speed_setpoint"])
        next_stamp = self.now_ns()
        self._publish_clock(next_stamp)
        self.pub_reward.publish(Float32(data=float(reward)))
        record = schema.step_record(
            episode=self.episode, step=self.step_index, obs_stamp_ns=self.obs_stamp_ns, next_obs_stamp_ns=next_stamp,
            action=action, linear_x=linear_x, angular_z=angular_z, reward=reward, reward_kind=self.reward_kind,
            info=info, terminated=terminated, truncated=truncated, actor=actor,
        )
        self.pub_step.publish(String(data=json.dumps(record)))
        self.step_index += 1
        self.episode_return += float(reward)
        # The observation after the step is published even when the episode ended: a truncated
        # transition bootstraps from it.
        self.obs_stamp_ns = self._publish_observation()
        if terminated or truncated:
            self._log_episode_end(info.get("termination_reason") or ("time_limit" if truncated else "terminated"))
            self._reset_episode()

    # --- services --------------------------------------------------------------------------
    def _on_reset(self, request, response):
        if self.step_index > 0:  # an empty episode (nothing stepped yet) needs no log line
            self._log_episode_end("reset")
        self._reset_episode()
        response.success = True
        response.message = f"episode {self.episode} started"
        return response

    def _on_pause(self, request, response):
        was, self.paused = self.paused, bool(request.data)
        if was != self.paused:
            self.get_logger().info("paused" if self.paused else "resumed")
        if not self.paused and self.held_twist is not None:
            twist, self.held_twist = self.held_twist, None
            self._step(twist)
        response.success = True
        # where it stopped, so a client can tell a step still in flight from one taken while paused
        response.message = (f"paused in episode {self.episode} after {self.step_index} steps" if self.paused
                            else "running")
        return response

    def close(self) -> None:
        self.env.close()


def main(args=None) -> int:
    return run_node(SimNode, args, on_shutdown=lambda n: n.close())


if __name__ == "__main__":
    raise SystemExit(main())
