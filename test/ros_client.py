"""A real ROS 2 client process for node tests. Subcommands:

  images  — publish camera images of given (width, height, encoding) to policy_node and report, as
            JSON lines, the cmd_action each one produced (or none within the timeout)
  drive   — send a Twist at 5 Hz for some seconds, then nothing, while recording odom speeds; then call
            the sim's reset service; prints one JSON object
  hostile — feed policy_node malformed records, hostile track descriptions, absurd stamps, odometry
            outside physical bounds and an oversized frame, each followed by a well-formed probe; JSON
            lines say how many commands each produced
  latched — latch a hostile track description before policy_node starts, then a good one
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


def await_replies(node, got: list, before: int, expected: bool) -> None:
    """Spin until a reply the caller expects has come (a deadline for a loaded machine), then a little
    longer for a duplicate; for an input that must get no reply, an absence window. A reply to a refused
    input that came after its window would be counted with the next probe's, so it still fails a test."""
    if expected:
        deadline = time.monotonic() + 20.0
        while len(got) <= before and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.01)
        spin_for(node, 0.3)
    else:
        spin_for(node, 0.6)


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
        spec, _, expect = spec.partition("=")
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
        await_replies(node, got, before, expected=expect != "drop")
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


def _image(stamp_ns: int, size: int = 84, seed: int = 0) -> Image:
    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = "camera"
    msg.height = msg.width = size
    msg.encoding, msg.step = "mono8", size
    msg.data = np.random.default_rng(seed).integers(0, 256, size * size, dtype=np.uint8).tobytes()
    return msg


def _odom(stamp_ns: int, x: float, y: float, qw: float = 1.0, speed: float = 0.0) -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.w = qw
    msg.twist.twist.linear.x = speed
    return msg


def hostile_descriptions() -> list[tuple[str, str]]:
    """(case, message) of track descriptions that killed policy_node and cockpit_node (issue 24 items 6, 8)."""
    from sim.track import Track, TrackConfig

    def described(change) -> str:
        d = Track(TrackConfig()).description()
        change(d)
        return json.dumps(d)

    return [
        ("track straight_length of 400 digits", described(lambda d: d["config"].update(straight_length=10**400))),
        ("track obstacle yaw of 400 digits", described(lambda d: d["obstacles"][0].update(yaw=10**400))),
        ("track radius 1e308", described(lambda d: d["config"].update(radius=1e308))),
        ("track 20 million obstacles on 1e9 m", described(lambda d: d["config"].update(
            n_obstacles=20_000_000, straight_length=1e9))),
        ("track seed of 5000 digits", described(lambda d: d["config"].update(seed=0)).replace(
            '"seed": 0', '"seed": ' + "9" * 5000)),
    ]


ANSWERED = ("probe", "stamp back to 1 s (a restarted sim)")  # hostile's cases that must get one command


