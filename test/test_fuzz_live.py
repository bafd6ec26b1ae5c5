"""Property-based fuzzing (Hypothesis) of live nodes across processes. sim_node, with a memory ceiling
over a short soak: any Twist (NaN, ±inf, 1e308, subnormal), any cmd_action byte and any interleaving
of reset / pause calls leave the node running, answering every service call, stepping on the next
well-formed command, with no traceback in its log and its RSS within a fixed margin of where it
started. policy_node (state and pixels) and cockpit_node (with a page connected): a few hundred hostile
messages on every topic each reads (the strategies of test_fuzz_messages.py) leave it running, with no
traceback, acting on the next well-formed input after every batch (0 deaths, 0 silent stops). The
fuzzer is this test process (its own rclpy context); the nodes are real node processes."""
from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import Twist
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from std_msgs.msg import String, UInt8
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
from rosgraph import log_has, ros_env, rss_mb, start_node, stop, wait_for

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
        start_rss = rss_mb(sim.pid)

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
        grown = rss_mb(sim.pid) - start_rss
    finally:
        fuzzer.close()
        rc = stop(sim, signal.SIGINT)
    text = log.read_text()
    assert rc == 0 and "Traceback" not in text, text[-3000:]
    assert grown < RSS_CEILING_MB, f"sim_node RSS grew {grown:.1f} MB over the soak"


# --- policy_node and cockpit_node: hostile messages on every topic they read ---------------------------
# The strategies of the in-process fuzzing (test_fuzz_messages.py); here a few hundred of their messages
# go over DDS to the real node processes, each batch followed by a well-formed probe that must be acted on.
LIVE_EXAMPLES = 80  # batches per node, up to 6 messages each (~300 messages)
# no shrinking: a dead node answers nothing, so a shrunk batch only repeats the failure, 20 s a try
LIVE = settings(max_examples=LIVE_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck),
                phases=[Phase.explicit, Phase.reuse, Phase.generate])


class Graph:
    """This test process on the nodes' graph (own rclpy context): publishers of everything policy_node and
    cockpit_node read, and the commands policy_node sends."""

    def __init__(self) -> None:
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import CompressedImage, Image

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("live_fuzzer", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        pub = self.node.create_publisher
        self.step = pub(String, topics.EPISODE_STEP.name, profile(topics.EPISODE_STEP))
        self.track = pub(String, topics.TRACK_DESCRIPTION.name, profile(topics.TRACK_DESCRIPTION))
        self.odom = pub(Odometry, topics.ODOM.name, profile(topics.ODOM))
        self.image = pub(Image, topics.IMAGE.name, profile(topics.IMAGE))
        self.compressed = pub(CompressedImage, topics.IMAGE_COMPRESSED.name, profile(topics.IMAGE_COMPRESSED))
        self.actions: list[int] = []
        self.node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: self.actions.append(m.data),
                                      profile(topics.CMD_ACTION))
        self.node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: None, profile(topics.CMD_VEL))
        self.clock = 10_000_000_000

    def stamp(self, msg):
        self.clock += 200_000_000
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self.clock, 1_000_000_000)
        return msg

    def spin(self, seconds: float, until=lambda: False) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return until()

    def publish(self, kind: str, msg) -> None:
        if kind == "record":
            self.step.publish(String(data=msg))
        elif kind == "track":
            self.track.publish(String(data=msg))
        elif kind == "odom":
            self.odom.publish(self.stamp(msg))
        elif hasattr(msg, "encoding"):
            self.image.publish(self.stamp(msg))
        else:
            self.compressed.publish(msg)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _probe_until(graph: Graph, send, answered, what: str, deadline_s: float = 20.0) -> None:
    """Send a well-formed input until it is answered: the camera is best effort, so a probe may be lost in
    transit (sent again, newly stamped); a node that stopped never answers."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        send()
        if graph.spin(1.0, answered):
            return
    raise AssertionError(f"no answer to a well-formed {what} within {deadline_s:.0f} s: a silent stop")


def _hostile_batches(mode: str):
    import test_fuzz_messages as fm

    kinds = [st.tuples(st.just("record"), st.one_of(fm.records(), fm.json_like_text))]
    if mode in ("state", "cockpit"):
        kinds += [st.tuples(st.just("track"), st.one_of(fm.descriptions(), fm.json_like_text)),
                  st.tuples(st.just("odom"), fm.odometries)]
    if mode in ("pixels", "cockpit"):
        kinds += [st.tuples(st.just("image"), fm.images)]
    if mode == "pixels":
        kinds += [st.tuples(st.just("image"), fm.compressed_images)]
    return st.lists(st.one_of(*kinds), min_size=1, max_size=6)


def _node_survived(proc, log) -> str:
    rc = stop(proc, signal.SIGINT)
    text = log.read_text()
    assert rc == 0 and "Traceback" not in text, text[-3000:]
    return text


@pytest.mark.parametrize("mode", ["state", "pixels"])
def test_fuzzed_messages_never_kill_or_silence_policy_node(tmp_path, monkeypatch, mode, state_policy):
    """policy_node (state: records, descriptions, odometry; pixels: records, Image and CompressedImage
    fields) as a real process: after each hostile batch the next well-formed observation gets a command."""
    import test_fuzz_messages as fm
    from test_fuzz_messages import odometry

    env = ros_env()
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(name, env[name])
    checkpoint = state_policy if mode == "state" else fm.untrained_pixel_policy(tmp_path / "pixels")
    log = tmp_path / "policy.log"
    graph = Graph()
    graph.track.publish(String(data=json.dumps(fm.GOOD_DESCRIPTION)))  # latched: a usable track to start from
    policy = start_node("policy_node", f"checkpoint:={checkpoint}", env=env, log=log)
    sent = [0]
    try:
        wait_for(lambda: log_has(log, "policy_node ready"), 120, "policy_node to start")
        listens = graph.odom if mode == "state" else graph.image
        assert graph.spin(60, lambda: listens.get_subscription_count() >= 1
                          and graph.node.count_publishers(topics.CMD_ACTION.name) >= 1)
        good = np.random.default_rng(0).integers(0, 256, 84 * 84, dtype=np.uint8).tobytes()

        def probe():  # at (0, 0): on the ground of every track the node may have taken
            graph.publish("odom", odometry(0.0, 0.0, (0.0, 0.0, 0.0, 1.0), 1.0, 0.0)) if mode == "state" \
                else graph.publish("image", fm.image(84, 84, "mono8", 84, good))

        @LIVE
        @given(_hostile_batches(mode))
        def run(batch):
            for kind, msg in batch:
                graph.publish(kind, msg)
                sent[0] += 1
            before = len(graph.actions)
            _probe_until(graph, probe, lambda: len(graph.actions) > before, "observation")
            assert policy.poll() is None, log.read_text()[-3000:]

        run()
    finally:
        graph.close()
    _node_survived(policy, log)
    assert sent[0] >= 100, sent[0]


class PageClient:
    """The cockpit's page as a websocket client in a thread of its own: the latest state, track and camera
    packet it was sent; every text message must be strict JSON (a NaN breaks the browser's JSON.parse)."""

    def __init__(self, url: str) -> None:
        import asyncio
        import threading

        self.url, self.latest, self.image, self.errors = url, {}, None, []
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=lambda: self.loop.run_until_complete(self._main()), daemon=True)
        self.thread.start()
        assert self.ready.wait(30), "the page's websocket did not connect"

    def _strict(self, token):
        self.errors.append(f"non-JSON constant {token} sent to the page")

    async def _main(self) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(self.url + "ws", headers={"Origin": self.url.rstrip("/")}) as ws:
                self.ws = ws
                self.ready.set()
                async for message in ws:
                    if message.type == aiohttp.WSMsgType.TEXT:
                        data = json.loads(message.data, parse_constant=self._strict)
                        self.latest[data["type"]] = data
                    elif message.type == aiohttp.WSMsgType.BINARY:
                        self.image = message.data
                    else:
                        break

    def close(self) -> None:
        import asyncio

        asyncio.run_coroutine_threadsafe(self.ws.close(), self.loop).result(10)
        self.thread.join(10)


