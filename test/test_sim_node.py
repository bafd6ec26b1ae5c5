"""sim_node with teleop_node and recorder_node as real processes on a private DDS domain."""
import json
import math
import shlex
import shutil
import signal
import subprocess
import sys
import time

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph import ROOT, log_has, ros_env, start_node, stop, wait_for

from nac_ros.bags.schema import stamp_ns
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
        for _ in range(8):  # ~2.4 s of "w": the car accelerates
            subprocess.run(["tmux", "send-keys", "-t", session, "w"], check=True)
            time.sleep(0.3)
        time.sleep(1.0)
        subprocess.run(["tmux", "send-keys", "-t", session, "q"], check=True)
        wait_for(lambda: session not in subprocess.run(["tmux", "ls"], capture_output=True, text=True).stdout, 15, "teleop exit")
        time.sleep(1.0)  # let the last step's messages arrive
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


def test_sigint_mid_recording_leaves_readable_bag(tmp_path):
    env = ros_env()
    bag = tmp_path / "bag"
    rec_log = tmp_path / "rec.log"
    sim = start_node("sim_node", "mode:=realtime", "image_size:=64", "image_encoding:=rgb8", env=env,
                     log=tmp_path / "sim.log")
    rec = start_node("recorder_node", f"output:={bag}", "storage:=sqlite3", env=env, log=rec_log)
    try:
        wait_for(lambda: log_has(rec_log, "first message on /camera/image_raw"), 60, "images in the recorder")
        time.sleep(2.0)
        assert stop(rec, signal.SIGINT) == 0, rec_log.read_text()
    finally:
        stop(rec)
        stop(sim)
    msgs = read_bag(bag)
    images = [m for topic, _, m in msgs if topic == "/camera/image_raw"]
    assert len(images) >= 5
    assert (images[0].height, images[0].width, images[0].encoding, images[0].step) == (64, 64, "rgb8", 64 * 3)
    assert len(images[0].data) == 64 * 64 * 3
    assert "closed" in rec_log.read_text()


def test_bad_parameter_is_one_clear_line(tmp_path):
    sim = start_node("sim_node", "mode:=fast", env=ros_env(), log=tmp_path / "sim.log")
    assert sim.wait(60) == 2
    log = (tmp_path / "sim.log").read_text()
    assert "'mode'" in log and "fast" in log and "Traceback" not in log


def test_realtime_holds_then_brakes_without_commands_and_resets(tmp_path):
    env = ros_env()
    # no obstacles and a slow straight drive: the episode cannot end by itself while we watch
    sim = start_node("sim_node", "mode:=realtime", "command_timeout:=1.0", "n_obstacles:=0", env=env,
                     log=tmp_path / "sim.log")
    try:
        out = subprocess.run(
            [sys.executable, str(ROOT / "test" / "ros_client.py"), "drive", "--speed", "1.0", "--drive-s", "2.5",
             "--idle-s", "5.0"],
            env=env, capture_output=True, text=True, timeout=120,
        )
        assert out.returncode == 0, out.stderr
    finally:
        assert stop(sim) == 0, (tmp_path / "sim.log").read_text()
    result = json.loads(out.stdout.splitlines()[-1])
    # (an idle real-time sim also ends episodes by itself: "stuck" after 5 s without progress)
    assert result["reset"]["success"] and result["reset"]["message"].startswith("episode ")
    odom = result["odom"]
    t_stop = result["t_stop"]
    def speed_at(t):
        return min(odom, key=lambda o: abs(o[0] - t))[1]
    assert speed_at(t_stop) > 0.8  # tracking the 1 m/s set-point
    assert abs(speed_at(t_stop + 1.5) - speed_at(t_stop)) < 0.2  # idle < 2 timeouts: holds its speed
    assert speed_at(t_stop + 4.8) < 0.5 * speed_at(t_stop)  # then brakes
    # the reset put the car back near the start line
    last = odom[-1]
    assert math.hypot(last[2] - odom[0][2], last[3] - odom[0][3]) < 1.0
