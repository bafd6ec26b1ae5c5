"""The repair of a rosbag2 folder: ``nac-bag reindex BAG`` (like ``ros2 bag reindex``), for a bag whose
writer never closed it (SIGKILL, power loss, a disk that filled while closing) or whose MCAP chunks
were damaged. It never destroys a recording:

* **a live recording is refused**: a bag whose storage file a living process holds open for writing
  (our recorder, the cockpit's, anyone's ``ros2 bag record``; :func:`recording_state.recording_in_progress`
  names it) is left alone, one line naming the process (rewriting a file that is still being written
  loses the recording);
* **the input is never changed until its replacement verifies**: the repaired storage file and
  metadata.yaml are written aside (a temporary folder inside the bag), verified (mcap's stream reader
  with every CRC, then rosbags' AnyReader reading every message, both counting them), and only then
  swapped in, each by one rename; the originals stay beside them as ``FILE.orig`` and
  ``metadata.yaml.orig`` (``.orig.1``, ``.orig.2`` … if those exist: nothing is ever overwritten or
  deleted). The original is hard-linked to its new name before the swap, so the bag never lacks its
  file. Where the disk lacks the room for the copy, the repair refuses, changing nothing. One repair
  of a bag runs at a time (a lock on its folder); the next one removes a killed repair's copy.

MCAP: the file is walked record by record from its start (a summary is not trusted for the data, but
its Schema and Channel records are used where a chunk that defined them was lost). Every chunk is
checked: its declared sizes against :mod:`nac_ros.bags.limits`, decompressed to no more than it
declares, its CRC-32, its records parsed (mcap's record parsers). A chunk that fails is dropped and
the walk resyncs: it scans forward for the next offset where a record parses as a chunk that checks,
so every intact chunk after any damage (a flipped byte, a damaged record length, a cut-off tail) is
kept. The messages of the kept chunks are written anew by mcap's writer (chunks with CRCs, indexes,
summary), each channel's Schema and Channel first; messages whose channel record was lost with a
dropped chunk (our writers put one in every chunk that uses it; other writers may not) are dropped
and counted. The one-line report says how many chunks and messages were kept and dropped, and where.

sqlite3: a hot journal (a writer killed mid-transaction) is rolled back in a copy; the copy is swapped
in (the original and its journal are kept as ``FILE.orig`` and ``FILE.orig-journal``, still a
consistent pair), and metadata.yaml is (re)written from the database.
"""
from __future__ import annotations

import fcntl
import mmap
import os
import shutil
import sqlite3
import tempfile
from binascii import crc32
from collections import Counter
from dataclasses import dataclass, field
from io import BytesIO, StringIO
from pathlib import Path
from struct import unpack_from

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapFileWriter
from rosbags.highlevel import AnyReader
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from nac_ros.bags.closing_room import METADATA_RESERVE_NAME
from nac_ros.bags.crashsafe import MCAP_MAGIC
from nac_ros.bags.limits import ChunkError, chunk_problem, decompress_chunk
from nac_ros.bags.recording_state import recording_in_progress

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
_OP_DATA_END = 0x0F
_OPS_SKIPPED = (0x09, 0x0C)  # attachment, metadata: a repair writes rosbag2's metadata record anew
_COMPRESSIONS = {"": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
ROOM_MARGIN_BYTES = 4 << 20  # free space wanted beyond the repaired copy's size (summary, metadata.yaml)


class ReindexError(ValueError):
    """A bag that cannot (or must not) be repaired; the message names the bag or file."""


@dataclass
class ReindexReport:
    """What :func:`reindex` did, for one line of output."""

    path: Path
    storage: str
    messages: int
    topics: dict[str, int]
    chunks_kept: int = 0
    dropped: list[str] = field(default_factory=list)  # one phrase per damaged region
    dropped_messages: int = 0  # as far as the damaged chunks' message indexes tell
    orphans: int = 0  # messages of kept chunks whose channel record was lost
    actions: list[str] = field(default_factory=list)

    def line(self) -> str:
        topics = ", ".join(f"{t}: {n}" for t, n in sorted(self.topics.items())) or "no messages"
        done = "; ".join(self.actions) or "nothing to repair"
        text = f"{self.path}: {done}: {self.messages} messages ({topics})"
        if self.storage == "mcap" and (self.dropped or self.actions):
            text += f"; kept {self.chunks_kept} chunk{'s' if self.chunks_kept != 1 else ''}"
        if self.dropped:
            lost = f" (about {self.dropped_messages} messages, by their indexes)" if self.dropped_messages else ""
            text += f"; dropped {len(self.dropped)} damaged region{'s' if len(self.dropped) != 1 else ''}{lost}: "
            more = len(self.dropped) - 5
            text += "; ".join(self.dropped[:5]) + (f"; and {more} more" if more > 0 else "")
        if self.orphans:
            text += f"; dropped {self.orphans} messages whose channel record was lost with a damaged chunk"
        return text


# ------------------------------------------------------------------------------------------------
# MCAP: the walk


class _Damage(ValueError):
    """Why the record at some offset is not kept (a phrase)."""


@dataclass
class _KeptChunk:
    offset: int
    end: int
    compression: str
    counts: Counter  # messages per input channel id


@dataclass
class _Walk:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_KeptChunk] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    dropped_messages: int = 0
    data_end: bool = False  # the data section ended in its DataEnd record (a closed file)


