"""policy_node latency: camera image published → Twist received, across processes on one machine,
torch vs ONNX (onnxruntime) side by side, against a bare rclpy relay in the same run, plus the bare
network forward time of each runtime in this process, back to back and each after 25 ms asleep (a
forward that follows an idle wait, as a node's does between camera frames, is slower on these VMs).

policy_node is started exactly as a user starts it (the installed ``policy_node`` executable, only
``-p checkpoint:=...``, no thread settings or environment variables of ours); the ONNX file comes
from ``nac-export`` as a user runs it. Cameras: the sim's 84×84 mono8, and a 640×480 bgr8 and JPEG
frame (the real-camera path: decode, crop, area resize, grey). Every process under test runs at
once, each on a ROS domain of its own, and image i goes to each in turn: the rows are measured side by
side in time, so a busy machine slows them alike. Images are best effort (sensor-data QoS): one that
is lost gets no Twist within 0.3 s and counts as unanswered.

A row "learning" runs policy_node with ``learn:=true`` (fine-tuning: nac_ros/learning/online.py) on the
84×84 camera: before each image this process publishes the ``episode/step`` record of the step that led
to it (the action the node sent last, a reward), as the lock-step sim does, so the node stores every
transition and runs one Nature-CNN update per image in its learning thread while it answers; the
updates it made are printed (from its checkpoint on Ctrl-C).

Rows "small" run the CPU-sized camera encoder (``network=cnn_small``) beside the Nature CNN.

Targets (issue 14): p50 ≤ the relay's p50 + 1.5 ms and p99 ≤ 10 ms, with and without learning running.
Run: .venv/bin/python bench/bench_policy_latency.py [-n 300]
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

# A bare rclpy process that answers each image with a Twist: the floor any node's latency stands on.
RELAY = r"""
import sys
import rclpy
from geometry_msgs.msg import Twist
from sensor_msgs.msg import CompressedImage, Image
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init()
node = rclpy.create_node("relay")
pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
spec, msgtype = (topics.IMAGE_COMPRESSED, CompressedImage) if sys.argv[1] == "compressed" else (topics.IMAGE, Image)
node.create_subscription(msgtype, spec.name, lambda m: pub.publish(Twist()), profile(spec))
print("relay ready", flush=True)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
"""


def make_policy(path: Path, network: str = "cnn") -> None:
    """A camera policy (``network``: the Nature CNN or cnn_small) with its initial weights (latency does
    not depend on training), as a nac-train run folder: ``policy.pt`` and the ``checkpoint.pt`` that
    learning starts from (updates after 32 steps)."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from sim.env import TrackEnv

    env = TrackEnv(obs_mode="pixels")
    cfg = LearnerConfig(method="nac", network=network, progress=False, tensorboard=False, pretrain_updates=0,
                        online_steps=1_000_000, learning_starts=32, replay_capacity=20_000, checkpoint_interval=0)
    learner = Learner(cfg, env.observation_space, 9, out_dir=path.parent)
    learner.save_checkpoint()  # policy.pt + checkpoint.pt
    learner.close()
    env.close()


def export_onnx(path: Path) -> Path:
    """nac-export as a user runs it; the ONNX file beside the checkpoint."""
    exe = Path(sys.executable).parent / "nac-export"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "nac_ros.cli.export"]
    subprocess.run([*cmd, "--checkpoint", str(path), "--format", "onnx"], check=True, capture_output=True, cwd=ROOT)
    return path.with_name("policy.onnx")