def test_fuzzed_messages_never_kill_or_silence_cockpit_node(tmp_path, monkeypatch):
    """cockpit_node as a real process with a page connected: hostile records, descriptions, odometry and
    camera images never kill it, the page is only sent strict JSON, and after each batch the page shows
    the next well-formed odometry, record, track and camera frame."""
    import test_fuzz_messages as fm
    from nac_ros.nodes.cockpit.page_data import IMAGE_HEADER
    from sim.track import Track, TrackConfig
    from test_cockpit import cockpit_url
    from test_fuzz_messages import odometry

    env = ros_env()
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(name, env[name])
    log = tmp_path / "cockpit.log"
    cockpit = start_node("cockpit_node", "port:=0", "drive:=false", f"bag_dir:={tmp_path / 'bags'}", env=env, log=log)
    graph = Graph()
    page = None
    sent, k = [0], [0]
    try:
        page = PageClient(cockpit_url(log))
        assert graph.spin(60, lambda: all(p.get_subscription_count() >= 1 for p in (graph.odom, graph.step, graph.image)))

        def probes():
            k[0] += 1
            n = k[0]
            x = round(-5.0 + 0.01 * n, 6)
            record = dict(fm.GOOD_RECORD, episode=1000, step=n)
            pixels = bytes([n % 256]) * (84 * 84)
            track = Track(TrackConfig(seed=n)).description()
            graph.publish("odom", odometry(x, 0.0, (0.0, 0.0, 0.0, 1.0), 0.5, 0.0))
            graph.publish("record", json.dumps(record))
            graph.track.publish(String(data=json.dumps(track)))
            graph.publish("image", fm.image(84, 84, "mono8", 84, pixels))

            def shown() -> bool:  # the page shows all four
                state = page.latest.get("state") or {}
                track = (page.latest.get("track") or {}).get("description") or {}
                return (state.get("odom") or {}).get("x") == x and state["episode"]["steps"] == n + 1 \
                    and track.get("config", {}).get("seed") == n and page.image == IMAGE_HEADER.pack(84, 84, 1) + pixels
            return shown

        @LIVE
        @given(_hostile_batches("cockpit"))
        def run(batch):
            for kind, msg in batch:
                graph.publish(kind, msg)
                sent[0] += 1
            answered = [lambda: False]

            def send():
                answered[0] = probes()

            _probe_until(graph, send, lambda: answered[0](), "odometry, record, track and frame")
            assert cockpit.poll() is None, log.read_text()[-3000:]
            assert not page.errors, page.errors[:3]

        run()
    finally:
        if page is not None:
            page.close()
        graph.close()
    _node_survived(cockpit, log)
    assert sent[0] >= 100, sent[0]
