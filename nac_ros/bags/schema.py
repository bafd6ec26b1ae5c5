"""What one control step puts on the wire: the content of every message, independent of rclpy.

sim_node fills rclpy messages from these, and ``nac-demos`` fills rosbags messages from the same
functions, so a bag written in-process has exactly the schema of a recorded one.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from sim import actions
from sim.observation import yaw_from_quaternion

CONTROL_PERIOD_NS = 200_000_000  # 5 Hz (docs/ARCHITECTURE.md, control rate); a reset also takes one period of sim time
CAMERA_FRAME = "camera"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"


@dataclass(frozen=True)
class OdometryFields:
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # quaternion x, y, z, w
    linear: tuple[float, float]  # forward, lateral m/s in base_link
    yaw_rate: float  # rad/s


@dataclass(frozen=True)
class ImageFields:
    height: int
    width: int
    encoding: str
    step: int
    data: bytes


def odometry_fields(env) -> OdometryFields:
    """The car's odometry from a ``sim.env.TrackEnv`` (REP-105: pose in odom, twist in base_link)."""
    position, orientation = env.car_pose_3d()
    forward, lateral, yaw_rate = env.car_velocity()
    return OdometryFields(
        tuple(float(v) for v in position), tuple(float(v) for v in orientation), (float(forward), float(lateral)),
        float(yaw_rate),
    )


def image_fields(frame: np.ndarray) -> ImageFields:
    """A camera frame ((H, W) mono8 or (H, W, 3) rgb8) as sensor_msgs/Image fields."""
    if frame.dtype != np.uint8 or frame.ndim not in (2, 3):
        raise ValueError(f"camera frame must be uint8 (H, W) or (H, W, 3), got {frame.dtype} {frame.shape}")
    height, width = int(frame.shape[0]), int(frame.shape[1])
    mono = frame.ndim == 2
    return ImageFields(height, width, "mono8" if mono else "rgb8", width * (1 if mono else 3), frame.tobytes())


def step_record(
    *, episode: int, step: int, obs_stamp_ns: int, next_obs_stamp_ns: int, action: int, linear_x: float,
    angular_z: float, reward: float, reward_kind: str, info: dict, terminated: bool, truncated: bool,
    behaviour_prob: float | None = None, mistake: bool | None = None, actor: dict | None = None,
) -> dict:
    """The ``episode/step`` JSON object (field list: ``nac_ros.bags.topics.EPISODE_STEP_FIELDS``)."""
    if not 0 <= int(action) < actions.NUM_ACTIONS:
        raise ValueError(f"action must be 0..{actions.NUM_ACTIONS - 1}, got {action}")
    extra = {} if behaviour_prob is None else {"behaviour_prob": float(behaviour_prob)}
    if mistake is not None:  # optional ground truth: the demonstrator's deliberate worst action (nac-demos)
        extra["mistake"] = bool(mistake)
    if actor is not None:  # coaching: who sent the command (a cmd_actor message) and what the policy wanted
        extra["actor"], extra["policy_action"] = actor["actor"], actor.get("policy_action")
    return {
        "episode": int(episode),
        "step": int(step),
        "obs_stamp_ns": int(obs_stamp_ns),
        "next_obs_stamp_ns": int(next_obs_stamp_ns),
        "action": int(action),
        "linear_x": float(linear_x),
        "angular_z": float(angular_z),
        "reward": float(reward),
        "reward_kind": reward_kind,
        "reward_terms": {k: (v if isinstance(v, str) else float(v)) for k, v in info["reward_terms"].items()},
        "damage": float(info["damage"]),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "termination_reason": info.get("termination_reason"),
    } | extra