def _record(data, pos: int) -> tuple[int, int, int] | None:
    """(opcode, body offset, end) of the record framed at ``pos``, or None if it runs past the data."""
    if pos + 9 > len(data):
        return None
    (length,) = unpack_from("<Q", data, pos + 1)
    end = pos + 9 + length
    return (data[pos], pos + 9, end) if end <= len(data) else None


def _parse(cls, body: memoryview, *extra):
    """An mcap record parsed from exactly ``body`` (mcap's parsers read short data silently: checked here)."""
    stream = ReadDataStream(BytesIO(body))
    try:
        rec = cls.read(stream, *extra)
    except (McapError, UnicodeDecodeError, ValueError, IndexError) as exc:
        raise _Damage(f"a malformed {cls.__name__} record ({exc or type(exc).__name__})") from exc
    except Exception as exc:  # struct.error on short data
        raise _Damage(f"a cut-off {cls.__name__} record") from exc
    if stream.count > len(body):
        raise _Damage(f"a cut-off {cls.__name__} record")
    return rec


def _chunk_content(data, pos: int, body: int, end: int) -> tuple[str, bytes]:
    """(compression, decompressed records) of the Chunk record at ``pos``, checked: _Damage if not."""
    if end - body < 40:
        raise _Damage("a cut-off chunk header")
    size, crc, n = unpack_from("<QII", data, body + 16)
    if n > 16 or body + 32 + n + 8 > end:
        raise _Damage("a malformed chunk header")
    compression = bytes(data[body + 32:body + 32 + n]).decode("ascii", "replace")
    (csize,) = unpack_from("<Q", data, body + 32 + n)
    start = body + 40 + n
    if start + csize > end:
        raise _Damage(f"chunk data runs past its record ({csize} bytes declared, {end - start} there)")
    problem = chunk_problem(compression, size, csize)
    if problem:
        raise _Damage(f"chunk {problem}")
    try:
        raw = decompress_chunk(data[start:start + csize], compression, size)
    except ChunkError as exc:
        raise _Damage(str(exc)) from exc
    if crc and crc32(raw) != crc:
        raise _Damage("chunk fails its CRC check")
    return compression, raw


def _records_in(raw: bytes):
    """(opcode, body) of each record of a decompressed chunk; _Damage if one runs past its end."""
    view, pos = memoryview(raw), 0
    while pos < len(view):
        rec = _record(view, pos)
        if rec is None:
            raise _Damage("a record runs past the end of its chunk")
        op, body, pos = rec
        yield op, view[body:pos]


def _check_chunk(data, pos: int, body: int, end: int, walk: _Walk) -> _KeptChunk:
    """The chunk at ``pos`` if it decompresses, checks and parses; its Schemas and Channels join ``walk``."""
    compression, raw = _chunk_content(data, pos, body, end)
    schemas, channels, counts = {}, {}, Counter()
    for op, rec in _records_in(raw):
        if op == _OP_SCHEMA:
            s = _parse(Schema, rec)
            schemas[s.id] = s
        elif op == _OP_CHANNEL:
            c = _parse(Channel, rec)
            channels[c.id] = c
        elif op == _OP_MESSAGE:
            if len(rec) < 22:
                raise _Damage("a cut-off Message record")
            counts[unpack_from("<H", rec, 0)[0]] += 1
    walk.schemas.update(schemas)
    walk.channels.update(channels)
    return _KeptChunk(pos, end, compression, counts)


