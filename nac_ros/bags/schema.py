"""What one control step puts on the wire: the content of every message, independent of rclpy.

sim_node fills rclpy messages from these, and ``nac-demos`` fills rosbags messages from the same
functions, so a bag written in-process has exactly the schema of a recorded one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import actions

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
    behaviour_prob: float | None = None,
) -> dict:
    """The ``episode/step`` JSON object (field list: ``nac_ros.bags.topics.EPISODE_STEP_FIELDS``)."""
    if not 0 <= int(action) < actions.NUM_ACTIONS:
        raise ValueError(f"action must be 0..{actions.NUM_ACTIONS - 1}, got {action}")
    extra = {} if behaviour_prob is None else {"behaviour_prob": float(behaviour_prob)}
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


def stamp_ns(header) -> int:
    """Nanoseconds of a std_msgs/Header stamp (rclpy or rosbags message)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def split_ns(t_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time (sec, nanosec) of a nanosecond stamp."""
    return divmod(int(t_ns), 1_000_000_000)
