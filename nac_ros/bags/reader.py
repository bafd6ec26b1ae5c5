"""Read demonstration bags (rosbag2, MCAP or sqlite3, through rosbags' AnyReader) into episodes.

Two alignment rules turn messages into transitions ``(s, a, r, s', terminated, truncated)``:

* **Lossless** — the bag has ``episode/step`` (every bag sim_node + recorder_node or ``nac-demos``
  writes, and ``ros2 bag record`` of the same topics). Each record names the header stamps of the
  observation before and after its step; images and odometry are looked up by header stamp, so bag
  timestamps and message order do not matter and repeated observations (the lock-step sim re-sends
  while idle) collapse. The action, reward, damage and episode end come from the record. A
  recording that starts or stops mid-episode, or misses a record, gives partial episodes that end
  truncated.
* **By arrival** — no ``episode/step`` (e.g. a bag of only camera, odom and cmd_vel). Messages are
  taken in bag order (by time; ties in the order they were written). A command's observation is the
  last one received before it (for an episode's first command) or the previous command's next
  observation; its next observation is the first one received after it and before the next command
  (a command with none is skipped). The action is ``cmd_action`` received within 50 ms of the Twist,
  else decoded from the Twist by sim/actions.py's rule. An episode ends where the car's odometry
  jumps by more than 1 m between commands (a reset); every episode ends ``truncated`` (the bag cannot
  tell a terminal) and damage counts as 0. Rewards come from the first ``reward`` message after each
  command, or are recomputed from odometry and the track description.

``reward="bag"`` keeps the recorded reward; ``"lane"`` or ``"speed2"`` recomputes it from the
odometry after the step, the recorded damage and the track description (``sim.reward``).
``obs="state"`` rebuilds the state vectors from odometry and the track description
(``sim.observation.state_observations``, all of a bag's at once), with the speed set-point from the
previous command.

Camera images may be ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` (JPEG/PNG, e.g.
``--topic-image /camera/image_raw/compressed``); any size or encoding becomes the policy's square
mono8 frame by nac_ros/bags/images.py's rule (``image_fit``, default ``center_crop``), the same rule
policy_node applies to live images.

Twist. A record's (or, by arrival, a ``cmd_vel``'s) finite ``linear_x`` / ``angular_z`` outside the
Twist semantics (set-point 0..MAX_SPEED, yaw rate ±YAW_RATE, sim/actions.py) is clamped to them and
counted (``DemoDataset.clamped``, a line of the summary), not the bag refused: another sim may record
the raw command (5000 m/s), and a sim tracks the set-point it clamps, which is what the reader derives
from ``linear_x`` anyway; the action comes from the record. Non-finite values are refused, naming the
message, as are odometry outside ``schema.odometry_pose``'s physical bounds, rewards beyond the
schema's bound and action indices beyond 8.

Memory. Each frame is decoded once, straight into one array preallocated for all the bags of a read
(one row per camera message, from the bags' metadata; the rows of re-sent frames are never touched,
so the OS never backs them), and that array is then put in replay slot order in place: the episodes'
``observations`` are consecutive views of it, which ``ReplayBuffer.from_episodes(..., release=True)``
adopts as its frame store instead of copying. Topics a read does not use are not decoded (no images
for ``obs="state"``, no odometry for lossless ``pixels`` with the bag's reward). What a bag declares is
checked before it sizes anything (nac_ros/bags/limits.py): message counts against what its files can
hold (at least limits.MIN_MESSAGE_BYTES a message: a metadata.yaml claiming 10^15 images is refused),
each MCAP chunk the read will decompress against its file, limits.MAX_CHUNK_BYTES and the compression's
ratio, and chunks with overlapping time ranges (rosbags holds them at once) against
limits.MAX_OPEN_CHUNK_BYTES; rosbags' decompressors are replaced by ones that stop at the declared
size, so a chunk that expands past it is refused having produced one byte more.

Every problem is a :class:`BagError` whose message starts with the bag's path.
"""
from __future__ import annotations

import bisect
import math
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rosbags.rosbag2.reader as _rosbag2_reader
import rosbags.rosbag2.storage_mcap as _storage_mcap
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import limits, topics
from nac_ros.bags.images import DEFAULT_IMAGE_FIT, ImageFormatError, check_fit, convert_message, image_format
from nac_ros.bags.schema import (MAX_ABS_REWARD, MAX_DESCRIPTION_BYTES, MAX_RECORD_BYTES, RecordError,
                                 check_step_record, odometry_pose, parse_json, stamp_ns)
from sim import actions
from sim.observation import state_observations
from sim.episode import Episode
from sim.reward import REWARD_KINDS, compute_reward
from sim.track import Track

OBS_MODES = ("pixels", "state")
REWARD_SOURCES = ("bag", *REWARD_KINDS)
RESET_JUMP_M = 1.0
ACTION_MATCH_NS = 50_000_000
# Why a Twist value was clamped (DemoDataset.clamped counts them; module docstring, "Twist")
CLAMP_LINEAR = f"linear_x out of 0..{actions.MAX_SPEED:g} m/s"
CLAMP_ANGULAR = f"angular_z out of ±{actions.YAW_RATE:g} rad/s"


class BagError(ValueError):
    """A bag that cannot be turned into demonstrations; the message names the file and the problem."""


