"""recorder_node survives crashes: SIGKILL at several moments, a full disk (a real small tmpfs in a user
namespace, and the file-size limit RLIMIT_FSIZE), two recorders on one path, a read-only folder, a file as
parent; MCAP chunk CRCs refuse flipped bytes. Real recorder_node processes, a real publisher process,
real files; nac-bag reindex as a user runs it."""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import crashsafe, repair
from nac_ros.bags.reader import BagError, read_bags
from nac_ros.bags.writer import DemoBagWriter
from rosgraph import ROOT, log_has, ros_env, start_node, stop, wait_for

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
RATE_HZ = 50  # messages per second the publisher sends
NAC_BAG = [sys.executable, "-m", "nac_ros.cli.bag"]

# A real publisher: numbered episode/step strings (padded to --size bytes) at --rate Hz, reliable, after the
# recorder subscribed; prints "published N" after each one.
PUBLISHER = r"""
import argparse, json, time
import rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
ap = argparse.ArgumentParser(); ap.add_argument("--count", type=int); ap.add_argument("--rate", type=float)
ap.add_argument("--size", type=int, default=0); args = ap.parse_args()
rclpy.init(); node = rclpy.create_node("crash_publisher")
pub = node.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
deadline = time.monotonic() + 60
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.05)  # polling a condition with a deadline: the recorder's subscription
print("matched", flush=True)
start = time.monotonic()
for i in range(args.count):
    pub.publish(String(data=json.dumps({"step": i, "pad": "x" * args.size})))
    print("published", i + 1, flush=True)
    time.sleep(max(0.0, start + (i + 1) / args.rate - time.monotonic()))  # pacing: the stream's rate
"""


def start_publisher(env, log: Path, count: int, size: int = 0, rate: float = RATE_HZ) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", PUBLISHER, "--count", str(count), "--rate", str(rate),
                             "--size", str(size)], env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            cwd=ROOT)


def published(log: Path) -> int:
    lines = [ln for ln in log.read_text().splitlines() if ln.startswith("published ")]
    return int(lines[-1].split()[1]) if lines else 0


def recorded_steps(bag: Path) -> list[int]:
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == "/episode/step"]
        return [json.loads(reader.deserialize(raw, c.msgtype).data)["step"] for c, _, raw in reader.messages(conns)]


