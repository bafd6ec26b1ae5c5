"""Decoding a bag's messages, in one pass in bag order, into what the alignment rules read.

* **Observations** — camera images (any size or encoding, to the policy's square mono8 frame by
  nac_ros/bags/images.py's rule), each decoded once into the read's ``ObservationStore``
  (nac_ros/bags/frames.py), and odometry poses within ``schema.odometry_pose``'s physical bounds,
  both by header stamp.
* **Step records** — ``episode/step`` JSON parsed and checked by schema.py, keeping only the fields the
  rules read.
* **Commands and rewards** — ``cmd_vel`` Twists (non-finite values refused), ``cmd_action`` indices
  0..8, ``reward`` values within the schema's bound, as arrivals in bag order for the by-arrival rule.
* **Twist clamps** — a finite ``linear_x`` / ``angular_z`` outside the Twist semantics is clamped and
  counted by reason (``CLAMP_*``; nac_ros/bags/reader.py's docstring, "Twist").
* **Track description** — the JSON, and the ``Track`` built from it.

Every problem is a :class:`~nac_ros.bags.bagfile.BagError` naming the bag and the message.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.highlevel import AnyReader

from nac_ros.bags.bagfile import EXPECTED_TYPES, BagError, BagTopics
from nac_ros.bags.frames import ObservationStore
from nac_ros.bags.images import ImageFormatError, convert_message, image_format
from nac_ros.bags.schema import (
    MAX_ABS_REWARD,
    MAX_DESCRIPTION_BYTES,
    MAX_RECORD_BYTES,
    RecordError,
    check_step_record,
    odometry_pose,
    parse_json,
    stamp_ns,
)
from sim import actions
from sim.track import Track

# Why a Twist value was clamped (DemoDataset.clamped counts them; reader.py's docstring, "Twist")
CLAMP_LINEAR = f"linear_x out of 0..{actions.MAX_SPEED:g} m/s"
CLAMP_ANGULAR = f"angular_z out of ±{actions.YAW_RATE:g} rad/s"


@dataclass
class Odom:
    """An odometry message as the rules use it: pose (within schema.odometry_pose's bounds) and speed."""

    x: float
    y: float
    yaw: float
    speed: float


@dataclass
class Decoded:
    """What one pass over a bag's messages gives: observations by header stamp (a repeated stamp keeps
    its first message; images as rows of the read's frame array), arrivals in message order for the
    by-arrival rule (None for a bag with step records: unused), step records, description."""

    store: ObservationStore
    images: dict[int, int] = field(default_factory=dict)
    odoms: dict[int, Odom] = field(default_factory=dict)
    arrivals: list[tuple[int, str, object]] | None = field(default_factory=list)  # (bag time, kind, value)
    records: list[dict] = field(default_factory=list)
    description: dict | None = None
    image_format: tuple[int, int, str] | None = None  # (width, height, encoding) of the first image
    clamped: Counter = field(default_factory=Counter)  # Twist values clamped, by reason (CLAMP_*)

    def add_image(self, path: Path, msg, t: int, image_size: int, image_fit: str) -> None:
        try:  # an Image's fields, or a CompressedImage's size and kind from its header
            fmt = image_format(msg)
        except ImageFormatError as exc:
            raise BagError(f"{path}: image at {t} ns: {exc}") from exc
        if self.image_format is None:
            self.image_format = fmt
        elif fmt != self.image_format:
            first = self.image_format
            raise BagError(f"{path}: images of inconsistent size: {first[0]}x{first[1]} "
                           f"{first[2]} first, then {fmt[0]}x{fmt[1]} {fmt[2]} at {t} ns")
        stamp = stamp_ns(msg.header)
        if stamp not in self.images:  # decode each frame once, however often it was sent
            try:
                self.images[stamp] = self.store.add_frame(
                    convert_message(msg, size=image_size, target="mono8", fit=image_fit))
            except ImageFormatError as exc:
                raise BagError(f"{path}: image at {t} ns: {exc}") from exc
        if self.arrivals is not None:
            self.arrivals.append((t, "obs_image", stamp))

    def add_odom(self, path: Path, topic: str, msg, t: int) -> None:
        stamp = stamp_ns(msg.header)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        try:  # the one rule for untrusted odometry (the nodes apply it too)
            pose = odometry_pose(p.x, p.y, q.x, q.y, q.z, q.w, msg.twist.twist.linear.x, msg.twist.twist.angular.z)
        except RecordError as exc:
            raise BagError(f"{path}: {topic} message at {t} ns: {exc}") from None
        self.odoms.setdefault(stamp, Odom(*pose))
        if self.arrivals is not None:
            self.arrivals.append((t, "obs_odom", stamp))


def decode_messages(reader: AnyReader, path: Path, names: BagTopics, lossless: bool, obs: str, reward: str,
                    image_size: int, image_fit: str, store: ObservationStore) -> Decoded:
    """Decode the topics this read uses, in one pass in bag order."""
    wanted = {getattr(names, k) for k in EXPECTED_TYPES}
    if lossless:  # lossless rule: commands and rewards are in the records
        wanted -= {names.cmd_vel, names.cmd_action, names.reward}
    if obs == "state":  # states come from odometry alone
        wanted.discard(names.image)
    elif lossless and reward == "bag":  # odometry only serves state, recomputed rewards and reset detection
        wanted.discard(names.odom)
    got = Decoded(store, arrivals=None if lossless else [])
    connections = [c for c in reader.connections if c.topic in wanted]
    for conn, t, raw in reader.messages(connections=connections):
        msg = reader.deserialize(raw, conn.msgtype)
        topic = conn.topic
        if topic == names.image:
            got.add_image(path, msg, t, image_size, image_fit)
        elif topic == names.odom:
            got.add_odom(path, topic, msg, t)
        elif topic == names.episode_step:
            got.records.append(_step_record(path, f"{topic} message at {t} ns", msg.data, got.clamped))
        elif topic == names.track:
            got.description = _json(path, topic, msg.data, MAX_DESCRIPTION_BYTES)
        elif topic == names.cmd_vel:
            got.arrivals.append((t, "cmd_vel", _command(path, f"{topic} message at {t} ns", msg, got.clamped)))
        elif topic == names.cmd_action:
            if not 0 <= msg.data < actions.NUM_ACTIONS:
                raise BagError(f"{path}: {topic} message at {t} ns: action {msg.data} is not 0..{actions.NUM_ACTIONS - 1}")
            got.arrivals.append((t, "cmd_action", int(msg.data)))
        elif topic == names.reward:
            if not abs(msg.data) <= MAX_ABS_REWARD:
                raise BagError(f"{path}: {topic} message at {t} ns: reward {float(msg.data)!r} is not a number "
                               f"within ±{MAX_ABS_REWARD:g}")
            got.arrivals.append((t, "reward", float(msg.data)))
    return got


def _json(path: Path, what: str, text: str, max_bytes: int):
    try:
        return parse_json(text, what, max_bytes)
    except RecordError as exc:
        raise BagError(f"{path}: {exc}") from exc


# The step record fields the alignment rules read; a record keeps only these (one key object for all of
# them): a whole record with its reward terms is ~2.4 kB in memory, a third of the frame it refers to.
_RECORD_FIELDS = ("episode", "step", "obs_stamp_ns", "next_obs_stamp_ns", "action", "linear_x", "reward", "damage",
                  "behaviour_prob", "terminated", "mistake", "actor", "policy_action")


def _clamp_twist(linear_x, angular_z, clamped: Counter) -> tuple:
    """A finite Twist's values clamped to the Twist semantics (set-point 0..MAX_SPEED, yaw rate within
    ±YAW_RATE), each clamp counted in ``clamped``; anything else (NaN, a string) is returned as is."""
    if type(linear_x) in (int, float) and math.isfinite(linear_x) and not 0 <= linear_x <= actions.MAX_SPEED:
        linear_x = min(max(linear_x, 0.0), actions.MAX_SPEED)
        clamped[CLAMP_LINEAR] += 1
    if type(angular_z) in (int, float) and math.isfinite(angular_z) and not abs(angular_z) <= actions.YAW_RATE:
        angular_z = min(max(angular_z, -actions.YAW_RATE), actions.YAW_RATE)
        clamped[CLAMP_ANGULAR] += 1
    return linear_x, angular_z


def _command(path: Path, what: str, msg, clamped: Counter) -> tuple[float, float]:
    """A cmd_vel Twist as (linear_x, angular_z): clamped to the Twist semantics, refused if not finite."""
    for name, v in (("linear.x", msg.linear.x), ("angular.z", msg.angular.z)):
        if not math.isfinite(v):
            raise BagError(f"{path}: {what}: {name} is {v!r}, not a finite number")
    return _clamp_twist(float(msg.linear.x), float(msg.angular.z), clamped)


def _step_record(path: Path, what: str, text: str, clamped: Counter) -> dict:
    """A parsed and checked step record: a non-finite reward, an action of 3.7 or a missing field is
    refused naming the message, never trained on; a finite Twist outside its semantics is clamped."""
    record = _json(path, what, text, MAX_RECORD_BYTES)
    if isinstance(record, dict):
        twist = _clamp_twist(record.get("linear_x"), record.get("angular_z"), clamped)
        record.update((k, v) for k, v in zip(("linear_x", "angular_z"), twist) if k in record)
    try:
        check_step_record(record)
    except RecordError as exc:
        raise BagError(f"{path}: {what}: {exc}") from exc
    return {k: record[k] for k in _RECORD_FIELDS if k in record}


def track_of(description: dict | None, path: Path) -> Track | None:
    if description is None:
        return None
    try:
        return Track.from_description(description)
    except (KeyError, TypeError, ValueError) as exc:
        raise BagError(f"{path}: track description cannot be used: {exc}") from exc