def _indexed_messages(data, pos: int) -> tuple[int, int]:
    """(messages, end) of the Message Index records that follow a chunk at ``pos``."""
    count = 0
    while (rec := _record(data, pos)) is not None and rec[0] == _OP_MESSAGE_INDEX and rec[2] - rec[1] >= 6:
        count += unpack_from("<I", data, rec[1] + 2)[0] // 16
        pos = rec[2]
    return count, pos


def _next_chunk(data, start: int, walk: _Walk) -> tuple[int, _KeptChunk] | None:
    """Resync after damage: the first offset at or after ``start`` where a record parses as a chunk
    that checks (a byte that merely looks like a chunk's opcode almost never frames a record whose
    sizes, decompression and CRC all agree), and that chunk; None if there is none."""
    pos = start
    while (pos := data.find(bytes([_OP_CHUNK]), pos)) >= 0:
        rec = _record(data, pos)
        if rec is not None and rec[2] - rec[1] >= 40:
            n = unpack_from("<I", data, rec[1] + 28)[0]
            # a chunk as writers frame it: its data ends its record (and a cheap way to pass most bytes by)
            framed = n <= 4 and rec[1] + 40 + n <= rec[2]
            if framed and rec[1] + 40 + n + unpack_from("<Q", data, rec[1] + 32 + n)[0] == rec[2]:
                try:
                    return pos, _check_chunk(data, pos, rec[1], rec[2], walk)
                except _Damage:
                    pass
        pos += 1
    return None


def _walk(data) -> _Walk:
    """Every chunk of an MCAP file that checks, from its start, resyncing after each damaged region."""
    walk = _Walk()
    pos = _after_header(data, walk)
    while pos is not None and pos < len(data):
        taken = _take_record(data, pos, walk)
        if taken is None:
            return walk
        if isinstance(taken, int):
            pos = taken
            continue
        found = _next_chunk(data, pos + 1, walk)
        resumed = found[0] if found else len(data)
        walk.dropped.append(f"at offset {pos} ({resumed - pos} bytes): {taken}")
        if found is None:
            return walk
        walk.chunks.append(found[1])
        pos = found[1].end
    return walk


def _after_header(data, walk: _Walk) -> int | None:
    """The offset after the file's magic and header record; None where the file stops inside them."""
    head = bytes(data[:8])
    if head != MCAP_MAGIC[:len(head)]:
        raise ReindexError("not an MCAP file (bad magic)")
    rec = _record(data, 8) if head == MCAP_MAGIC else None
    if rec is None:  # killed while writing the header: nothing was recorded yet
        if len(data) > 8:
            walk.dropped.append(f"a cut-off header ({len(data)} bytes)")
        return None
    if rec[0] != _OP_HEADER:
        raise ReindexError("no MCAP header record")
    return rec[2]


def _take_record(data, pos: int, walk: _Walk) -> int | str | None:
    """The record at ``pos`` into ``walk``: the next record's offset, None at the data's end, or why it
    is damaged (the caller resyncs at the next chunk that checks)."""
    rec = _record(data, pos)
    if rec is None:
        return ("a record cut off at the end of the file" if pos + 9 > len(data) else
                "a record longer than the rest of the file (a damaged length, or cut off)")
    op, body, end = rec
    if op in (_OP_DATA_END, _OP_FOOTER) and (op != _OP_DATA_END or end - body == 4):
        walk.data_end = op == _OP_DATA_END
        return None
    if op == _OP_CHUNK:
        try:
            walk.chunks.append(_check_chunk(data, pos, body, end, walk))
            return end
        except _Damage as exc:
            walk.dropped_messages += _indexed_messages(data, end)[0]
            return str(exc)
    if op in (_OP_SCHEMA, _OP_CHANNEL):  # outside chunks (other writers)
        try:
            if op == _OP_SCHEMA:
                schema = _parse(Schema, data[body:end])
                walk.schemas.setdefault(schema.id, schema)
            else:
                channel = _parse(Channel, data[body:end])
                walk.channels.setdefault(channel.id, channel)
            return end
        except _Damage as exc:
            return str(exc)
    if op == _OP_MESSAGE_INDEX or op in _OPS_SKIPPED:  # an index of the chunk before: the writer indexes anew
        return end
    return f"an unknown record (opcode 0x{op:02x})"


