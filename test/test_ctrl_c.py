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


IDLE_SPIN = r"""
import threading, time, rclpy
from nac_ros.nodes.common import SPIN_WAKE_S, spin_until_stopped
rclpy.init()
node = rclpy.create_node("idle")  # no timer, no subscription: nothing but a signal's wake-up ends its wait
noted = []
threading.Timer(0.3, lambda: noted.append(2)).start()  # a signal noted without waking the executor
t = time.monotonic()
spin_until_stopped(node, noted)
print(time.monotonic() - t, SPIN_WAKE_S)
"""


def test_a_noted_signal_ends_the_spin_even_when_the_executor_missed_its_wake_up():
    """A cockpit_node on a silent graph once ignored Ctrl-C for good (1 in ~50 stops): py-spy showed its
    main thread still in rcl_wait inside rclpy.spin 20 s after the SIGINT. A steady timer wakes the spin,
    so a signal that run_node noted ends it within SPIN_WAKE_S even if the signal's wake-up never comes."""
    out = subprocess.run([sys.executable, "-c", IDLE_SPIN], env=ros_env(), capture_output=True, text=True, timeout=30,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    took, wake = map(float, out.stdout.split())
    assert took < 0.3 + wake + 1.0, f"the spin took {took:.2f} s to notice the noted signal"


SIGNAL_THREAD = r"""
import os, signal, rclpy
from rclpy.signals import get_current_signal_handlers_options
from nac_ros.nodes.common import run_node
seen = {}
def make_node():
    node = rclpy.create_node("signalled")
    node.create_timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT))  # an ordinary Ctrl-C, once spinning
    return node
def on_shutdown(node):
    seen["handlers"] = get_current_signal_handlers_options().name
rc = run_node(make_node, ["signalled"], on_shutdown=on_shutdown)
print(rc, seen["handlers"])
"""


def test_the_teardown_after_a_signal_starts_once_rclpys_signal_thread_is_done():
    """rclpy's signal thread shuts the context down and triggers guard conditions that a node's teardown
    frees; run_node joins it (by uninstalling rclpy's handlers) before the teardown. A sim_node once
    exited -11 on an ordinary SIGINT on a loaded machine, which this race may explain."""
    out = subprocess.run([sys.executable, "-c", SIGNAL_THREAD], env=ros_env(), capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    # At the teardown rclpy's handlers are gone: its thread was joined. (Without the join, 3 of 12 runs
    # reached the teardown with the context still up, i.e. before that thread had done its work.)
    assert out.stdout.split() == ["0", "NO"], out.stdout + out.stderr


def test_a_node_that_crashes_in_native_code_prints_its_python_stack(tmp_path):
    log = tmp_path / "cockpit.log"
    proc = start_node("cockpit_node", "port:=0", env=ros_env(), log=log)
    try:
        wait_for(lambda: log_has(log, "cockpit at http") or proc.poll() is not None, 120, "cockpit_node's ready line")
        proc.send_signal(signal.SIGSEGV)  # what a crash in DDS, PyBullet or torch raises
        rc = proc.wait(60)
    finally:
        proc.kill()
    text = log.read_text()
    assert rc == -signal.SIGSEGV, text[-2000:]
    assert "Fatal Python error: Segmentation fault" in text and "most recent call first" in text, text[-2000:]