def reindex_cli(bag: Path) -> subprocess.CompletedProcess:
    return subprocess.run(NAC_BAG + ["reindex", str(bag)], capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("kill_after", [0, 37, 160])
def test_sigkill_loses_at_most_the_last_second(tmp_path, storage, kill_after):
    env = ros_env()
    bag = tmp_path / "bag"
    rec = start_node("recorder_node", f"output:={bag}", f"storage:={storage}", env=env, log=tmp_path / "rec.log")
    pub_log = tmp_path / "pub.log"
    pub = start_publisher(env, pub_log, count=400)
    try:
        wait_for(lambda: log_has(pub_log, f"published {kill_after}\n") or (kill_after == 0 and log_has(pub_log, "matched")),
                 120, f"{kill_after} messages published")
        sent = published(pub_log)
        rec.send_signal(signal.SIGKILL)
        rec.wait(30)
    finally:
        stop(pub, signal.SIGINT)
    assert not (bag / "metadata.yaml").exists()  # the bag was not closed ...
    with pytest.raises(BagError, match="never closed.*nac-bag reindex"):  # ... and the reader says what to do
        read_bags(bag, obs="state")
    fixed = reindex_cli(bag)
    assert fixed.returncode == 0 and len(fixed.stdout.strip().splitlines()) == 1, fixed.stdout + fixed.stderr
    steps = recorded_steps(bag)  # rosbags reads the repaired bag
    assert steps == list(range(len(steps)))  # a prefix of the stream, in order
    assert sent - len(steps) <= RATE_HZ * 1.0, f"lost {sent - len(steps)} of {sent} messages (more than 1 s)"
    assert reindex_cli(bag).stdout.startswith(f"{bag}: nothing to repair")


def test_sigkill_while_closing_or_after_leaves_a_repairable_bag(tmp_path):
    """A cut at every record boundary and mid-record of a closed MCAP file repairs to a prefix of its
    messages (the moments a SIGKILL can leave: mid-chunk, mid-index, mid-summary, before metadata.yaml)."""
    closed = tmp_path / "closed"
    String = TYPESTORE.types["std_msgs/msg/String"]
    writer = crashsafe.CrashSafeWriter(closed, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conn = writer.add_connection("/episode/step", "std_msgs/msg/String", typestore=TYPESTORE)
    for i in range(300):
        writer.write(conn, i * 1000, TYPESTORE.serialize_cdr(String(data=json.dumps({"step": i})), String.__msgtype__))
        if i % 40 == 39:
            writer.flush()  # several chunks
    writer.close()
    data = (closed / "closed.mcap").read_bytes()
    rng = random.Random(0)
    cuts = sorted({len(data), len(data) - 1, len(data) - 37, 17, *rng.sample(range(20, len(data)), 25)})
    for cut in cuts:
        bag = tmp_path / f"cut{cut}"
        bag.mkdir()
        (bag / f"{bag.name}.mcap").write_bytes(data[:cut])
        repair.reindex(bag)
        steps = recorded_steps(bag)
        assert steps == list(range(len(steps)))
        if cut == len(data):
            assert len(steps) == 300


def _wait_exit(proc: subprocess.Popen, timeout: float) -> int:
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the recorder did not stop on the full disk")


def _assert_full_disk_stop(log: str, bag: Path, sent: int) -> None:
    lines = [ln for ln in log.splitlines() if "stopped recording" in ln]
    assert len(lines) == 1 and "Traceback" not in log, log
    assert "readable" in lines[0] and str(bag.name) in lines[0], lines[0]
    steps = recorded_steps(bag)  # closed by the recorder itself: no reindex needed
    assert (bag / "metadata.yaml").exists()
    assert steps == list(range(len(steps))) and len(steps) > 20
    assert f"with the {len(steps)} messages" in lines[0]
    assert len(steps) <= sent


def test_full_filesystem_stops_cleanly_and_the_bag_stays_readable(tmp_path):
    """A real full disk: a 6 MiB tmpfs mounted in a user + mount namespace (no root needed); the
    recorder runs inside it, the publisher outside; the bag is copied out before the namespace goes."""
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"user namespaces unavailable: {probe.stderr.decode().strip()}")
    env = ros_env()
    mnt, out = tmp_path / "small", tmp_path / "out"
    mnt.mkdir()
    out.mkdir()
    rec_log, pub_log = tmp_path / "rec.log", tmp_path / "pub.log"
    inner = (f"mount -t tmpfs -o size=6m tmpfs {mnt} && {sys.executable} -m nac_ros.nodes.recorder_node "
             f"--ros-args -p output:={mnt}/bag; rc=$?; cp -a {mnt}/bag {out}/bag; exit $rc")
    rec = subprocess.Popen(["unshare", "-rm", "sh", "-c", inner], env=env, cwd=ROOT, stdout=open(rec_log, "wb"),
                           stderr=subprocess.STDOUT)
    pub = start_publisher(env, pub_log, count=2000, size=20_000, rate=100)  # 2 MB/s
    try:
        assert _wait_exit(rec, 120) == 1, rec_log.read_text()
    finally:
        stop(pub, signal.SIGINT)
    _assert_full_disk_stop(rec_log.read_text(), out / "bag", published(pub_log))
    assert "disk is full" in rec_log.read_text()


def test_file_size_limit_stops_cleanly_and_the_bag_stays_readable(tmp_path):
    """RLIMIT_FSIZE (prlimit) on the recorder: the same clean stop as a full disk."""
    env = ros_env()
    bag = tmp_path / "bag"
    rec_log, pub_log = tmp_path / "rec.log", tmp_path / "pub.log"
    rec = subprocess.Popen(["prlimit", f"--fsize={5 << 20}", sys.executable, "-m", "nac_ros.nodes.recorder_node",
                            "--ros-args", "-p", f"output:={bag}"], env=env, cwd=ROOT, stdout=open(rec_log, "wb"),
                           stderr=subprocess.STDOUT)
    pub = start_publisher(env, pub_log, count=2000, size=20_000, rate=100)
    try:
        assert _wait_exit(rec, 120) == 1, rec_log.read_text()
    finally:
        stop(pub, signal.SIGINT)
    _assert_full_disk_stop(rec_log.read_text(), bag, published(pub_log))
    assert "RLIMIT_FSIZE" in rec_log.read_text()


def _one_clear_line(rec: subprocess.Popen, log: Path, *expected: str) -> str:
    assert rec.wait(60) == 2, log.read_text()
    text = log.read_text()
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in text, text
    for e in expected:
        assert e in errors[0], errors[0]
    return errors[0]


def test_two_recorders_on_one_path_one_records_the_other_says_so(tmp_path):
    env = ros_env()
    bag = tmp_path / "bag"
    for attempt in range(3):  # started together, so either may win the race for the folder
        out = tmp_path / f"try{attempt}"
        out.mkdir()
        target = out / "bag"
        recs = [start_node("recorder_node", f"output:={target}", env=env, log=out / f"rec{k}.log") for k in range(2)]
        wait_for(lambda: any(r.poll() is not None for r in recs), 60, "one recorder to refuse")
        loser = next(k for k, r in enumerate(recs) if r.poll() is not None)
        winner = 1 - loser
        _one_clear_line(recs[loser], out / f"rec{loser}.log", "already exists", str(target))
        wait_for(lambda: log_has(out / f"rec{winner}.log", "recording ["), 60, "the other one to record")
        assert stop(recs[winner], signal.SIGINT) == 0
        assert (target / "metadata.yaml").exists()
    assert not bag.exists()


def test_read_only_folder_and_file_as_parent_are_one_line_each(tmp_path):
    env = ros_env()
    ro = tmp_path / "ro"
    ro.mkdir()
    # A read-only folder that stays read-only for root too: a read-only bind mount in a user + mount
    # namespace (or, without namespaces, chmod, which binds non-root users only).
    if subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0:
        inner = (f"mount --bind {ro} {ro} && mount -o remount,bind,ro {ro} && exec {sys.executable} -m "
                 f"nac_ros.nodes.recorder_node --ros-args -p output:={ro}/bag")
        rec = subprocess.Popen(["unshare", "-rm", "sh", "-c", inner], env=env, cwd=ROOT,
                               stdout=open(tmp_path / "ro.log", "wb"), stderr=subprocess.STDOUT)
    elif os.geteuid() != 0:
        ro.chmod(0o555)
        rec = start_node("recorder_node", f"output:={ro}/bag", env=env, log=tmp_path / "ro.log")
    else:
        pytest.skip("root without user namespaces: no read-only folder to test with")
    try:
        _one_clear_line(rec, tmp_path / "ro.log", "not writable", str(ro))
    finally:
        ro.chmod(0o755)
    assert not (ro / "bag").exists()
    parent = tmp_path / "plain.txt"
    parent.write_text("a file")
    rec = start_node("recorder_node", f"output:={parent}/sub/bag", env=env, log=tmp_path / "file.log")
    _one_clear_line(rec, tmp_path / "file.log", "is a file", str(parent))


def _demo_bag(path: Path, compress: bool) -> None:
    from sim.env import TrackEnv
    env = TrackEnv(obs_mode="pixels")
    env.reset(seed=0)
    with DemoBagWriter(path, compress=compress) as bag:
        bag.write_track(env.description())
        t = 0
        bag.write_observation(env, t)
        for step in range(40):
            _, reward, term, trunc, info = env.step(4)
            record = {"episode": 0, "step": step, "obs_stamp_ns": t, "next_obs_stamp_ns": t + 200_000_000,
                      "action": 4, "linear_x": info["speed_setpoint"], "angular_z": 0.0, "reward": float(reward),
                      "terminated": bool(term), "truncated": bool(trunc)}
            bag.write_command(4, info["speed_setpoint"], 0.0, t)
            t += 200_000_000
            bag.write_step(record, t)
            bag.write_observation(env, t)
            if term or trunc:
                break
    env.close()


@pytest.mark.parametrize("compress", [False, True])
def test_flipped_bytes_in_chunks_are_refused_in_one_line(tmp_path, compress):
    good = tmp_path / "good"
    _demo_bag(good, compress)
    mcap = good / "good.mcap"
    data = mcap.read_bytes()
    good_transitions = read_bags(good).transitions
    assert good_transitions > 0
    good_contents = _chunk_contents(data)
    # chunk payloads (between each Chunk record's header and its end) of the chunks that hold camera images,
    # which the reader must read: a chunk of only topics it does not read is never opened, so a flip there
    # (seen in a loaded pass: a chunk holding just the last /odom) harms nothing and goes unseen
    spans = [(pos + 60, end) for (pos, end), topics in zip(_chunk_records(data), _chunk_topics(good_contents))
             if "/camera/image_raw" in topics]
    assert spans
    rng = random.Random(1)
    refused = 0
    for trial in range(12):
        start, end = spans[trial % len(spans)]
        at = rng.randrange(start, end)
        bag = tmp_path / f"flip{trial}"
        bag.mkdir()
        shutil.copy(good / "metadata.yaml", bag / "metadata.yaml")
        flipped = data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1:]
        (bag / "good.mcap").write_bytes(flipped)
        if compress and _chunk_contents(flipped) == good_contents:
            # zstd ignores some bits (a bitstream's padding): this flip altered no data, so the bag reads
            # as the good one does (seen once in a loaded pass; the bag's bytes, and so the flips, vary)
            assert read_bags(bag).transitions == good_transitions
            continue
        with pytest.raises(BagError) as err:
            read_bags(bag)
        refused += 1
        message = str(err.value)
        assert "\n" not in message and message.startswith(str(bag)), message
        if not compress:  # zstd itself may notice first; an uncompressed chunk has only its CRC
            assert "CRC" in message, message
    assert refused >= 10, refused  # flips that alter nothing are rare: the check above is not vacuous


