"""Bag ingest: transitions/s from a rosbag2 file into the replay buffer, and peak memory, side by side
with a bare ``rosbags`` read (open + deserialize every message but /clock) of the same bag.

``speed vs bare`` is the bare read's seconds over the ingest's (1.0 = as fast; target >= 0.7);
``RSS growth`` is the peak RSS of the measured process minus its RSS when the clock started;
``frame copies`` is that growth over the replay buffer's bytes, nearly all frames (pixels; target <= 1.2:
each frame decoded once into the array the buffer adopts).

The 100k-transition bag is built from the bundled one (bags/demo_mixed) by repeating its episodes
with shifted stamps and episode numbers, so it has the real schema and image content.
Run: nice .venv/bin/python bench/bench_ingest.py [--transitions 100000] [--rounds 3]
(rounds interleave bare / pixels / state so machine load hits all three alike; each figure is the
median over the rounds, ``speed vs bare`` the median of the per-round ratios with their range.)
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "bags" / "demo_mixed"


def build_bag(dst: Path, transitions: int) -> int:
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([SOURCE], default_typestore=ts) as reader:
        msgs = [(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
        conns_src = {c.topic: c for c in reader.connections}
    steps = [json.loads(m.data) for topic, _, _, m in msgs if topic == "/episode/step"]
    per_copy, n_episodes = len(steps), max(s["episode"] for s in steps) + 1
    span = max(t for _, _, t, _ in msgs) + 200_000_000
    copies = -(-transitions // per_copy)
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {topic: writer.add_connection(topic, c.msgtype, typestore=ts,
                                              offered_qos_profiles=c.ext.offered_qos_profiles)
                 for topic, c in conns_src.items()}
        for k in range(copies):
            off = k * span
            for topic, msgtype, t, m in msgs:
                if topic == "/track/description" and k:
                    continue
                if hasattr(m, "header"):
                    ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec + off
                    m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                    data = ts.serialize_cdr(m, msgtype)
                    ns -= off
                    m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                elif topic == "/episode/step":
                    r = json.loads(m.data)
                    r["episode"] += k * n_episodes
                    r["obs_stamp_ns"] += off
                    r["next_obs_stamp_ns"] += off
                    data = ts.serialize_cdr(type(m)(data=json.dumps(r)), msgtype)
                else:
                    data = ts.serialize_cdr(m, msgtype)
                writer.write(conns[topic], t + off, data)
    return copies * per_copy


def worker(mode: str, bag: Path) -> None:
    """One measurement in a fresh process, so peak RSS is its own; imports happen before the clock
    starts (torch alone takes ~2 s to import). Prints JSON."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags.reader import read_bags
    from nac_ros.learning.replay import ReplayBuffer

    rss0_mb = int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize() / 2**20
    obs_mb = 0.0
    t0 = time.perf_counter()
    if mode == "bare":
        n = 0
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            conns = [c for c in reader.connections if c.topic != "/clock"]
            for c, _, raw in reader.messages(connections=conns):
                reader.deserialize(raw, c.msgtype)
                n += 1
        transitions = None
    else:
        data = read_bags([bag], obs=mode)
        buf = ReplayBuffer.from_episodes(data.episodes, data.obs_shape, data.obs_dtype, 4 if mode == "pixels" else 1,
                                         release=True)
        n, transitions, obs_mb = len(buf), data.transitions, buf.nbytes / 2**20
    seconds = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"mode": mode, "seconds": seconds, "items": n, "transitions": transitions, "peak_mb": peak_mb,
                      "growth_mb": peak_mb - rss0_mb, "obs_mb": obs_mb}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--worker", nargs=2, metavar=("MODE", "BAG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker[0], Path(args.worker[1]))
        return
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "big"
        t = time.perf_counter()
        n = build_bag(bag, args.transitions)
        size = sum(f.stat().st_size for f in bag.rglob("*") if f.is_file())
        print(f"built a {n}-transition bag ({size / 1e6:.0f} MB, zstd MCAP) in {time.perf_counter() - t:.0f} s")
        rounds: list[dict] = []
        for _ in range(max(args.rounds, 1)):
            rounds.append({})
            for mode in ("bare", "pixels", "state"):
                out = subprocess.run([sys.executable, __file__, "--worker", mode, str(bag)], capture_output=True,
                                     text=True, check=True)
                rounds[-1][mode] = json.loads(out.stdout.strip().splitlines()[-1])
    res = {mode: {k: statistics.median(r[mode][k] for r in rounds) if isinstance(v, float) else v
                  for k, v in rounds[0][mode].items()} for mode in rounds[0]}
    ratios = {mode: [r["bare"]["seconds"] / r[mode]["seconds"] for r in rounds] for mode in ("pixels", "state")}
    bare = res["bare"]
    print(f"\n{'':24s}{'seconds':>8s}{'transitions/s':>15s}{'speed vs bare':>15s}{'peak RSS MB':>13s}"
          f"{'RSS growth MB':>15s}{'buffer MB':>11s}{'frame copies':>14s}")
    print(f"{'bare rosbags read':24s}{bare['seconds']:8.1f}{n / bare['seconds']:15.0f}{1.0:15.2f}"
          f"{bare['peak_mb']:13.0f}{bare['growth_mb']:15.0f}{'':25s}   ({bare['items']} messages deserialized)")
    for mode in ("pixels", "state"):
        r = res[mode]
        copies = f"{r['growth_mb'] / r['obs_mb']:14.2f}" if mode == "pixels" else f"{'-':>14s}"
        print(f"{'ingest --obs ' + mode:24s}{r['seconds']:8.1f}{r['transitions'] / r['seconds']:15.0f}"
              f"{statistics.median(ratios[mode]):15.2f}{r['peak_mb']:13.0f}{r['growth_mb']:15.0f}{r['obs_mb']:11.0f}"
              f"{copies}"
              + (f"   speed {min(ratios[mode]):.2f}-{max(ratios[mode]):.2f} over {len(rounds)} rounds"
                 if len(rounds) > 1 else ""))


if __name__ == "__main__":
    main()
