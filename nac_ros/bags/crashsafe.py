"""Crash-safe rosbag2 writing (MCAP or sqlite3).

``rosbags``' own MCAP writer keeps up to 1 MiB of messages in memory, writes chunks without a CRC and
only makes the file readable when it is closed: a SIGKILL or a full disk lost the whole recording.
:class:`CrashSafeWriter` is the same ``rosbags.rosbag2.Writer`` (same files, same metadata.yaml) with
storages that

* close an MCAP chunk every ``CHUNK_SECONDS`` of wall time (or 1 MiB), with its CRC-32, and write it
  with its message indexes in one ``write`` (so a killed writer leaves whole chunks and at most one
  cut-off tail); a sqlite3 bag commits at the same pace. :meth:`CrashSafeWriter.flush` does it on
  demand (the recorder calls it from a timer, so a quiet topic is on disk within a second too);
* make every MCAP chunk self-describing: it holds the Schema and Channel records of every channel
  with messages in it, so any chunk that survives damage can be read on its own (``nac-bag reindex``,
  :mod:`nac_ros.bags.repair`, recovers each chunk that checks);
* keep the room to close the bag reserved (:mod:`nac_ros.bags.closing_room`), so that a disk filled by
  *any* process still takes the summary and metadata.yaml: a chunk that would not leave it is not
  written, :class:`DiskFullError` instead, and the writer can still be closed into a readable bag. A
  sqlite3 bag's disk-full errors are :class:`DiskFullError` too: the last transaction is rolled back,
  the database keeps every commit;
* hold an advisory lock (``flock``) on the storage file while recording, by which
  :func:`~nac_ros.bags.recording_state.recording_in_progress` tells a recording still going on.

What a crash leaves (no metadata.yaml, an MCAP file without its summary) is repaired by ``nac-bag
reindex`` (:mod:`nac_ros.bags.repair`). Data flushed is not fsync'ed: a killed process loses nothing
the kernel has, a power cut may lose more.

The storages subclass rosbags' writers and use its private MCAP helpers; rosbags is pinned
(requirements.txt), and importing this module checks that what they rely on is there
(:func:`check_rosbags`: one ImportError line naming both versions, not a recording that breaks later).
"""
from __future__ import annotations

import errno
import fcntl
import importlib
import importlib.metadata
import os
import sqlite3
import time
import types
from binascii import crc32
from collections import defaultdict
from io import BytesIO
from pathlib import Path

from nac_ros.bags.closing_room import (
    METADATA_RESERVE_NAME,
    AppendFile,
    DiskFullError,
    ReservedMetadata,
    release_reserve,
    room_problem,
)
from nac_ros.bags.recording_state import recording_in_progress

__all__ = ["CHUNK_BYTES", "CHUNK_SECONDS", "MCAP_MAGIC", "METADATA_RESERVE_NAME", "CrashSafeMcapWriter",
           "CrashSafeSqlite3Writer", "CrashSafeWriter", "DiskFullError", "check_rosbags", "recording_in_progress"]

# what the storages below override, call or read in rosbags: (module, class or None) -> its attributes;
# ".name": a name the class's methods' code uses (an attribute of its instances, or one it calls on them)
ROSBAGS_USED = {
    ("rosbags.rosbag2.storage_mcap", None): ("write_channel", "write_record", "write_schema", "write_string",
                                             "write_uint16", "write_uint32", "write_uint64"),
    ("rosbags.rosbag2", "StoragePlugin"): ("MCAP", "SQLITE3"),
    ("rosbags.rosbag2", "Writer"): ("STORAGE_PLUGINS", "open", "close", "abort", ".metapath", ".storage", ".counts",
                                    ".min_timestamp", ".max_timestamp", ".with_suffix", ".write_text", ".replace"),
    ("rosbags.rosbag2.storage_mcap", "McapWriter"): ("add_msgtype", "add_connection", "write", "close_chunk",
                                                     "close", ".bio", ".path", ".chunk", ".channels", ".schemas",
                                                     ".chunks", ".compressor", ".compression", ".channel_stats",
                                                     ".message_start_time", ".message_end_time", ".close_chunk"),
    ("rosbags.rosbag2.storage_mcap", "PendingChunk"): ("message_start_time", "message_end_time", "bio", "msgs"),
    ("rosbags.rosbag2.storage_sqlite3", "Sqlite3Writer"): ("write", "close", ".conn", ".path"),
}