def percentiles(ms: list[float]) -> tuple[float, float, float]:
    a = np.asarray(ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def bare_forward(policies: dict, n: int, gap_s: float = 0.0) -> dict[str, list[float]]:
    """Policy.act on one frame, the runtimes alternating call by call (the same background load);
    ``gap_s``: this process sleeps that long before each call, as a node does between camera frames."""
    frame = np.random.default_rng(0).integers(0, 256, (84, 84), dtype=np.uint8)
    for policy in policies.values():
        for _ in range(20):
            policy.act(frame)
    out: dict[str, list[float]] = {name: [] for name in policies}
    for _ in range(n):
        for name, policy in policies.items():
            if gap_s:
                time.sleep(gap_s)
            t = time.perf_counter()
            policy.act(frame)
            out[name].append((time.perf_counter() - t) * 1e3)
    return out


def camera_message(camera: str):
    """One image message of a camera kind (the stamp is set before each publish)."""
    from sensor_msgs.msg import CompressedImage, Image

    from nac_ros.bags.images import encode_compressed

    if camera == "mono8 84x84":
        frame = np.random.default_rng(0).integers(0, 256, (84, 84), dtype=np.uint8)
        return Image(height=84, width=84, encoding="mono8", step=84, data=frame.tobytes())
    yy, xx = np.mgrid[0:480, 0:640]  # a smooth, scene-like frame (noise would make JPEG unrealistically slow)
    frame = np.dstack([xx * 255 // 639, yy * 255 // 479, (xx + yy) % 256]).astype(np.uint8)
    if camera == "jpeg 640x480":
        return CompressedImage(format="rgb8; jpeg compressed bgr8", data=encode_compressed(frame, "jpeg", 90))
    return Image(height=480, width=640, encoding="bgr8", step=640 * 3, data=frame[..., ::-1].tobytes())


class Target:
    """One process under test (a node answering images with Twists) on a ROS domain of its own, and
    this process's publisher and subscriber for it, in an rclpy context bound to that domain."""

    def __init__(self, name: str, camera: str, args: list[str], env: dict, domain_id: int, k: int,
                 records: bool = False):
        import rclpy
        from geometry_msgs.msg import Twist
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import CompressedImage
        from std_msgs.msg import UInt8

        from nac_ros.bags import topics
        from nac_ros.nodes.qos import profile

        self.name, self.camera, self.latencies = name, camera, []
        self.msg = camera_message(camera)
        self.log = Path(tempfile.gettempdir()) / f"bench_policy_run{k}.log"
        self.proc = subprocess.Popen(args, env=dict(env, ROS_DOMAIN_ID=str(domain_id)), stdout=open(self.log, "wb"),
                                     stderr=subprocess.STDOUT, cwd=ROOT)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(f"bench_latency_{k}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        spec = topics.IMAGE_COMPRESSED if isinstance(self.msg, CompressedImage) else topics.IMAGE
        self.pub = self.node.create_publisher(type(self.msg), spec.name, profile(spec))
        self.received: list[int] = []
        self.node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: self.received.append(time.perf_counter_ns()),
                                      profile(topics.CMD_VEL))
        self.last_action = 4
        self.node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: setattr(self, "last_action", m.data),
                                      profile(topics.CMD_ACTION))
        self.cmd_vel = topics.CMD_VEL.name
        self.records = None
        if records:  # the lock-step sim's step records, so that a learning node learns from each image
            from std_msgs.msg import String

            self.records = self.node.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))

    def ready(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f"{self.name} exited; see {self.log}")
        self.executor.spin_once(timeout_sec=0.01)
        return self.pub.get_subscription_count() >= 1 and self.node.count_publishers(self.cmd_vel) >= 1

    def measure(self, i: int, keep: bool) -> None:
        """Publish image ``i`` (stamp i + 1 s) and time its Twist; a lost image (best effort) gets none."""
        self.msg.header.stamp.sec, self.msg.header.stamp.nanosec = i + 1, 0
        if self.records is not None and i > 0:
            self.records.publish(step_message(i, self.last_action))
        before = len(self.received)
        t0 = time.perf_counter_ns()
        self.pub.publish(self.msg)
        limit = time.monotonic() + 0.3
        while len(self.received) == before and time.monotonic() < limit:
            self.executor.spin_once(timeout_sec=0.001)
        if keep and len(self.received) > before:
            self.latencies.append((self.received[before] - t0) / 1e6)

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def step_message(i: int, action: int):
    """The ``episode/step`` record of the step from image i - 1 to image i (one endless episode)."""
    import json

    from std_msgs.msg import String

    from nac_ros.bags import schema

    info = {"reward_terms": {}, "damage": 0.0}
    record = schema.step_record(episode=0, step=i - 1, obs_stamp_ns=i * 1_000_000_000,
                                next_obs_stamp_ns=(i + 1) * 1_000_000_000, action=action, linear_x=0.0, angular_z=0.0,
                                reward=float(np.sin(i)), reward_kind="lane", info=info, terminated=False,
                                truncated=False)
    return String(data=json.dumps(record))


