"""A real ROS 2 client process for node tests. Subcommands:

  images  — publish camera images of given (width, height, encoding) to policy_node and report, as
            JSON lines, the cmd_action each one produced (or none within the timeout)
  drive   — send a Twist at 5 Hz for some seconds, then nothing, while recording odom speeds; then call
            the sim's reset service; prints one JSON object
"""
import argparse
import json
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image
from std_msgs.msg import UInt8
from std_srvs.srv import Trigger

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile


def spin_for(node, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.01)


def images(args):
    node = rclpy.create_node("test_images")
    pub = node.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
    got = []
    node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: got.append(m.data), profile(topics.CMD_ACTION))
    node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: None, profile(topics.CMD_VEL))  # a sim would
    deadline = time.monotonic() + 30
    while (pub.get_subscription_count() < 1 or node.count_publishers(topics.CMD_ACTION.name) < 1) and time.monotonic() < deadline:
        spin_for(node, 0.1)
    spin_for(node, 1.0)
    for i, spec in enumerate(args.specs):
        width, height, encoding = spec.split(":")
        width, height = int(width), int(height)
        channels = {"mono8": 1, "rgb8": 3, "bgr8": 3, "yuv422": 2}[encoding]
        msg = Image()
        msg.header.stamp.sec = i + 1
        msg.header.frame_id = "camera"
        msg.height, msg.width, msg.encoding, msg.step = height, width, encoding, width * channels
        msg.data = np.random.default_rng(i).integers(0, 256, height * width * channels, dtype=np.uint8).tobytes()
        before = len(got)
        pub.publish(msg)
        spin_for(node, 1.0)
        print(json.dumps({"spec": spec, "actions": got[before:]}), flush=True)


def drive(args):
    node = rclpy.create_node("test_drive")
    pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
    speeds = []
    node.create_subscription(Odometry, topics.ODOM.name,
                             lambda m: speeds.append((time.monotonic(), m.twist.twist.linear.x, m.pose.pose.position.x,
                                                      m.pose.pose.position.y)), profile(topics.ODOM))
    client = node.create_client(Trigger, "reset")
    if not client.wait_for_service(timeout_sec=30):
        print(json.dumps({"error": "no reset service"}))
        return 1
    t0 = time.monotonic()
    cmd = Twist()
    cmd.linear.x = args.speed
    while time.monotonic() - t0 < args.drive_s:
        pub.publish(cmd)
        spin_for(node, 0.2)
    t_stop = time.monotonic()
    spin_for(node, args.idle_s)
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=10)
    spin_for(node, 1.0)
    result = future.result()
    print(json.dumps({
        "t_stop": t_stop - t0,
        "odom": [(t - t0, v, x, y) for t, v, x, y in speeds],
        "reset": {"success": bool(result.success), "message": result.message} if result else None,
    }), flush=True)


parser = argparse.ArgumentParser()
sub = parser.add_subparsers(dest="cmd", required=True)
p = sub.add_parser("images")
p.add_argument("specs", nargs="+", help="WIDTHxHEIGHT:ENCODING as W:H:ENC")
p = sub.add_parser("drive")
p.add_argument("--speed", type=float, default=2.0)
p.add_argument("--drive-s", type=float, default=3.0)
p.add_argument("--idle-s", type=float, default=4.0)
args = parser.parse_args()
rclpy.init()
sys.exit(images(args) if args.cmd == "images" else drive(args))