# Limits on what a message may hold: every reader of our JSON topics treats them as untrusted input.
MAX_RECORD_BYTES = 64 * 1024  # an episode/step record is about 0.5 KB
MAX_DESCRIPTION_BYTES = 1 << 20  # a track description is a few KB
MAX_STAMP_NS = (1 << 63) - 1  # what an int64 time holds
MAX_ABS_REWARD = 1e6  # far beyond either reward kind (|r| < 100 on any track); catches garbage such as 1e30
MAX_INT_DIGITS = 20  # an integer literal's digits: a uint64 (seeds) has 20, an int64 stamp 19. Python refuses
# more than 4300 with a ValueError of its own, and a 400-digit one overflows every float it meets later.
_MAX_INT = 10 ** MAX_INT_DIGITS  # the literals of at most MAX_INT_DIGITS digits are the ints with |v| < this


class RecordError(ValueError):
    """A JSON message that is not what its topic carries; the message names the field and the problem."""


def _no_constant(name: str):
    raise RecordError(f"{name} is not a JSON number")


def _shown(literal: str) -> str:
    """A number's literal as an error message shows it: one short line even for 60 000 digits."""
    return literal if len(literal) <= 32 else f"{literal[:24]}... ({len(literal)} characters)"


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise RecordError(f"number {_shown(text)} does not fit a float")
    return value


def _bounded_int(text: str) -> int:
    digits = len(text) - text.startswith("-")
    if digits > MAX_INT_DIGITS:  # checked before int(), whose time grows with the digits
        raise RecordError(f"integer {_shown(text)} has {digits} digits, more than the {MAX_INT_DIGITS} allowed")
    return int(text)


# The fast parse lets json's C scanner make every number (no Python call per number) and then checks
# them; text it refuses, or bytes, goes through the checked parse, whose messages every refusal gives.
_FAST_DECODER = json.JSONDecoder(parse_constant=_no_constant)


def _all_bounded(value) -> bool:
    """Whether every number in a parsed JSON value is what the checked parse accepts: floats finite
    (with NaN and Infinity refused, the one way the fast parser makes a non-finite float is a literal
    that overflows, 1e400) and ints of at most MAX_INT_DIGITS digits. No recursion."""
    stack = [value]
    while stack:
        v = stack.pop()
        t = type(v)
        if t is float:
            if not math.isfinite(v):
                return False
        elif t is int:
            if not -_MAX_INT < v < _MAX_INT:
                return False
        elif t is dict:
            stack.extend(v.values())
        elif t is list:
            stack.extend(v)
    return True


def parse_json(text: str | bytes, what: str, max_bytes: int = MAX_RECORD_BYTES):
    """``text`` as JSON with limits: at most ``max_bytes``, finite numbers only (no NaN, Infinity or
    1e400), integers of at most MAX_INT_DIGITS digits, nesting within the interpreter's recursion
    limit. Raises :class:`RecordError` (one line naming ``what``) and nothing else."""
    if len(text) > max_bytes:
        raise RecordError(f"{what}: {len(text)} bytes, more than the {max_bytes} allowed")
    if isinstance(text, str):
        try:
            value = _FAST_DECODER.decode(text)
        except (ValueError, RecursionError):  # refused below, with the checked parser's message
            pass  # (a literal of more than 4300 digits is a ValueError of int() in the C scanner)
        else:
            if _all_bounded(value):
                return value  # what the checked parser returns: its hooks differ only on what they refuse
    try:
        return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int)
    except RecursionError:
        raise RecordError(f"{what}: nested too deeply") from None
    except json.JSONDecodeError as exc:
        raise RecordError(f"{what} is not JSON: {exc}") from exc
    except UnicodeDecodeError as exc:  # bytes that are no UTF-8/16/32 text
        raise RecordError(f"{what} is not JSON text: {exc.reason} at byte {exc.start}") from None
    except RecordError as exc:
        raise RecordError(f"{what}: {exc}") from None


def _shown_value(value) -> str:
    """A field's value as a refusal shows it: one short line, whatever the record holds."""
    try:
        return _shown(repr(value))
    except ValueError:  # an int beyond str()'s digit limit
        return f"an integer of {value.bit_length()} bits"


