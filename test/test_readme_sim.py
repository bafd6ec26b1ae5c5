"""What the README's "Topics and QoS" and "Nodes" tables promise of sim_node, with the node as a real
process and a client process on a private DDS domain: each topic's offered QoS (camera best effort,
the track description latched), the publishing order per step, ``reward:=speed2`` and ``rate_hz``."""
import json
import subprocess
import sys

import pytest

from rosgraph import log_has, ros_env, start_node, stop, wait_for
from sim.reward import speed2_reward

# Drives the sim (lock-step: one cmd_vel, then waits for that step's record; real-time: commands at
# 20 Hz until N steps came), keeps every message with its DDS source timestamp (the sim's write time)
# and prints what discovery says each topic's publisher offers.
CLIENT = r"""
import json, sys, time, rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import Float32, String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile

mode, n_steps = sys.argv[1], int(sys.argv[2])
rclpy.init(); node = rclpy.create_node("test_readme_sim")
got = {k: [] for k in ("clock", "reward", "step", "image", "odom", "description")}
def stamp(h): return h.stamp.sec * 10**9 + h.stamp.nanosec
def keep(key, value):
    return lambda msg, info: got[key].append((info["source_timestamp"], time.monotonic(), value(msg)))
node.create_subscription(Clock, topics.CLOCK.name, keep("clock", lambda m: m.clock.sec * 10**9 + m.clock.nanosec),
                         profile(topics.CLOCK))
node.create_subscription(Float32, topics.REWARD.name, keep("reward", lambda m: m.data), profile(topics.REWARD))
node.create_subscription(String, topics.EPISODE_STEP.name, keep("step", lambda m: json.loads(m.data)),
                         profile(topics.EPISODE_STEP))
node.create_subscription(Image, topics.IMAGE.name, keep("image", lambda m: stamp(m.header)), profile(topics.IMAGE))
node.create_subscription(Odometry, topics.ODOM.name, keep("odom", lambda m: (stamp(m.header), m.twist.twist.linear.x)),
                         profile(topics.ODOM))
node.create_subscription(String, topics.TRACK_DESCRIPTION.name, keep("description", lambda m: json.loads(m.data)),
                         profile(topics.TRACK_DESCRIPTION))
pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
deadline = time.monotonic() + 60
while (pub.get_subscription_count() < 1 or not got["description"] or not got["odom"]) and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
assert got["description"] and got["odom"], "the sim never showed up"
speed = 0.0
deadline = time.monotonic() + 120
while len(got["step"]) < n_steps and time.monotonic() < deadline:
    speed = min(speed + 0.5, 3.0)
    cmd = Twist(); cmd.linear.x = speed; pub.publish(cmd)
    before, until = len(got["step"]), time.monotonic() + (10 if mode == "lockstep" else 0.05)
    while time.monotonic() < until and (mode != "lockstep" or len(got["step"]) == before):
        rclpy.spin_once(node, timeout_sec=0.01)
# the observation after the last step follows its record
until = time.monotonic() + 10
last = got["step"][-1][2]["next_obs_stamp_ns"] if got["step"] else None
while time.monotonic() < until and not any(o[2][0] == last for o in got["odom"]):
    rclpy.spin_once(node, timeout_sec=0.01)
qos = {}
for spec in (topics.IMAGE, topics.ODOM, topics.CLOCK, topics.REWARD, topics.EPISODE_STEP, topics.TRACK_DESCRIPTION):
    qos[spec.name] = [(i.qos_profile.reliability.name, i.qos_profile.durability.name)
                      for i in node.get_publishers_info_by_topic(node.resolve_topic_name(spec.name))]
print(json.dumps({"got": got, "qos": qos}), flush=True)
"""


def run_sim_and_client(tmp_path, mode: str, n_steps: int, *params: str) -> tuple[dict, str]:
    env = ros_env()
    log = tmp_path / "sim.log"
    sim = start_node("sim_node", f"mode:={mode}", "n_obstacles:=0", *params, env=env, log=log)
    try:
        wait_for(lambda: log_has(log, "sim_node ready"), 60, "sim_node start")
        out = subprocess.run([sys.executable, "-c", CLIENT, mode, str(n_steps)], env=env, capture_output=True,
                             text=True, timeout=240)
        assert out.returncode == 0, out.stderr[-3000:]
    finally:
        assert stop(sim) == 0, log.read_text()
    return json.loads(out.stdout.splitlines()[-1]), log.read_text()


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    return run_sim_and_client(tmp_path_factory.mktemp("lockstep"), "lockstep", 8)[0]


