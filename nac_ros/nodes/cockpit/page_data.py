"""What the page is sent, made from untrusted messages (each bounded before use), and the name of a
new recording."""
from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
from nav_msgs.msg import Odometry

from nac_ros.bags.images import decode_image
from nac_ros.bags.schema import MAX_DESCRIPTION_BYTES, RecordError, odometry_pose, parse_json
from sim.track import Track

IMAGE_HEADER = struct.Struct("<HHB3x")  # width, height, channels; then the pixels, row-major


def parse_description(text: str) -> dict:
    """A ``track/description`` message as the page draws it: the track sim/track.py rebuilds from it (its
    bounds checked), described again; RecordError (one line) otherwise."""
    description = parse_json(text, "track/description", MAX_DESCRIPTION_BYTES)
    try:
        return Track.from_description(description).description()
    except ValueError as exc:
        raise RecordError(f"track/description: {exc}") from None


def bag_path(bag_dir: Path, when: time.struct_time, prefix: str = "teleop") -> Path:
    """``bag_dir/teleop-YYYYmmdd-HHMMSS``, with ``-2``, ``-3``, … if that name is taken."""
    base = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S', when)}"
    path, n = bag_dir / base, 1
    while path.exists():
        n += 1
        path = bag_dir / f"{base}-{n}"
    return path


def image_packet(msg) -> bytes:
    """A camera frame as the page draws it: IMAGE_HEADER + grey or RGB pixels."""
    pixels = decode_image(msg.height, msg.width, msg.encoding, msg.step, msg.data)
    if pixels.ndim == 3:
        pixels = pixels[..., 2::-1] if msg.encoding.startswith("bgr") else pixels[..., :3]
    channels = 1 if pixels.ndim == 2 else 3
    return IMAGE_HEADER.pack(msg.width, msg.height, channels) + np.ascontiguousarray(pixels).tobytes()


def odom_dict(msg: Odometry) -> dict:
    """What the page shows of an odometry message; RecordError if it is outside physical bounds."""
    q, pos, twist = msg.pose.pose.orientation, msg.pose.pose.position, msg.twist.twist
    x, y, yaw, speed = odometry_pose(pos.x, pos.y, q.x, q.y, q.z, q.w, twist.linear.x, twist.angular.z)
    return {"x": x, "y": y, "yaw": yaw, "speed": speed, "yaw_rate": float(twist.angular.z),
            "stamp_ns": msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec}
