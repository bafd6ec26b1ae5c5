"""Crash-safe rosbag2 writing (MCAP or sqlite3), and how to tell that a bag is still being recorded.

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
* keep the room to close the bag reserved, so that a disk filled by *any* process (not only by this
  writer) still takes the summary and metadata.yaml: the blocks past the MCAP file's end that its
  summary needs (``fallocate`` with ``FALLOC_FL_KEEP_SIZE``: allocated, the file's size unchanged,
  released when it closes) and those of metadata.yaml (written at close into a file reserved when
  the bag opened, then renamed). A chunk that would not leave :data:`HEADROOM_BYTES` plus the summary
  reserved (or would pass the process's file-size limit, ``RLIMIT_FSIZE``) is not written:
  :class:`DiskFullError` instead, and the writer can still be closed into a readable bag. On a file
  system without ``fallocate`` the free space is checked before each chunk instead (a disk that
  another process fills there may still leave a bag to repair). A sqlite3 bag's disk-full errors are
  :class:`DiskFullError` too: the last transaction is rolled back, the database keeps every commit;
* hold an advisory lock (``flock``) on the storage file while recording: :func:`recording_in_progress`
  names the living process that holds a bag's storage file open for writing (ours, by that lock and
  ``/proc``, or anyone's ``ros2 bag record``, by ``/proc/*/fd``), so a repair or a reader refuses a
  recording that is still going on instead of calling it crashed.

What a crash leaves (no metadata.yaml, an MCAP file without its summary) is repaired by ``nac-bag
reindex`` (:mod:`nac_ros.bags.repair`). Data flushed is not fsync'ed: a killed process loses nothing
the kernel has, a power cut may lose more.
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import resource
import sqlite3
import time
from binascii import crc32
from collections import defaultdict
from io import BytesIO
from pathlib import Path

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
HEADROOM_BYTES = 2 << 20  # kept free for closing the bag (summary, metadata.yaml) when the disk fills
METADATA_RESERVE_BYTES = 256 << 10  # reserved for metadata.yaml (~1 KiB a topic)
METADATA_RESERVE_NAME = ".metadata.yaml.reserved"  # in the bag folder while it is recorded; empty
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_CHUNK, _OP_MESSAGE_INDEX = 1, 6, 7
_FALLOC_FL_KEEP_SIZE = 1
STORAGE_SUFFIXES = (".mcap", ".db3")


class DiskFullError(OSError):
    """Writing on would fill the disk (or pass the file-size limit); the bag can still be closed."""


# ------------------------------------------------------------------------------------------------
# who is recording a bag


def storage_files(bag: Path) -> list[Path]:
    """The storage files of a bag folder (``*.mcap``, ``*.db3`` and a sqlite3 journal), or the file itself."""
    if not bag.is_dir():
        return [bag]
    return sorted(p for p in bag.iterdir() if p.suffix in STORAGE_SUFFIXES
                  or p.name.endswith((".db3-journal", ".db3-wal")))


def _writers_of(files: list[Path]) -> list[tuple[int, str]]:
    """(pid, command line) of each living process with one of ``files`` open for writing (/proc/*/fd)."""
    wanted = set()
    for f in files:
        try:
            st = f.stat()
        except OSError:
            continue
        wanted.add((st.st_dev, st.st_ino))
    found = []
    if not wanted:
        return found
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            fds = list((proc / "fd").iterdir())
        except OSError:  # exited meanwhile, or not ours to read
            continue
        for fd in fds:
            try:
                st = os.stat(fd)
                if (st.st_dev, st.st_ino) not in wanted:
                    continue
                flags = next(int(line.split()[1], 8) for line in (proc / "fdinfo" / fd.name).read_text().splitlines()
                             if line.startswith("flags:"))
            except (OSError, StopIteration, ValueError):
                continue
            if flags & os.O_ACCMODE in (os.O_WRONLY, os.O_RDWR):
                try:
                    cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    cmd = ""
                cmd = " ".join("".join(ch if ch.isprintable() else " " for ch in cmd).split())  # one line
                found.append((int(proc.name), cmd or "?"))
                break
    return found


def _locked(files: list[Path]) -> bool:
    """Whether a writer of ours holds its lock on one of ``files`` (seen across pid namespaces too)."""
    for f in files:
        try:
            fd = os.open(f, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return True
        finally:
            os.close(fd)  # also drops our shared lock
    return False


def recording_in_progress(bag: str | Path) -> str | None:
    """Why the bag folder (or storage file) ``bag`` is still being recorded, as a phrase naming the
    process ("still being recorded by PID 123 (python -m nac_ros.nodes.recorder_node ...)"), or None
    when no living process holds its storage file open for writing."""
    files = storage_files(Path(bag))
    holders = _writers_of(files)
    if holders:
        pid, cmd = holders[0]
        more = f" and {len(holders) - 1} other process(es)" if len(holders) > 1 else ""
        return f"still being recorded by PID {pid} ({cmd[:160]}){more}"
    if _locked(files):
        return "still being recorded by another process (it holds the recording lock; its PID is not visible here)"
    return None


# ------------------------------------------------------------------------------------------------
# room kept for closing


def _load_fallocate():
    try:
        fn = ctypes.CDLL(None, use_errno=True).fallocate
    except (OSError, AttributeError):  # not Linux / glibc: the free-space check alone
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_longlong, ctypes.c_longlong]
    fn.restype = ctypes.c_int
    return fn


_fallocate = _load_fallocate()


def reserve_blocks(fd: int, offset: int, length: int) -> bool:
    """Allocate the blocks of bytes ``[offset, offset + length)`` of the open file ``fd`` without
    changing its size (``FALLOC_FL_KEEP_SIZE``): later writes there cannot meet a full disk. False where
    the file system cannot; OSError (ENOSPC) where the disk lacks the room."""
    if _fallocate is None or length <= 0:
        return False
    if _fallocate(fd, _FALLOC_FL_KEEP_SIZE, offset, length) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL, errno.ENODEV):
        return False
    raise OSError(err, os.strerror(err))


def release_reserve(path: Path) -> None:
    """Free the blocks reserved past the end of the closed file ``path`` (a truncation to its own size)."""
    os.truncate(path, path.stat().st_size)


def _free_bytes(fd: int) -> int:
    st = os.fstatvfs(fd)
    return st.f_bavail * st.f_frsize


def _room_problem(fd: int, offset: int, size: int, closing: int, can_reserve: bool) -> tuple[str | None, bool]:
    """Why ``size`` more bytes at ``offset`` of ``fd``, with ``closing`` + HEADROOM_BYTES kept for
    closing after them, cannot be written (or None), and whether the file system reserves blocks."""
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and offset + size + closing + HEADROOM_BYTES > limit:
        return f"the file-size limit (RLIMIT_FSIZE {limit} bytes) is reached", can_reserve
    keep = closing + HEADROOM_BYTES
    if can_reserve:
        try:
            if reserve_blocks(fd, offset, size + keep):
                return None, True
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            return (f"the disk is full ({_free_bytes(fd) / 2**20:.1f} MiB free; the room to close the bag "
                    f"was reserved before)"), True
    free = _free_bytes(fd)
    if free - size < keep:
        return f"the disk is full ({free / 2**20:.1f} MiB free, {keep / 2**20:.0f} MiB kept for closing the bag)", False
    return None, False


class _AppendFile:
    """The storage file as the MCAP writer sees it: ``write`` stages bytes, ``tell`` is the file offset
    they will have, :meth:`commit` appends everything staged with one ``write`` (retried if partial) or,
    on any error, cuts the file back to what was committed before, so it never ends in half a record.
    The file is locked (``flock``) while open; the blocks reserved past its end for closing stay
    allocated after it closes, until :func:`release_reserve` (once metadata.yaml is written too)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # new file: nobody else holds it
        self.committed = 0
        self.pending = bytearray()
        self.can_reserve = True  # until fallocate says this file system cannot

    def write(self, data) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self.pending)

    def commit(self, *, keep_headroom: bool = True, closing: int = 0) -> None:
        """Append what is staged; with ``keep_headroom``, only if ``closing`` bytes (the summary) plus
        HEADROOM_BYTES stay reserved after it (else :class:`DiskFullError`, nothing written)."""
        if not self.pending:
            return
        if keep_headroom:
            problem, self.can_reserve = _room_problem(self.fd, self.committed, len(self.pending), closing,
                                                      self.can_reserve)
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


class _ReservedMetadata:
    """Where rosbags' ``Writer.close`` writes metadata.yaml (it is the writer's ``metapath``; close
    calls ``with_suffix``, ``write_text``, ``replace``): a file in the bag folder whose blocks were
    reserved when the bag opened, renamed to metadata.yaml once written, so a disk that another process
    has filled meanwhile still takes it."""

    def __init__(self, final: Path) -> None:
        self.final = final
        self.staging = final.with_name(METADATA_RESERVE_NAME)
        self.fd = os.open(self.staging, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            reserve_blocks(self.fd, 0, METADATA_RESERVE_BYTES)
        except OSError:  # no room even now: the writer's own checks stop the recording soon
            pass

    def with_suffix(self, _suffix: str) -> _ReservedMetadata:
        return self

    def write_text(self, text: str, encoding: str = "utf8") -> int:
        data, written = text.encode(encoding), 0
        while written < len(data):
            written += os.pwrite(self.fd, data[written:], written)
        os.ftruncate(self.fd, len(data))  # and releases the rest of the reservation
        return len(text)

    def replace(self, _target) -> Path:
        self.discard(unlink=False)
        os.replace(self.staging, self.final)
        return self.final

    def discard(self, unlink: bool = True) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
            if unlink:
                self.staging.unlink(missing_ok=True)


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
        self.bio = _AppendFile(self.path)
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
        problem, _ = _room_problem(self._dir_fd(), self.path.stat().st_size, 0, 0, False)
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
        self.metapath = _ReservedMetadata(Path(self.metapath))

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
        if isinstance(self.metapath, _ReservedMetadata):
            self.metapath.discard()
