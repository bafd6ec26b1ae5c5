"""Replay benchmark: insert rate, sampling rate (batch 32, 4 stacked 84×84 frames), memory per transition.

Side by side with a naive buffer that stores every transition's stacked obs and next_obs (the layout
frame-sharing avoids), so the memory and speed ratios come from the same run.

    python bench/bench_replay.py                 # 100k transitions (about 0.7 GB)
    python bench/bench_replay.py --transitions 20000 --seconds 1
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from nac_ros.learning.replay import ReplayBuffer

FRAME = (84, 84)
K = 4


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def rate(fn, seconds: float) -> float:
    """Calls per second of fn over about `seconds` (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


class NaiveStackedReplay:
    """Stores (k, 84, 84) obs and next_obs per transition: 2k frames each (the layout we avoid)."""

    def __init__(self, capacity: int):
        self.obs = np.zeros((capacity, K, *FRAME), np.uint8)
        self.next_obs = np.zeros((capacity, K, *FRAME), np.uint8)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.size = 0

    def sample(self, batch_size: int, rng: np.random.Generator):
        i = rng.integers(0, self.size, size=batch_size)
        return (torch.from_numpy(self.obs[i]), torch.from_numpy(self.action[i]),
                torch.from_numpy(self.reward[i]), torch.from_numpy(self.next_obs[i]),
                torch.from_numpy(self.done[i]))

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.obs, self.next_obs, self.action, self.reward, self.done))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=100_000)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seconds", type=float, default=1.0, help="time per sampling measurement")
    p.add_argument("--naive-transitions", type=int, default=10_000,
                   help="size of the naive stacked-copies buffer for the side-by-side sampling rate")
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats per sampling figure (median)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    pool = rng.integers(0, 256, size=(256, *FRAME), dtype=np.uint8)  # frames to insert (reused)
    episodes = args.transitions // args.episode_length
    n = episodes * args.episode_length
    capacity = n + episodes  # one extra slot per episode for its reset observation
    print(f"torch threads: {torch.get_num_threads()}, numpy {np.__version__}, torch {torch.__version__}")
    print(f"{n} transitions in {episodes} episodes of {args.episode_length}, frames {FRAME} uint8, "
          f"frame_stack {K}, capacity {capacity} slots")

    buf, naive = _memory_and_insert(args, pool, episodes, n, capacity)
    _sampling(args, buf, naive, pool, rng)


def _memory_and_insert(args, pool: np.ndarray, episodes: int, n: int, capacity: int):
    """Fill the buffer (insert rate, bytes and RSS per transition) beside a naive stacked-copies one."""
    rss0 = rss_bytes()
    buf = ReplayBuffer(capacity, FRAME, np.uint8, frame_stack=K)
    t0 = time.perf_counter()
    for e in range(episodes):
        buf.start_episode(pool[e % 256])
        for t in range(args.episode_length):
            buf.add(t % 9, 0.1, pool[(e + t + 1) % 256], terminated=t == args.episode_length - 1,
                    truncated=False)
    insert_s = time.perf_counter() - t0
    rss_per = (rss_bytes() - rss0) / len(buf)
    assert len(buf) == n, (len(buf), n)

    print("\n== memory")
    print(f"array bytes / transition: {buf.nbytes / len(buf):.1f}  (one frame = {84 * 84} bytes; "
          f"per slot {buf.nbytes / buf.capacity:.1f})")
    print(f"process RSS growth / transition: {rss_per:.1f}")
    print(f"projected for 1M transitions (episodes of {args.episode_length}): "
          f"{buf.nbytes / len(buf) * 1e6 / 1e9:.3f} GB arrays")
    naive = NaiveStackedReplay(max(1, min(args.naive_transitions, n)))
    naive_per = naive.nbytes / naive.obs.shape[0]
    print(f"naive stacked obs+next_obs bytes / transition: {naive_per:.1f}  "
          f"-> ours uses {buf.nbytes / len(buf) / naive_per:.3f}x")

    print("\n== insert")
    print(f"add(): {n / insert_s:,.0f} transitions/s")
    small = ReplayBuffer(20 * (args.episode_length + 1), FRAME, np.uint8, frame_stack=K)
    ep_obs = pool[np.arange(args.episode_length + 1) % 256]
    ep_act = np.arange(args.episode_length) % 9
    ep_rew = np.zeros(args.episode_length)
    eps = rate(lambda: small.add_episode(ep_obs, ep_act, ep_rew, True, False), args.seconds)
    print(f"add_episode(): {eps * args.episode_length:,.0f} transitions/s")
    return buf, naive


def _sampling(args, buf: ReplayBuffer, naive: NaiveStackedReplay, pool: np.ndarray, rng: np.random.Generator) -> None:
    """Batches per second of each sampling kind, ours against the naive buffer, interleaved."""
    print(f"\n== sampling, batch {args.batch_size} (median of {args.repeats} interleaved runs)")
    bs = args.batch_size
    for i in range(naive.obs.shape[0]):  # real data: untouched zero pages would all share one page
        naive.obs[i] = pool[(i + np.arange(K)) % 256]
        naive.next_obs[i] = pool[(i + 1 + np.arange(K)) % 256]
    naive.size = naive.obs.shape[0]
    # Interleaved repeats, median reported: this VM's memory timings drift between runs.
    runs = {"n1": [], "n10": [], "seq": [], "naive": []}
    for _ in range(args.repeats):
        runs["n1"].append(rate(lambda: buf.sample(bs, rng, n_step=1), args.seconds))
        runs["n10"].append(rate(lambda: buf.sample(bs, rng, n_step=10), args.seconds))
        runs["seq"].append(rate(lambda: buf.sample_sequences(bs, 10, rng), args.seconds))
        runs["naive"].append(rate(lambda: naive.sample(bs, rng), args.seconds))
    r1, r10, rseq, rnaive = (float(np.median(runs[k])) for k in ("n1", "n10", "seq", "naive"))
    print(f"sample(n_step=1):           {r1:9,.0f} batches/s  ({r1 * bs:,.0f} transitions/s)")
    print(f"sample(n_step=10):          {r10:9,.0f} batches/s")
    seq_shape = tuple(buf.sample_sequences(bs, 10, rng).obs.shape)
    print(f"sample_sequences(L=10):     {rseq:9,.0f} batches/s  (obs {seq_shape})")
    paired = np.array(runs["n1"]) / np.array(runs["naive"])  # per round: same machine load
    print(f"naive stacked sample:       {rnaive:9,.0f} batches/s  -> ours n_step=1 at {np.median(paired):.2f}x "
          f"[{paired.min():.2f}, {paired.max():.2f}] (8x less memory)")


if __name__ == "__main__":
    main()