def _summary_records(data, walk: _Walk) -> None:
    """Schemas and Channels of the file's summary (a closed file), for channels whose chunk was lost."""
    if len(data) < 8 + 9 + 20 + 8 or bytes(data[-8:]) != MCAP_MAGIC:
        return
    at = len(data) - 8 - 29
    if data[at] != _OP_FOOTER:
        return
    try:
        footer = _parse(Footer, data[at + 9:at + 29])
    except _Damage:
        return
    start, stop = footer.summary_start, footer.summary_offset_start or at
    if not 0 < start <= stop <= at:
        return
    if footer.summary_crc and crc32(data[start:at + 9 + 16]) != footer.summary_crc:
        return
    pos = start
    while pos < stop and (rec := _record(data, pos)) is not None and rec[2] <= stop:
        op, body, pos = rec
        try:
            if op == _OP_SCHEMA:
                s = _parse(Schema, data[body:pos])
                walk.schemas.setdefault(s.id, s)
            elif op == _OP_CHANNEL:
                c = _parse(Channel, data[body:pos])
                walk.channels.setdefault(c.id, c)
        except _Damage:
            return


# ------------------------------------------------------------------------------------------------
# MCAP: writing aside, verifying


def _type_hash(msgtype: str) -> str:
    try:
        return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(msgtype)
    except Exception:  # a type this typestore does not know: rosbags reads the bag without the hash
        return ""


def _topic_entry(topic: str, msgtype: str, encoding: str, qos, digest: str, count: int) -> dict:
    return {"topic_metadata": {"name": topic, "type": msgtype, "serialization_format": encoding,
                               "offered_qos_profiles": qos, "type_description_hash": digest},
            "message_count": count}


def _metadata_text(storage: str, file_name: str, topics: list[dict], start: int, end: int) -> tuple[str, str]:
    """(metadata.yaml, the same information as rosbag2 embeds it in an MCAP file)."""
    count = sum(t["message_count"] for t in topics)
    duration = max(0, end - start) if count else 0
    start = start if count else 0
    info = {
        "version": 9, "storage_identifier": storage, "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count, "topics_with_message_count": topics, "compression_format": "",
        "compression_mode": "",
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": None, "ros_distro": "rosbags",
    }
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    text, inner = StringIO(), StringIO()
    yaml.dump({"rosbag2_bagfile_information": info}, text)
    yaml.dump(info, inner)
    return text.getvalue(), inner.getvalue().strip()


def _channel_qos(channel: Channel):
    try:
        return dump_qos_v9(parse_qos(channel.metadata.get("offered_qos_profiles", "")))
    except Exception:  # unreadable QoS metadata: the topic is kept without it
        return []