def hostile(args):
    from std_msgs.msg import String

    from sim.track import Track, TrackConfig

    node = rclpy.create_node("test_hostile")
    pub_img = node.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
    pub_odom = node.create_publisher(Odometry, topics.ODOM.name, profile(topics.ODOM))
    pub_step = node.create_publisher(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
    pub_track = node.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
    got = []
    node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: got.append(m.data), profile(topics.CMD_ACTION))
    node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: None, profile(topics.CMD_VEL))  # a robot base
    deadline = time.monotonic() + 30
    while node.count_subscribers(topics.EPISODE_STEP.name) < 1 and time.monotonic() < deadline:
        spin_for(node, 0.1)
    spin_for(node, 1.0)
    clock = [10_000_000_000]  # a plausible stamp that moves on, 0.2 s per probe

    def probe(name: str, publish) -> None:
        before = len(got)
        publish()
        await_replies(node, got, before, expected=name in ANSWERED)
        print(json.dumps({"case": name, "actions": got[before:]}), flush=True)

    def observe(stamp=None, **kw):
        if stamp is None:
            clock[0] += 200_000_000
            stamp = clock[0]
        if args.mode == "pixels":
            pub_img.publish(_image(stamp, **kw))
        else:
            pub_odom.publish(_odom(stamp, *kw.get("xy", (0.0, -5.4)), qw=kw.get("qw", 1.0), speed=kw.get("speed", 0.0)))

    def publish_track(text):
        return lambda: pub_track.publish(String(data=text))

    if args.mode == "state":
        probe("track nested 100000 deep", publish_track("[" * 100_000))
        probe("odom before any usable track", observe)
        for name, text in hostile_descriptions():
            probe(name, publish_track(text))
            probe("odom before any usable track", observe)
        probe("valid track", publish_track(json.dumps(Track(TrackConfig()).description())))
        probe("probe", observe)
        for name, kw in (("odom NaN", {"xy": (float("nan"), 0.0)}), ("odom 1e308", {"xy": (1e308, -5.4)}),
                         ("odom off the track's ground", {"xy": (50.0, 50.0)}), ("odom quaternion norm 2", {"qw": 2.0}),
                         ("odom speed 1e308", {"speed": 1e308})):
            probe(name, lambda: observe(**kw))
            probe("probe", observe)
        probe("track of 400 digits after a good one", publish_track(hostile_descriptions()[0][1]))
        probe("probe", observe)  # the good track stays in use
    for name, data in (("record Infinity", '{"next_obs_stamp_ns": Infinity}'),
                       ("record 1e400", '{"next_obs_stamp_ns": 1e400, "episode": 0}'),
                       ("record nested 100000 deep", "{" * 50_000 + "[" * 50_000),
                       ("record nested 5000 deep", "[" * 5_000),
                       ("record not an object", '"step"'),
                       ("record episode of 5000 digits", '{"episode": ' + "7" * 5000 + ', "step": 0}'),
                       ("record action 3.7", json.dumps({"episode": 0, "step": 0, "obs_stamp_ns": 1, "action": 3.7,
                                                         "next_obs_stamp_ns": 2, "linear_x": 0, "angular_z": 0,
                                                         "reward": 0}))):
        probe(name, lambda: pub_step.publish(String(data=data)))
        probe("probe", observe)
    probe("stamp 2^31-1 s", lambda: observe((2**31 - 1) * 1_000_000_000))
    probe("probe", observe)
    probe("stamp back to 1 s (a restarted sim)", lambda: observe(1_000_000_000))
    clock[0] = 1_000_000_000
    probe("probe", observe)
    if args.mode == "pixels":
        probe("frame 4000x4000", lambda: observe(size=4000))
        probe("probe", observe)
    return 0


def latched(args):
    """A hostile track description latched before policy_node starts, then a good one (issue 24 item 6:
    the latched one killed every state policy_node started after it)."""
    from std_msgs.msg import String

    from sim.track import Track, TrackConfig

    node = rclpy.create_node("test_latched")
    pub_odom = node.create_publisher(Odometry, topics.ODOM.name, profile(topics.ODOM))
    pub_track = node.create_publisher(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
    got = []
    node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: got.append(m.data), profile(topics.CMD_ACTION))
    node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: None, profile(topics.CMD_VEL))
    pub_track.publish(String(data=dict(hostile_descriptions())[args.case]))
    print(json.dumps({"latched": args.case}), flush=True)  # the test starts policy_node now
    deadline = time.monotonic() + 60
    while node.count_subscribers(topics.ODOM.name) < 1 and time.monotonic() < deadline:
        spin_for(node, 0.1)
    spin_for(node, 2.0)
    clock = [10_000_000_000]

    def probe(name, publish, expected):
        before = len(got)
        publish()
        await_replies(node, got, before, expected=expected)
        print(json.dumps({"case": name, "actions": got[before:]}), flush=True)

    def observe():
        clock[0] += 200_000_000
        pub_odom.publish(_odom(clock[0], 0.0, -5.4))

    probe("odom while only the hostile track is known", observe, False)
    probe("good track", lambda: pub_track.publish(String(data=json.dumps(Track(TrackConfig()).description()))), False)
    probe("probe", observe, True)
    return 0


parser = argparse.ArgumentParser()
sub = parser.add_subparsers(dest="cmd", required=True)
p = sub.add_parser("images")
p.add_argument("specs", nargs="+", help="W:H:ENC, or W:H:ENC=drop for an image that must get no command")
p = sub.add_parser("drive")
p.add_argument("--speed", type=float, default=2.0)
p.add_argument("--drive-s", type=float, default=3.0)
p.add_argument("--idle-s", type=float, default=4.0)
p = sub.add_parser("hostile")
p.add_argument("mode", choices=("pixels", "state"))
p = sub.add_parser("latched")
p.add_argument("case", help="a case name of hostile_descriptions()")
args = parser.parse_args()
rclpy.init()
sys.exit({"images": images, "drive": drive, "hostile": hostile, "latched": latched}[args.cmd](args))
