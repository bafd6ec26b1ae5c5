"""teleop_node: drive the car from a terminal keyboard onto the 9 discrete actions at 5 Hz.

Keys: arrows or WASD — up/w accelerate, down/s brake, left/a and right/d steer; space brakes and
centres the wheel; q or Ctrl-C quits. Terminals report key presses but no releases, so each key
holds its effect for ``key_timeout`` seconds (key auto-repeat keeps it alive while held), after which
steering returns to straight and throttle to hold. A tap always acts for at least one control tick.
The browser cockpit (cockpit_node) has real key releases and a gamepad; this is for SSH sessions.

Every control tick publishes ``cmd_vel`` (Twist: linear.x = speed set-point, angular.z = yaw rate,
see sim/actions.py) and ``cmd_action`` (UInt8 index), and redraws one status line with the action,
the set-point, the measured speed from ``odom``, and from ``episode/step`` the episode, its return so
far and why the last one ended. The set-point restarts at 0 with every episode (the car does), so a
new episode does not start at the old speed.

Parameters: rate_hz (double, 5.0), key_timeout (double, 0.3 s: a tap turns 1–2 ticks, ≈ 0.24–0.48 rad),
wait_for_subscribers (int, 1): commands start once ``cmd_vel`` has that many subscribers (the sim, a
recorder), so none is lost.
"""
from __future__ import annotations

import os
import select
import sys
import termios
import time
import tty

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import String, UInt8

from nac_ros.bags import topics
from nac_ros.bags.schema import RecordError, odometry_pose, parse_step_record
from nac_ros.nodes.common import NodeConfigError, run_node
from nac_ros.nodes.episode_stats import EpisodeStats
from nac_ros.nodes.qos import profile
from sim import actions

# key sequence -> ("steer", index) or ("throttle", index)
KEYMAP = {
    b"\x1b[A": ("throttle", 0), b"w": ("throttle", 0), b"W": ("throttle", 0),
    b"\x1b[B": ("throttle", 2), b"s": ("throttle", 2), b"S": ("throttle", 2),
    b"\x1b[D": ("steer", 0), b"a": ("steer", 0), b"A": ("steer", 0),
    b"\x1b[C": ("steer", 2), b"d": ("steer", 2), b"D": ("steer", 2),
}  # fmt: skip
QUIT_KEYS = (b"q", b"Q", b"\x03")
HELP = "arrows/WASD drive, space brake, q quit"


def split_keys(data: bytes) -> list[bytes]:
    """Split a burst of terminal input into keys (3-byte arrow escape sequences or single bytes)."""
    keys, i = [], 0
    while i < len(data):
        if data[i : i + 2] == b"\x1b[" and i + 2 < len(data):
            keys.append(data[i : i + 3])
            i += 3
        else:
            keys.append(data[i : i + 1])
            i += 1
    return keys


def episode_status(stats: EpisodeStats) -> str:
    """The status line's episode part: index, return so far, and the last end."""
    d = stats.as_dict()
    now = "episode -" if d["episode"] is None else f"episode {d['episode']} return {d['return']:.1f}"
    last = d["last_end"]
    return now if last is None else f"{now}, last {last['return']:.1f} ({last['reason']})"