def _names(obj) -> set[str]:
    """The attributes of ``obj``; of a class also its dataclass fields and, as ".name", the names its
    methods' code uses."""
    names = set(dir(obj))
    if isinstance(obj, type):
        for klass in obj.__mro__:
            names.update(vars(klass).get("__dataclass_fields__", {}))
            codes = [f.__code__ for f in vars(klass).values() if isinstance(f, types.FunctionType)]
            while codes:
                code = codes.pop()
                names.update(f".{name}" for name in code.co_names)
                codes += [c for c in code.co_consts if isinstance(c, types.CodeType)]
    return names


def rosbags_problem() -> str | None:
    """What of :data:`ROSBAGS_USED` the installed rosbags lacks, or None."""
    for (module, cls), wanted in ROSBAGS_USED.items():
        where = f"{module}.{cls}" if cls else module
        try:
            obj = importlib.import_module(module)
            obj = getattr(obj, cls) if cls else obj
        except (ImportError, AttributeError):
            return f"there is no {where}"
        if missing := [name for name in wanted if name not in _names(obj)]:
            return f"{where} has no {', '.join(missing)}"
    return None


def _pinned_rosbags() -> str:
    """The rosbags version requirements.txt pins ("?" without the checkout's requirements.txt)."""
    try:
        lines = (Path(__file__).resolve().parents[2] / "requirements.txt").read_text().splitlines()
    except OSError:
        return "?"
    return next((line.split("==", 1)[1].split()[0] for line in lines if line.startswith("rosbags==")), "?")


def check_rosbags() -> None:
    """ImportError (one line) where the installed rosbags lacks what these storages rely on."""
    if problem := rosbags_problem():
        try:
            found = importlib.metadata.version("rosbags")
        except importlib.metadata.PackageNotFoundError:
            found = "?"
        raise ImportError(f"rosbags {found} is installed, requirements.txt pins {_pinned_rosbags()}, and "
                          f"nac_ros/bags/crashsafe.py's writers subclass its internals: {problem}")


check_rosbags()  # before the imports below: a helper that moved is named here, in one line

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import (
    McapWriter,
    PendingChunk,
    write_channel,
    write_record,
    write_schema,
    write_string,
    write_uint16,
    write_uint32,
    write_uint64,
)
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

CHUNK_SECONDS = 0.5  # a chunk (or sqlite3 transaction) is on disk at most this long after its first message
CHUNK_BYTES = 1 << 20
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_CHUNK, _OP_MESSAGE_INDEX = 1, 6, 7


class CrashSafeMcapWriter(McapWriter):
    """rosbags' MCAP storage with chunk CRCs, time-bounded self-describing chunks, whole-chunk writes
    and the closing room reserved (module doc)."""

    def __init__(self, path: Path, compression) -> None:
        super().__init__(path, compression)
        self.bio.close()  # rosbags opened it buffered and wrote the header: start over unbuffered
        self.path.unlink()
        header = BytesIO()
        write_string(header, "ros2")
        write_string(header, "nac_ros (rosbags)")
        self.bio = AppendFile(self.path)
        self.bio.write(MCAP_MAGIC)
        write_record(self.bio, _OP_HEADER, header)
        self.bio.commit()
        self.chunk_opened = time.monotonic()
        self.chunk_counts: dict[int, int] = defaultdict(int)  # messages per channel in the pending chunk
        self.chunk_described: set[int] = set()  # channels whose Channel record the pending chunk holds
        self.chunk_schemas: set[str] = set()  # and the schemas (by name) it holds
        self.committed_counts: dict[int, int] = defaultdict(int)  # messages per channel on disk
        self.committed_times = (2**63 - 1, 0)
        self.broken = False  # a commit failed: the pending chunk was dropped, the file ends at a chunk

    def add_msgtype(self, connection) -> None:
        super().add_msgtype(connection)  # into the pending chunk, as rosbags does
        self.chunk_schemas.add(connection.msgtype)

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        super().add_connection(connection, offered_qos_profiles)  # into the pending chunk, as rosbags does
        self.chunk_described.add(connection.id)

    def write(self, connection, timestamp: int, data) -> None:
        if not self.chunk.msgs:
            self.chunk_opened = time.monotonic()
        if connection.id not in self.chunk_described:
            self._describe(connection.id)
        self.chunk_counts[connection.id] += 1
        super().write(connection, timestamp, data)  # closes the chunk itself at 1 MiB
        if self.chunk.msgs and time.monotonic() - self.chunk_opened >= CHUNK_SECONDS:
            self.close_chunk()

    def _describe(self, cid: int) -> None:
        """Put the Schema and Channel records of channel ``cid`` in the pending chunk (before its first
        message there): a chunk read alone, after the others were lost, still names its messages."""
        channel = next(c for c in self.channels if c.id == cid)
        if channel.schema not in self.chunk_schemas:
            write_schema(self.chunk.bio, next(s for s in self.schemas if s.name == channel.schema))
            self.chunk_schemas.add(channel.schema)
        write_channel(self.chunk.bio, channel, self.schemas)
        self.chunk_described.add(cid)

    def flush(self) -> None:
        """Put the pending chunk on disk now (if it holds anything)."""
        if self.chunk.bio.tell():
            self.close_chunk()

    def closing_bytes(self) -> int:
        """A bound on what closing writes after the last chunk: the summary (metadata record, schemas,
        channels, a chunk index per chunk, statistics, offsets) and the footer."""
        channels = len(self.channels)
        return (8192 + sum(len(s.data) + len(s.name) + 64 for s in self.schemas)
                + sum(2 * (len(c.metadata) + len(c.topic)) + 1024 for c in self.channels)
                + (len(self.chunks) + 1) * (96 + 10 * channels))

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
        self.chunk_described, self.chunk_schemas = set(), set()
        try:
            self.bio.commit(closing=self.closing_bytes())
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


