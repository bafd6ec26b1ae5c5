"""Ctrl-C at an arbitrary moment stops a node cleanly, even while it is busy taking messages.

A node's SIGINT used to raise Python's KeyboardInterrupt wherever the main thread was; inside rclpy's
message conversion pybind11 turns it into "RuntimeError: Unable to convert call argument '0'" and the node
exited 1 (CI, cockpit_node and policy_node under nac-loop). Here a flood publisher (test/flood.py, camera
frames and odometry back to back) keeps the node taking messages, and each run sends SIGINT at a random
moment from the node's "ready" line (logged at the end of its construction, before the first spin) to
well into spinning. A Ctrl-C while the node still imports (torch, rosbags' type store) is Python's own
KeyboardInterrupt traceback, before any of our code runs; that is not covered. Before the fix, 2 of 12
such cockpit_node stops failed.
"""
import random
import signal
import subprocess
import sys

import pytest
from rosgraph import ROOT, log_has, ros_env, start_node, wait_for

STOPS = 10


@pytest.fixture
def flood():
    env = ros_env()
    proc = subprocess.Popen([sys.executable, str(ROOT / "test" / "flood.py")], env=env, stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "flooding"
        yield env
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("node", ["cockpit_node", "policy_node"])
def test_ctrl_c_during_a_message_flood_exits_0_without_a_traceback(flood, node, tmp_path, state_policy):
    params = {"cockpit_node": ["port:=0"], "policy_node": [f"checkpoint:={state_policy}", "wait_for_subscribers:=0"]}
    ready = {"cockpit_node": "cockpit at http", "policy_node": "policy_node ready"}[node]
    rng = random.Random(node)
    for i in range(STOPS):
        log = tmp_path / f"{node}{i}.log"
        proc = start_node(node, *params[node], env=flood, log=log)
        wait_for(lambda: log_has(log, ready) or proc.poll() is not None, 120, f"{node}'s ready line")
        try:
            proc.wait(timeout=3.0 * rng.random())
        except subprocess.TimeoutExpired:
            pass
        assert proc.poll() is None, f"{node} ended before Ctrl-C: {log.read_text()[-2000:]}"
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(60)
        text = log.read_text()
        assert rc == 0 and "Traceback" not in text, f"stop {i}: {node} exit {rc}\n{text[-3000:]}"
