"""sim_node under load: 100 concurrent resets from another process are all answered, a lock-step
burst of Twists steps once per Twist, and resets neither leak memory (TrackEnv, 1000 resets) nor
change the episode a seed gives (a reused world drives exactly like a fresh one)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from rosgraph import ROOT, log_has, ros_env, rss_mb, start_node, stop, wait_for
from sim import car
from sim.env import TrackEnv

RESET_CLIENT = r"""
import json, sys, time
import rclpy
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile
from std_srvs.srv import Trigger
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
n = int(sys.argv[1])
rclpy.init(); node = rclpy.create_node("reset_storm")
# n callers, each with a response queue of n: every client's response reader receives the answers to all
# of them, so at the default depth of 10 one that is taken late keeps only the 10 newest answers (measured:
# a client that takes them 5 s late gets 10 of 100 at depth 10, 100 of 100 at depth 100; loaded pass 22
# lost 14). That is the client's side; the sim's queue (SERVICE_QUEUE) is what this test is about.
clients = [node.create_client(Trigger, "reset", qos_profile=QoSProfile(depth=n)) for _ in range(n)]
for c in clients:
    assert c.wait_for_service(timeout_sec=60)
# wait_for_service means the sim's request reader is matched, not that the sim has matched each client's
# response reader: rmw_fastrtps drops a response whose reader is still unmatched 100 ms after the request
# ("failed to send response (timeout)"; a known rmw race, not what the loaded failures above hit). The sim
# learns this node's readers in creation order (SEDP is reliable and ordered), so once a reader created after
# every client receives the sim's odom (re-sent every 0.5 s while it waits), it has matched them all.
odom = []
node.create_subscription(Odometry, topics.ODOM.name, odom.append, profile(topics.ODOM))
deadline = time.monotonic() + 60
while not odom and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
assert odom, "no odom from the sim within 60 s"
start = time.monotonic()
futures = [c.call_async(Trigger.Request()) for c in clients]  # all at once
deadline = start + 150
while not all(f.done() for f in futures) and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
answers = [f.result().message for f in futures if f.done() and f.result() is not None and f.result().success]
print(json.dumps({"answered": len(answers), "messages": answers, "seconds": time.monotonic() - start}), flush=True)
"""

# A lock-step driver's start, shared by the scripts below: a Twist publisher and an episode/step
# subscriber, both matched with the sim before anything is sent.
MATCHED_DRIVER = r"""
import json, sys, time
import rclpy
from geometry_msgs.msg import Twist
from std_msgs.msg import String, UInt8
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("driver")
twist_pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))  # as teleop / policy do
steps = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: steps.append(json.loads(m.data)),
                         profile(topics.EPISODE_STEP))
deadline = time.monotonic() + 60
while (twist_pub.get_subscription_count() < 1 or node.count_publishers(topics.EPISODE_STEP.name) < 1) \
        and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)  # until the sim is matched both ways
for _ in range(20):
    rclpy.spin_once(node, timeout_sec=0.05)  # let the sim's reader of episode/step match too
"""

BURST = MATCHED_DRIVER + r"""
n = int(sys.argv[1])
action_pub = node.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
for _ in range(20):
    rclpy.spin_once(node, timeout_sec=0.05)  # the new publisher matched too
for i in range(n):  # straight + hold: the car stays put, so no episode ends in between
    action_pub.publish(UInt8(data=4))
    twist_pub.publish(Twist())
deadline = time.monotonic() + 60
while len(steps) < n and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
for _ in range(10):  # a few more spins: a step too many would show up here
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps({"steps": len(steps), "actions": sorted({s["action"] for s in steps})}), flush=True)
"""


OUT_OF_RANGE = MATCHED_DRIVER + r"""
for linear, angular in json.loads(sys.argv[1]):  # one at a time: each is one lock-step step
    before = len(steps)
    msg = Twist()
    msg.linear.x, msg.angular.z = linear, angular
    twist_pub.publish(msg)
    deadline = time.monotonic() + 30
    while len(steps) == before and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.02)
