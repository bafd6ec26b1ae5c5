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
``observations`` are consecutive views of it, named by one ``sim.episode.SlotRows`` (each episode's
``slot_rows`` and ``first_row``), which ``ReplayBuffer.from_episodes(..., release=True)`` adopts as its
frame store instead of copying. Topics a read does not use are not decoded (no images
for ``obs="state"``, no odometry for lossless ``pixels`` with the bag's reward). What a bag declares is
checked before it sizes anything (nac_ros/bags/limits.py): message counts against what its files can
hold (at least limits.MIN_MESSAGE_BYTES a message: a metadata.yaml claiming 10^15 images is refused),
each MCAP chunk the read will decompress against its file, limits.MAX_CHUNK_BYTES and the compression's
ratio, and chunks with overlapping time ranges (rosbags holds them at once) against
limits.MAX_OPEN_CHUNK_BYTES; rosbags' decompressors are replaced by ones that stop at the declared
size, so a chunk that expands past it is refused having produced one byte more.

Where each part lives: opening a bag and the checks before decoding in nac_ros/bags/bagfile.py
(rosbags' decompression bounded by nac_ros/bags/rosbags_decompression.py), decoding messages and step
records in decode.py, the frame store in frames.py, the two rules in align_lossless.py and
align_arrival.py (what both build on in episodes.py); this module reads bags into a
:class:`DemoDataset`.

Every problem is a :class:`BagError` whose message starts with the bag's path.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from nac_ros.bags import limits
from nac_ros.bags.align_arrival import ACTION_MATCH_NS, RESET_JUMP_M, arrival_episodes
from nac_ros.bags.align_lossless import DROP_END, DROP_LOST, DROP_START, lossless_episodes
from nac_ros.bags.bagfile import (
    ACCEPTED_TYPES,
    EXPECTED_TYPES,
    READ_TOPICS,
    BagError,
    BagTopics,
    bag_topic_names,
    check_declared,
    check_topics,
    open_bag,
)
from nac_ros.bags.decode import CLAMP_ANGULAR, CLAMP_LINEAR, decode_messages, track_of
from nac_ros.bags.episodes import BagEpisode, ReadContext
from nac_ros.bags.frames import ObservationStore
from nac_ros.bags.images import DEFAULT_IMAGE_FIT, check_fit
from sim import actions
from sim.episode import Episode, SlotRows
from sim.reward import REWARD_KINDS

__all__ = ["ACCEPTED_TYPES", "ACTION_MATCH_NS", "CLAMP_ANGULAR", "CLAMP_LINEAR", "DROP_END", "DROP_LOST", "DROP_START",
           "EXPECTED_TYPES", "OBS_MODES", "READ_TOPICS", "RESET_JUMP_M", "REWARD_SOURCES", "BagEpisode", "BagError",
           "BagTopics", "DemoDataset", "bag_topic_names", "read_bag", "read_bags"]

OBS_MODES = ("pixels", "state")
REWARD_SOURCES = ("bag", *REWARD_KINDS)


@dataclass
class DemoDataset:
    """The episodes of one or more bags, with statistics taken when it was read: they stay valid when
    the episodes are moved into a replay buffer (``ReplayBuffer.from_episodes(..., release=True)``).
    ``read_bags`` gives the episodes' observations as consecutive rows of one array, a
    ``sim.episode.SlotRows`` (module docstring, "Memory")."""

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


def read_bag(path: str | Path, *, obs: str = "pixels", reward: str = "bag", topics: BagTopics = BagTopics(),
             image_size: int = 84, image_fit: str = DEFAULT_IMAGE_FIT) -> tuple[list[Episode], dict | None, dict[str, int]]:
    """Episodes of one bag, its track description (or None), and how many step records were dropped
    for want of their observation, by reason."""
    data = read_bags([path], obs=obs, reward=reward, topics=topics, image_size=image_size, image_fit=image_fit)
    return data.episodes, data.track_description, data.dropped


def _read_guarded(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics, image_size: int,
                  image_fit: str, store: ObservationStore):
    """:func:`_read` with every failure turned into one :class:`BagError` naming the bag."""
    try:
        return _read(reader, path, obs, reward, names, image_size, image_fit, store)
    except BagError:
        raise
    except Exception as exc:  # a truncated chunk or a message that does not deserialize
        if "checksum mismatch" in str(exc):  # rosbags checks the MCAP chunk CRCs our writers record
            raise BagError(f"{path}: corrupt bag: a chunk fails its CRC check (flipped bytes?); refusing to "
                           f"read altered data") from exc
        if isinstance(exc, limits.ChunkError):  # the bounded decompressors (rosbags_decompression.py)
            raise BagError(f"{path}: cannot read messages: a {exc} (a corrupt or hostile bag); refusing it") from exc
        raise BagError(f"{path}: cannot read messages: {type(exc).__name__}: {exc}") from exc


def _read(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics, image_size: int, image_fit: str,
          store: ObservationStore):
    present = check_topics(reader, path, obs, reward, names)
    decoded = decode_messages(reader, path, names, names.episode_step in present, obs, reward, image_size, image_fit,
                              store)
    ctx = ReadContext(path, obs, reward, decoded.images, decoded.odoms, track_of(decoded.description, path), store)
    if decoded.records:
        episodes = lossless_episodes(ctx, decoded.records)
    else:
        episodes = arrival_episodes(ctx, sorted(decoded.arrivals or [], key=lambda a: a[0]))  # [] if no record came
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
            readers.append(open_bag(path))
            check_declared(readers[-1], path, topics)
        frame_rows = 0 if obs == "state" else sum(c.msgcount for r in readers for c in r.connections
                                                  if c.topic == topics.image)
        store = ObservationStore(frame_rows, image_size)
        for path, reader in zip(paths, readers):
            eps, desc, drops, clamps = _read_guarded(reader, path, obs, reward, topics, image_size, image_fit, store)
            episodes += eps
            description = description if description is not None else desc
            dropped.update(drops)
            clamped.update(clamps)
    finally:
        for reader in readers:
            reader.close()
    slots = store.in_slot_order(obs, np.concatenate([ep.store_rows for ep in episodes]))
    del store  # its state list, or the frame array if the slots were gathered into a new one
    shared, start = SlotRows(slots), 0
    for ep in episodes:  # consecutive views: from_episodes(release=True) adopts the array, no copy
        n, ep.store_rows = len(ep.store_rows), None
        ep.observations, ep.slot_rows, ep.first_row = slots[start:start + n], shared, start
        start += n
    return DemoDataset(episodes, obs, tuple(slots.shape[1:]), slots.dtype, reward, description,
                       [str(p) for p in paths], dict(dropped), dict(clamped))
