"""policy_node latency: camera image published → Twist received, across processes on one machine,
side by side with the bare network forward time of the same policy in this process.

Target (issue 4): p99 ≤ 10 ms on these CPUs. Run: .venv/bin/python bench/bench_policy_latency.py [-n 300]
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def make_policy(path: Path) -> None:
    """A Nature-CNN policy with its initial weights: latency does not depend on training."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from sim.env import TrackEnv

    env = TrackEnv(obs_mode="pixels")
    cfg = LearnerConfig(method="nac", network="cnn", progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    env.close()


def percentiles(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"p50 {np.percentile(a, 50):6.2f} ms   p99 {np.percentile(a, 99):6.2f} ms   max {a.max():6.2f} ms"


def bare_forward(path: Path, n: int) -> list[float]:
    from nac_ros.learning.policy import Policy

    policy = Policy.from_checkpoint(path)
    frame = np.random.default_rng(0).integers(0, 256, (84, 84), dtype=np.uint8)
    for _ in range(20):
        policy.act(frame)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        policy.act(frame)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def across_processes(path: Path, n: int, env: dict) -> list[float]:
    import rclpy
    from geometry_msgs.msg import Twist
    from sensor_msgs.msg import Image
    from std_msgs.msg import UInt8

    from nac_ros.bags import topics
    from nac_ros.nodes.qos import profile

    log = open(Path(tempfile.gettempdir()) / "bench_policy_node.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "nac_ros.nodes.policy_node", "--ros-args", "-p", f"checkpoint:={path}"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    rclpy.init()
    node = rclpy.create_node("bench_latency")
    pub = node.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
    received: list[int] = []
    node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: received.append(time.perf_counter_ns()),
                             profile(topics.CMD_VEL))
    node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: None, profile(topics.CMD_ACTION))  # as the sim
    try:
        deadline = time.monotonic() + 60
        while (pub.get_subscription_count() < 1 or node.count_publishers(topics.CMD_VEL.name) < 1):
            if time.monotonic() > deadline:
                raise RuntimeError("policy_node did not come up; see " + log.name)
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(1.0)
        frame = np.random.default_rng(0).integers(0, 256, (84, 84), dtype=np.uint8).tobytes()
        latencies = []
        for i in range(n + 20):
            msg = Image()
            msg.header.stamp.sec, msg.header.stamp.nanosec = i + 1, 0
            msg.height = msg.width = 84
            msg.encoding, msg.step, msg.data = "mono8", 84, frame
            before = len(received)
            t0 = time.perf_counter_ns()
            pub.publish(msg)
            limit = time.monotonic() + 1.0
            while len(received) == before and time.monotonic() < limit:
                rclpy.spin_once(node, timeout_sec=0.001)
            if len(received) > before and i >= 20:  # first 20: warm-up
                latencies.append((received[before] - t0) / 1e6)
            time.sleep(0.02)
        return latencies
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.send_signal(signal.SIGINT)
        proc.wait(15)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-n", type=int, default=300, help="images (default 300)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    # policy_node is started as the README says: no thread settings of ours (it picks its own).
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(60 + os.getpid() % 30))
    env.pop("OMP_NUM_THREADS", None)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.pt"
        make_policy(path)
        bare = bare_forward(path, args.n)
        e2e = across_processes(path, args.n, env)
    print(f"policy latency, {len(e2e)} of {args.n} images answered (torch threads: 1 here, policy_node's default)")
    print(f"  bare Policy.act (frame stack + Nature CNN forward): {percentiles(bare)}")
    print(f"  image published -> Twist received (2 processes):    {percentiles(e2e)}")
    print(f"  overhead of ROS transport + node, p50: {np.percentile(e2e, 50) - np.percentile(bare, 50):.2f} ms; "
          f"target p99 <= 10 ms: {'met' if np.percentile(e2e, 99) <= 10 else 'NOT met'}")


if __name__ == "__main__":
    main()