def learning_updates(log: Path) -> str:
    """What the learning node's last checkpoint line says (it writes one on Ctrl-C)."""
    lines = [line for line in log.read_text(errors="replace").splitlines() if "checkpoint:" in line]
    return lines[-1].split("checkpoint:", 1)[1].strip() if lines else "no checkpoint written (see the log)"


def round_robin(targets: list[Target], n: int, warmup: int = 20) -> None:
    """Image i goes to every target in turn (rotating who goes first), one at a time, so that all
    rows share the same background load: side by side in time, not one after another."""
    for i in range(n + warmup):
        for k in range(len(targets)):
            targets[(i + k) % len(targets)].measure(i, keep=i >= warmup)
            time.sleep(0.01)


LEARNING_ROW = "policy_node, learning"
IDLE_GAP_S = 0.025


def policy_node_command(checkpoint: Path, *params: str) -> list[str]:
    """policy_node as the README starts it: the installed executable (``ros2 run`` runs the same one)."""
    exe = shutil.which("policy_node", path=str(Path(sys.executable).parent))
    base = [exe] if exe else [sys.executable, "-m", "nac_ros.nodes.policy_node"]
    return [*base, "--ros-args", "-p", f"checkpoint:={checkpoint}", *[x for p in params for x in ("-p", p)]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-n", type=int, default=300, help="images per row (default 300)")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT / "test"))
    from nac_ros.learning.export import load_onnx_policy
    from nac_ros.learning.policy import Policy
    from rosgraph import lease_domain  # a domain no test or other run holds (a lock per id, kept till exit)

    lease = lease_domain()
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(lease.domain_id))
    env.pop("OMP_NUM_THREADS", None)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"])
    with tempfile.TemporaryDirectory() as tmp:
        path, small = Path(tmp) / "policy.pt", Path(tmp) / "small" / "policy.pt"
        make_policy(path)
        small.parent.mkdir()
        make_policy(small, "cnn_small")
        onnx, small_onnx = export_onnx(path), export_onnx(small)
        # this process's bare forward passes on one thread, as policy_node's default (the Learner that
        # made the policy set its own training threads)
        torch.set_num_threads(1)
        runtimes = {"torch": Policy.from_checkpoint(path), "onnxruntime": load_onnx_policy(onnx, threads=1)[0],
                    "torch, cnn_small": Policy.from_checkpoint(small),
                    "onnxruntime, cnn_small": load_onnx_policy(small_onnx, threads=1)[0]}
        bare = bare_forward(runtimes, args.n)
        # after 25 ms asleep (a 40 Hz camera): slower here than back to back, and what a node answering pays
        after_idle = bare_forward(runtimes, args.n, gap_s=IDLE_GAP_S)
        relay = [sys.executable, "-c", RELAY]
        learn = policy_node_command(path, "learn:=true", f"learn_dir:={Path(tmp) / 'learning'}")
        runs = [("bare rclpy relay", "mono8 84x84", [*relay, "raw"]),
                ("policy_node torch", "mono8 84x84", policy_node_command(path)),
                (LEARNING_ROW, "mono8 84x84", learn),
                ("policy_node onnxruntime", "mono8 84x84", policy_node_command(onnx)),
                ("policy_node torch small", "mono8 84x84", policy_node_command(small)),
                ("policy_node onnx small", "mono8 84x84", policy_node_command(small_onnx)),
                ("bare rclpy relay", "bgr8 640x480", [*relay, "raw"]),
                ("policy_node torch", "bgr8 640x480", policy_node_command(path)),
                ("policy_node onnxruntime", "bgr8 640x480", policy_node_command(onnx)),
                ("bare rclpy relay", "jpeg 640x480", [*relay, "compressed"]),
                ("policy_node torch", "jpeg 640x480", policy_node_command(path, "image_transport:=compressed")),
                ("policy_node onnxruntime", "jpeg 640x480",
                 policy_node_command(onnx, "image_transport:=compressed"))]
        leases = [lease] + [lease_domain() for _ in runs[1:]]  # one domain per process under test
        targets = []
        try:
            for k, ((name, camera, cmd), dom) in enumerate(zip(runs, leases)):
                targets.append(Target(name, camera, cmd, env, dom.domain_id, k, records=name == LEARNING_ROW))
            deadline = time.monotonic() + 120
            while not all([t.ready() for t in targets]):
                if time.monotonic() > deadline:
                    raise RuntimeError("not every node came up in 120 s; see the bench_policy_run*.log files")
            time.sleep(1.0)
            round_robin(targets, args.n)
        finally:
            for t in targets:
                t.close()
        rows = [(t.name, t.camera, t.latencies) for t in targets]
        learned = [learning_updates(t.log) for t in targets if t.name == LEARNING_ROW]
    print_results(args.n, bare, after_idle, rows, learned)


