"""The 9 discrete actions and their Twist semantics — the one module that owns them.

Index ``a = 3*steer + throttle`` with steer 0=left, 1=straight, 2=right and
throttle 0=accelerate, 1=hold, 2=brake (docs/ARCHITECTURE.md).

Twist semantics (REP-103): ``linear.x`` is the desired forward speed in m/s (a set-point),
``angular.z`` the desired yaw rate in rad/s, positive = left. Accelerate/brake move the speed
set-point by ``SPEED_STEP``; the sim's drive controller tracks it with bounded acceleration.

No ROS types here (sim/ never imports rclpy): Twists are ``(linear_x, angular_z)`` floats and the
ROS nodes copy them into ``geometry_msgs/Twist``.

Inverse rule (for bags that carry only ``cmd_vel``, not the action index):
  * steer from ``angular_z``: > +YAW_RATE/2 → left, < −YAW_RATE/2 → right, else straight;
  * throttle from the change of the speed set-point against the previous command's ``linear_x``
    (for the first command of an episode: against ``0.0``, the set-point at reset):
    > +SPEED_STEP/2 → accelerate, < −SPEED_STEP/2 → brake, else hold. A command at the
    set-point's clamp (0 or MAX_SPEED) cannot tell accelerate/brake from hold; it decodes as hold,
    which is what the car then does.

The one clamp rule (:func:`clamp_speed_setpoint`, :func:`clamp_twist`): a set-point lies in
[0, MAX_SPEED] (the car does not reverse) and a commanded yaw rate in [−YAW_RATE, +YAW_RATE] (the
steering actions' rate). Every Twist the sim acts on and records has been clamped by it, so our bags
never hold a command outside these semantics; callers refuse non-finite values before clamping.
"""
from __future__ import annotations

from typing import NamedTuple

STEER_NAMES = ("left", "straight", "right")
THROTTLE_NAMES = ("accelerate", "hold", "brake")
NUM_ACTIONS = 9

# Action table constants (the sim's drive controller tracks these set-points).
SPEED_STEP = 0.5  # m/s added to / removed from the speed set-point per accelerate / brake step
MAX_SPEED = 4.0  # m/s, clamp of the speed set-point
YAW_RATE = 1.2  # rad/s commanded for left / right

_STEER_SIGN = (+1.0, 0.0, -1.0)  # left is positive yaw rate (REP-103)
_THROTTLE_DELTA = (+1.0, 0.0, -1.0)


class Twist2D(NamedTuple):
    """The two Twist fields this project uses."""

    linear_x: float
    angular_z: float


def action_index(steer: int, throttle: int) -> int:
    if not (0 <= steer < 3 and 0 <= throttle < 3):
        raise ValueError(f"steer and throttle must be in 0..2, got steer={steer}, throttle={throttle}")
    return 3 * steer + throttle


def decompose(action: int) -> tuple[int, int]:
    """``a`` → ``(steer, throttle)``."""
    a = int(action)
    if not 0 <= a < NUM_ACTIONS:
        raise ValueError(f"action index must be in 0..{NUM_ACTIONS - 1}, got {action}")
    return divmod(a, 3)


def action_name(action: int) -> str:
    steer, throttle = decompose(action)
    return f"{STEER_NAMES[steer]}+{THROTTLE_NAMES[throttle]}"


ACTION_NAMES = tuple(action_name(a) for a in range(NUM_ACTIONS))


def clamp_speed_setpoint(linear_x: float) -> float:
    """A speed set-point (Twist ``linear.x``) clamped to [0, MAX_SPEED]; finite input (NaN passes through)."""
    return min(max(float(linear_x), 0.0), MAX_SPEED)


def clamp_twist(linear_x: float, angular_z: float) -> Twist2D:
    """A Twist clamped to the semantics above: set-point in [0, MAX_SPEED], yaw rate within ±YAW_RATE."""
    return Twist2D(clamp_speed_setpoint(linear_x), min(max(float(angular_z), -YAW_RATE), YAW_RATE))


def next_speed_setpoint(action: int, speed_setpoint: float) -> float:
    """The speed set-point after applying ``action`` to ``speed_setpoint``."""
    _, throttle = decompose(action)
    return clamp_speed_setpoint(speed_setpoint + _THROTTLE_DELTA[throttle] * SPEED_STEP)


def action_to_twist(action: int, speed_setpoint: float) -> Twist2D:
    """The Twist that commands ``action`` given the current speed set-point."""
    steer, _ = decompose(action)
    return Twist2D(next_speed_setpoint(action, speed_setpoint), _STEER_SIGN[steer] * YAW_RATE)


def twist_to_action(linear_x: float, angular_z: float, previous_linear_x: float = 0.0) -> int:
    """Inverse of :func:`action_to_twist` (rule in the module docstring)."""
    steer = _up_none_down(angular_z, YAW_RATE / 2)  # left / straight / right
    throttle = _up_none_down(linear_x - previous_linear_x, SPEED_STEP / 2)  # accelerate / hold / brake
    return action_index(steer, throttle)


def _up_none_down(value: float, threshold: float) -> int:
    """0 above ``threshold``, 2 below ``-threshold``, 1 between: the index order of both action parts."""
    return 0 if value > threshold else 2 if value < -threshold else 1


STILL_SPEED = 0.05  # m/s: below this the car stands still


def waits_standing(speed: float, speed_setpoint: float, linear_x: float) -> bool:
    """Whether the real-time sim waits instead of stepping: the car stands still, its set-point is 0 and
    the command keeps it so. Nothing is recorded while it waits, so a person's recording holds no idle
    time (sim_node's rule; nac-demos applies it to the drivers that stand for people)."""
    return abs(speed) < STILL_SPEED and speed_setpoint <= 0.0 and linear_x <= 0.0
