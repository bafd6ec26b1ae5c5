"""teleop_node through a real terminal (tmux send-keys), its commands recorded by recorder_node."""
import shlex
import shutil
import signal
import subprocess
import sys
import time

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from rosgraph import ROOT, ros_env, start_node, stop, tmux, wait_for
from sim import actions

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (.ci/run installs it)")


def test_keys_drive_actions_and_timeout_returns_to_hold(tmp_path):
    env = ros_env()
    bag = tmp_path / "cmds"
    rec = start_node(
        "recorder_node", f"output:={bag}", "topics:=[cmd_vel,cmd_action]", "use_sim_time:=false",
        env=env, log=tmp_path / "rec.log",
    )
    session = f"teleop{env['ROS_DOMAIN_ID']}_{int(time.time())}"
    exports = " ".join(f"{k}={shlex.quote(env[k])}" for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "PATH"))
    cmd = f"env {exports} {shlex.quote(sys.executable)} -m nac_ros.nodes.teleop_node --ros-args -p key_timeout:=0.6"
    tmux("new-session", "-d", "-s", session, "-x", "160", "-y", "10", "-c", str(ROOT), cmd)
    try:
        wait_for(lambda: "set-point" in tmux("capture-pane", "-p", "-t", session), 30, "teleop status line")
        wait_for(lambda: b"subscribed /cmd_action" in (tmp_path / "rec.log").read_bytes(), 30, "recorder")
        def screen_shows(text: str) -> bool:
            return text in tmux("capture-pane", "-p", "-t", session)

        for _ in range(4):  # hold "w" for ~1.2 s (input pacing, a held key): accelerate ticks
            tmux("send-keys", "-t", session, "w")
            time.sleep(0.3)
        wait_for(lambda: screen_shows("straight+hold"), 30, "key timeout -> straight+hold")
        for _ in range(3):  # hold left arrow
            tmux("send-keys", "-t", session, "Left")
            time.sleep(0.3)
        screen = tmux("capture-pane", "-p", "-t", session)
        assert "left+hold" in screen or "straight+hold" in screen, screen
        wait_for(lambda: screen_shows("straight+hold"), 30, "key timeout -> straight+hold again")
        tmux("send-keys", "-t", session, "q")
        wait_for(lambda: session not in subprocess.run(["tmux", "ls"], capture_output=True, text=True).stdout, 15, "teleop exit")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
        stop(rec, signal.SIGINT)

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        msgs = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    seq = [m.data for topic, m in msgs if topic == "/cmd_action"]
    twists = [m for topic, m in msgs if topic == "/cmd_vel"]
    accel, hold, left = actions.action_index(1, 0), actions.action_index(1, 1), actions.action_index(0, 1)
    assert accel in seq and left in seq and hold in seq
    # order: accelerate block, then hold (timeout), then left, then hold again
    first_accel, first_left = seq.index(accel), seq.index(left)
    assert first_accel < first_left
    assert hold in seq[first_accel:first_left] and seq[-1] == hold
    # 5 Hz: several accelerate ticks raised the set-point by SPEED_STEP each, then it holds
    speeds = [t.linear.x for t in twists]
    n_accel = seq.count(accel)
    assert n_accel >= 3
    assert max(speeds) == pytest.approx(min(n_accel * actions.SPEED_STEP, actions.MAX_SPEED))
    assert any(t.angular.z == pytest.approx(actions.YAW_RATE) for t in twists)


def test_set_point_restarts_with_each_episode_and_the_status_line_says_why_it_ended(tmp_path):
    """Holding accelerate through an episode end: the next episode starts from rest (its first
    command is one SPEED_STEP), not at the old speed; the status line shows episode, return, reason."""
    import json

    from rosgraph import log_has

    env = ros_env()
    bag = tmp_path / "bag"
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=tmp_path / "rec.log")
    sim = start_node("sim_node", "mode:=lockstep", "time_limit:=12", env=env, log=tmp_path / "sim.log")
    session = f"teleop_ep{env['ROS_DOMAIN_ID']}_{int(time.time())}"
    exports = " ".join(f"{k}={shlex.quote(env[k])}" for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "PATH"))
    cmd = f"env {exports} {shlex.quote(sys.executable)} -m nac_ros.nodes.teleop_node --ros-args -p wait_for_subscribers:=2"
    try:
        wait_for(lambda: log_has(tmp_path / "sim.log", "sim_node ready"), 60, "sim start")
        wait_for(lambda: log_has(tmp_path / "rec.log", "subscribed /cmd_action"), 30, "recorder")
        tmux("new-session", "-d", "-s", session, "-x", "200", "-y", "10", "-c", str(ROOT), cmd)
        wait_for(lambda: "set-point" in tmux("capture-pane", "-p", "-t", session), 30, "teleop status line")
        # hold "w" (a key press every 0.1 s, as a terminal repeats a held key) through three episode ends
        # (and until the status line shows why the last one ended); then q at once, while "w" still holds,
        # so that no episode starts with the hold that follows the key timeout
        def done() -> bool:
            return log_has(tmp_path / "sim.log", "episode 2 ended") and \
                "(time_limit)" in tmux("capture-pane", "-p", "-t", session)

        deadline = time.monotonic() + 120
        while not done() and time.monotonic() < deadline:
            tmux("send-keys", "-t", session, "w")
            time.sleep(0.1)
        screen = tmux("capture-pane", "-p", "-t", session)
        assert "episode" in screen and "(time_limit)" in screen, screen
        tmux("send-keys", "-t", session, "q")
        wait_for(lambda: session not in subprocess.run(["tmux", "ls"], capture_output=True, text=True).stdout, 15, "teleop exit")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
        stop(sim, signal.SIGINT)
        stop(rec, signal.SIGINT)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        records = [json.loads(reader.deserialize(raw, c.msgtype).data)
                   for c, _, raw in reader.messages() if c.topic == "/episode/step"]
    starts = [r for r in records if r["step"] == 0 and r["episode"] >= 1]
    assert len(starts) >= 2, [(r["episode"], r["step"]) for r in records]
    # every later episode's first command starts from rest: accelerate from 0 is one SPEED_STEP
    assert all(r["linear_x"] == pytest.approx(actions.SPEED_STEP) for r in starts), [r["linear_x"] for r in starts]
    assert max(r["linear_x"] for r in records) >= 3 * actions.SPEED_STEP  # it did speed up within episodes
