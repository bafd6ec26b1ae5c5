"""sim_node with teleop_node and recorder_node as real processes on a private DDS domain."""
import json
import math
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags.schema import stamp_ns
from rosgraph import ROOT, log_has, ros_env, start_node, stop, wait_for, wait_sim_idle
from sim import actions

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def read_bag(path):
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (.ci/run installs it)")
def test_lockstep_sim_teleop_recorder_bag_holds_every_step(tmp_path):
    env = ros_env()
    bag = tmp_path / "bag"
    rec_log, sim_log = tmp_path / "rec.log", tmp_path / "sim.log"
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=rec_log)
    sim = None
    session = f"simtel{env['ROS_DOMAIN_ID']}_{int(time.time())}"
    try:
        wait_for(lambda: log_has(rec_log, "recording"), 30, "recorder start")
        sim = start_node("sim_node", "mode:=lockstep", "seed:=3", env=env, log=sim_log)
        # the sim re-sends its first observation while idle, so the recorder gets it whenever it matched
        wait_for(lambda: log_has(rec_log, "first message on /camera/image_raw"), 60, "first image in the recorder")
        exports = " ".join(f"{k}={shlex.quote(env[k])}" for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "PATH"))
        cmd = (f"env {exports} {shlex.quote(sys.executable)} -m nac_ros.nodes.teleop_node "
               "--ros-args -p wait_for_subscribers:=2 -p key_timeout:=0.6")
        subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "160", "-y", "10", "-c", str(ROOT), cmd], check=True)
        wait_for(lambda: "set-point" in subprocess.run(["tmux", "capture-pane", "-p", "-t", session],
                                                       capture_output=True, text=True).stdout, 60, "teleop driving")
        def screen() -> str:
            return subprocess.run(["tmux", "capture-pane", "-p", "-t", session], capture_output=True, text=True).stdout

        for _ in range(8):  # ~2.4 s of "w" (input pacing, a held key): the car accelerates
            subprocess.run(["tmux", "send-keys", "-t", session, "w"], check=True)
            time.sleep(0.3)
        wait_for(lambda: "straight+hold" in screen(), 30, "the key timeout: straight+hold")
        subprocess.run(["tmux", "send-keys", "-t", session, "q"], check=True)
        wait_for(lambda: session not in subprocess.run(["tmux", "ls"], capture_output=True, text=True).stdout, 15, "teleop exit")
        wait_sim_idle(env)  # the last step's messages went out a republish period ago
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
        assert stop(rec, signal.SIGINT) == 0, rec_log.read_text()
        if sim is not None:
            assert stop(sim, signal.SIGINT) == 0, sim_log.read_text()

    msgs = read_bag(bag)
    steps = [json.loads(m.data) for topic, _, m in msgs if topic == "/episode/step"]
    commands = [m for topic, _, m in msgs if topic == "/cmd_vel"]
    indices = [m.data for topic, _, m in msgs if topic == "/cmd_action"]
    rewards = [m.data for topic, _, m in msgs if topic == "/reward"]
    image_stamps = sorted({stamp_ns(m.header) for topic, _, m in msgs if topic == "/camera/image_raw"})
    n = len(steps)
    assert n >= 10, f"only {n} steps recorded"
    # every step: one command, one index, one reward, and an image before and after it
    assert len(commands) == len(indices) == len(rewards) == n
    assert len(image_stamps) == n + 1
    assert [s["step"] for s in steps] == list(range(n)) and {s["episode"] for s in steps} == {0}
    assert [s["obs_stamp_ns"] for s in steps] == image_stamps[:-1]
    assert [s["next_obs_stamp_ns"] for s in steps] == image_stamps[1:]
    assert image_stamps == [i * 200_000_000 for i in range(n + 1)]  # 5 Hz sim time
    assert rewards == pytest.approx([s["reward"] for s in steps], rel=1e-6)  # Float32 vs JSON double
    assert [s["action"] for s in steps] == indices  # the index the sender published, kept losslessly
    accelerate = actions.action_index(1, 0)
    assert indices.count(accelerate) >= 4 and accelerate in indices[:3]
    assert max(c.linear.x for c in commands) >= 4 * actions.SPEED_STEP - 1e-9
    description = [json.loads(m.data) for topic, _, m in msgs if topic == "/track/description"]
    assert len(description) == 1 and description[0]["config"]["seed"] == 3
    odom = [m for topic, _, m in msgs if topic == "/odom"]
    assert odom[0].header.frame_id == "odom" and odom[0].child_frame_id == "base_link"
    assert max(m.twist.twist.linear.x for m in odom) > 0.5  # it really drove
    # episode k starts where nac-train's in-process fine-tuning starts its episode k (sim.env.episode_seed)
    from sim.env import TrackEnv, episode_seed

    reference = TrackEnv.from_description(description[0], "state", "lane")
    reference.reset(seed=episode_seed(3, 0))
    x, y, _ = reference.car_pose()
    reference.close()
    assert (odom[0].pose.pose.position.x, odom[0].pose.pose.position.y) == pytest.approx((x, y), abs=1e-6)


