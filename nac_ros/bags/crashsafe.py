"""Crash-safe rosbag2 writing (MCAP or sqlite3) and the repair of a bag whose writer never closed it.

``rosbags``' own MCAP writer keeps up to 1 MiB of messages in memory, writes chunks without a CRC and
only makes the file readable when it is closed: a SIGKILL or a full disk lost the whole recording.
:class:`CrashSafeWriter` is the same ``rosbags.rosbag2.Writer`` (same files, same metadata.yaml) with
storages that

* close an MCAP chunk every ``CHUNK_SECONDS`` of wall time (or 1 MiB), with its CRC-32, and write it
  with its message indexes in one ``write`` (so a killed writer leaves whole chunks and at most one
  cut-off tail); a sqlite3 bag commits at the same pace. :meth:`CrashSafeWriter.flush` does it on
  demand (the recorder calls it from a timer, so a quiet topic is on disk within a second too);
* refuse to write a chunk that would leave less than :data:`HEADROOM_BYTES` free on the disk (or
  under the process's file-size limit, ``RLIMIT_FSIZE``) and raise :class:`DiskFullError` instead:
  the writer can then still be closed into a readable bag in the space kept free.

What a crash leaves (no metadata.yaml, an MCAP file without its summary, or a sqlite3 file without
its metadata) is repaired by :func:`reindex` (``nac-bag reindex BAG``, like ``ros2 bag reindex``):
it keeps every chunk whose CRC checks and whose message indexes are complete, cuts the file after
the last such chunk, writes the summary and footer, and (re)writes metadata.yaml. Data-flushed is
not fsync'ed: a killed process loses nothing the kernel has, a power cut may lose more.
"""
from __future__ import annotations

import errno
import mmap
import os
import resource
import sqlite3
import time
from binascii import crc32
from collections import defaultdict
from dataclasses import dataclass, field
from io import BytesIO, StringIO
from pathlib import Path
from struct import unpack_from

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.rosbag2.storage_mcap import Channel, McapWriter, PendingChunk, Schema, get_qos, write_record, \
    write_string, write_uint16, write_uint32, write_uint64
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

CHUNK_SECONDS = 0.5  # a chunk (or sqlite3 transaction) is on disk at most this long after its first message
CHUNK_BYTES = 1 << 20
HEADROOM_BYTES = 2 << 20  # kept free for closing the bag (summary, metadata.yaml) when the disk fills
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
_OP_DATA_END = 0x0F
_OPS_METADATA = (0x09, 0x0C)  # attachment, metadata


class DiskFullError(OSError):
    """Writing on would fill the disk (or pass the file-size limit); the bag can still be closed."""


class ReindexError(ValueError):
    """A bag that cannot be repaired; the message names the file."""


def _headroom_problem(fd: int, offset: int, size: int) -> str | None:
    """Why ``size`` more bytes at ``offset`` of the open file ``fd`` would leave too little room, or None."""
    st = os.fstatvfs(fd)
    free = st.f_bavail * st.f_frsize
    if free - size < HEADROOM_BYTES:
        return f"the disk is full ({free / 2**20:.1f} MiB free, {HEADROOM_BYTES / 2**20:.0f} MiB kept for closing the bag)"
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and offset + size + HEADROOM_BYTES > limit:
        return f"the file-size limit (RLIMIT_FSIZE {limit} bytes) is reached"
    return None