def _mcap_records(buf: bytes, pos: int, end: int):
    """(opcode, start, end) of each MCAP record in buf[pos:end]: opcode (1 byte), length (8), body."""
    while pos < end:
        op, length = buf[pos], int.from_bytes(buf[pos + 1:pos + 9], "little")
        yield op, pos, pos + 9 + length
        pos += 9 + length


def _chunk_records(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each MCAP Chunk record (opcode 0x06) of a file: after its 8-byte magic, before the
    closing one."""
    return [(start, end) for op, start, end in _mcap_records(data, 8, len(data) - 8) if op == 0x06]


def _chunk_topics(contents: list[bytes]) -> list[set[str]]:
    """The topics of each decompressed chunk's messages (a Channel record, opcode 0x04, comes before
    its channel's first Message, 0x05)."""
    channels, topics = {}, []
    for records in contents:
        seen = set()
        for op, start, end in _mcap_records(records, 0, len(records)):
            body = records[start + 9:end]
            channel = int.from_bytes(body[:2], "little")
            if op == 0x04:  # id (u16), schema id (u16), topic (u32 length + bytes), ...
                channels[channel] = body[8:8 + int.from_bytes(body[4:8], "little")].decode()
            elif op == 0x05:  # channel id (u16), sequence, times, data
                seen.add(channels[channel])
        topics.append(seen)
    return topics


def _chunk_contents(data: bytes) -> list[bytes | None]:
    """Each MCAP Chunk's records as decompressed by rosbags (None where decompression fails)."""
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

    contents = []
    for pos, _ in _chunk_records(data):
        # body: start, end, uncompressed size, CRC, compression (string), records (u64 + bytes)
        body = pos + 9
        size = int.from_bytes(data[body + 16:body + 24], "little")
        n = int.from_bytes(data[body + 28:body + 32], "little")
        compression = data[body + 32:body + 32 + n].decode(errors="replace")
        records_at = body + 32 + n
        records_len = int.from_bytes(data[records_at:records_at + 8], "little")
        try:
            contents.append(DECOMPRESSORS[compression](data[records_at + 8:records_at + 8 + records_len], size))
        except Exception:  # noqa: BLE001 - any failure: the content is not the good one
            contents.append(None)
    return contents
