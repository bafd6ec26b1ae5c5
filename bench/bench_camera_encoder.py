"""Camera encoders side by side: the Nature CNN (``network=cnn``, the paper's) against the CPU-sized one
(``network=cnn_small``), with and without DrQ's random shift (``augment=shift``).

* updates/s: the real update path, a batch of 32 frame stacks sampled from nac_ros.learning.replay, then
  Learner.update with NAC's loss (lr schedule, backward, clip, Adam, target sync), variants interleaved
  for --repeats rounds (medians);
* forward latency of one frame stack, as policy_node pays it: back to back, and after 25 ms asleep
  (the gap between camera frames; the first convolution is slower then on these VMs), p50 / p99.

Targets (issue: camera policies on a CPU budget): cnn_small >= 4x the Nature CNN's updates/s, and its
forward after an idle gap <= 0.5 ms.

    python bench/bench_camera_encoder.py [--threads 1] [--updates 60] [--repeats 3] [--forwards 300]
"""
from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from bench_learner import N_ACTIONS, SIZE, K, filled_replay  # the same random frames

from nac_ros.learning.config import LearnerConfig
from nac_ros.learning.learner import Learner
from nac_ros.learning.replay import ReplayBuffer

VARIANTS = {"cnn": ("cnn", "none"), "cnn + shift": ("cnn", "shift"), "cnn_small": ("cnn_small", "none"),
            "cnn_small + shift": ("cnn_small", "shift")}


def learner_of(network: str, augment: str, threads: int) -> Learner:
    cfg = LearnerConfig(method="nac", network=network, augment=augment, torch_threads=threads, progress=False,
                        tensorboard=False)
    return Learner(cfg, gym.spaces.Box(0, 255, (SIZE, SIZE), np.uint8), N_ACTIONS)


def updates_per_s(learner: Learner, replay: ReplayBuffer, rng: np.random.Generator, n: int) -> float:
    learner.update(replay.sample(32, rng), online=True)  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        learner.update(replay.sample(32, rng), online=True)
    return n / (time.perf_counter() - t0)


def forward_ms(net: torch.nn.Module, n: int, gap_s: float) -> tuple[float, float]:
    x = torch.randint(0, 256, (1, K, SIZE, SIZE), dtype=torch.uint8)
    times = []
    with torch.no_grad():
        net(x)
        for _ in range(n):
            if gap_s:
                time.sleep(gap_s)
            t0 = time.perf_counter()
            net(x)
            times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2], times[min(len(times) - 1, int(0.99 * len(times)))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (policy_node uses 1)")
    p.add_argument("--updates", type=int, default=60)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--forwards", type=int, default=300)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    replay = filled_replay(rng, 2000)
    learners = {name: learner_of(net, aug, args.threads) for name, (net, aug) in VARIANTS.items()}
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for _ in range(args.repeats):
        for name, learner in learners.items():
            rates[name].append(updates_per_s(learner, replay, rng, args.updates))
    base = statistics.median(rates["cnn"])
    print(f"updates/s (NAC, batch 32, {args.threads} torch thread(s), median of {args.repeats} rounds)")
    for name, r in rates.items():
        print(f"  {name:<18} {statistics.median(r):7.1f}   x{statistics.median(r) / base:.2f} the Nature CNN")
    print(f"forward of one frame stack, ms (p50 / p99 of {args.forwards})")
    for name in ("cnn", "cnn_small"):
        net = learners[name].q_net.eval()
        b2b, idle = forward_ms(net, args.forwards, 0.0), forward_ms(net, args.forwards, 0.025)
        print(f"  {name:<18} back to back {b2b[0]:.3f} / {b2b[1]:.3f}   after 25 ms asleep {idle[0]:.3f} / {idle[1]:.3f}")


if __name__ == "__main__":
    main()