class _BoundedZstd:
    """rosbags' zstd module as its per-message decompression (rosbag2 ``compression_mode: message``)
    sees it: a message decompresses to at most limits.MAX_MESSAGE_BYTES."""

    def __init__(self, module) -> None:
        self._module = module

    def __getattr__(self, name: str):
        return getattr(self._module, name)

    def decompress(self, data: bytes) -> bytes:
        raw = limits.decompress_bounded(data, "zstd", limits.MAX_MESSAGE_BYTES, "compressed message")
        if len(raw) > limits.MAX_MESSAGE_BYTES:
            raise limits.ChunkError(f"compressed message of {len(data)} bytes expands to more than "
                                    f"{limits.MAX_MESSAGE_BYTES} bytes")
        return raw


def _bound_rosbags_decompression() -> None:
    """rosbags decompresses an MCAP chunk (and a message of a bag compressed per message) with no bound
    on its output and checks the size afterwards: a 64 KB zstd chunk fills 2 GiB first. Its
    decompressors become limits.py's, which stop at the size the chunk declares (rosbags is pinned:
    if its hooks move, importing the reader fails here rather than reading unbounded)."""
    table = getattr(_storage_mcap, "DECOMPRESSORS", None)
    if not isinstance(table, dict) or set(table) != {"", "lz4", "zstd"} or not hasattr(_rosbag2_reader, "zstd"):
        raise ImportError("rosbags' decompressors are not where nac_ros/bags/reader.py bounds them")
    for compression in ("", "lz4", "zstd"):
        table[compression] = lambda data, size, c=compression: limits.decompress_chunk(data, c, size)
    if not isinstance(_rosbag2_reader.zstd, _BoundedZstd):
        _rosbag2_reader.zstd = _BoundedZstd(_rosbag2_reader.zstd)


_bound_rosbags_decompression()


@dataclass
class BagEpisode(Episode):
    """An episode read from a bag, with where it is in the bag (for nac-inspect's timelines and frames)."""

    obs_stamps_ns: np.ndarray | None = None  # (T+1,) int64 header stamps of s_0 .. s_T
    mistakes: np.ndarray | None = None  # (T,) bool: the step record's optional ``mistake`` flag; None if absent
    record_ids: np.ndarray | None = None  # (T, 2) int64 (episode, step) of each step record; None by arrival


# What a bag is read from: each BagTopics field is one of topics.py's topics (name and type fixed there).
READ_TOPICS = {
    "image": topics.IMAGE,
    "odom": topics.ODOM,
    "cmd_vel": topics.CMD_VEL,
    "cmd_action": topics.CMD_ACTION,
    "reward": topics.REWARD,
    "episode_step": topics.EPISODE_STEP,
    "track": topics.TRACK_DESCRIPTION,
}
EXPECTED_TYPES = {key: spec.msgtype for key, spec in READ_TOPICS.items()}
# the camera topic may also be image_transport's compressed one (JPEG/PNG: a real camera's bag)
ACCEPTED_TYPES = {**{key: (t,) for key, t in EXPECTED_TYPES.items()},
                  "image": (topics.IMAGE.msgtype, topics.IMAGE_COMPRESSED.msgtype)}


@dataclass(frozen=True)
class BagTopics:
    """Topic names to read (override for bags recorded under other names or namespaces)."""

    image: str = topics.IMAGE.absolute
    odom: str = topics.ODOM.absolute
    cmd_vel: str = topics.CMD_VEL.absolute
    cmd_action: str = topics.CMD_ACTION.absolute
    reward: str = topics.REWARD.absolute
    episode_step: str = topics.EPISODE_STEP.absolute
    track: str = topics.TRACK_DESCRIPTION.absolute


@dataclass
class DemoDataset:
    """The episodes of one or more bags, with statistics taken when it was read: they stay valid when
    the episodes are moved into a replay buffer (``ReplayBuffer.from_episodes(..., release=True)``).
    ``read_bags`` gives the episodes' observations as consecutive rows of one array (module docstring,
    "Memory")."""

    episodes: list[Episode]
    obs_mode: str
    obs_shape: tuple[int, ...]
    obs_dtype: np.dtype
    reward: str  # "bag" or the recomputed kind
    track_description: dict | None
    sources: list[str] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # step records dropped, by reason (reader.DROP_*)
    clamped: dict[str, int] = field(default_factory=dict)  # Twist values clamped, by reason (reader.CLAMP_*)
    transitions: int = field(init=False)
    returns: np.ndarray = field(init=False, repr=False)
    episode_lengths: np.ndarray = field(init=False, repr=False)
    episode_ends: dict[str, int] = field(init=False)
    actions: np.ndarray = field(init=False, repr=False)  # histogram over the 9 actions

    def __post_init__(self) -> None:
        self.episode_lengths = np.array([len(ep) for ep in self.episodes])
        self.transitions = int(self.episode_lengths.sum())
        self.returns = np.array([ep.episode_return for ep in self.episodes])
        self.episode_ends = dict(Counter("terminated" if ep.terminated else "truncated" for ep in self.episodes))
        self.actions = np.zeros(actions.NUM_ACTIONS, dtype=np.int64)
        for ep in self.episodes:
            self.actions += np.bincount(ep.actions, minlength=actions.NUM_ACTIONS)

    def action_histogram(self) -> np.ndarray:
        return self.actions

    def summary(self) -> str:
        ret, hist = self.returns, self.actions
        total = max(int(hist.sum()), 1)
        lines = [
            f"dataset: {len(self.sources)} bag(s), {len(self.returns)} episodes, {self.transitions} transitions, "
            f"obs={self.obs_mode} {self.obs_shape}, reward={self.reward}",
            f"  episode ends: {self.episode_ends}",
            *([f"  {_dropped_text(self.dropped)}; the cockpit's bag list counts every step record, so it shows "
               f"{sum(self.dropped.values())} more"] if self.dropped else []),
            *([f"  {_clamped_text(self.clamped)}"] if self.clamped else []),
            f"  return: mean {ret.mean():.2f}  std {ret.std():.2f}  min {ret.min():.2f}  max {ret.max():.2f}",
            f"  episode length: mean {self.episode_lengths.mean():.1f}",
            "  actions: " + "  ".join(f"{actions.ACTION_NAMES[a]} {100 * hist[a] / total:.1f}%" for a in range(len(hist))),
        ]
        return "\n".join(lines)


