"""A real ROS 2 publisher process for recorder tests: /clock, a latched track/description and N
numbered episode/step strings, one per 0.2 s of sim time (published as fast as ``--period`` allows)."""
import argparse
import json
import time

import rclpy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile

parser = argparse.ArgumentParser()
parser.add_argument("--count", type=int, default=20)
parser.add_argument("--period", type=float, default=0.02)
parser.add_argument("--wait-subscribers", type=int, default=1)
args = parser.parse_args()

rclpy.init()
node = rclpy.create_node("publish_sequence")
clock = node.create_publisher(Clock, topics.CLOCK.name, profile(topics.CLOCK))
steps = node.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
latched = node.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
latched.publish(String(data=json.dumps({"seed": 0})))
deadline = time.monotonic() + 20
while steps.get_subscription_count() < args.wait_subscribers and time.monotonic() < deadline:
    time.sleep(0.05)
time.sleep(0.3)
for i in range(args.count):
    stamp = Clock()
    stamp.clock.sec, stamp.clock.nanosec = divmod(i * 200_000_000, 1_000_000_000)
    clock.publish(stamp)
    time.sleep(args.period / 2)
    steps.publish(String(data=json.dumps({"step": i})))
    time.sleep(args.period / 2)
print("published", args.count, flush=True)
time.sleep(0.5)
node.destroy_node()
rclpy.try_shutdown()