class TeleopNode(Node):
    def __init__(self) -> None:
        super().__init__("teleop_node")
        self.declare_parameter("rate_hz", 5.0)
        self.declare_parameter("key_timeout", 0.3)
        self.declare_parameter("wait_for_subscribers", 1)
        rate = float(self.get_parameter("rate_hz").value)
        self.key_timeout = float(self.get_parameter("key_timeout").value)
        self.wait_for_subscribers = int(self.get_parameter("wait_for_subscribers").value)
        if rate <= 0 or self.key_timeout <= 0:
            raise NodeConfigError("teleop_node: parameters 'rate_hz' and 'key_timeout' must be > 0")
        if not os.isatty(sys.stdin.fileno()):
            raise NodeConfigError("teleop_node: standard input is not a terminal; run it in a terminal (or tmux)")

        self.cmd_vel = self.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
        self.cmd_action = self.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
        self.create_subscription(Odometry, topics.ODOM.name, self._on_odom, profile(topics.ODOM))
        self.create_subscription(String, topics.EPISODE_STEP.name, self._on_episode_step, profile(topics.EPISODE_STEP))
        self.speed_setpoint = 0.0
        self.measured_speed = float("nan")
        self.episode = EpisodeStats()
        self.steer, self.steer_until, self.steer_ticks = 1, 0.0, 0
        self.throttle, self.throttle_until, self.throttle_ticks = 1, 0.0, 0
        self.quit_requested = False

        self._fd = sys.stdin.fileno()
        self._saved_tty = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)  # keys arrive one by one, no echo; output processing stays normal
        steady = Clock(clock_type=ClockType.STEADY_TIME)  # the keyboard runs on wall time, not sim time
        self.create_timer(0.02, self._read_keys, clock=steady)
        self.create_timer(1.0 / rate, self._tick, clock=steady)
        sys.stdout.write(f"teleop_node: {HELP}\n")
        sys.stdout.flush()

    def _on_odom(self, msg: Odometry) -> None:
        q, pos, twist = msg.pose.pose.orientation, msg.pose.pose.position, msg.twist.twist
        try:  # untrusted: a speed of 1e308 or NaN is not shown (the status line keeps the last good one)
            self.measured_speed = odometry_pose(pos.x, pos.y, q.x, q.y, q.z, q.w, twist.linear.x, twist.angular.z)[3]
        except RecordError as exc:
            self.get_logger().warn(f"dropping odometry: {exc}", throttle_duration_sec=10.0)

    def _on_episode_step(self, msg: String) -> None:
        try:
            record = parse_step_record(msg.data)
        except RecordError:
            return
        if self.episode.on_step(record):
            self.speed_setpoint = 0.0  # the sim resets the car at rest: so does the set-point

    def _read_keys(self) -> None:
        if not select.select([self._fd], [], [], 0)[0]:
            return
        now = time.monotonic()
        for key in split_keys(os.read(self._fd, 64)):
            if key in QUIT_KEYS:
                self.quit_requested = True
                raise KeyboardInterrupt
            if key == b" ":
                self.steer, self.steer_until, self.steer_ticks = 1, now + self.key_timeout, 1
                self.throttle, self.throttle_until, self.throttle_ticks = 2, now + self.key_timeout, 1
            elif key in KEYMAP:
                kind, index = KEYMAP[key]
                if kind == "steer":
                    self.steer, self.steer_until, self.steer_ticks = index, now + self.key_timeout, 1
                else:
                    self.throttle, self.throttle_until, self.throttle_ticks = index, now + self.key_timeout, 1

    def current_action(self) -> int:
        """The held keys' action; a key pressed since the last tick counts even if its hold is over."""
        now = time.monotonic()
        steer = self.steer if now < self.steer_until or self.steer_ticks else 1
        throttle = self.throttle if now < self.throttle_until or self.throttle_ticks else 1
        self.steer_ticks = self.throttle_ticks = 0
        return actions.action_index(steer, throttle)

    def _tick(self) -> None:
        waiting = self.cmd_vel.get_subscription_count()
        if waiting < self.wait_for_subscribers:
            sys.stdout.write(f"\r\x1b[Kwaiting for cmd_vel subscribers ({waiting}/{self.wait_for_subscribers})  ({HELP})")
            sys.stdout.flush()
            return
        action = self.current_action()
        twist = actions.action_to_twist(action, self.speed_setpoint)
        self.speed_setpoint = twist.linear_x
        msg = Twist()
        msg.linear.x = float(twist.linear_x)
        msg.angular.z = float(twist.angular_z)
        self.cmd_action.publish(UInt8(data=action))  # the index first: it must not trail the Twist
        self.cmd_vel.publish(msg)
        sys.stdout.write(
            f"\r\x1b[Kaction {action} {actions.ACTION_NAMES[action]:<18} set-point {self.speed_setpoint:4.1f} m/s"
            f"  speed {self.measured_speed:4.1f} m/s  {episode_status(self.episode)}  ({HELP})"
        )
        sys.stdout.flush()

    def restore_terminal(self) -> None:
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved_tty)
        sys.stdout.write("\n")
        sys.stdout.flush()


def main(args=None) -> int:
    return run_node(TeleopNode, args, on_shutdown=lambda n: n.restore_terminal())


if __name__ == "__main__":
    raise SystemExit(main())
