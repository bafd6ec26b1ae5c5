"""Property-based fuzzing (Hypothesis) of a live sim_node across processes, with a memory ceiling
over a short soak: any Twist (NaN, ±inf, 1e308, subnormal), any cmd_action byte and any interleaving
of reset / pause calls leave the node running, answering every service call, stepping on the next
well-formed command, with no traceback in its log and its RSS within a fixed margin of where it
started. The fuzzer is this test process (its own rclpy context); the sim is a real node process."""
from __future__ import annotations

import signal
import time

import rclpy
from geometry_msgs.msg import Twist
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from std_msgs.msg import String, UInt8
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
from rosgraph import log_has, ros_env, start_node, stop, wait_for

RSS_CEILING_MB = 60.0  # growth allowed over the soak (the old per-reset leak alone was 0.3 MB a reset)
EXAMPLES = 150

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 0.4, -0.4, 1e308, -1e308]))
twists = st.tuples(floats, floats, floats, floats, floats, floats)
events = st.lists(st.one_of(
    st.tuples(st.just("twist"), twists),
    st.tuples(st.just("action"), st.integers(0, 255)),
    st.tuples(st.just("reset"), st.none()),
    st.tuples(st.just("pause"), st.booleans()),
), min_size=1, max_size=12)


def _rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


class Fuzzer:
    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("fuzzer", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.twist = self.node.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))
        self.action = self.node.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
        self.reset = self.node.create_client(Trigger, "reset")
        self.pause = self.node.create_client(SetBool, "pause")
        self.steps = 0
        self.node.create_subscription(String, topics.EPISODE_STEP.name, self._on_step, profile(topics.EPISODE_STEP))

    def _on_step(self, _msg) -> None:
        self.steps += 1

    def call(self, client, request, timeout: float = 30.0):
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done() and future.result() is not None, f"{client.srv_name}: no answer within {timeout} s"
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _twist(values) -> Twist:
    msg = Twist()
    msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z = values
    return msg


def test_fuzzed_commands_and_services_never_kill_or_stall_sim_node(tmp_path, monkeypatch):
    env = ros_env()
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):  # this process joins the sim's graph
        monkeypatch.setenv(name, env[name])
    log = tmp_path / "sim.log"
    sim = start_node("sim_node", "mode:=lockstep", "time_limit:=30", env=env, log=log)
    fuzzer = Fuzzer()
    try:
        wait_for(lambda: log_has(log, "sim_node ready"), 120, "the sim to start")
        assert fuzzer.reset.wait_for_service(timeout_sec=60) and fuzzer.pause.wait_for_service(timeout_sec=60)
        deadline = time.monotonic() + 60
        while (fuzzer.twist.get_subscription_count() < 1 or fuzzer.node.count_publishers(topics.EPISODE_STEP.name) < 1) \
                and time.monotonic() < deadline:
            fuzzer.executor.spin_once(timeout_sec=0.05)  # matched both ways
        fuzzer.call(fuzzer.reset, Trigger.Request())
        start_rss = _rss_mb(sim.pid)

        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow])
        @given(events)
        def run(sequence):
            for kind, value in sequence:
                if kind == "twist":
                    fuzzer.twist.publish(_twist(value))
                elif kind == "action":
                    fuzzer.action.publish(UInt8(data=value))
                elif kind == "reset":
                    assert fuzzer.call(fuzzer.reset, Trigger.Request()).success
                else:
                    assert fuzzer.call(fuzzer.pause, SetBool.Request(data=value)).success
            # property: unpaused, a well-formed command steps the sim (it is alive and not stalled)
            assert fuzzer.call(fuzzer.pause, SetBool.Request(data=False)).success
            before = fuzzer.steps
            fuzzer.twist.publish(Twist())
            end = time.monotonic() + 30
            while fuzzer.steps <= before and time.monotonic() < end:
                fuzzer.executor.spin_once(timeout_sec=0.05)
            assert fuzzer.steps > before, "a well-formed Twist made no step"
            assert sim.poll() is None, log.read_text()[-2000:]

        run()
        grown = _rss_mb(sim.pid) - start_rss
    finally:
        fuzzer.close()
        rc = stop(sim, signal.SIGINT)
    text = log.read_text()
    assert rc == 0 and "Traceback" not in text, text[-3000:]
    assert grown < RSS_CEILING_MB, f"sim_node RSS grew {grown:.1f} MB over the soak"