def _write_mcap(data, walk: _Walk, out: Path, file_name: str) -> tuple[dict[str, int], int, str]:
    """Write the kept chunks' messages to ``out`` (mcap's writer); (messages per topic, orphans, the
    metadata.yaml text)."""
    usable = {cid: ch for cid, ch in walk.channels.items() if ch.schema_id == 0 or ch.schema_id in walk.schemas}
    counts, start, end, orphans = Counter(), 2**63 - 1, 0, 0
    for chunk in walk.chunks:
        for cid, n in chunk.counts.items():
            if cid in usable:
                counts[cid] += n
            else:
                orphans += n
    compression = Counter(c.compression for c in walk.chunks).most_common(1)
    with out.open("xb") as f:
        writer = McapFileWriter(f, compression=_COMPRESSIONS[compression[0][0] if compression else "zstd"])
        writer.start(profile="ros2", library="nac_ros repair (mcap)")
        schema_ids, channel_ids = {}, {}
        for sid, s in sorted(walk.schemas.items()):
            if any(ch.schema_id == sid for ch in usable.values()):
                schema_ids[sid] = writer.register_schema(s.name, s.encoding, s.data)
        for cid, ch in sorted(usable.items()):
            channel_ids[cid] = writer.register_channel(ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                                                       dict(ch.metadata))
        for chunk in walk.chunks:
            rec = _record(data, chunk.offset)
            _, raw = _chunk_content(data, chunk.offset, rec[1], rec[2])
            for op, body in _records_in(raw):
                if op != _OP_MESSAGE:
                    continue
                msg = _parse(Message, body, len(body))
                if msg.channel_id in channel_ids:
                    writer.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data, msg.publish_time,
                                       msg.sequence)
                    start, end = min(start, msg.log_time), max(end, msg.log_time)
        entries = [_topic_entry(ch.topic, walk.schemas[ch.schema_id].name if ch.schema_id in walk.schemas else "",
                                ch.message_encoding, _channel_qos(ch),
                                _type_hash(walk.schemas[ch.schema_id].name) if ch.schema_id in walk.schemas else "",
                                counts.get(cid, 0)) for cid, ch in sorted(usable.items())]
        meta, embedded = _metadata_text("mcap", file_name, entries, start, end)
        writer.add_metadata("rosbag2", {"serialized_metadata": embedded})
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    topics = Counter()
    for cid, n in counts.items():
        topics[usable[cid].topic] += n
    return dict(topics), orphans, meta