class _AppendFile:
    """The storage file as the MCAP writer sees it: ``write`` stages bytes, ``tell`` is the file offset
    they will have, :meth:`commit` appends everything staged with one ``write`` (retried if partial) or,
    on any error, cuts the file back to what was committed before, so it never ends in half a record."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.committed = 0
        self.pending = bytearray()

    def write(self, data) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self.pending)

    def commit(self, *, keep_headroom: bool = True) -> None:
        if not self.pending:
            return
        if keep_headroom:
            problem = _headroom_problem(self.fd, self.committed, len(self.pending))
            if problem:
                self.pending.clear()
                raise DiskFullError(errno.ENOSPC, f"{self.path}: {problem}")
        view, written = memoryview(self.pending), 0
        try:
            while written < len(view):
                written += os.write(self.fd, view[written:])
        except OSError:
            os.ftruncate(self.fd, self.committed)
            raise
        finally:
            view.release()
            self.pending.clear()
        self.committed += written

    def close(self) -> None:
        if self.fd >= 0:
            try:
                self.commit(keep_headroom=False)
            finally:
                os.close(self.fd)
                self.fd = -1


class CrashSafeMcapWriter(McapWriter):
    """rosbags' MCAP storage with chunk CRCs, time-bounded chunks and whole-chunk writes (module doc)."""

    def __init__(self, path: Path, compression) -> None:
        super().__init__(path, compression)
        self.bio.close()  # rosbags opened it buffered and wrote the header: start over unbuffered
        self.path.unlink()
        header = BytesIO()
        write_string(header, "ros2")
        write_string(header, "nac_ros (rosbags)")
        self.bio = _AppendFile(self.path)
        self.bio.write(MCAP_MAGIC)
        write_record(self.bio, _OP_HEADER, header)
        self.bio.commit()
        self.chunk_opened = time.monotonic()
        self.chunk_counts: dict[int, int] = defaultdict(int)  # messages per channel in the pending chunk
        self.committed_counts: dict[int, int] = defaultdict(int)  # messages per channel on disk
        self.committed_times = (2**63 - 1, 0)
        self.broken = False  # a commit failed: the pending chunk was dropped, the file ends at a chunk

    def write(self, connection, timestamp: int, data) -> None:
        if not self.chunk.msgs:
            self.chunk_opened = time.monotonic()
        self.chunk_counts[connection.id] += 1
        super().write(connection, timestamp, data)  # closes the chunk itself at 1 MiB
        if self.chunk.msgs and time.monotonic() - self.chunk_opened >= CHUNK_SECONDS:
            self.close_chunk()

    def flush(self) -> None:
        """Put the pending chunk on disk now (if it holds anything)."""
        if self.chunk.bio.tell():
            self.close_chunk()

    def close_chunk(self) -> None:
        """rosbags' chunk writer, with the chunk's CRC-32 and one commit for the chunk and its indexes."""
        data = self.chunk.bio.getvalue()
        compressed = self.compressor(data)
        rec = BytesIO()
        write_uint64(rec, self.chunk.message_start_time)
        write_uint64(rec, self.chunk.message_end_time)
        write_uint64(rec, len(data))
        write_uint32(rec, crc32(data))
        write_string(rec, self.compression)
        write_uint64(rec, len(compressed))
        rec.write(compressed)
        chunk_start = self.bio.tell()
        write_record(self.bio, _OP_CHUNK, rec)
        chunk_end = self.bio.tell()
        offsets = []
        for cid, msgs in self.chunk.msgs.items():
            offsets.append((cid, self.bio.tell()))
            idx = BytesIO()
            write_uint16(idx, cid)
            write_uint32(idx, len(msgs) * 16)
            for ts, offset in msgs:
                write_uint64(idx, ts)
                write_uint64(idx, offset)
            write_record(self.bio, _OP_MESSAGE_INDEX, idx)
        index = _chunk_index(self.chunk.message_start_time, self.chunk.message_end_time, chunk_start,
                             chunk_end - chunk_start, offsets, self.bio.tell() - chunk_end, self.compression,
                             len(compressed), len(data))
        pending, counts = self.chunk, dict(self.chunk_counts)
        self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        self.chunk_counts = defaultdict(int)
        try:
            self.bio.commit()
        except OSError:
            self.broken = True
            raise
        self.chunks.append(index)
        for cid, n in counts.items():
            self.committed_counts[cid] += n
        lo, hi = self.committed_times
        self.committed_times = (min(lo, pending.message_start_time), max(hi, pending.message_end_time))

    def close(self, version: int, metadata: str) -> None:
        if self.broken:  # the data that did not fit is gone; close what is on disk
            self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        self.channel_stats = {cid: self.committed_counts.get(cid, 0) for cid in self.channel_stats}
        self.message_start_time, self.message_end_time = self.committed_times
        super().close(version, metadata)

    def abort(self) -> None:
        self.bio.close()