def print_results(n: int, bare: dict, after_idle: dict, rows: list, learned: list[str]) -> None:
    """The bare forwards (back to back, after sleeping) and the end-to-end rows against their relay."""
    print(f"policy latency, {n} images per row, one at a time (policy_node as a user starts it)")
    print(f"  {'bare forward in-process (frame stack + network)':<52}{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}")
    for name, ms in bare.items():
        print(f"  {name + ', back to back':<52}" + "".join(f"{v:8.2f}" for v in percentiles(ms)))
    for name, ms in after_idle.items():
        print(f"  {name + f', each after {IDLE_GAP_S * 1e3:.0f} ms asleep':<52}" + "".join(f"{v:8.2f}" for v in percentiles(ms)))
    for label, runs_ in (("back to back", bare), ("after sleeping", after_idle)):
        t50, o50 = percentiles(runs_["torch"])[0], percentiles(runs_["onnxruntime"])[0]
        s50 = percentiles(runs_["torch, cnn_small"])[0]
        print(f"  onnxruntime / torch, p50, {label}: {o50 / t50:.2f}x; cnn_small / Nature CNN (torch): {s50 / t50:.2f}x")
    print(f"\n  {'image published -> Twist received (2 processes)':<40}{'answered':>9}{'p50 ms':>8}{'p99 ms':>8}"
          f"{'max ms':>8}{'p50 - relay':>12}  target p50 <= relay + 1.5, p99 <= 10")
    relay_p50 = {camera: percentiles(ms)[0] for name, camera, ms in rows if name.startswith("bare") and ms}
    for name, camera, ms in rows:
        p50, p99, mx = percentiles(ms) if ms else (float("nan"),) * 3
        over = p50 - relay_p50.get(camera, float("nan"))  # against the relay of the same camera
        verdict = "" if name.startswith("bare") else ("met" if over <= 1.5 and p99 <= 10 else "NOT met")
        print(f"  {name:<24} {camera:<15}{len(ms):>9}{p50:8.2f}{p99:8.2f}{mx:8.2f}{over:12.2f}  {verdict}")
    for line in learned:
        print(f"  {LEARNING_ROW}: {line}")


if __name__ == "__main__":
    main()
