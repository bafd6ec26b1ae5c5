"""Hostile bags (issue 24, items 7, 9 and the reader side of 4): a decompression bomb, chunks that
expand past what they declare, metadata that claims 10^15 images, Twist values far outside their
semantics. Each is refused in one line naming the bag (or read, for the Twist), quickly, and
nac-train's peak memory stays within 4x the bag's size of its own start-up cost.

The bombs are crafted in place in a bag our writer recorded: a chunk's zstd data is replaced by a
frame of RLE blocks (4 bytes per 128 KiB of output) padded with a skippable frame to the chunk's own
length, so every offset in the file stays valid and only the sizes (and a CRC set to 0: none) change.
"""
import json
import shutil
import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.typesys import Stores, get_typestore

from bag_edit import rewrite_json
from nac_ros.bags import limits
from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.reader import BagError, read_bags
from rosgraph import ROOT, run_measured

TS = get_typestore(Stores.ROS2_JAZZY)
BUNDLED = ROOT / "bags" / "demo_mixed"
RLE_BLOCK = 128 * 1024  # what one 4-byte zstd RLE block expands to
# nac-train on a hostile bag may use this much more than on a missing path (its start-up: Python,
# numpy, torch: ~280 MB) beyond 4x the bag's size: what the reader builds before it meets the bad chunk
# (rosbags' type store, the chunks read before it, their frames). Measured: +1 to +4 MiB when the
# refusal comes from the index, +25 MiB for the chunk found out while decompressing: it is the 26th of
# 27, and the 25 good ones before it give 27 MB of 84x84 frames (frames compress 17:1 in the bag), the
# reader's real output; the 2 GiB the bombs expand to would be 30x the slack.
SLACK_BYTES = 64 << 20


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "good"
    record_demonstrations(path, DemoConfig(transitions=150, corrupt=(0.0, 0.3), seed=3, time_limit=60), progress=False)
    return path


def copy_bag(src: Path, dst: Path) -> tuple[Path, Path]:
    """A copy of a bag folder; (folder, its .mcap file)."""
    shutil.copytree(src, dst)
    return dst, next(dst.glob("*.mcap"))


def chunk_index(mcap: Path) -> list:
    """The file's chunk index as rosbags reads it (ChunkInfo), in file order."""
    reader = McapReader(mcap)
    reader.open()
    try:
        return sorted(reader.chunks, key=lambda c: c.chunk_start_offset)
    finally:
        reader.close()


def index_records(data: bytes) -> dict[int, int]:
    """Chunk start offset -> where its chunk index record's body starts (the summary section)."""
    summary_start = struct.unpack_from("<Q", data, len(data) - 37 + 9)[0]
    pos, found = summary_start, {}
    while data[pos] != 0x02:  # up to the footer
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x08:
            found[struct.unpack_from("<Q", data, pos + 9 + 16)[0]] = pos + 9
        pos += 9 + length
    return found


def rle_bomb(length: int, blocks: int | None = None) -> tuple[bytes, int]:
    """A zstd frame of ``length`` bytes (RLE blocks of zeros, then a skippable frame as padding) and
    how many bytes it expands to."""
    room = (length - 6 - 8) // 4
    blocks = room if blocks is None else blocks
    assert 0 < blocks <= room
    frame = bytearray(b"\x28\xb5\x2f\xfd\x00\x38")  # magic; no content size; 128 KiB window
    for i in range(blocks):
        header = (RLE_BLOCK << 3) | (1 << 1) | (i == blocks - 1)  # block size, type RLE, last block
        frame += header.to_bytes(3, "little") + b"\x00"
    pad = length - len(frame) - 8
    frame += struct.pack("<II", 0x184D2A50, pad) + bytes(pad)
    assert len(frame) == length
    return bytes(frame), blocks * RLE_BLOCK