def _chunk_index(start: int, end: int, chunk_start: int, chunk_length: int, index_offsets, index_length: int,
                 compression: str, compressed_size: int, uncompressed_size: int) -> BytesIO:
    """A Chunk Index record body (MCAP summary), as rosbags writes it."""
    rec = BytesIO()
    write_uint64(rec, start)
    write_uint64(rec, end)
    write_uint64(rec, chunk_start)
    write_uint64(rec, chunk_length)
    write_uint32(rec, len(index_offsets) * 10)
    for cid, offset in index_offsets:
        write_uint16(rec, cid)
        write_uint64(rec, offset)
    write_uint64(rec, index_length)
    write_string(rec, compression)
    write_uint64(rec, compressed_size)
    write_uint64(rec, uncompressed_size)
    return rec


class CrashSafeSqlite3Writer(Sqlite3Writer):
    """rosbags' sqlite3 storage, committing at least every CHUNK_SECONDS (a killed writer keeps all
    earlier transactions; the journal rolls back only the last)."""

    def __init__(self, path: Path, compression) -> None:
        super().__init__(path, compression)
        self.conn.commit()  # the schema tables, so even an empty killed bag opens
        self.last_commit = time.monotonic()
        self.committed_counts: dict[int, int] = defaultdict(int)
        self.pending_counts: dict[int, int] = defaultdict(int)
        self.broken = False

    def write(self, connection, timestamp: int, data) -> None:
        super().write(connection, timestamp, data)
        self.pending_counts[connection.id] += 1
        if time.monotonic() - self.last_commit >= CHUNK_SECONDS:
            self.flush()

    def flush(self) -> None:
        problem = _headroom_problem(self._dir_fd(), self.path.stat().st_size, 0)
        try:
            if problem:
                raise DiskFullError(errno.ENOSPC, f"{self.path}: {problem}")
            try:
                self.conn.commit()
            except sqlite3.OperationalError as exc:  # "database or disk is full"
                raise DiskFullError(errno.ENOSPC, f"{self.path}: {exc}") from exc
        except DiskFullError:
            self.conn.rollback()  # the last transaction's messages are lost; the file stays consistent
            self.broken = True
            self.pending_counts.clear()
            raise
        for cid, n in self.pending_counts.items():
            self.committed_counts[cid] += n
        self.pending_counts.clear()
        self.last_commit = time.monotonic()

    def _dir_fd(self) -> int:
        if not hasattr(self, "_stat_fd"):
            self._stat_fd = os.open(self.path.parent, os.O_RDONLY)
        return self._stat_fd

    def close(self, version: int, metadata: str) -> None:
        try:
            super().close(version, metadata)
        finally:
            if hasattr(self, "_stat_fd"):
                os.close(self._stat_fd)


class CrashSafeWriter(Writer):
    """``rosbags.rosbag2.Writer`` with the crash-safe storages (module doc); same constructor and API,
    plus :meth:`flush`. After a :class:`DiskFullError` from ``write``/``flush``, :meth:`close` still
    writes a readable bag of what reached the disk (metadata.yaml counts only that)."""

    STORAGE_PLUGINS = {StoragePlugin.MCAP: CrashSafeMcapWriter, StoragePlugin.SQLITE3: CrashSafeSqlite3Writer}

    def flush(self) -> None:
        if self.storage is not None:
            self.storage.flush()

    def close(self) -> None:
        storage = self.storage
        if storage is not None:
            if not storage.broken:
                try:
                    storage.flush()  # so the counts below include the last chunk / transaction
                except DiskFullError:  # it did not fit: the bag closes with what is on disk
                    pass
            self.counts = {cid: storage.committed_counts.get(cid, 0) for cid in self.counts}
            if isinstance(storage, CrashSafeMcapWriter):
                self.min_timestamp, self.max_timestamp = storage.committed_times
        super().close()


# ------------------------------------------------------------------------------------------------
# repair


@dataclass
class ReindexReport:
    """What :func:`reindex` did, for one line of output."""

    path: Path
    storage: str
    messages: int
    topics: dict[str, int]
    dropped_bytes: int = 0
    why_dropped: str = ""
    actions: list[str] = field(default_factory=list)

    def line(self) -> str:
        topics = ", ".join(f"{t}: {n}" for t, n in sorted(self.topics.items())) or "no messages"
        dropped = f"; dropped the last {self.dropped_bytes} bytes ({self.why_dropped})" if self.dropped_bytes else ""
        done = "; ".join(self.actions) or "nothing to repair"
        return f"{self.path}: {done}: {self.messages} messages ({topics}){dropped}"