def _integer(record: dict, name: str, low: int, high: int) -> int:
    value = record[name]
    if type(value) is int and low <= value <= high:  # the usual case first (bool is not int here)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise RecordError(f"field {name!r} must be an integer, got {_shown_value(value)}")
    if not low <= int(value) <= high:
        raise RecordError(f"field {name!r} must be in {low}..{high}, got {_shown_value(value)}")
    return int(value)


def _number(record: dict, name: str, bound: float) -> float:
    value = record[name]
    if type(value) is float and abs(value) <= bound:  # the usual case first (NaN fails the test)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not abs(value) <= bound:
        raise RecordError(f"field {name!r} must be a number within ±{bound:g}, got {_shown_value(value)}")
    return float(value)


def check_step_record(record) -> dict:
    """``record`` (a parsed ``episode/step`` message) if its fields have the types and ranges the schema
    gives them; else :class:`RecordError` naming the field. Unknown fields are kept."""
    if not isinstance(record, dict):
        raise RecordError(f"a step record is a JSON object, got {type(record).__name__}")
    try:
        _integer(record, "episode", 0, MAX_STAMP_NS)
        _integer(record, "step", 0, MAX_STAMP_NS)
        _integer(record, "obs_stamp_ns", 0, MAX_STAMP_NS)
        _integer(record, "next_obs_stamp_ns", 0, MAX_STAMP_NS)
        _integer(record, "action", 0, actions.NUM_ACTIONS - 1)
        _number(record, "linear_x", 1e3)
        _number(record, "angular_z", 1e3)
        _number(record, "reward", MAX_ABS_REWARD)
    except KeyError as exc:
        raise RecordError(f"a step record lacks field {exc}") from None
    for name in ("terminated", "truncated"):
        if not isinstance(record.get(name, False), bool):
            raise RecordError(f"field {name!r} must be true or false, got {_shown_value(record[name])}")
    if "damage" in record:
        _number(record, "damage", 1.0)
    if "behaviour_prob" in record and not (isinstance(record["behaviour_prob"], (int, float))
                                           and 0.0 < record["behaviour_prob"] <= 1.0):
        raise RecordError(f"field 'behaviour_prob' must be in (0, 1], got {_shown_value(record['behaviour_prob'])}")
    if "mistake" in record and not isinstance(record["mistake"], bool):
        raise RecordError(f"field 'mistake' must be true or false, got {_shown_value(record['mistake'])}")
    _check_actor(record)
    return record


ACTORS = ("person", "policy")  # who sent a command while coaching (the step record's optional "actor")


def _check_actor(record: dict) -> None:
    """The optional coaching fields: ``actor`` one of ACTORS, ``policy_action`` an action index or null."""
    if "actor" in record and record["actor"] not in ACTORS:
        raise RecordError(f"field 'actor' must be one of {', '.join(ACTORS)}, got {_shown_value(record['actor'])}")
    if record.get("policy_action") is not None:
        _integer(record, "policy_action", 0, actions.NUM_ACTIONS - 1)


def actor_record(actor: str, action: int, policy_action: int | None) -> dict:
    """The ``cmd_actor`` message that goes before a command while coaching (topics.CMD_ACTOR)."""
    return {"actor": actor, "action": int(action), "policy_action": None if policy_action is None else int(policy_action)}


def parse_actor_record(text: str | bytes) -> dict:
    """A ``cmd_actor`` message, parsed with limits and checked (:class:`RecordError` otherwise)."""
    record = parse_json(text, "cmd_actor message", MAX_RECORD_BYTES)
    if not isinstance(record, dict):
        raise RecordError(f"a cmd_actor message is a JSON object, got {type(record).__name__}")
    try:
        _integer(record, "action", 0, actions.NUM_ACTIONS - 1)
        record["actor"]
    except KeyError as exc:
        raise RecordError(f"a cmd_actor message lacks field {exc}") from None
    _check_actor(record)
    return record


def advice_record(obs_stamp_ns: int, action: int, prob: float | None, gap: float | None) -> dict:
    """policy_node's ``policy/action`` message (drive:=false): the action for the observation stamped
    ``obs_stamp_ns``, π_Q of it and the gap between the best and second-best Q (null when unknown)."""
    return {"obs_stamp_ns": int(obs_stamp_ns), "action": int(action),
            "prob": None if prob is None else float(prob), "gap": None if gap is None else float(gap)}


