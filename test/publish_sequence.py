"""A real ROS 2 publisher process for recorder tests: /clock, a latched track/description and N
numbered episode/step strings, one per 0.2 s of sim time (published as fast as ``--period`` allows,
0 = back to back).

No sleep synchronises anything. The start waits until the recorder acknowledged the latched
description (reliable): it has then matched this participant's writers, /clock's included, which were
announced before. Step i is stamped with /clock = 0.2 i s only if /clock i reached the recorder before step i and step
i before /clock i+1: the recorder stamps at receipt (as ``ros2 bag record`` does) and its /clock
subscription (rclpy's TimeSource: best effort, depth 1) acknowledges nothing, so no condition can be
waited on. The tests therefore publish at the sim's own rate (``--period 0.2``: 100 ms between each
message and the next), ten times the old 10 ms margin; with ``--period 0`` the reliable steps arrive
after later /clock samples. The end waits for the steps' acknowledgement before exiting.
``--extra-topic NAME`` also publishes a foreign topic (``std_msgs/String``, best effort, keep last 7)
that appears only after step ``--extra-after``. Prints ``published K`` after each step, so a test can
wait for a point mid-stream."""
import argparse
import json
import time

import rclpy
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile

ACK_TIMEOUT = Duration(seconds=30)

parser = argparse.ArgumentParser()
parser.add_argument("--count", type=int, default=20)
parser.add_argument("--period", type=float, default=0.02)
parser.add_argument("--wait-subscribers", type=int, default=1)
parser.add_argument("--extra-topic", default=None)
parser.add_argument("--extra-after", type=int, default=5)
args = parser.parse_args()

rclpy.init()
node = rclpy.create_node("publish_sequence")
clock = node.create_publisher(Clock, topics.CLOCK.name, profile(topics.CLOCK))
steps = node.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
latched = node.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
latched.publish(String(data=json.dumps({"seed": 0})))
deadline = time.monotonic() + 30
while (steps.get_subscription_count() < args.wait_subscribers
       or clock.get_subscription_count() < args.wait_subscribers) and time.monotonic() < deadline:
    time.sleep(0.05)  # polling a condition with a deadline
extra = None


def acked(pub) -> None:
    if not pub.wait_for_all_acked(ACK_TIMEOUT):
        raise SystemExit(f"publish_sequence: {pub.topic_name} not acknowledged within 30 s")


acked(latched)
for i in range(args.count):
    if args.extra_topic and i == args.extra_after:
        extra = node.create_publisher(String, args.extra_topic,
                                      QoSProfile(depth=7, reliability=ReliabilityPolicy.BEST_EFFORT))
        deadline = time.monotonic() + 30
        while extra.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)  # the recorder discovers it and subscribes
    stamp = Clock()
    stamp.clock.sec, stamp.clock.nanosec = divmod(i * 200_000_000, 1_000_000_000)
    clock.publish(stamp)
    time.sleep(args.period / 2)  # pacing only: the stream's rate
    steps.publish(String(data=json.dumps({"step": i})))
    if extra is not None:
        extra.publish(String(data=json.dumps({"extra": i})))
    time.sleep(args.period / 2)
    print("published", i + 1, flush=True)
acked(steps)  # every step reached the recorder before this participant goes away
node.destroy_node()
rclpy.try_shutdown()