@dataclass
class _Odom:
    x: float
    y: float
    yaw: float
    speed: float


def _open(path: Path) -> AnyReader:
    from nac_ros.bags.crashsafe import recording_in_progress  # a bag still being recorded is not a crashed one

    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        if not any(path.glob("*.mcap")) and not any(path.glob("*.db3")):
            raise BagError(f"{path}: not a rosbag2 folder (no metadata.yaml, .mcap or .db3 file)")
        if live := recording_in_progress(path):
            raise BagError(f"{path}: {live}; stop the recording first, then read it")
        raise BagError(f"{path}: the recording was never closed (no metadata.yaml: recorder killed?); "
                       f"repair it with `nac-bag reindex {path}`")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable storage
        if "end magic is invalid" in str(exc) and (live := recording_in_progress(path)):
            raise BagError(f"{path}: {live}; stop the recording first, then read it") from exc
        if "end magic is invalid" in str(exc):  # an MCAP file without its summary (nac_ros/bags/repair.py repairs it)
            raise BagError(f"{path}: cannot open bag: the recording was never closed (no MCAP summary); repair "
                           f"it with `nac-bag reindex {path if path.is_dir() else path.parent}`") from exc
        raise BagError(f"{path}: cannot open bag: {exc}") from exc
    return reader


def _storages(reader: AnyReader) -> list:
    """The storage readers (rosbags' McapReader / Sqlite3Reader, one per file) behind an open bag."""
    found = []
    for bag in reader.readers:
        storage = bag.storage
        found += getattr(storage, "storages", None) or [storage]  # a folder's files, or the one file
    return found


def _check_declared(reader: AnyReader, path: Path, names: BagTopics) -> None:
    """Refuse, before anything is allocated or decompressed for them, a bag whose metadata declares more
    messages than its files can hold, or whose MCAP chunk index declares chunks no writer produces
    (limits.py): what is later sized by these numbers stays proportional to the bag's real size."""
    files = _storages(reader)
    size = sum(Path(s.path).stat().st_size for s in files)
    counts = [c.msgcount for c in reader.connections]
    if not all(type(n) is int and n >= 0 for n in counts):
        raise BagError(f"{path}: the bag's metadata declares message counts that are not counts: "
                       f"{sorted({repr(n) for n in counts if type(n) is not int or n < 0})[:3]}")
    declared = sum(counts)
    if declared > size // limits.MIN_MESSAGE_BYTES:
        raise BagError(f"{path}: the bag's metadata declares {declared} messages, more than its storage files "
                       f"({size} bytes) can hold (a message takes at least {limits.MIN_MESSAGE_BYTES} bytes): "
                       f"corrupt or hostile metadata; refusing it")
    read = {getattr(names, key) for key in READ_TOPICS}
    for storage in files:
        chunks = getattr(storage, "chunks", None)  # an MCAP file's chunk index (None: sqlite3)
        if chunks:
            wanted = {c.id for c in storage.connections if c.topic in read}
            _check_chunks(path, Path(storage.path), [c for c in chunks if wanted & c.channel_count.keys()])


def _check_chunks(path: Path, file: Path, chunks: list) -> None:
    """The chunks the read will decompress, as the MCAP summary declares them: inside the file, sizes
    within limits.py's bounds, and no more declared bytes open at once (rosbags holds the chunks whose
    time ranges overlap together) than limits.MAX_OPEN_CHUNK_BYTES."""
    file_size = file.stat().st_size
    for c in chunks:
        where = f"{path}: chunk at offset {c.chunk_start_offset} of {file.name}"
        if not (0 <= c.chunk_start_offset and 0 <= c.compressed_size <= c.chunk_length
                and c.chunk_start_offset + c.chunk_length <= file_size):
            raise BagError(f"{where} declares {c.chunk_length} bytes ({c.compressed_size} compressed) beyond the "
                           f"file's {file_size} bytes: corrupt chunk index; refusing it")
        problem = limits.chunk_problem(c.compression, c.uncompressed_size, c.compressed_size)
        if problem:
            raise BagError(f"{where} {problem}: a decompression bomb or a corrupt index; refusing it before "
                           f"decompressing")
    events = sorted([(c.message_start_time, 0, c.uncompressed_size) for c in chunks]
                    + [(c.message_end_time, 1, -c.uncompressed_size) for c in chunks])  # opens before closes
    open_bytes = 0
    for t, _, change in events:
        open_bytes += change
        if open_bytes > limits.MAX_OPEN_CHUNK_BYTES:
            raise BagError(f"{path}: chunks of {file.name} overlapping at {t} ns declare {open_bytes} bytes "
                           f"uncompressed, more than the {limits.MAX_OPEN_CHUNK_BYTES} a reader may hold at once; "
                           f"refusing it")