def _read_record(data: memoryview, pos: int) -> tuple[int, memoryview, int] | None:
    """(opcode, body, next position) of the record at ``pos``, or None if it does not fit in ``data``."""
    if pos + 9 > len(data):
        return None
    op = data[pos]
    (length,) = unpack_from("<Q", data, pos + 1)
    end = pos + 9 + length
    if end > len(data):
        return None
    return op, data[pos + 9:end], end


def _decompress(compression: str, payload: bytes, size: int) -> bytes:
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS  # zstd / lz4 / '' as rosbags reads them
    if compression not in DECOMPRESSORS:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    return DECOMPRESSORS[compression](payload, size)


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[BytesIO] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    start: int = 2**63 - 1
    end: int = 0
    good_end: int = 0  # where the last complete chunk (with its indexes) ends
    why_stop: str = ""


def _string(body: memoryview, pos: int) -> tuple[str, int]:
    (n,) = unpack_from("<I", body, pos)
    return bytes(body[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _scan_chunk_content(raw: bytes, scan: _Scan) -> dict[int, list[int]]:
    """Schemas and channels of a chunk (added to ``scan``) and the log times of its messages by channel."""
    times: dict[int, list[int]] = defaultdict(list)
    view, pos = memoryview(raw), 0
    while pos < len(view):
        rec = _read_record(view, pos)
        if rec is None:
            raise ValueError("a record runs past the end of its chunk")
        op, body, pos = rec
        if op == _OP_SCHEMA:
            (sid,) = unpack_from("<H", body, 0)
            name, p = _string(body, 2)
            encoding, p = _string(body, p)
            (n,) = unpack_from("<I", body, p)
            scan.schemas[sid] = Schema(sid, name, encoding, bytes(body[p + 4:p + 4 + n]).decode())
        elif op == _OP_CHANNEL:
            cid, sid = unpack_from("<HH", body, 0)
            topic, p = _string(body, 4)
            encoding, p = _string(body, p)
            (n,) = unpack_from("<I", body, p)
            schema = scan.schemas.get(sid)
            scan.channels[cid] = Channel(cid, schema.name if schema else "__schemaless__", topic, encoding,
                                         bytes(body[p + 4:p + 4 + n]))
        elif op == _OP_MESSAGE:
            cid, _, log_time = unpack_from("<HIQ", body, 0)
            times[cid].append(log_time)
    return times


def _scan_mcap(data: memoryview) -> _Scan:
    """The complete chunks of an MCAP file, from its start (the summary, if any, is not trusted)."""
    scan = _Scan()
    head = bytes(data[:8])
    if head != MCAP_MAGIC[:len(head)]:
        raise ReindexError("not an MCAP file (bad magic)")
    rec = _read_record(data, 8) if head == MCAP_MAGIC else None
    if rec is None:  # killed while writing the header: nothing was recorded yet
        scan.why_stop = "the file's header is cut off"
        return scan
    if rec[0] != _OP_HEADER:
        raise ReindexError("no MCAP header record")
    pos = scan.good_end = rec[2]
    while True:
        rec = _read_record(data, pos)
        if rec is None:
            scan.why_stop = "a record cut off by the crash" if pos < len(data) else ""
            return scan
        op, body, after = rec
        if op in (_OP_DATA_END, _OP_FOOTER):
            scan.why_stop = ""
            return scan
        if op in (_OP_SCHEMA, _OP_CHANNEL):  # outside chunks (other writers): take them as they come
            _scan_chunk_content(bytes(data[pos:after]), scan)
            pos = scan.good_end = after
            continue
        if op in _OPS_METADATA:  # a writer's metadata or attachments: kept, but a repair rewrites
            pos = after  # the summary after the last chunk (the 'rosbag2' metadata record comes again)
            continue
        if op != _OP_CHUNK:
            scan.why_stop = f"unexpected record 0x{op:02x} at offset {pos}"
            return scan
        start, end, size, crc = unpack_from("<QQQI", body, 0)
        compression, p = _string(body, 28)
        (csize,) = unpack_from("<Q", body, p)
        payload = bytes(body[p + 8:p + 8 + csize])
        try:
            raw = _decompress(compression, payload, size)
        except Exception as exc:  # a cut-off or damaged compressed chunk
            scan.why_stop = f"chunk at offset {pos} does not decompress ({exc})"
            return scan
        if len(raw) != size or (crc and crc32(raw) != crc):
            scan.why_stop = f"chunk at offset {pos} fails its CRC check"
            return scan
        try:
            times = _scan_chunk_content(raw, scan)
        except (ValueError, UnicodeDecodeError) as exc:
            scan.why_stop = f"chunk at offset {pos} is malformed ({exc})"
            return scan
        # its message index records must follow, one per channel with messages in it
        offsets, ipos = [], after
        for _ in range(len(times)):
            idx = _read_record(data, ipos)
            if idx is None or idx[0] != _OP_MESSAGE_INDEX:
                scan.why_stop = f"the message indexes of the chunk at offset {pos} are cut off"
                return scan
            offsets.append((unpack_from("<H", idx[1], 0)[0], ipos))
            ipos = idx[2]
        if sorted(c for c, _ in offsets) != sorted(times):
            scan.why_stop = f"the message indexes of the chunk at offset {pos} do not match it"
            return scan
        scan.chunks.append(_chunk_index(start, end, pos, after - pos, offsets, ipos - after, compression, csize, size))
        for cid, ts in times.items():
            scan.counts[cid] += len(ts)
            scan.start, scan.end = min(scan.start, min(ts)), max(scan.end, max(ts))
        pos = scan.good_end = ipos


def _topic_entry(topic: str, msgtype: str, encoding: str, qos, digest: str, count: int) -> dict:
    return {"topic_metadata": {"name": topic, "type": msgtype, "serialization_format": encoding,
                               "offered_qos_profiles": qos, "type_description_hash": digest},
            "message_count": count}


def _type_hash(msgtype: str) -> str:
    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        return store.hash_rihs01(msgtype)
    except Exception:  # a type this typestore does not know: rosbags reads the bag without the hash
        return ""


def _write_metadata(bag: Path, storage: str, file_name: str, topics: list[dict], start: int, end: int) -> str:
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
    text = StringIO()
    yaml.dump({"rosbag2_bagfile_information": info}, text)
    tmp = bag / "metadata.yaml.tmp"
    tmp.write_text(text.getvalue(), "utf8")
    tmp.replace(bag / "metadata.yaml")
    inner = StringIO()
    yaml.dump(info, inner)
    return inner.getvalue().strip()


def _has_footer(path: Path) -> bool:
    size = path.stat().st_size
    if size < 8 + 37:
        return False
    with path.open("rb") as f:
        f.seek(-37, 2)
        tail = f.read()
    return tail[-8:] == MCAP_MAGIC and tail[0] == _OP_FOOTER


def _reindex_mcap(bag: Path, file: Path, force: bool) -> ReindexReport:
    size = file.stat().st_size
    with file.open("rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
    data = memoryview(mapped if mapped is not None else b"")
    try:
        scan = _scan_mcap(data)
    except ReindexError as exc:
        raise ReindexError(f"{file}: {exc}") from exc
    finally:
        data.release()
        if mapped is not None:
            mapped.close()
    names = {cid: ch.topic for cid, ch in scan.channels.items()}
    topics = {names[c]: n for c, n in scan.counts.items() if c in names}
    complete = _has_footer(file) and not scan.why_stop  # closed by its writer; scan.good_end = its DataEnd
    report = ReindexReport(bag, "mcap", sum(scan.counts.values()), topics)
    if not complete:
        report.dropped_bytes, report.why_dropped = size - scan.good_end, scan.why_stop or "no summary"
    entries = [_topic_entry(ch.topic, ch.schema, ch.message_encoding, dump_qos_v9(get_qos(ch.metadata)),
                            _type_hash(ch.schema), scan.counts.get(cid, 0))
               for cid, ch in sorted(scan.channels.items())]
    if complete and (bag / "metadata.yaml").exists() and not force:
        return report
    meta = _write_metadata(bag, "mcap", file.name, entries, scan.start, scan.end)
    if not complete or force:
        writer = CrashSafeMcapWriter.__new__(CrashSafeMcapWriter)  # its summary writer, on the kept part
        writer.path = file
        writer.bio = _ReopenedFile(file, scan.good_end)
        if scan.good_end == 0:
            header = BytesIO()
            write_string(header, "ros2")
            write_string(header, "nac_ros (rosbags)")
            writer.bio.write(MCAP_MAGIC)
            write_record(writer.bio, _OP_HEADER, header)
        writer.schemas = [scan.schemas[k] for k in sorted(scan.schemas)]
        writer.channels = [scan.channels[k] for k in sorted(scan.channels)]
        writer.chunks = scan.chunks
        writer.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        writer.committed_counts = {cid: scan.counts.get(cid, 0) for cid in scan.channels}
        writer.channel_stats = dict(writer.committed_counts)
        writer.committed_times = (scan.start, scan.end)
        writer.broken = False
        writer.close(9, meta)
        report.actions.append(f"wrote the summary of {file.name}" if complete or report.dropped_bytes == 0
                              else f"cut {file.name} after its last complete chunk and wrote its summary")
    report.actions.append("wrote metadata.yaml")
    return report


class _ReopenedFile(_AppendFile):
    """An existing file cut at ``offset``, appended to from there."""

    def __init__(self, path: Path, offset: int) -> None:
        self.path = path
        self.fd = os.open(path, os.O_WRONLY)
        os.ftruncate(self.fd, offset)
        os.lseek(self.fd, offset, os.SEEK_SET)
        self.committed = offset
        self.pending = bytearray()


def _reindex_sqlite3(bag: Path, file: Path, force: bool) -> ReindexReport:
    try:
        conn = sqlite3.connect(f"file:{file}", uri=True)  # read-write: rolls back a hot journal
        rows = conn.execute("SELECT id, name, type, serialization_format, offered_qos_profiles, "
                            "type_description_hash FROM topics").fetchall()
        counts = dict(conn.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall())
        start, end = conn.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
        conn.close()
    except sqlite3.DatabaseError as exc:
        raise ReindexError(f"{file}: not a readable rosbag2 sqlite3 file ({exc})") from exc
    yaml = YAML(typ="safe")
    topics = {name: counts.get(tid, 0) for tid, name, *_ in rows}
    report = ReindexReport(bag, "sqlite3", sum(counts.values()), topics)
    if (bag / "metadata.yaml").exists() and not force:
        try:
            info = yaml.load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            if int(info["message_count"]) == report.messages:
                return report
        except Exception:  # unreadable metadata.yaml: rewrite it
            pass
    entries = [_topic_entry(name, msgtype, fmt, yaml.load(qos) if qos else [], digest or _type_hash(msgtype),
                            counts.get(tid, 0)) for tid, name, msgtype, fmt, qos, digest in rows]
    _write_metadata(bag, "sqlite3", file.name, entries, start or 0, end or 0)
    report.actions.append("wrote metadata.yaml")
    return report


def reindex(bag: str | Path, *, force: bool = False) -> ReindexReport:
    """Repair the rosbag2 folder ``bag`` left by a writer that did not close it (module doc). A bag
    that needs nothing is left as it is (``force`` rewrites its summary and metadata.yaml anyway)."""
    bag = Path(bag)
    if not bag.is_dir():
        raise ReindexError(f"{bag}: not a bag folder")
    mcaps, dbs = sorted(bag.glob("*.mcap")), sorted(bag.glob("*.db3"))
    if len(mcaps) + len(dbs) != 1:
        found = ", ".join(p.name for p in mcaps + dbs) or "none"
        raise ReindexError(f"{bag}: expected one .mcap or .db3 file, found {found}")
    if not os.access(bag, os.W_OK):
        raise ReindexError(f"{bag}: folder is not writable")
    try:
        return _reindex_mcap(bag, mcaps[0], force) if mcaps else _reindex_sqlite3(bag, dbs[0], force)
    except OSError as exc:
        raise ReindexError(f"{bag}: {exc.strerror or exc}") from exc
