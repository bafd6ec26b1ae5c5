"""The room to close a bag on a full disk, kept by nac_ros/bags/crashsafe.py's writers.

The room to close the bag stays reserved, so that a disk filled by *any* process (not only by the
writer) still takes the summary and metadata.yaml: the blocks past the MCAP file's end that its
summary needs (``fallocate`` with ``FALLOC_FL_KEEP_SIZE``: allocated, the file's size unchanged,
released when it closes) and those of metadata.yaml (written at close into a file reserved when
the bag opened, then renamed). A chunk that would not leave :data:`HEADROOM_BYTES` plus the summary
reserved (or would pass the process's file-size limit, ``RLIMIT_FSIZE``) is not written:
:class:`DiskFullError` instead, and the writer can still be closed into a readable bag. On a file
system without ``fallocate`` the free space is checked before each chunk instead (a disk that
another process fills there may still leave a bag to repair).
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import resource
from pathlib import Path

HEADROOM_BYTES = 2 << 20  # kept free for closing the bag (summary, metadata.yaml) when the disk fills
METADATA_RESERVE_BYTES = 256 << 10  # reserved for metadata.yaml (~1 KiB a topic)
METADATA_RESERVE_NAME = ".metadata.yaml.reserved"  # in the bag folder while it is recorded; empty
_FALLOC_FL_KEEP_SIZE = 1


class DiskFullError(OSError):
    """Writing on would fill the disk (or pass the file-size limit); the bag can still be closed."""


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


def room_problem(fd: int, offset: int, size: int, closing: int, can_reserve: bool) -> tuple[str | None, bool]:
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


class AppendFile:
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
            problem, self.can_reserve = room_problem(self.fd, self.committed, len(self.pending), closing,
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


class ReservedMetadata:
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

    def with_suffix(self, _suffix: str) -> ReservedMetadata:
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