def test_sigint_mid_recording_leaves_readable_bag(tmp_path):
    env = ros_env()
    bag = tmp_path / "bag"
    rec_log = tmp_path / "rec.log"
    sim = start_node("sim_node", "mode:=realtime", "image_size:=64", "image_encoding:=rgb8", env=env,
                     log=tmp_path / "sim.log")
    rec = start_node("recorder_node", f"output:={bag}", "storage:=sqlite3", env=env, log=rec_log)
    try:
        wait_for(lambda: log_has(rec_log, "first message on /camera/image_raw"), 60, "images in the recorder")
        for _ in range(3):  # three re-sends of the first observation (0.5 s apart) after that
            wait_sim_idle(env)
        assert stop(rec, signal.SIGINT) == 0, rec_log.read_text()
    finally:
        stop(rec)
        stop(sim)
    msgs = read_bag(bag)
    images = [m for topic, _, m in msgs if topic == "/camera/image_raw"]
    # Nobody drives, so the sim waits and re-sends its first observation every republish_period (0.5 s)
    assert len(images) >= 3
    assert {stamp_ns(m.header) for m in images} == {0} and not [t for t, _, _ in msgs if t == "/episode/step"]
    assert (images[0].height, images[0].width, images[0].encoding, images[0].step) == (64, 64, "rgb8", 64 * 3)
    assert len(images[0].data) == 64 * 64 * 3
    assert "closed" in rec_log.read_text()


def test_bad_parameter_is_one_clear_line(tmp_path):
    sim = start_node("sim_node", "mode:=fast", env=ros_env(), log=tmp_path / "sim.log")
    assert sim.wait(60) == 2
    log = (tmp_path / "sim.log").read_text()
    assert "'mode'" in log and "fast" in log and "Traceback" not in log


