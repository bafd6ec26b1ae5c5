"""nac-bag reindex never destroys a recording (issue 24, items 1, 2, 3 and the repair side of 7): it
refuses a bag that a living process is still recording, keeps every chunk that decompresses and
checks (resyncing past damage), writes its output aside and swaps it in only once it verifies (the
original kept), refuses in one line when the disk lacks the room for the copy, and stays small on a
decompression bomb. A disk filled by another process while recording still leaves a bag that reads as
it is, with honest counts. Real recorder_node processes, real files, real small file systems (tmpfs in
a user + mount namespace), nac-bag as a user runs it."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from backports import zstd
from mcap.writer import Writer as McapFileWriter
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import crashsafe
from nac_ros.bags.reader import BagError, read_bags
from rosgraph import ROOT, log_has, ros_env, run_measured, start_node, stop, wait_for
from test_recorder_crash import published, recorded_steps, start_publisher

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
String, UInt8 = TYPESTORE.types["std_msgs/msg/String"], TYPESTORE.types["std_msgs/msg/UInt8"]
NAC_BAG = [sys.executable, "-m", "nac_ros.cli.bag"]
STEPS, PER_CHUNK = 320, 20  # 16 chunks of /episode/step (plus one /other message in every third step)


def _step(i: int) -> bytes:
    return TYPESTORE.serialize_cdr(String(data=json.dumps({"step": i, "pad": "x" * 100})), String.__msgtype__)


def _write_bag(path: Path, writer_class=crashsafe.CrashSafeWriter, late_topic: bool = False) -> None:
    """A closed MCAP bag of STEPS step records in chunks of PER_CHUNK (our crash-safe writer, or
    rosbags' own with ``writer_class=Writer``); ``late_topic`` adds /late, first used in chunk 9."""
    writer = writer_class(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    step = writer.add_connection("/episode/step", "std_msgs/msg/String", typestore=TYPESTORE)
    other = writer.add_connection("/other", "std_msgs/msg/String", typestore=TYPESTORE)
    late = None
    for i in range(STEPS):
        writer.write(step, i * 1000, _step(i))
        if i % 3 == 0:
            writer.write(other, i * 1000, TYPESTORE.serialize_cdr(String(data="o"), String.__msgtype__))
        if late_topic and i == 8 * PER_CHUNK:
            late = writer.add_connection("/late", "std_msgs/msg/UInt8", typestore=TYPESTORE)  # a new schema too
        if late is not None:
            writer.write(late, i * 1000, TYPESTORE.serialize_cdr(UInt8(data=1), UInt8.__msgtype__))
        if i % PER_CHUNK == PER_CHUNK - 1:
            if isinstance(writer, crashsafe.CrashSafeWriter):
                writer.flush()
            else:
                writer.storage.close_chunk()
    writer.close()


def _records(data: bytes):
    """(opcode, start, end) of each top-level MCAP record after the magic, up to DataEnd."""
    pos = 8
    while pos < len(data) - 8:
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        yield op, pos, pos + 9 + length
        if op == 0x0F:
            return
        pos += 9 + length


def _chunks(data: bytes) -> list[tuple[int, int]]:
    return [(start, end) for op, start, end in _records(data) if op == 0x06]


def _crashed(data: bytes) -> bytes:
    """The file as a killed writer leaves it: its data section without DataEnd, summary or footer."""
    return data[:next(start for op, start, _ in _records(data) if op in (0x0C, 0x0F))]


def _bag_of(tmp_path: Path, name: str, data: bytes, metadata: Path | None = None) -> Path:
    bag = tmp_path / name
    bag.mkdir()
    (bag / f"{name}.mcap").write_bytes(data)
    if metadata is not None:
        (bag / "metadata.yaml").write_bytes(metadata.read_bytes())
    return bag


def _nac_bag(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(NAC_BAG + list(args), capture_output=True, text=True, cwd=ROOT, timeout=120)


def _one_line(out: subprocess.CompletedProcess, rc: int) -> str:
    text = out.stdout + out.stderr
    assert out.returncode == rc and "Traceback" not in text and len(text.strip().splitlines()) == 1, text
    return text.strip()


def _files(bag: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(bag.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("good") / "good"
    _write_bag(path)
    assert len(_chunks((path / "good.mcap").read_bytes())) == STEPS // PER_CHUNK
    return path


def _steps_lost(bag: Path, dropped_chunks: set[int]) -> None:
    """The repaired bag holds every step record except those of the dropped chunks (0-based), in order."""
    expected = [i for i in range(STEPS) if i // PER_CHUNK not in dropped_chunks]
    assert recorded_steps(bag) == expected


# ------------------------------------------------------------------------------------------------
# item 2: every chunk that decompresses and checks is kept


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1:]


def _set_length(data: bytes, record: int, length: int) -> bytes:
    return data[:record + 1] + length.to_bytes(8, "little") + data[record + 9:]


@pytest.mark.parametrize("closed", [True, False], ids=["closed", "crashed"])
def test_a_flipped_byte_in_chunk_2_of_16_drops_only_that_chunk(tmp_path, good, closed):
    data = (good / "good.mcap").read_bytes()
    start, end = _chunks(data)[1]
    damaged = _flip(data, (start + end) // 2)
    bag = _bag_of(tmp_path, "flip", damaged if closed else _crashed(damaged), good / "metadata.yaml" if closed else None)
    with pytest.raises(BagError):
        read_bags(bag, obs="state")  # the damage is seen
    line = _one_line(_nac_bag("reindex", str(bag)), 0)
    assert "kept 15 chunks" in line and "dropped 1 damaged region" in line and f"at offset {start}" in line, line
    assert "CRC" in line, line
    _steps_lost(bag, {1})


@pytest.mark.parametrize("chunk", [0, 4])
@pytest.mark.parametrize("length", [1, 2**40], ids=["short", "past-the-end"])
def test_a_damaged_chunk_length_drops_only_that_chunk(tmp_path, good, chunk, length):
    """A chunk record's length field damaged (the first chunk's too, whose loss once dropped everything):
    the walk resyncs on the next chunk that checks. Crashed bags (no summary): the chunks name their
    own channels."""
    data = (good / "good.mcap").read_bytes()
    start, _ = _chunks(data)[chunk]
    bag = _bag_of(tmp_path, "len", _set_length(_crashed(data), start, length))
    line = _one_line(_nac_bag("reindex", str(bag)), 0)
    assert "kept 15 chunks" in line and f"at offset {start}" in line, line
    _steps_lost(bag, {chunk})


@pytest.mark.parametrize("closed", [False, True], ids=["crashed", "closed"])
def test_channels_lost_with_a_chunk_come_from_the_summary_or_their_messages_are_counted(tmp_path, closed):
    """rosbags' own writer defines each channel (and schema) only in the chunk where it was added.
    With that chunk's length damaged, a closed bag's summary still names the channels, and every other
    chunk is kept whole; in a crashed bag (no summary) the messages of those channels cannot be named
    and are dropped, counted, while a channel defined in a later chunk with a schema of its own (/late)
    keeps its messages."""
    _write_bag(tmp_path / "plain", writer_class=Writer, late_topic=True)
    data = (tmp_path / "plain" / "plain.mcap").read_bytes()
    start, _ = _chunks(data)[0]
    damaged = _set_length(data if closed else _crashed(data), start, 1)  # its chunks have no CRC to fail
    bag = _bag_of(tmp_path, "lost", damaged, tmp_path / "plain" / "metadata.yaml" if closed else None)
    line = _one_line(_nac_bag("reindex", str(bag)), 0)
    assert "kept 15 chunks" in line, line
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
    late = STEPS - 8 * PER_CHUNK
    if closed:
        assert "channel record was lost" not in line, line
        assert counts == {"/episode/step": STEPS - PER_CHUNK, "/other": 100, "/late": late}, counts
    else:
        assert "whose channel record was lost" in line, line
        assert counts == {"/late": late}, counts


# ------------------------------------------------------------------------------------------------
# item 3: written aside, verified, swapped in; the original kept


def test_the_repair_keeps_the_original_and_never_overwrites_a_kept_one(tmp_path, good):
    data = _crashed((good / "good.mcap").read_bytes())
    bag = _bag_of(tmp_path, "crashed", data)
    _one_line(_nac_bag("reindex", str(bag)), 0)
    assert (bag / "crashed.mcap.orig").read_bytes() == data  # the input, byte for byte
    assert recorded_steps(bag) == list(range(STEPS))
    repaired = _files(bag)
    line = _one_line(_nac_bag("reindex", "--force", str(bag)), 0)
    assert "crashed.mcap.orig.1" in line and "metadata.yaml.orig" in line, line
    after = _files(bag)
    assert after["crashed.mcap.orig"] == repaired["crashed.mcap.orig"]  # kept, not overwritten
    assert after["crashed.mcap.orig.1"] == repaired["crashed.mcap"]
    assert after["metadata.yaml.orig"] == repaired["metadata.yaml"]
    assert not [p for p in bag.iterdir() if p.name.startswith(".")]  # no temporary folder left behind
    assert recorded_steps(bag) == list(range(STEPS))


def test_a_copy_that_does_not_read_back_changes_nothing(tmp_path):
    """A crashed MCAP file of JSON messages (another tool's, not ROS 2 CDR) repairs into a file that
    rosbags cannot read: the copy fails its verification, and the bag is left exactly as it was."""
    bag = tmp_path / "json"
    bag.mkdir()
    with (bag / "json.mcap").open("wb") as f:
        writer = McapFileWriter(f)
        writer.start(profile="", library="another tool")
        channel = writer.register_channel("/points", "json", writer.register_schema("Point", "jsonschema", b"{}"), {})
        for i in range(50):
            writer.add_message(channel, i * 1000, json.dumps({"x": i}).encode(), i * 1000)
        writer.finish()
    data = (bag / "json.mcap").read_bytes()
    (bag / "json.mcap").write_bytes(data[:next(start for op, start, _ in _records(data) if op in (0x0C, 0x0F))])
    before = _files(bag)
    line = _one_line(_nac_bag("reindex", str(bag)), 2)
    assert line.startswith(f"nac-bag: error: {bag}: the repaired copy does not read back") and "left as it was" in line
    assert _files(bag) == before and sorted(p.name for p in bag.iterdir()) == ["json.mcap"]


KILLED_MID_TRANSACTION = r"""
import json, os, signal, sys
from rosbags.rosbag2 import StoragePlugin
from rosbags.typesys import Stores, get_typestore
from nac_ros.bags import crashsafe
crashsafe.CHUNK_SECONDS = 1e9  # no commit by the clock: only the flush below (a loaded machine is slow)
ts = get_typestore(Stores.ROS2_JAZZY)
String = ts.types["std_msgs/msg/String"]
writer = crashsafe.CrashSafeWriter(sys.argv[1], version=9, storage_plugin=StoragePlugin.SQLITE3)
writer.open()
conn = writer.add_connection("/episode/step", "std_msgs/msg/String", typestore=ts)
for i in range(int(sys.argv[2])):
    writer.write(conn, i, ts.serialize_cdr(String(data=json.dumps({"step": i, "pad": "x" * 20000})), String.__msgtype__))
    if i == 99:
        writer.flush()  # 100 committed; the rest (12 MB) spills from sqlite's cache into the file, journalled
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_sqlite3_bag_killed_mid_transaction_is_rolled_back_in_a_copy(tmp_path):
    bag = tmp_path / "db"
    subprocess.run([sys.executable, "-c", KILLED_MID_TRANSACTION, str(bag), "700"], cwd=ROOT, timeout=120)
    journal = bag / "db.db3-journal"
    assert journal.exists(), sorted(p.name for p in bag.iterdir())  # a hot journal: the file holds half a transaction
    before = _files(bag)
    line = _one_line(_nac_bag("reindex", str(bag)), 0)
    assert "rolled back" in line and "db.db3.orig" in line, line
    assert recorded_steps(bag) == list(range(100))
    after = _files(bag)
    assert after["db.db3.orig"] == before["db.db3"] and after["db.db3.orig-journal"] == before["db.db3-journal"]
    assert not journal.exists()


def _in_small_fs(tmp_path: Path, size: str, script: str, env=None) -> subprocess.CompletedProcess:
    """Run ``script`` (sh) as root of a user + mount namespace with a tmpfs of ``size`` at $FS."""
    if subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode != 0:
        pytest.skip("user namespaces unavailable: no small file system to fill")
    fs = tmp_path / "fs"
    fs.mkdir()
    return subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size={size} tmpfs {fs} && {script}"],
                          capture_output=True, text=True, cwd=ROOT, timeout=180,
                          env={**(env or os.environ), "FS": str(fs)})


def test_no_room_for_the_copy_is_refused_in_one_line_changing_nothing(tmp_path, good):
    data = _crashed((good / "good.mcap").read_bytes()) + bytes(3 << 20)  # a crashed bag of ~3 MiB
    src = _bag_of(tmp_path, "big", data)
    out = tmp_path / "out"
    out.mkdir()
    # the bag on an 8 MiB file system with ~5 MiB of it taken by another file: no room for a 3 MiB copy
    script = (f"cp -a {src} $FS/big && head -c 5000000 /dev/zero > $FS/other && "
              f"sha256sum $FS/big/* > {out}/before && ls -a $FS/big > {out}/ls-before && "
              f"{sys.executable} -m nac_ros.cli.bag reindex $FS/big; rc=$?; "
              f"sha256sum $FS/big/* > {out}/after; ls -a $FS/big > {out}/ls-after; exit $rc")
    done = _in_small_fs(tmp_path, "8m", script)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stdout + done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and "not enough room" in line and "left as it was" in line, line
    assert (out / "before").read_text() == (out / "after").read_text()
    assert (out / "ls-before").read_text() == (out / "ls-after").read_text()


# ------------------------------------------------------------------------------------------------
# item 1: a live recording is refused


FOREIGN_WRITER = r"""
import sys, time
f = open(sys.argv[1], "ab")  # like `ros2 bag record`'s writer: open for writing, no lock of ours
print("holding", flush=True)
time.sleep(120)
"""


def test_a_live_recording_is_refused_naming_the_recorder_and_left_as_it_is(tmp_path):
    env = ros_env()
    bag = tmp_path / "live"
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=tmp_path / "rec.log")
    pub_log = tmp_path / "pub.log"
    pub = start_publisher(env, pub_log, count=100_000, rate=50)
    try:
        wait_for(lambda: log_has(pub_log, "published 40\n"), 120, "40 messages published")
        wait_for(lambda: (bag / "live.mcap").stat().st_size > 2000, 30, "chunks on disk")
        before = (bag / "live.mcap").read_bytes()
        names = sorted(p.name for p in bag.iterdir())
        out = _nac_bag("reindex", str(bag))
        line = _one_line(out, 2)
        assert f"still being recorded by PID {rec.pid} (" in line and "recorder_node" in line, line
        assert "nothing was changed" in line, line
        assert sorted(p.name for p in bag.iterdir()) == names
        assert (bag / "live.mcap").read_bytes()[:len(before)] == before  # only grown, by the recorder
        with pytest.raises(BagError) as err:  # what nac-train reads: no advice to repair a live bag
            read_bags(bag, obs="state")
        assert f"still being recorded by PID {rec.pid}" in str(err.value) and "reindex" not in str(err.value)
        pub.send_signal(signal.SIGINT)
        pub.wait(30)
        sent = published(pub_log)
    finally:
        stop(pub, signal.SIGINT)
        assert stop(rec, signal.SIGINT) == 0, (tmp_path / "rec.log").read_text()
    steps = recorded_steps(bag)  # closed by the recorder: every message there, the repair never touched it
    assert steps == list(range(len(steps))) and len(steps) >= 40 and len(steps) <= sent
    assert _one_line(_nac_bag("reindex", str(bag)), 0).startswith(f"{bag}: nothing to repair")


def test_a_file_held_open_for_writing_by_another_program_is_refused(tmp_path, good):
    bag = _bag_of(tmp_path, "held", _crashed((good / "good.mcap").read_bytes()))
    holder = subprocess.Popen([sys.executable, "-c", FOREIGN_WRITER, str(bag / "held.mcap")], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "holding"
        before = _files(bag)
        line = _one_line(_nac_bag("reindex", str(bag)), 2)
        assert f"still being recorded by PID {holder.pid} (" in line and "FOREIGN" not in line, line
        assert _files(bag) == before
    finally:
        holder.kill()
        holder.wait()
    _one_line(_nac_bag("reindex", str(bag)), 0)  # once it is gone, the bag is repaired
    assert recorded_steps(bag) == list(range(STEPS))


# ------------------------------------------------------------------------------------------------
# item 7, repair side: a decompression bomb is damage, dropped, in bounded memory


def _zstd_bomb(size: int) -> bytes:
    """``size`` zero bytes as one zstd frame (~32 KB per GiB)."""
    c = zstd.ZstdCompressor(level=1)
    zeros = bytes(16 << 20)
    return b"".join([c.compress(zeros) for _ in range(size // len(zeros))] + [c.flush()])


def _chunk_record(declared: int, payload: bytes) -> bytes:
    body = (b"\0" * 16 + declared.to_bytes(8, "little") + b"\0\0\0\0" + (4).to_bytes(4, "little") + b"zstd"
            + len(payload).to_bytes(8, "little") + payload)
    return b"\x06" + len(body).to_bytes(8, "little") + body


def test_a_decompression_bomb_is_dropped_in_bounded_memory(tmp_path, good):
    """A 64 KB zstd chunk that expands to 2 GiB, declared as such (refused by its declared size) or
    declared as 1 MiB (decompression stops at the declared size): each is one dropped region, the
    chunks after it are kept, and nac-bag's peak memory stays within 4x the bag's size (plus 16 MiB of
    slack for allocator and import noise between two runs) of its peak on a small valid bag."""
    data = _crashed((good / "good.mcap").read_bytes())
    chunks = _chunks(data)
    bomb = _zstd_bomb(2 << 30)
    assert len(bomb) < 80_000
    baseline_bag = _bag_of(tmp_path, "small", data)
    rc, out, baseline = run_measured(NAC_BAG + ["reindex", str(baseline_bag)], timeout=120)
    assert rc == 0, out
    for declared in (2 << 30, 1 << 20):
        start, end = chunks[2]
        hostile = data[:start] + _chunk_record(declared, bomb) + data[end:]
        bag = _bag_of(tmp_path, f"bomb{declared}", hostile)
        rc, out, peak = run_measured(NAC_BAG + ["reindex", str(bag)], timeout=120)
        assert rc == 0 and "Traceback" not in out and len(out.strip().splitlines()) == 1, out
        assert f"at offset {start}" in out and ("more than" in out), out
        _steps_lost(bag, {2})
        assert peak - baseline <= 4 * len(hostile) + (16 << 20), (peak, baseline, len(hostile))


# ------------------------------------------------------------------------------------------------
# item 3 (recording side): a disk filled by another process


FILLER = r"""
import os, sys, time
storage, fill, stopped = sys.argv[1:4]
deadline = time.monotonic() + 60
while not (os.path.exists(storage) and os.path.getsize(storage) > 400_000) and time.monotonic() < deadline:
    time.sleep(0.05)  # until the recording is under way
fd, block, taken = os.open(fill, os.O_WRONLY | os.O_CREAT), 1 << 16, 0
while not os.path.exists(stopped) and time.monotonic() < deadline:  # fill the disk, keep taking what frees up
    try:
        taken += os.write(fd, bytes(block))
    except OSError:  # full: from now on, a page at a time, without pause (the recorder stops within a second)
        block = 4096
print("filler took", taken, flush=True)
"""


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_disk_filled_by_another_process_leaves_a_bag_readable_as_it_is(tmp_path, storage):
    env = ros_env()
    out = tmp_path / "out"
    out.mkdir()
    rec_log, pub_log = tmp_path / "rec.log", tmp_path / "pub.log"
    suffix = "mcap" if storage == "mcap" else "db3"
    script = (f"({sys.executable} -m nac_ros.nodes.recorder_node --ros-args -p output:=$FS/bag -p storage:={storage} "
              f"> {rec_log} 2>&1; echo $? > {out}/rc) & "
              f"{sys.executable} -c '{FILLER}' $FS/bag/bag.{suffix} $FS/fill {out}/rc; wait; cp -a $FS/bag {out}/bag")
    pub = start_publisher(env, pub_log, count=3000, size=20_000, rate=100)  # 2 MB/s once matched
    try:
        done = _in_small_fs(tmp_path, "24m", script, env=env)
    finally:
        stop(pub, signal.SIGINT)
    log = rec_log.read_text()
    assert done.returncode == 0 and (out / "rc").read_text().strip() == "1", done.stdout + done.stderr + log
    lines = [ln for ln in log.splitlines() if "stopped recording" in ln]
    assert len(lines) == 1 and "Traceback" not in log and "disk is full" in lines[0], log
    bag = out / "bag"
    assert (bag / "metadata.yaml").exists(), sorted(p.name for p in bag.iterdir())
    steps = recorded_steps(bag)  # as it is: no repair
    assert steps == list(range(len(steps))) and len(steps) > 5, steps[:10]
    assert f"with the {len(steps)} messages" in lines[0], (lines[0], len(steps))
    assert not (bag / crashsafe.METADATA_RESERVE_NAME).exists()