print(json.dumps({"steps": [(s["linear_x"], s["angular_z"], s["action"]) for s in steps]}), flush=True)
"""


def test_clamp_twist_is_the_twist_semantics():
    from sim import actions

    assert actions.clamp_twist(5000.0, 0.0) == (actions.MAX_SPEED, 0.0)
    assert actions.clamp_twist(-3.0, 50.0) == (0.0, actions.YAW_RATE)
    assert actions.clamp_twist(2.5, -1e308) == (2.5, -actions.YAW_RATE)
    assert actions.clamp_twist(1.5, 0.3) == (1.5, 0.3)


def test_a_finite_cmd_vel_outside_the_twist_semantics_is_acted_on_and_recorded_clamped(tmp_path):
    """Item 4: a cmd_vel of linear.x 5000 or 1e308 was recorded as such, and nac-train refused the whole
    bag; now every step record holds the clamped set-point the car was given (sim/actions.py's rule)."""
    sent = [(5000.0, 0.0), (1e308, 0.0), (2.0, 50.0), (2.0, -1e308), (-3.0, 0.0), (1.5, 0.5)]
    result = _against_lockstep_sim(tmp_path, OUT_OF_RANGE, json.dumps(sent))
    assert [(lx, az) for lx, az, _ in result["steps"]] == [(4.0, 0.0), (4.0, 0.0), (2.0, 1.2), (2.0, -1.2),
                                                          (0.0, 0.0), (1.5, 0.5)], result
    # decoded from the clamped Twist (index 3·steer + throttle): 4 after 0 accelerates (3), 4 after 4 holds (4),
    # 2 after 4 brakes turning left (2), 2 after 2 holds turning right (7); unclamped, 1e308 after 4 would accelerate
    assert [a for _, _, a in result["steps"]][:4] == [3, 4, 2, 7], result
    log = (tmp_path / "sim.log").read_text()
    assert "is outside the Twist semantics" in log and "Traceback" not in log


def _run(script: str, arg, env) -> dict:
    out = subprocess.run([sys.executable, "-c", script, str(arg)], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _against_lockstep_sim(tmp_path, script: str, arg) -> dict:
    """Run a client script against a fresh lock-step sim_node; the sim must stop cleanly after."""
    env = ros_env()
    log = tmp_path / "sim.log"
    sim = start_node("sim_node", "mode:=lockstep", env=env, log=log)
    try:
        wait_for(lambda: log_has(log, "sim_node ready"), 120, "the sim to start")
        return _run(script, arg, env)
    finally:
        assert stop(sim, signal.SIGINT) == 0


def test_100_concurrent_resets_are_all_answered(tmp_path):
    result = _against_lockstep_sim(tmp_path, RESET_CLIENT, 100)
    episodes = sorted(int(m.split()[1]) for m in result["messages"])
    missing = sorted(set(range(1, 101)) - set(episodes))
    warnings = [line for line in (tmp_path / "sim.log").read_text().splitlines() if "failed to send" in line]
    assert result["answered"] == 100, f"episodes {missing} unanswered after {result['seconds']:.1f} s; {warnings}"
    assert episodes == list(range(1, 101))  # served one at a time, each a new episode


def test_lockstep_burst_steps_once_per_twist(tmp_path):
    result = _against_lockstep_sim(tmp_path, BURST, 50)
    assert result == {"steps": 50, "actions": [4]}, result


@pytest.mark.slow  # 16 s of resets, guarding no break_on_purpose entry: the full suite runs it
def test_rss_stays_flat_over_1000_resets():
    env = TrackEnv(obs_mode="pixels")
    try:
        for i in range(100):
            env.reset(seed=i)  # warm up: the world, the renderer's buffers, the allocator's pools
        start = rss_mb()
        for i in range(100, 1100):
            env.reset(seed=i)
        grown = rss_mb() - start
    finally:
        env.close()
    # rebuilding the world on every reset grew 0.30 MB per reset (300 MB here); now a few MB in all
    assert grown < 10.0, f"RSS grew {grown:.1f} MB over 1000 resets"


def _episode(env: TrackEnv, seed: int, steps: int = 60) -> list:
    env.reset(seed=seed)
    actions = np.random.default_rng(7).integers(0, 9, size=steps)
    trace = []
    for a in actions:
        obs, reward, term, trunc, _ = env.step(int(a))
        trace.append((env.car_pose(), float(reward), obs.tobytes()))
        if term or trunc:
            break
    return trace


def test_a_reset_world_drives_exactly_like_a_fresh_one():
    fresh = TrackEnv(obs_mode="pixels")
    used = TrackEnv(obs_mode="pixels")
    try:
        reference = _episode(fresh, 5)
        for seed in (0, 1, 2):
            _episode(used, seed, steps=30)  # crashes and contacts in earlier episodes
        assert _episode(used, 5) == reference
        used.world._car_loads = car.CAR_LOADS_PER_WORLD  # the next reset rebuilds the whole world
        assert _episode(used, 5) == reference
        assert used.world._car_loads == 1
    finally:
        fresh.close()
        used.close()