@pytest.mark.parametrize("node, expected", [
    ("sim_node", "command_timeout"), ("recorder_node", "output"), ("cockpit_node", "bag_dir"),
    ("teleop_node", "key_timeout"), ("policy_node", "checkpoint"),
])
def test_help_prints_usage_and_starts_nothing(node, expected):
    """Every node's --help (run_node in nodes/common.py): its docstring, exit 0, no traceback."""
    out = subprocess.run([sys.executable, "-m", f"nac_ros.nodes.{node}", "--help"], env=ros_env(),
                         capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith(f"{node}:") or f"\n{node}:" in out.stdout, out.stdout[:300]
    assert expected in out.stdout and "Traceback" not in out.stderr
    assert "ready" not in out.stdout + out.stderr and "recording" not in out.stderr


# A real-time driver in its own process: phases of commands, what the sim stepped in each, services.
REALTIME_CLIENT = r"""
import json, sys, time, rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile

rclpy.init(); node = rclpy.create_node("test_realtime_driver")
pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
steps, odom = [], []
# Messages are placed in the phases by their DDS source timestamp (when the sim wrote them, system
# clock), not by when they arrived here: a late delivery on a loaded machine cannot move a step.
node.create_subscription(String, topics.EPISODE_STEP.name,
                         lambda m, info: steps.append((info["source_timestamp"] * 1e-9, json.loads(m.data))),
                         profile(topics.EPISODE_STEP))
node.create_subscription(Odometry, topics.ODOM.name, lambda m, info: odom.append(
    (info["source_timestamp"] * 1e-9, m.twist.twist.linear.x, m.pose.pose.position.x, m.pose.pose.position.y,
     m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)), profile(topics.ODOM))
reset, pause = node.create_client(Trigger, "reset"), node.create_client(SetBool, "pause")
assert reset.wait_for_service(timeout_sec=30) and pause.wait_for_service(timeout_sec=30)

def spin_for(seconds, speed=None):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if speed is not None:
            cmd = Twist(); cmd.linear.x = speed; pub.publish(cmd)
        until = min(end, time.monotonic() + 0.2)
        while time.monotonic() < until:
            rclpy.spin_once(node, timeout_sec=0.01)

def call(client, request):
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=10)
    return future.result()

phases = {}
def phase(name, seconds, speed=None):
    t0 = time.time(); spin_for(seconds, speed); phases[name] = (t0, time.time())

spin_for(1.0)
phase("idle_at_start", 2.0)             # nobody drives
phase("drive", 2.5, 1.0)                # 1 m/s
phase("no_commands", 4.0)               # the driver went away
phase("brake_to_zero", 6.0, 0.0)        # a driver who keeps the car still
r = call(reset, Trigger.Request())
phase("after_reset", 1.0)
paused = call(pause, SetBool.Request(data=True))
phase("paused", 1.5, 1.0)
call(pause, SetBool.Request(data=False))
phase("resumed", 1.5, 1.0)
print(json.dumps({"phases": phases, "steps": steps, "odom": odom, "reset": [r.success, r.message],
                  "paused": paused.message}), flush=True)
"""


def test_realtime_waits_while_no_driver_is_active_pauses_and_resets(tmp_path):
    """The waiting rule of sim_node's docstring: no steps while nobody drives, nor while the car stands
    still with a zero set-point; none while paused; the world freezes and continues."""
    env = ros_env()
    sim_log = tmp_path / "sim.log"
    # no obstacles and a slow straight drive: the episode cannot end by itself while we watch
    sim = start_node("sim_node", "mode:=realtime", "command_timeout:=1.0", "n_obstacles:=0", env=env, log=sim_log)
    try:
        out = subprocess.run([sys.executable, "-c", REALTIME_CLIENT], env=env, capture_output=True, text=True,
                             timeout=180)
        assert out.returncode == 0, out.stderr
    finally:
        assert stop(sim) == 0, sim_log.read_text()
    result = json.loads(out.stdout.splitlines()[-1])
    phases, odom = result["phases"], result["odom"]

    def steps_in(name, skip=0.0):
        t0, t1 = phases[name]
        return [s for t, s in result["steps"] if t0 + skip <= t < t1]

    def odom_in(name, skip=0.0):
        t0, t1 = phases[name]
        return [o for o in odom if t0 + skip <= o[0] < t1]

    assert steps_in("idle_at_start") == []  # standing idle is not an episode
    driven = steps_in("drive")
    assert len(driven) >= 8 and max(o[1] for o in odom_in("drive")) > 0.8
    # no command for command_timeout (1 s): no steps, and the re-sent observation stays the same
    # (1 s without a command, then the next 5 Hz tick: 1.2 s; 2 s leaves a loaded sim 0.8 s more)
    frozen = odom_in("no_commands", skip=2.0)
    assert steps_in("no_commands", skip=2.0) == [] and len(frozen) >= 2
    assert len({(o[2], o[3], o[4]) for o in frozen}) == 1 and frozen[0][1] > 0.5  # frozen mid-drive
    # set-point 0: the car brakes to a stop, then the sim waits although commands keep coming
    assert len(steps_in("brake_to_zero")) >= 1 and steps_in("brake_to_zero", skip=4.0) == []
    assert abs(odom_in("brake_to_zero")[-1][1]) < 0.05
    assert not any(s["termination_reason"] == "stuck" for _, s in result["steps"])
    assert result["reset"][0] and result["reset"][1].startswith("episode ")
    first = odom_in("after_reset")[0]
    assert math.hypot(first[2] - odom[0][2], first[3] - odom[0][3]) < 1.0  # back at the start line
    # no step after the one the pause reply names (a record still in flight may arrive during the window)
    match = re.fullmatch(r"paused in episode (\d+) after (\d+) steps", result["paused"])
    assert match, result["paused"]
    paused_at = (int(match[1]), int(match[2]))
    assert [s for s in steps_in("paused") if (s["episode"], s["step"] + 1) > paused_at] == []
    resumed = steps_in("resumed")
    assert len(resumed) >= 4 and resumed[0]["step"] == 0  # the new episode started with the first command
    log = sim_log.read_text()
    assert "paused" in log and "resumed" in log
    episode0 = [s for _, s in result["steps"] if s["episode"] == 0]
    assert f"episode 0 ended: {len(episode0)} steps, return {sum(s['reward'] for s in episode0):.2f}, reason reset" in log


SET_PARAMS_CLIENT = r"""
import json, sys, rclpy
from geometry_msgs.msg import Twist
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("test_params")
client = node.create_client(SetParameters, "/sim_node/set_parameters")
assert client.wait_for_service(timeout_sec=30)
def value(v):
    if isinstance(v, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v)
    if isinstance(v, str):
        return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)
    return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v)
out = {}
for name, v in [("rate_hz", 10.0), ("mode", "lockstep"), ("seed", 4), ("command_timeout", 2.5),
                ("command_timeout", -1.0), ("camera_frame", "cam2")]:
    future = client.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=value(v))]))
    rclpy.spin_until_future_complete(node, future, timeout_sec=10)
    r = future.result().results[0]
    out[f"{name}={v}"] = [r.successful, r.reason]
print(json.dumps(out), flush=True)
"""


LOCKSTEP_DRIVER = r"""
import json, time, rclpy
from geometry_msgs.msg import Twist
from std_msgs.msg import String
from std_srvs.srv import Trigger
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("test_lockstep_driver")
pub = node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(json.loads(m.data)), profile(topics.EPISODE_STEP))
reset = node.create_client(Trigger, "reset")
assert reset.wait_for_service(timeout_sec=30)
while pub.get_subscription_count() < 1:
    rclpy.spin_once(node, timeout_sec=0.05)
for k in range(7):
    cmd = Twist(); cmd.linear.x = 1.0; pub.publish(cmd)
    end = time.monotonic() + 10
    while len(got) <= k and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.01)
assert len(got) == 7, got
future = reset.call_async(Trigger.Request())
rclpy.spin_until_future_complete(node, future, timeout_sec=10)
assert future.result().success
"""


def test_fixed_parameters_are_refused_with_a_reason_and_episode_ends_are_logged(tmp_path):
    env = ros_env()
    sim_log = tmp_path / "sim.log"
    sim = start_node("sim_node", "mode:=lockstep", "time_limit:=5", "n_obstacles:=0", env=env, log=sim_log)
    try:
        out = subprocess.run([sys.executable, "-c", SET_PARAMS_CLIENT], env=env, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        # lock-step: 5 commands end episode 0 (time limit), 2 more start episode 1, then a reset
        wait_for(lambda: log_has(sim_log, "sim_node ready"), 60, "sim start")
        steps = subprocess.run([sys.executable, "-c", LOCKSTEP_DRIVER], env=env, capture_output=True, text=True,
                               timeout=120)
        assert steps.returncode == 0, steps.stderr
        wait_for(lambda: log_has(sim_log, "reason reset"), 30, "the reset's log line")
    finally:
        assert stop(sim) == 0, sim_log.read_text()
    results = json.loads(out.stdout.splitlines()[-1])
    for fixed in ("rate_hz=10.0", "mode=lockstep", "seed=4"):
        ok, reason = results[fixed]
        name = fixed.split("=")[0]
        assert not ok and f"parameter '{name}' cannot change at run time" in reason and "sim_node" in reason
    assert results["command_timeout=2.5"] == [True, ""] and results["camera_frame=cam2"][0]
    assert results["command_timeout=-1.0"][0] is False and "must be > 0" in results["command_timeout=-1.0"][1]
    log = sim_log.read_text()
    assert "episode 0 ended: 5 steps, return " in log and "reason time_limit" in log
    assert "episode 1 ended: 2 steps, return " in log and "reason reset" in log