def _sqlite_failure(path: Path, exc: sqlite3.Error) -> OSError:
    """A sqlite3 error while recording, as the OSError the recorder stops on (one line)."""
    text = str(exc)
    if "full" in text:  # "database or disk is full"
        return DiskFullError(errno.ENOSPC, f"{path}: the disk is full ({text})")
    return OSError(errno.EIO, f"{path}: {text}")


class CrashSafeSqlite3Writer(Sqlite3Writer):
    """rosbags' sqlite3 storage, committing at least every CHUNK_SECONDS (a killed writer keeps all
    earlier transactions; the journal rolls back only the last). Every sqlite3 error while recording
    rolls back the last transaction and is an OSError (DiskFullError on a full disk)."""

    def __init__(self, path: Path, compression) -> None:
        super().__init__(path, compression)
        self.conn.commit()  # the schema tables, so even an empty killed bag opens
        self._lock_fd = os.open(self.path, os.O_RDONLY)  # the recording lock (module doc); closed last
        fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self.last_commit = time.monotonic()
        self.committed_counts: dict[int, int] = defaultdict(int)
        self.pending_counts: dict[int, int] = defaultdict(int)
        self.broken = False

    def write(self, connection, timestamp: int, data) -> None:
        try:
            super().write(connection, timestamp, data)
        except sqlite3.Error as exc:  # the page cache spilled to a full disk mid-transaction
            self._give_up_transaction()
            raise _sqlite_failure(self.path, exc) from exc
        self.pending_counts[connection.id] += 1
        if time.monotonic() - self.last_commit >= CHUNK_SECONDS:
            self.flush()

    def _give_up_transaction(self) -> None:
        try:
            self.conn.rollback()  # the last transaction's messages are lost; the file stays consistent
        except sqlite3.Error:
            pass
        self.broken = True
        self.pending_counts.clear()

    def flush(self) -> None:
        problem, _ = room_problem(self._dir_fd(), self.path.stat().st_size, 0, 0, False)
        if problem:
            self._give_up_transaction()
            raise DiskFullError(errno.ENOSPC, f"{self.path}: {problem}")
        try:
            self.conn.commit()
        except sqlite3.Error as exc:
            self._give_up_transaction()
            raise _sqlite_failure(self.path, exc) from exc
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
        except sqlite3.Error:  # the metadata row does not fit: the database keeps its committed messages
            try:
                self.conn.rollback()
            except sqlite3.Error:
                pass
            self.conn.close()
        finally:
            if hasattr(self, "_stat_fd"):
                os.close(self._stat_fd)
            os.close(self._lock_fd)


class CrashSafeWriter(Writer):
    """``rosbags.rosbag2.Writer`` with the crash-safe storages (module doc); same constructor and API,
    plus :meth:`flush`. After a :class:`DiskFullError` from ``write``/``flush``, :meth:`close` still
    writes a readable bag of what reached the disk (metadata.yaml counts only that, and so does
    :attr:`counts`, by connection id)."""

    STORAGE_PLUGINS = {StoragePlugin.MCAP: CrashSafeMcapWriter, StoragePlugin.SQLITE3: CrashSafeSqlite3Writer}

    def open(self) -> None:
        super().open()
        self.metapath = ReservedMetadata(Path(self.metapath))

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
        if isinstance(storage, CrashSafeMcapWriter):
            release_reserve(storage.path)  # after metadata.yaml: the disk may be full of others' data

    def abort(self) -> None:
        super().abort()
        if isinstance(self.metapath, ReservedMetadata):
            self.metapath.discard()
