"""Opening a bag and the checks made before anything is decoded.

* **Topics** — what a bag is read from (``READ_TOPICS``: each ``BagTopics`` field is one of
  topics.py's topics, which fixes its type) and the types accepted for each (``ACCEPTED_TYPES``: the
  camera may also be a ``CompressedImage`` topic).
* **Opening** — ``open_bag`` opens a rosbag2 folder or a single .mcap / .db3 file through rosbags'
  AnyReader, telling a bag still being recorded from one whose recording was never closed (which
  ``nac-bag reindex`` repairs). Importing this module bounds rosbags' decompression first
  (nac_ros/bags/rosbags_decompression.py).
* **Declared sizes** — ``check_declared``: the metadata's message counts against what the files can
  hold, and each MCAP chunk the read will decompress against its file and limits.py's bounds, before
  they size anything (nac_ros/bags/reader.py's docstring, "Memory").
* **Needed topics** — ``check_topics``: the topics a read needs are there, with the expected types,
  and the observation topic is not empty.

Every problem is a :class:`BagError` whose message starts with the bag's path.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import (
    limits,
    rosbags_decompression,  # noqa: F401  (bounds rosbags' decompressors on import)
    topics,
)


class BagError(ValueError):
    """A bag that cannot be turned into demonstrations; the message names the file and the problem."""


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


def open_bag(path: Path) -> AnyReader:
    from nac_ros.bags.recording_state import recording_in_progress  # a bag still being recorded is not a crashed one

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


def check_declared(reader: AnyReader, path: Path, names: BagTopics) -> None:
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
    reader = open_bag(Path(path))
    try:
        return {c.topic for c in reader.connections}
    finally:
        reader.close()


def check_topics(reader: AnyReader, path: Path, obs: str, reward: str, names: BagTopics) -> dict[str, str]:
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
