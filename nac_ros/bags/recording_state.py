"""Whether a bag is still being recorded.

nac_ros/bags/crashsafe.py's writers hold an advisory lock (``flock``) on the storage file while
recording: :func:`recording_in_progress` names the living process that holds a bag's storage file open
for writing (ours, by that lock and ``/proc``, or anyone's ``ros2 bag record``, by ``/proc/*/fd``), so a
repair or a reader refuses a recording that is still going on instead of calling it crashed.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

STORAGE_SUFFIXES = (".mcap", ".db3")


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