def _verify(folder: Path, storage_file: Path, expected: dict[str, int]) -> None:
    """The repaired bag in ``folder`` must read back with exactly the ``expected`` messages per topic:
    mcap's stream reader with every CRC (MCAP), and rosbags' AnyReader reading every message."""
    if storage_file.suffix == ".mcap":
        topics, seen = {}, Counter()
        try:
            with storage_file.open("rb") as f:
                for rec in StreamReader(f, validate_crcs=True).records:
                    if isinstance(rec, Channel):
                        topics[rec.id] = rec.topic
                    elif isinstance(rec, Message):
                        seen[topics.get(rec.channel_id, "")] += 1
        except Exception as exc:  # McapError, CRCValidationError, EndOfFile ...
            raise ReindexError(f"the repaired copy does not verify (mcap: {exc}); the bag is left as it was") from exc
        if {t: n for t, n in seen.items() if n} != {t: n for t, n in expected.items() if n}:
            raise ReindexError(f"the repaired copy holds {dict(seen)} messages, expected {expected}; the bag is "
                               f"left as it was")
    seen = Counter()
    try:
        with AnyReader([folder], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            for connection, _, _ in reader.messages():
                seen[connection.topic] += 1
    except Exception as exc:  # rosbags raises several types
        raise ReindexError(f"the repaired copy does not read back (rosbags: {exc}); the bag is left as it was") from exc
    if {t: n for t, n in seen.items() if n} != {t: n for t, n in expected.items() if n}:
        raise ReindexError(f"the repaired copy reads {dict(seen)} messages, expected {expected}; the bag is left "
                           f"as it was")


def _backup_name(path: Path) -> Path:
    """``path.orig``, or the first free ``path.orig.N``: a kept original is never overwritten."""
    candidate, k = path.with_name(path.name + ".orig"), 0
    while candidate.exists() or candidate.is_symlink():
        k += 1
        candidate = path.with_name(f"{path.name}.orig.{k}")
    return candidate


def _keep_original(target: Path) -> Path:
    """Give ``target`` a backup name too (returned): a hard link, so that ``target`` exists at every
    moment until it is replaced; a rename where the file system has no hard links."""
    backup = _backup_name(target)
    try:
        os.link(target, backup)
    except OSError:
        os.rename(target, backup)
    return backup


def _swap_in(new: Path, target: Path) -> Path | None:
    """Put ``new`` at ``target``; the original ``target`` (if any) stays under a backup name, which is
    returned."""
    backup = _keep_original(target) if target.exists() else None
    os.replace(new, target)
    return backup


def _check_room(bag: Path, needed: int) -> None:
    st = os.statvfs(bag)
    free = st.f_bavail * st.f_frsize
    if free < needed + ROOM_MARGIN_BYTES:
        raise ReindexError(f"{bag}: not enough room for the repaired copy beside the original (needs about "
                           f"{(needed + ROOM_MARGIN_BYTES) / 2**20:.1f} MiB, {free / 2**20:.1f} MiB free); the bag "
                           f"is left as it was")


def _bag_counts(bag: Path) -> dict[str, int] | None:
    """Messages per topic as rosbags reads the bag now (its summary and metadata.yaml), or None."""
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            return {c.topic: c.msgcount for c in reader.connections}
    except Exception:  # unreadable as it is: that is what a repair is for
        return None


def _reindex_mcap(bag: Path, file: Path, force: bool) -> ReindexReport:
    size = file.stat().st_size
    with file.open("rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
    data = mapped if mapped is not None else b""
    try:
        try:
            walk = _walk(data)
        except ReindexError as exc:
            raise ReindexError(f"{file}: {exc}") from exc
        _summary_records(data, walk)
        names = {cid: ch.topic for cid, ch in walk.channels.items()}
        found = Counter()
        for chunk in walk.chunks:
            for cid, n in chunk.counts.items():
                found[names.get(cid, "")] += n
        report = ReindexReport(bag, "mcap", sum(found.values()), {t: n for t, n in found.items() if t},
                               len(walk.chunks), walk.dropped, walk.dropped_messages)
        intact = walk.data_end and not walk.dropped and "" not in found
        if intact and not force and (bag / "metadata.yaml").exists():
            now = _bag_counts(bag)
            if now is not None and {t: n for t, n in now.items() if n} == {t: n for t, n in found.items() if n}:
                return report
        _check_room(bag, size)
        work = Path(tempfile.mkdtemp(prefix=".nac-bag-repair-", dir=bag))
        try:
            topics, report.orphans, meta = _write_mcap(data, walk, work / file.name, file.name)
            (work / "metadata.yaml").write_text(meta, "utf8")
            try:
                _verify(work, work / file.name, topics)
            except ReindexError as exc:
                raise ReindexError(f"{bag}: {exc}") from exc
            report.topics, report.messages = topics, sum(topics.values())
            kept = _swap_in(work / file.name, file)
            kept_meta = _swap_in(work / "metadata.yaml", bag / "metadata.yaml")
        except OSError as exc:
            raise ReindexError(f"{bag}: cannot write the repaired copy ({exc.strerror or exc}); the bag is left "
                               f"as it was") from exc
        finally:
            shutil.rmtree(work, ignore_errors=True)
    finally:
        if mapped is not None:
            mapped.close()
    what = "rewrote" if intact else "repaired"
    report.actions.append(f"{what} {file.name}" + (f" (the original is {kept.name})" if kept else ""))
    report.actions.append("wrote metadata.yaml" + (f" (the original is {kept_meta.name})" if kept_meta else ""))
    return report


# ------------------------------------------------------------------------------------------------
# sqlite3


def _read_db(file: Path) -> tuple[list, dict, int, int]:
    """(topic rows, messages per topic id, first and last stamp) of a rosbag2 sqlite3 file, read-only."""
    conn = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
    try:
        if conn.execute("PRAGMA quick_check").fetchone()[0] != "ok":
            raise sqlite3.DatabaseError("the database fails its integrity check")
        rows = conn.execute("SELECT id, name, type, serialization_format, offered_qos_profiles, "
                            "type_description_hash FROM topics").fetchall()
        counts = dict(conn.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall())
        start, end = conn.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
    finally:
        conn.close()
    return rows, counts, start or 0, end or 0


def _reindex_sqlite3(bag: Path, file: Path, force: bool) -> ReindexReport:
    journal = file.with_name(file.name + "-journal")
    work = Path(tempfile.mkdtemp(prefix=".nac-bag-repair-", dir=bag))
    try:
        db = file
        if journal.exists():  # a hot journal: roll it back in a copy, never in the recording itself
            _check_room(bag, file.stat().st_size + journal.stat().st_size)
            db = work / file.name
            shutil.copy2(file, db)
            shutil.copy2(journal, work / journal.name)
            conn = sqlite3.connect(f"file:{db}", uri=True)  # read-write: its first read rolls the journal back
            try:
                conn.execute("SELECT COUNT(*) FROM topics").fetchone()
            except sqlite3.DatabaseError as exc:
                raise ReindexError(f"{file}: not a readable rosbag2 sqlite3 file ({exc})") from exc
            finally:
                conn.close()
        try:
            rows, counts, start, end = _read_db(db)
        except sqlite3.DatabaseError as exc:
            raise ReindexError(f"{file}: not a readable rosbag2 sqlite3 file ({exc})") from exc
        yaml = YAML(typ="safe")
        topics = {name: counts.get(tid, 0) for tid, name, *_ in rows}
        report = ReindexReport(bag, "sqlite3", sum(counts.values()), topics)
        if db is file and (bag / "metadata.yaml").exists() and not force:
            try:
                info = yaml.load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                if int(info["message_count"]) == report.messages:
                    return report
            except Exception:  # unreadable metadata.yaml: rewrite it
                pass
        entries = [_topic_entry(name, msgtype, fmt, yaml.load(qos) if qos else [], digest or _type_hash(msgtype),
                                counts.get(tid, 0)) for tid, name, msgtype, fmt, qos, digest in rows]
        meta, _ = _metadata_text("sqlite3", file.name, entries, start, end)
        (work / "metadata.yaml").write_text(meta, "utf8")
        if db is file:
            os.symlink(file, work / file.name)  # verified in place: the database itself is not changed
        try:
            _verify(work, work / file.name, topics)
        except ReindexError as exc:
            raise ReindexError(f"{bag}: {exc}") from exc
        if db is not file:
            # the original and its journal move together (a journal beside the new file would be rolled
            # back into it); the original stays at its name until the new file replaces it
            kept = _keep_original(file)
            os.rename(journal, kept.with_name(kept.name + "-journal"))
            os.replace(db, file)
            report.actions.append(f"rolled back the last transaction of {file.name} (the original is {kept.name})")
        kept_meta = _swap_in(work / "metadata.yaml", bag / "metadata.yaml")
        report.actions.append("wrote metadata.yaml" + (f" (the original is {kept_meta.name})" if kept_meta else ""))
        return report
    except OSError as exc:
        raise ReindexError(f"{bag}: cannot write the repaired copy ({exc.strerror or exc}); the bag is left as it "
                           f"was") from exc
    finally:
        shutil.rmtree(work, ignore_errors=True)


def reindex(bag: str | Path, *, force: bool = False) -> ReindexReport:
    """Repair the rosbag2 folder ``bag`` (module doc). A bag that needs nothing is left as it is
    (``force`` rewrites its storage file and metadata.yaml anyway, keeping the originals)."""
    bag = Path(bag)
    if not bag.is_dir():
        raise ReindexError(f"{bag}: not a bag folder")
    mcaps, dbs = sorted(bag.glob("*.mcap")), sorted(bag.glob("*.db3"))
    if len(mcaps) + len(dbs) != 1:
        found = ", ".join(p.name for p in mcaps + dbs) or "none"
        raise ReindexError(f"{bag}: expected one .mcap or .db3 file, found {found}")
    live = recording_in_progress(bag)
    if live:
        raise ReindexError(f"{bag}: {live}; stop the recording first (a repair of a live recording would destroy "
                           f"it); nothing was changed")
    if not os.access(bag, os.W_OK):
        raise ReindexError(f"{bag}: folder is not writable")
    folder = os.open(bag, os.O_RDONLY)
    try:
        try:
            fcntl.flock(folder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # one repair of a bag at a time
        except OSError:
            raise ReindexError(f"{bag}: another nac-bag reindex is repairing it; nothing was changed") from None
        for stale in bag.glob(".nac-bag-repair-*"):  # a killed repair's copy: never swapped in, the input kept
            shutil.rmtree(stale, ignore_errors=True)
        report = _reindex_mcap(bag, mcaps[0], force) if mcaps else _reindex_sqlite3(bag, dbs[0], force)
    except OSError as exc:
        raise ReindexError(f"{bag}: {exc.strerror or exc}") from exc
    finally:
        os.close(folder)
    reserve = bag / METADATA_RESERVE_NAME
    if report.actions and reserve.is_file() and reserve.stat().st_size == 0:
        reserve.unlink()  # a killed recorder's empty reservation for its metadata.yaml: it holds nothing
    return report