def plant(mcap: Path, chunk, data: bytes, declared: int, times: tuple[int, int] | None = None) -> None:
    """Put ``data`` in place of ``chunk``'s compressed bytes, declaring ``declared`` bytes uncompressed
    in the chunk and in its index (and, with ``times``, another time range in the index)."""
    raw = bytearray(mcap.read_bytes())
    start = chunk.chunk_start_offset
    assert len(data) == chunk.compressed_size and chunk.compression == "zstd"
    body = start + 9 + 40 + len(chunk.compression)
    raw[body:body + len(data)] = data
    struct.pack_into("<Q", raw, start + 9 + 16, declared)  # the chunk record's uncompressed size
    struct.pack_into("<I", raw, start + 9 + 24, 0)  # its CRC: none
    at = index_records(bytes(raw))[start]
    index_end = at + struct.unpack_from("<Q", raw, at - 8)[0]
    struct.pack_into("<Q", raw, index_end - 8, declared)  # the index's uncompressed size
    if times is not None:
        struct.pack_into("<QQ", raw, at, *times)
    mcap.write_bytes(bytes(raw))


def test_the_crafted_bomb_is_a_real_zstd_frame():
    """The crafting itself: the frame decompresses (zstd's own decoder) to exactly what it says."""
    frame, size = rle_bomb(4096, blocks=3)
    assert limits.zstd.decompress(frame) == bytes(size)
    assert limits.decompress_chunk(frame, "zstd", size) == bytes(size)


def nac_train_measured(bag: Path, out: Path, obs: str = "state", timeout: float = 30) -> tuple[int, str, int, float]:
    t0 = time.monotonic()
    rc, output, peak = run_measured([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bag), "--obs", obs,
                                     "--out", str(out), "--no-progress"], timeout=timeout)
    return rc, output, peak, time.monotonic() - t0


@pytest.fixture(scope="module")
def baseline_peak(tmp_path_factory):
    """nac-train's peak RSS refusing a missing bag: its start-up cost, the same on every refusal."""
    tmp = tmp_path_factory.mktemp("baseline")
    rc, output, peak, _ = nac_train_measured(tmp / "no-such-bag", tmp / "out")
    assert rc != 0 and "no such file" in output
    return peak


def assert_refused_in_one_line(rc: int, output: str, bag: Path, *patterns: str) -> None:
    lines = [line for line in output.strip().splitlines() if not line.startswith("pybullet build time")]
    assert rc != 0, output
    assert "Traceback" not in output and len(lines) == 1, output
    assert str(bag) in lines[0], output
    for pattern in patterns:
        assert pattern in lines[0], output


def assert_memory_bounded(peak: int, baseline: int, bag: Path, elapsed: float) -> None:
    size = sum(f.stat().st_size for f in bag.rglob("*") if f.is_file())
    print(f"{bag.name}: peak {peak / 2**20:.0f} MiB, baseline {baseline / 2**20:.0f} MiB, bag {size / 2**20:.2f} MiB, "
          f"{elapsed:.1f} s")
    assert peak - baseline <= 4 * size + SLACK_BYTES, (peak, baseline, size)
    assert elapsed < 30, elapsed


def a_64_kb_chunk(mcap: Path):
    """The bundled bag's chunk of 64 KB compressed (its chunks hold 1 MiB at ~16:1)."""
    return min(chunk_index(mcap), key=lambda c: abs(c.compressed_size - 65536))


def test_a_chunk_declaring_2_gib_is_refused_before_decompressing(tmp_path, baseline_peak):
    """Item 7: a 64 KB zstd chunk whose index declares the 2 GiB it really expands to (today: 4.4 GB
    and a hang) is refused from the index alone, naming the chunk and both sizes."""
    bag, mcap = copy_bag(BUNDLED, tmp_path / "bomb")
    chunk = a_64_kb_chunk(mcap)
    frame, size = rle_bomb(chunk.compressed_size)
    assert chunk.compressed_size == 65536 and size > 2_000_000_000
    plant(mcap, chunk, frame, size)
    rc, output, peak, elapsed = nac_train_measured(bag, tmp_path / "out")
    assert_refused_in_one_line(rc, output, bag, f"chunk at offset {chunk.chunk_start_offset}",
                               f"declares {size} bytes uncompressed from {chunk.compressed_size} compressed")
    assert_memory_bounded(peak, baseline_peak, bag, elapsed)