def test_each_topic_offers_the_qos_of_the_readme_table(lockstep_run):
    qos = lockstep_run["qos"]
    assert qos["camera/image_raw"] == [["BEST_EFFORT", "VOLATILE"]]  # sensor data
    assert qos["track/description"] == [["RELIABLE", "TRANSIENT_LOCAL"]]  # latched
    for name in ("odom", "/clock", "reward", "episode/step"):
        assert qos[name] == [["RELIABLE", "VOLATILE"]], name


def test_every_step_publishes_clock_reward_record_then_image_and_odom(lockstep_run):
    """README: per step /clock, reward, episode/step, then camera/image_raw and odom stamped with the new
    sim time. Checked on the DDS source timestamps, i.e. the order of the sim's writes, whatever order
    the subscriptions here happened to be served in."""
    got = lockstep_run["got"]
    steps = got["step"]
    assert len(steps) == 8 and len(got["reward"]) == 8
    complete = 0
    for k, (t_step, _, record) in enumerate(steps):
        new_time = record["next_obs_stamp_ns"]
        t_clock = min(t for t, _, v in got["clock"] if v == new_time)
        t_reward = got["reward"][k][0]
        assert got["reward"][k][2] == pytest.approx(record["reward"], rel=1e-6, abs=1e-6)
        t_odom = min(t for t, _, (s, _v) in got["odom"] if s == new_time)
        assert t_clock < t_reward < t_step < t_odom, (k, t_clock, t_reward, t_step, t_odom)
        images = [t for t, _, s in got["image"] if s == new_time]  # best effort: may be lost
        if images:
            assert t_step < min(images) < t_odom
            complete += 1
    assert complete >= 6, "most camera images of an idle machine arrive"
    # sim time advances one control period per step and the record names it
    assert [s[2]["next_obs_stamp_ns"] - s[2]["obs_stamp_ns"] for s in steps] == [200_000_000] * 8


def test_reward_speed2_is_the_speed_squared_reward(tmp_path):
    """sim_node reward:=speed2: each step's reward is (1 - d) max(v, 0)^2 - 10 d of the speed after it
    (not the lane reward), and the track description says so."""
    result, _ = run_sim_and_client(tmp_path, "lockstep", 10, "reward:=speed2")
    got = result["got"]
    speed_at = {s: v for _, _, (s, v) in got["odom"]}
    records = [r for _, _, r in got["step"]]
    assert len(records) == 10 and {r["reward_kind"] for r in records} == {"speed2"}
    for r in records:
        assert r["reward"] == pytest.approx(speed2_reward(speed_at[r["next_obs_stamp_ns"]], r["damage"]), rel=1e-5,
                                            abs=1e-6)
    assert max(r["reward"] for r in records) > 0.5  # it drove: speed^2 of more than 0.7 m/s
    assert "speed2" in json.dumps(got["description"][-1][2])


def test_rate_hz_sets_the_real_time_step_rate(tmp_path):
    """sim_node mode:=realtime rate_hz:=10 steps every 0.1 wall seconds (default 5 Hz: 0.2 s), each step
    still one control period of sim time. A loaded machine can only make steps late, never early, so the
    typical interval is checked against both rates, not against a tight window."""
    result, _ = run_sim_and_client(tmp_path, "realtime", 30, "rate_hz:=10.0")
    arrivals = [t for _, t, _ in result["got"]["step"]]
    assert len(arrivals) >= 30
    gaps = sorted(b - a for a, b in zip(arrivals[5:], arrivals[6:]))
    median = gaps[len(gaps) // 2]
    assert 0.07 < median < 0.15, gaps  # 10 Hz, clearly not 5 Hz
    assert (arrivals[-1] - arrivals[5]) / (len(arrivals) - 6) > 0.085  # never faster than rate_hz