def bag_topic_names(path: str | Path) -> set[str]:
    """The topics a bag holds; :class:`BagError` if it cannot be opened."""
    reader = _open(Path(path))
    try:
        return {c.topic for c in reader.connections}
    finally:
        reader.close()


def read_bag(path: str | Path, *, obs: str = "pixels", reward: str = "bag", topics: BagTopics = BagTopics(),
             image_size: int = 84, image_fit: str = DEFAULT_IMAGE_FIT) -> tuple[list[Episode], dict | None, dict[str, int]]:
    """Episodes of one bag, its track description (or None), and how many step records were dropped
    for want of their observation, by reason."""
    data = read_bags([path], obs=obs, reward=reward, topics=topics, image_size=image_size, image_fit=image_fit)
    return data.episodes, data.track_description, data.dropped


def _read_guarded(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics, image_size: int,
                  image_fit: str, store: _Observations):
    """:func:`_read` with every failure turned into one :class:`BagError` naming the bag."""
    try:
        return _read(reader, path, obs, reward, names, image_size, image_fit, store)
    except BagError:
        raise
    except Exception as exc:  # a truncated chunk or a message that does not deserialize
        if "checksum mismatch" in str(exc):  # rosbags checks the MCAP chunk CRCs our writers record
            raise BagError(f"{path}: corrupt bag: a chunk fails its CRC check (flipped bytes?); refusing to "
                           f"read altered data") from exc
        if isinstance(exc, limits.ChunkError):  # the bounded decompressors (_bound_rosbags_decompression)
            raise BagError(f"{path}: cannot read messages: a {exc} (a corrupt or hostile bag); refusing it") from exc
        raise BagError(f"{path}: cannot read messages: {type(exc).__name__}: {exc}") from exc


def _read(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics, image_size: int, image_fit: str,
          store: _Observations):
    present = _check_topics(reader, path, obs, reward, names)
    decoded = _collect(reader, path, names, names.episode_step in present, obs, reward, image_size, image_fit, store)
    ctx = _Context(path, obs, reward, decoded.images, decoded.odoms, _track_of(decoded.description, path), store)
    if decoded.records:
        episodes = _lossless(ctx, decoded.records)
    else:
        episodes = _by_arrival(ctx, sorted(decoded.arrivals or [], key=lambda a: a[0]))  # [] if no record came
    if obs == "state":
        store.compute_states(ctx.track)  # this bag's states, before the next bag brings its own track
    if not episodes:
        why = f" ({_dropped_text(ctx.dropped)})" if ctx.dropped else ""
        raise BagError(f"{path}: no complete transition in the bag{why}")
    return episodes, decoded.description, dict(ctx.dropped), dict(decoded.clamped)


def _clamped_text(clamped: dict[str, int]) -> str:
    total = sum(clamped.values())
    reasons = "; ".join(f"{n}: {why}" for why, n in clamped.items())
    return (f"clamped {total} Twist value{'s' if total != 1 else ''} to their semantics by the set-point rule "
            f"of sim/actions.py ({reasons})")


def _dropped_text(dropped: dict[str, int]) -> str:
    total = sum(dropped.values())
    reasons = "; ".join(f"{n}: {why}" for why, n in dropped.items())
    return f"dropped {total} step record{'s' if total != 1 else ''} without their observations ({reasons})"


def _check_topics(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics) -> dict[str, str]:
    """The bag's topics (name -> type), after checking that the ones this read needs are there, with
    the expected types, and that the observation topic is not empty (before decoding anything)."""
    present = {c.topic: c.msgtype for c in reader.connections}
    listing = ", ".join(f"{t} [{m}]" for t, m in sorted(present.items())) or "no topics"
    for key, msgtypes in ACCEPTED_TYPES.items():
        topic = getattr(names, key)
        if topic in present and present[topic] not in msgtypes:
            raise BagError(f"{path}: topic {topic} has type {present[topic]}, expected {' or '.join(msgtypes)}")
    obs_topic = names.image if obs == "pixels" else names.odom
    need = [obs_topic] + ([names.odom, names.track] if obs == "state" else [])
    if reward != "bag":
        need += [names.odom, names.track]
    if names.episode_step not in present:  # by arrival: commands and rewards come from their own topics
        if names.cmd_vel not in present and names.cmd_action not in present:
            need.append(f"{names.cmd_vel} or {names.cmd_action}")
        if reward == "bag" and names.reward not in present:
            need.append(f"{names.reward} (or pass a reward kind to recompute it)")
    missing = [t for t in dict.fromkeys(need) if t not in present]
    if missing:
        raise BagError(f"{path}: required topic(s) missing: {', '.join(missing)}; the bag has: {listing}")
    if sum(c.msgcount for c in reader.connections if c.topic == obs_topic) == 0:
        raise BagError(f"{path}: topic {obs_topic} has no messages (empty bag?)")
    return present