def test_a_chunk_expanding_past_what_it_declares_stops_at_the_declared_size(tmp_path, baseline_peak):
    """Item 7: a chunk that declares its true 1 MiB but whose data expands to 2 GiB: decompression
    stops one byte past the declared size (rosbags' own would produce all of it, then compare)."""
    bag, mcap = copy_bag(BUNDLED, tmp_path / "liar")
    chunk = a_64_kb_chunk(mcap)
    frame, size = rle_bomb(chunk.compressed_size)
    plant(mcap, chunk, frame, chunk.uncompressed_size)
    rc, output, peak, elapsed = nac_train_measured(bag, tmp_path / "out", obs="pixels")
    assert_refused_in_one_line(rc, output, bag,
                               f"chunk decompresses to more than the {chunk.uncompressed_size} bytes it declares")
    assert_memory_bounded(peak, baseline_peak, bag, elapsed)


def test_overlapping_chunks_may_not_declare_more_than_a_reader_holds_at_once(good_bag, tmp_path, baseline_peak):
    """Item 7: chunks each within the bound but with overlapping time ranges are held together by
    rosbags' reader (a merge over all of them): 100 MiB each, all at once, is refused."""
    bag, mcap = copy_bag(good_bag, tmp_path / "overlap")
    chunks = chunk_index(mcap)
    assert len(chunks) >= 3
    blocks = 100 * 1024 * 1024 // RLE_BLOCK
    for chunk in chunks:
        frame, size = rle_bomb(chunk.compressed_size, blocks)
        plant(mcap, chunk, frame, size, times=(0, 10**12))
    rc, output, peak, elapsed = nac_train_measured(bag, tmp_path / "out")
    assert_refused_in_one_line(rc, output, bag, "overlapping at 0 ns declare",
                               f"bytes uncompressed, more than the {limits.MAX_OPEN_CHUNK_BYTES} a reader may hold")
    assert_memory_bounded(peak, baseline_peak, bag, elapsed)