def parse_advice_record(text: str | bytes) -> dict:
    """A ``policy/action`` message, parsed with limits and checked (:class:`RecordError` otherwise)."""
    record = parse_json(text, "policy/action message", MAX_RECORD_BYTES)
    if not isinstance(record, dict):
        raise RecordError(f"a policy/action message is a JSON object, got {type(record).__name__}")
    try:
        _integer(record, "obs_stamp_ns", 0, MAX_STAMP_NS)
        _integer(record, "action", 0, actions.NUM_ACTIONS - 1)
    except KeyError as exc:
        raise RecordError(f"a policy/action message lacks field {exc}") from None
    if record.get("prob") is not None and not (isinstance(record["prob"], (int, float)) and 0.0 <= record["prob"] <= 1.0):
        raise RecordError(f"field 'prob' must be in [0, 1], got {_shown_value(record['prob'])}")
    if record.get("gap") is not None:
        _number(record, "gap", MAX_ABS_REWARD)
    return record


def end_reason(record: dict) -> str:
    """Why the episode of a record that ended it ended: its ``termination_reason``, else ``time_limit`` for
    a truncation and ``terminated`` for a terminal (records of other recorders may not name one)."""
    return str(record.get("termination_reason") or ("time_limit" if record.get("truncated") else "terminated"))


def parse_step_record(text: str | bytes) -> dict:
    """One ``episode/step`` message, parsed with limits and checked (:class:`RecordError` otherwise)."""
    return check_step_record(parse_json(text, "episode/step record"))


# Physical bounds of odometry (the car tops out at actions.MAX_SPEED = 4 m/s; the largest track sim/track.py
# allows is ~230 m across): what lies outside is garbage, never a pose to act on.
MAX_ODOM_POSITION_M = 1e4  # |x|, |y| in the odom frame
MAX_ODOM_SPEED = 100.0  # |forward speed| (m/s) and |yaw rate| (rad/s)
QUATERNION_TOLERANCE = 0.01  # | |q|^2 - 1 |: tf2's QUATERNION_NORMALIZATION_TOLERANCE, beyond which it drops a transform


def odometry_pose(x: float, y: float, qx: float, qy: float, qz: float, qw: float, speed: float,
                  yaw_rate: float = 0.0) -> tuple[float, float, float, float]:
    """``(x, y, yaw, speed)`` of untrusted odometry (position, orientation quaternion, forward speed and
    yaw rate of a nav_msgs/Odometry), or :class:`RecordError` saying which value is outside its
    physical bounds (NaN and infinities included)."""
    if not (abs(x) <= MAX_ODOM_POSITION_M and abs(y) <= MAX_ODOM_POSITION_M):  # NaN fails every comparison
        raise RecordError(f"odometry position ({x:.6g}, {y:.6g}) is not within ±{MAX_ODOM_POSITION_M:g} m")
    if not (abs(speed) <= MAX_ODOM_SPEED and abs(yaw_rate) <= MAX_ODOM_SPEED):
        raise RecordError(f"odometry speed {speed:.6g} m/s or yaw rate {yaw_rate:.6g} rad/s is not within "
                          f"±{MAX_ODOM_SPEED:g}")
    if not abs(qx * qx + qy * qy + qz * qz + qw * qw - 1.0) <= QUATERNION_TOLERANCE:  # 1e308 squares to inf
        raise RecordError(f"odometry orientation ({qx:.6g}, {qy:.6g}, {qz:.6g}, {qw:.6g}) is not a unit quaternion")
    return float(x), float(y), yaw_from_quaternion(qx, qy, qz, qw), float(speed)


def stamp_ns(header) -> int:
    """Nanoseconds of a std_msgs/Header stamp (rclpy or rosbags message)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def split_ns(t_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time (sec, nanosec) of a nanosecond stamp."""
    return divmod(int(t_ns), 1_000_000_000)