class _Observations:
    """Where one read's observations go as they are decoded, each once: camera frames into one
    preallocated (rows, size, size) uint8 array; state vectors as the poses they are computed from,
    turned into vectors a bag at a time (:meth:`compute_states`: one batched call costs 20-40x less a
    pose than a call per pose); an episode holds their row numbers until :meth:`in_slot_order` turns
    the rows into one array in replay slot order."""

    def __init__(self, frame_rows: int, image_size: int) -> None:
        # np.zeros is lazily backed: rows of re-sent frames (one stamp, several messages) cost nothing
        self.frames = np.zeros((max(frame_rows, 1), image_size, image_size), dtype=np.uint8)
        self.frames_used = 0
        self.states: list[np.ndarray] = []  # (n, D) blocks of computed state rows, one per bag
        self.state_rows = 0  # rows handed out: computed + pending
        self.pending = array("d")  # (x, y, yaw, speed, set-point) of each pending row, flat: 40 bytes a row

    def add_frame(self, frame: np.ndarray) -> int:
        if self.frames_used == len(self.frames):  # more frames than the metadata counted: grow (a copy)
            self.frames = np.concatenate([self.frames, np.zeros_like(self.frames[: len(self.frames) // 2 + 1])])
        self.frames[self.frames_used] = frame
        self.frames_used += 1
        return self.frames_used - 1

    def add_state(self, odom: _Odom, setpoint: float) -> int:
        """The row of the state at this pose; it is computed by the next :meth:`compute_states`."""
        self.pending.extend((odom.x, odom.y, odom.yaw, odom.speed, setpoint))
        self.state_rows += 1
        return self.state_rows - 1

    def compute_states(self, track: Track) -> None:
        """The pending rows' state vectors, all at once, on ``track`` (that of the bag they came from)."""
        if self.pending:
            self.states.append(state_observations(track, *np.frombuffer(self.pending, dtype=float).reshape(-1, 5).T))
            self.pending = array("d")

    def in_slot_order(self, obs: str, order: np.ndarray) -> np.ndarray:
        """The observations of rows ``order`` (one per replay slot), as one array."""
        if obs == "state":
            return np.concatenate(self.states)[order]
        return _gather_in_place(self.frames, order)


_MOVE_ROWS = 1024  # frames moved per block by _gather_in_place (7 MB of 84x84 frames)


def _gather_in_place(frames: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``frames[order]`` without a second copy of the frames. Frames are decoded in bag order and the
    slots follow it episode by episode, so a slot's frame lies at or after the slot (order[i] >= i):
    moving the rows front to back, a block at a time, never overwrites a row a later slot still needs.
    Otherwise (episodes out of bag order, a frame reused by the by-arrival rule) a gathered copy."""
    n = len(order)
    if n > len(frames) or np.any(order < np.arange(n)):
        return frames[order]
    for lo in range(0, n, _MOVE_ROWS):
        src = order[lo:lo + _MOVE_ROWS]
        if not np.array_equal(src, np.arange(lo, lo + len(src))):  # rows already in place stay
            frames[lo:lo + len(src)] = frames[src]  # fancy indexing reads the block before writing it
    return frames[:n]


@dataclass
class _Decoded:
    """What one pass over a bag's messages gives: observations by header stamp (a repeated stamp keeps
    its first message; images as rows of the read's frame array), arrivals in message order for the
    by-arrival rule (None for a bag with step records: unused), step records, description."""

    store: _Observations
    images: dict[int, int] = field(default_factory=dict)
    odoms: dict[int, _Odom] = field(default_factory=dict)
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
        self.odoms.setdefault(stamp, _Odom(*pose))
        if self.arrivals is not None:
            self.arrivals.append((t, "obs_odom", stamp))


def _collect(reader: AnyReader, path: Path, names: BagTopics, lossless: bool, obs: str, reward: str,
             image_size: int, image_fit: str, store: _Observations) -> _Decoded:
    """Decode the topics this read uses, in one pass in bag order."""
    wanted = {getattr(names, k) for k in EXPECTED_TYPES}
    if lossless:  # lossless rule: commands and rewards are in the records
        wanted -= {names.cmd_vel, names.cmd_action, names.reward}
    if obs == "state":  # states come from odometry alone
        wanted.discard(names.image)
    elif lossless and reward == "bag":  # odometry only serves state, recomputed rewards and reset detection
        wanted.discard(names.odom)
    got = _Decoded(store, arrivals=None if lossless else [])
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


# The step record fields the rules below read; a record keeps only these (one key object for all of
# them): a whole record with its reward terms is ~2.4 kB in memory, a third of the frame it refers to.
_RECORD_FIELDS = ("episode", "step", "obs_stamp_ns", "next_obs_stamp_ns", "action", "linear_x", "reward", "damage",
                  "behaviour_prob", "terminated", "mistake")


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


def _track_of(description: dict | None, path: Path) -> Track | None:
    if description is None:
        return None
    try:
        return Track.from_description(description)
    except (KeyError, TypeError, ValueError) as exc:
        raise BagError(f"{path}: track description cannot be used: {exc}") from exc


@dataclass
class _Context:
    path: Path
    obs: str
    reward: str
    images: dict[int, int]  # stamp -> row in store.frames
    odoms: dict[int, _Odom]
    track: Track | None
    store: _Observations
    dropped: Counter = field(default_factory=Counter)  # step records dropped, by reason

    def has_observation(self, stamp: int, after_step: bool) -> bool:
        """Whether the bag holds what a step needs at ``stamp``: the image or odometry it observes, and
        after the step the odometry a recomputed reward is computed from."""
        if (stamp not in self.images) if self.obs == "pixels" else (stamp not in self.odoms):
            return False
        return not (after_step and self.reward != "bag" and stamp not in self.odoms)

    def observation(self, stamp: int, setpoint: float) -> int:
        """The row in ``store`` of the observation at ``stamp`` (a state vector is computed here)."""
        if self.obs == "pixels":
            if stamp not in self.images:
                raise BagError(f"{self.path}: no camera image with stamp {stamp} ns (a step refers to it)")
            return self.images[stamp]
        return self.store.add_state(self.odom(stamp), setpoint)

    def odom(self, stamp: int) -> _Odom:
        if stamp not in self.odoms:
            raise BagError(f"{self.path}: no odometry with stamp {stamp} ns (a step refers to it)")
        return self.odoms[stamp]

    def recomputed_reward(self, next_stamp: int, damage: float) -> float:
        o = self.odom(next_stamp)
        r, _ = compute_reward(self.reward, self.track, o.x, o.y, o.yaw, o.speed, damage)
        return float(r)


def _episode(ctx: _Context, obs: list, acts: list, rews: list, mus: list, terminated: bool, truncated: bool,
             stamps: list[int], steps: list[dict] | None = None) -> BagEpisode:
    mistakes = record_ids = None
    if steps is not None:
        record_ids = np.array([(int(r["episode"]), int(r["step"])) for r in steps], dtype=np.int64)
        if any("mistake" in r for r in steps):
            mistakes = np.array([bool(r.get("mistake", False)) for r in steps], dtype=bool)
    # observations: rows in ctx.store until read_bags puts them in slot order (module docstring)
    return BagEpisode(np.asarray(obs, dtype=np.int64), np.asarray(acts, dtype=np.int64),
                      np.asarray(rews, dtype=np.float32), terminated, truncated, np.asarray(mus, dtype=np.float32), str(ctx.path),
                      np.asarray(stamps, dtype=np.int64), mistakes, record_ids)


def _setpoint_before(record: dict) -> float:
    """The speed set-point in force before a step, from the step's own command (for a recording that
    starts mid-episode, where the command before it is not in the bag): exact except at the clamps."""
    _, throttle = actions.decompose(int(record["action"]))
    before = float(record["linear_x"]) - (1 - throttle) * actions.SPEED_STEP  # throttle 0 = +1 step, 2 = -1
    return actions.clamp_speed_setpoint(before)


# Why a step record was dropped (DemoDataset.dropped counts them): its observation before or after the
# step is not in the bag. A real recording starts and ends mid-step, and best-effort images get lost.
DROP_START = "the bag starts after its observation"
DROP_END = "the bag ends before its next observation"
DROP_LOST = "its observation was lost mid-bag"


def _lossless(ctx: _Context, records: list[dict]) -> list[Episode]:
    """Episodes from ``episode/step`` records. A recording that starts or stops mid-episode gives a
    partial episode (ended truncated unless its last step terminated); a gap in the records (a lost
    message, or a record dropped because its observation is missing) splits an episode into two such
    segments."""
    try:
        records = sorted(records, key=lambda r: (int(r["episode"]), int(r["step"]), int(r["obs_stamp_ns"])))
        records = _observed(ctx, _without_repeats(records))
    except KeyError as exc:
        raise BagError(f"{ctx.path}: an episode/step record lacks field {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise BagError(f"{ctx.path}: episode/step records lack episode/step indices or stamps: {exc}") from exc
    return [_lossless_episode(ctx, steps) for steps in _segments(records)]


def _without_repeats(records: list[dict]) -> list[dict]:
    """Sorted records without the same record twice (recorded from two sources)."""
    kept: list[dict] = []
    for r in records:
        prev = kept[-1] if kept else None
        if (prev is not None and int(prev["episode"]) == int(r["episode"])
                and int(r["step"]) == int(prev["step"]) and int(r["obs_stamp_ns"]) == int(prev["obs_stamp_ns"])):
            continue
        kept.append(r)
    return kept


def _observed(ctx: _Context, records: list[dict]) -> list[dict]:
    """The records whose observations before and after the step are in the bag; the others are
    counted in ``ctx.dropped`` by reason."""
    kept = []
    for i, r in enumerate(records):
        if not ctx.has_observation(int(r["obs_stamp_ns"]), after_step=False):
            ctx.dropped[DROP_START if i == 0 else DROP_LOST] += 1
        elif not ctx.has_observation(int(r["next_obs_stamp_ns"]), after_step=True):
            ctx.dropped[DROP_END if i == len(records) - 1 else DROP_LOST] += 1
        else:
            kept.append(r)
    return kept


def _segments(records: list[dict]) -> list[list[dict]]:
    """Runs of records that follow each other: same episode, next step, from the previous step's next
    observation."""
    segments: list[list[dict]] = []
    for r in records:
        prev = segments[-1][-1] if segments else None
        continues = (prev is not None and int(prev["episode"]) == int(r["episode"])
                     and int(r["step"]) == int(prev["step"]) + 1
                     and int(r["obs_stamp_ns"]) == int(prev["next_obs_stamp_ns"]))
        if continues:
            segments[-1].append(r)
        else:
            segments.append([r])
    return segments


def _lossless_episode(ctx: _Context, steps: list[dict]) -> Episode:
    obs, acts, rews, mus = [], [], [], []
    try:
        first = steps[0]
        setpoint = 0.0 if int(first["step"]) == 0 else _setpoint_before(first)
        obs.append(ctx.observation(int(first["obs_stamp_ns"]), setpoint))
        for r in steps:
            a = int(r["action"])
            if not 0 <= a < actions.NUM_ACTIONS:
                raise BagError(f"{ctx.path}: episode {r['episode']} step {r['step']}: action {a} is not 0..8")
            setpoint = actions.clamp_speed_setpoint(r["linear_x"])
            obs.append(ctx.observation(int(r["next_obs_stamp_ns"]), setpoint))
            acts.append(a)
            rews.append(float(r["reward"]) if ctx.reward == "bag" else
                        ctx.recomputed_reward(int(r["next_obs_stamp_ns"]), float(r.get("damage", 0.0))))
            mus.append(float(r.get("behaviour_prob", float("nan"))))
    except KeyError as exc:
        raise BagError(f"{ctx.path}: an episode/step record lacks field {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise BagError(f"{ctx.path}: a malformed episode/step record: {exc}") from exc
    if ctx.obs == "pixels":  # each frame belongs to one episode: another may not take it again
        for r in steps:
            ctx.images.pop(int(r["obs_stamp_ns"]), None)
        ctx.images.pop(int(steps[-1]["next_obs_stamp_ns"]), None)
    terminated = bool(steps[-1].get("terminated", False))
    stamps = [int(steps[0]["obs_stamp_ns"])] + [int(r["next_obs_stamp_ns"]) for r in steps]
    return _episode(ctx, obs, acts, rews, mus, terminated, not terminated, stamps, steps)


def _by_arrival(ctx: _Context, arrivals: list[tuple[int, str, object]]) -> list[Episode]:
    """``arrivals`` in bag order: (bag time, kind, value); positions in this list order events."""
    index = _ArrivalIndex(ctx, arrivals)
    _check_arrivals(ctx, index)
    commands = _pair_commands(arrivals, index)
    ep = _EpisodeBuilder(ctx)
    for k, (pos, twist, action) in enumerate(commands):
        hi = commands[k + 1][0] if k + 1 < len(commands) else None
        latest = index.last_before(index.obs_kind, pos)
        nxt = index.first_between(index.obs_kind, pos, hi)  # the observation this command produced
        if latest is None or nxt is None:
            ep.close()  # no observation before it, or none before the next command: skipped, the episode ends
            continue
        if ep.chain is not None and latest != ep.chain and _reset_between(index, ep.chain, latest):
            ep.close()  # the car jumped: the sim was reset between the two commands
        if ep.chain is None:
            ep.open(ctx.observation(arrivals[latest][2], 0.0), arrivals[latest][2])
        action, linear_x = _command_action(twist, action, ep.prev_linear)
        ep.prev_linear = linear_x
        next_obs = ctx.observation(arrivals[nxt][2], actions.clamp_speed_setpoint(linear_x))
        ep.add(nxt, next_obs, action, _arrival_reward(ctx, index, pos, hi, nxt), arrivals[nxt][2])
    ep.close()
    return ep.episodes


class _ArrivalIndex:
    """The positions (in bag order) of each kind of arrival, and the look-ups the by-arrival rule makes."""

    def __init__(self, ctx: _Context, arrivals: list[tuple[int, str, object]]) -> None:
        self.ctx, self.arrivals = ctx, arrivals
        self.obs_kind = "obs_image" if ctx.obs == "pixels" else "obs_odom"
        self.positions: dict[str, list[int]] = {}
        for i, (_, kind, _) in enumerate(arrivals):
            self.positions.setdefault(kind, []).append(i)
        self.odom_times = [arrivals[i][0] for i in self.of("obs_odom")]

    def of(self, kind: str) -> list[int]:
        return self.positions.get(kind, [])

    def last_before(self, kind: str, pos: int) -> int | None:
        positions = self.of(kind)
        k = bisect.bisect_left(positions, pos) - 1
        return positions[k] if k >= 0 else None

    def first_between(self, kind: str, lo: int, hi: int | None) -> int | None:
        """The first position of ``kind`` after ``lo`` and before ``hi`` (None: no upper bound)."""
        positions = self.of(kind)
        k = bisect.bisect_right(positions, lo)
        return positions[k] if k < len(positions) and (hi is None or positions[k] < hi) else None

    def odom_stamp_of(self, obs_position: int) -> int | None:
        """The stamp of an observation's odometry: the same header stamp, else the nearest in bag time."""
        stamp, t = self.arrivals[obs_position][2], self.arrivals[obs_position][0]
        if self.ctx.obs == "state" or stamp in self.ctx.odoms:
            return stamp
        odom_pos = self.of("obs_odom")
        if not odom_pos:
            return None
        k = bisect.bisect_left(self.odom_times, t)
        near = [i for i in (k - 1, k) if 0 <= i < len(odom_pos)]
        _, best = min((abs(self.odom_times[i] - t), i) for i in near)  # a tie keeps the earlier one
        return self.arrivals[odom_pos[best]][2]

    def pose_of(self, obs_position: int) -> _Odom | None:
        stamp = self.odom_stamp_of(obs_position)
        return None if stamp is None else self.ctx.odoms[stamp]


def _check_arrivals(ctx: _Context, index: _ArrivalIndex) -> None:
    if not index.of("cmd_vel") and not index.of("cmd_action"):
        raise BagError(f"{ctx.path}: no commands (cmd_vel / cmd_action messages) in the bag")
    if ctx.reward == "bag" and not index.of("reward"):
        raise BagError(f"{ctx.path}: no reward messages; pass a reward kind (lane|speed2) to recompute rewards")
    if (ctx.reward != "bag" or ctx.obs == "state") and ctx.track is None:
        raise BagError(f"{ctx.path}: the track description topic is missing (needed for rewards / state)")


def _pair_commands(arrivals: list[tuple[int, str, object]],
                   index: _ArrivalIndex) -> list[tuple[int, tuple[float, float] | None, int | None]]:
    """The commands as (position, twist, action index): each Twist with the nearest index sent within
    ACTION_MATCH_NS of it and not taken by an earlier Twist (else None); lone indices if no Twist."""
    twists, free = index.of("cmd_vel"), list(index.of("cmd_action"))
    if not twists:
        return [(i, None, arrivals[i][2]) for i in free]
    commands = []
    for i in twists:
        t = arrivals[i][0]
        near = [(abs(arrivals[j][0] - t), j) for j in free if abs(arrivals[j][0] - t) <= ACTION_MATCH_NS]
        j = min(near)[1] if near else None  # free is in bag order: a tie keeps the earlier index
        if j is not None:
            free.remove(j)
        commands.append((i, arrivals[i][2], None if j is None else arrivals[j][2]))
    return commands


def _reset_between(index: _ArrivalIndex, a_pos: int, b_pos: int) -> bool:
    """Whether the car's odometry moved more than RESET_JUMP_M between two observations."""
    a, b = index.pose_of(a_pos), index.pose_of(b_pos)
    return a is not None and b is not None and math.hypot(b.x - a.x, b.y - a.y) > RESET_JUMP_M


def _command_action(twist: tuple[float, float] | None, action: int | None, prev_linear: float) -> tuple[int, float]:
    """A command's action index (sent with it, else decoded from the Twist) and its linear speed (the
    Twist's, else what the index commands from the previous set-point)."""
    if action is None:
        action = actions.twist_to_action(twist[0], twist[1], prev_linear)
    linear_x = twist[0] if twist is not None else actions.action_to_twist(action, prev_linear).linear_x
    return action, linear_x


def _arrival_reward(ctx: _Context, index: _ArrivalIndex, pos: int, hi: int | None, nxt: int) -> float:
    """The reward of the command at ``pos``: the first reward message before the next command
    (``hi``), or recomputed from the odometry of its next observation (damage unknown: 0)."""
    if ctx.reward != "bag":
        return ctx.recomputed_reward(index.odom_stamp_of(nxt), 0.0)
    r = index.first_between("reward", pos, hi)
    if r is None:
        raise BagError(f"{ctx.path}: no reward message between the command at {index.arrivals[pos][0]} ns and the next")
    return index.arrivals[r][2]


@dataclass
class _EpisodeBuilder:
    """The episode being read by arrival and those already closed. ``chain`` is the position of the
    last step's next observation (the next step's observation); None while no episode is open."""

    ctx: _Context
    episodes: list[Episode] = field(default_factory=list)
    obs: list = field(default_factory=list)
    acts: list = field(default_factory=list)
    rews: list = field(default_factory=list)
    mus: list = field(default_factory=list)
    stamps: list = field(default_factory=list)  # header stamps of the observations
    chain: int | None = None
    prev_linear: float = 0.0  # the previous command's speed, for decoding Twists and set-points

    def open(self, first_obs: int, stamp: int) -> None:
        self.prev_linear = 0.0
        self.obs.append(first_obs)
        self.stamps.append(int(stamp))

    def add(self, next_position: int, next_obs: int, action: int, reward: float, stamp: int) -> None:
        self.obs.append(next_obs)
        self.stamps.append(int(stamp))
        self.acts.append(int(action))
        self.rews.append(reward)
        self.mus.append(float("nan"))  # no behaviour probabilities without episode/step
        self.chain = next_position

    def close(self) -> None:
        if self.acts:  # the bag cannot tell a terminal: every episode ends truncated
            self.episodes.append(_episode(self.ctx, self.obs, self.acts, self.rews, self.mus, False, True, self.stamps))
        self.obs, self.acts, self.rews, self.mus, self.stamps, self.chain = [], [], [], [], [], None


def read_bags(paths, *, obs: str = "pixels", reward: str = "bag", topics: BagTopics = BagTopics(),
              image_size: int = 84, image_fit: str = DEFAULT_IMAGE_FIT) -> DemoDataset:
    """All episodes of one or more bags (each a rosbag2 folder or a single .mcap / .db3 file), their
    observations one array in replay slot order (module docstring, "Memory")."""
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise BagError("no bag given")
    if obs not in OBS_MODES:
        raise ValueError(f"obs must be one of {OBS_MODES}, got {obs!r}")
    if reward not in REWARD_SOURCES:
        raise ValueError(f"reward must be one of {REWARD_SOURCES}, got {reward!r}")
    check_fit(image_fit)  # images.IMAGE_FITS: the crop/resize rule policy_node applies too
    episodes, description, dropped, clamped = [], None, Counter(), Counter()
    readers: list[AnyReader] = []
    try:  # all bags open first: their camera message counts size the one frame array
        for path in paths:
            readers.append(_open(path))
            _check_declared(readers[-1], path, topics)
        frame_rows = 0 if obs == "state" else sum(c.msgcount for r in readers for c in r.connections
                                                  if c.topic == topics.image)
        store = _Observations(frame_rows, image_size)
        for path, reader in zip(paths, readers):
            eps, desc, drops, clamps = _read_guarded(reader, path, obs, reward, topics, image_size, image_fit, store)
            episodes += eps
            description = description if description is not None else desc
            dropped.update(drops)
            clamped.update(clamps)
    finally:
        for reader in readers:
            reader.close()
    slots = store.in_slot_order(obs, np.concatenate([ep.observations for ep in episodes]))
    del store  # its state list, or the frame array if the slots were gathered into a new one
    start = 0
    for ep in episodes:  # consecutive views: from_episodes(release=True) adopts the array, no copy
        ep.observations = slots[start:start + len(ep.observations)]
        start += len(ep.observations)
    return DemoDataset(episodes, obs, tuple(slots.shape[1:]), slots.dtype, reward, description,
                       [str(p) for p in paths], dict(dropped), dict(clamped))