def test_a_bag_compressed_per_message_is_decompressed_within_bounds(good_bag, tmp_path, baseline_peak):
    """rosbag2's compression_mode "message": rosbags decompressed each message without a bound (a 64 KB
    camera message expanding to 2 GiB); now at most limits.MAX_MESSAGE_BYTES, then refused in one line."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode

    bag = tmp_path / "per-message"
    frame, _ = rle_bomb(65536)
    w = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with AnyReader([good_bag], default_typestore=TS) as reader, w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TS) for c in reader.connections}
        images = 0
        for c, t, raw in reader.messages():
            images += c.topic == "/camera/image_raw"
            if c.topic == "/camera/image_raw" and images == 5:  # written as it is: already "compressed"
                w.compression_mode = CompressionMode.NONE
                w.write(conns[c.id], t, frame)
                w.compression_mode = CompressionMode.MESSAGE
            else:
                w.write(conns[c.id], t, raw)
    rc, output, peak, elapsed = nac_train_measured(bag, tmp_path / "out", obs="pixels")
    assert_refused_in_one_line(rc, output, bag, f"compressed message of 65536 bytes expands to more than "
                                                f"{limits.MAX_MESSAGE_BYTES} bytes")
    print(f"{bag.name}: peak {peak / 2**20:.0f} MiB, baseline {baseline_peak / 2**20:.0f} MiB, {elapsed:.1f} s")
    # the bound itself, twice (zstd's output buffer grows by doubling): measured +126 MiB for 64 MiB
    assert peak - baseline_peak <= 2 * limits.MAX_MESSAGE_BYTES + SLACK_BYTES, (peak, baseline_peak)
    assert elapsed < 30


def claim_counts(bag: Path, topic: str, count: int) -> None:
    """metadata.yaml of ``bag`` rewritten to declare ``count`` messages on ``topic``."""
    meta = bag / "metadata.yaml"
    text = meta.read_text().splitlines()
    i = next(k for k, line in enumerate(text) if line.strip() == f"name: {topic}")
    j = max(k for k in range(i) if "message_count:" in text[k])
    text[j] = text[j].split("message_count:")[0] + f"message_count: {count}"
    meta.write_text("\n".join(text) + "\n")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_metadata_claiming_10_to_the_15_images_is_refused(good_bag, tmp_path, baseline_peak, storage):
    """Item 9: a metadata.yaml that claims 10^15 camera images (today: numpy._ArrayMemoryError,
    6.12 EiB) is refused in one line: no file that size holds that many messages."""
    if storage == "mcap":
        bag, _ = copy_bag(good_bag, tmp_path / "claims")
    else:
        bag = tmp_path / "claims"
        with AnyReader([good_bag], default_typestore=TS) as reader, \
                Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
            conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TS) for c in reader.connections}
            for c, t, raw in reader.messages():
                w.write(conns[c.id], t, raw)
    claim_counts(bag, "/camera/image_raw", 10**15)
    rc, output, peak, elapsed = nac_train_measured(bag, tmp_path / "out", obs="pixels")
    assert_refused_in_one_line(rc, output, bag, "metadata declares", "messages, more than its storage files")
    assert_memory_bounded(peak, baseline_peak, bag, elapsed)


def test_a_track_declaring_20_million_obstacles_is_refused_quickly(good_bag, tmp_path, baseline_peak):
    """Item 8 through nac-train: a small track description declaring 20 million obstacles on a 1e9 m
    straight (nac-train: 5.9 GB and a hang) is refused in one line (sim/track.py bounds it) within
    the memory target."""
    bad = tmp_path / "track"

    def huge(d: dict) -> dict:
        d["config"].update(n_obstacles=20_000_000, straight_length=1e9)
        return d

    rewrite_json(good_bag, bad, "/track/description", huge)
    rc, output, peak, elapsed = nac_train_measured(bad, tmp_path / "out")
    assert_refused_in_one_line(rc, output, bad, "track description cannot be used")
    assert_memory_bounded(peak, baseline_peak, bad, elapsed)


def test_bags_our_writers_make_pass_every_bound(good_bag):
    """The bounds refuse no legitimate bag: the bundled one and one nac-demos wrote read as before."""
    for bag in (BUNDLED, good_bag):
        for chunk in chunk_index(next(bag.glob("*.mcap"))):
            assert limits.chunk_problem(chunk.compression, chunk.uncompressed_size, chunk.compressed_size) is None
        assert read_bags([bag], obs="state").transitions > 100


def rewrite_records(src: Path, dst: Path, change) -> None:
    """``src`` rewritten to ``dst`` with each step record replaced by ``change(record)``."""
    String = TS.types["std_msgs/msg/String"]
    with AnyReader([src], default_typestore=TS) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TS) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic == "/episode/step":
                record = change(json.loads(reader.deserialize(raw, c.msgtype).data))
                raw = TS.serialize_cdr(String(data=json.dumps(record)), c.msgtype)
            w.write(conns[c.id], t, raw)


def test_a_finite_twist_outside_its_semantics_is_clamped_not_the_bag_refused(good_bag, tmp_path):
    """Reader side of item 4: records of another sim with linear_x 5000 or angular_z -1e308 (finite,
    outside the Twist semantics) are clamped by the set-point rule and counted; the bag trains."""
    bad = tmp_path / "fast"

    def change(r):
        if (r["episode"], r["step"]) in ((0, 2), (0, 5)):
            return r | {"linear_x": 5000.0}
        if (r["episode"], r["step"]) == (1, 1):
            return r | {"angular_z": -1e308}
        return r

    rewrite_records(good_bag, bad, change)
    want, got = read_bags([good_bag], obs="state"), read_bags([bad], obs="state")
    assert got.transitions == want.transitions
    assert got.clamped == {"linear_x out of 0..4 m/s": 2, "angular_z out of ±1.2 rad/s": 1}
    assert "clamped 3 Twist values to their semantics" in got.summary()
    for a, b in zip(got.episodes, want.episodes):  # the set-point was clamped to 4 m/s before too
        np.testing.assert_array_equal(a.actions, b.actions)
    assert not want.clamped


def test_a_non_finite_command_is_still_refused(good_bag, tmp_path):
    """A cmd_vel of NaN (a bag without step records: commands are read from their topic) is refused
    naming the message; today it became a NaN set-point in the state vectors."""
    bad = tmp_path / "nan"
    with AnyReader([good_bag], default_typestore=TS) as reader, Writer(bad, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TS)
                 for c in reader.connections if c.topic != "/episode/step"}
        n = 0
        for c, t, raw in reader.messages():
            if c.id not in conns:
                continue
            if c.topic == "/cmd_vel":
                n += 1
                if n == 4:
                    msg = reader.deserialize(raw, c.msgtype)
                    msg.linear.x = float("nan")
                    raw = TS.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)
    with pytest.raises(BagError, match=rf"^{bad}: /cmd_vel message at \d+ ns: linear.x is nan"):
        read_bags([bad], obs="state")
