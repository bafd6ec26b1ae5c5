"""Property-based fuzzing (Hypothesis), in-process and fast, of everything the nodes read from a message:
every JSON topic (``episode/step``, ``track/description``, the cockpit page's messages) and the fields of
Odometry, Image and CompressedImage, through the very functions and callbacks the nodes run. Properties:
a hostile input is refused with the one exception its parser documents (RecordError / ValueError /
ImageFormatError, one short line) — anything else would kill the node — and what is accepted lies
within its bounds; policy_node's real callbacks (a node in this process, state and pixels) never raise
and act on the next well-formed observation after any hostile one (no silent stop); what cockpit_node
would send its page is strict JSON. Thousands of cases in seconds; the live test of the node
processes is test_fuzz_live.py."""
from __future__ import annotations

import asyncio
import json
import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nac_ros.bags.images import ImageFormatError
from nac_ros.bags.schema import MAX_INT_DIGITS, RecordError, parse_json, parse_step_record
from sim.track import MAX_OBSTACLES, MAX_TEXTURE_PIXELS, Track, TrackConfig

# ~8000 cases in all, ~1 minute on 2 loaded cores; derandomized, so a failure reproduces
FUZZ = settings(max_examples=1000, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
FEW = settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))

GOOD_RECORD = {"episode": 2, "step": 7, "obs_stamp_ns": 1_400_000_000, "next_obs_stamp_ns": 1_600_000_000,
               "action": 4, "linear_x": 1.5, "angular_z": 0.0, "reward": -0.5, "reward_kind": "lane",
               "reward_terms": {"speed": 1.5, "lane_ratio": 0.1}, "damage": 0.0, "terminated": False,
               "truncated": False, "termination_reason": None}
GOOD_DESCRIPTION = Track(TrackConfig()).description()

# numbers as they break things: huge ints (beyond int64, float and str() limits), overflowing and
# non-finite floats, negative zero, subnormals, bools where numbers go
# (5000-digit literals come from json_like_text: Hypothesis cannot show an int beyond Python's str() limit)
huge_ints = st.sampled_from([10**19, 2**63, 2**64, 10**20, -(10**20), 10**400, -(10**400), 10**4000])
numbers = st.one_of(st.integers(), huge_ints, st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, -0.0, 1e308, -1e308, 5e-324, 1e-300, 0.5, 1.0, 100.0]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))
json_values = st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=5),
                                                           st.dictionaries(st.text(max_size=8), kids, max_size=5)),
                           max_leaves=15)


def dumps(value) -> str:
    """JSON text of anything json_values makes, NaN and Infinity tokens included."""
    return json.dumps(value)


def nested_text(kind: str, depth: int) -> str:
    return ("[" if kind == "list" else '{"a":') * depth


# raw text: JSON's alphabet shuffled, plus hostile fragments
json_like_text = st.one_of(
    st.text(alphabet='{}[]":,0123456789.eE+-ntrufalsNIiy \\', max_size=200),
    st.builds(nested_text, st.sampled_from(["list", "dict"]), st.integers(1, 200_000)),
    st.builds(lambda d: '{"x": [' + "9" * d + "]}", st.integers(1, 60_000)),
    st.builds(lambda d: '{"x": 1' + "0" * d + ".5}", st.integers(1, 60_000)),
    st.builds(dumps, json_values),
)


def mutate(base: dict, draw) -> dict:
    """``base`` with some fields (top level or one level down) replaced, removed or added."""
    out = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 4))):
        target = out
        keys = list(target)
        if keys and draw(st.booleans()):
            key = draw(st.sampled_from(keys))
            if isinstance(target[key], dict) and target[key] and draw(st.booleans()):
                target = target[key]
            elif isinstance(target[key], list) and target[key] and draw(st.booleans()):
                target = draw(st.sampled_from(target[key]))
                if not isinstance(target, dict):
                    continue
        keys = list(target)
        action = draw(st.sampled_from(["replace", "replace", "remove", "add"]))
        if action == "remove" and keys:
            target.pop(draw(st.sampled_from(keys)))
        elif action == "add":
            target[draw(st.text(max_size=10))] = draw(json_values)
        elif keys:
            target[draw(st.sampled_from(keys))] = draw(json_values)
    return out


@st.composite
def records(draw) -> str:
    return dumps(mutate(GOOD_RECORD, draw))


@st.composite
def descriptions(draw) -> str:
    d = mutate(GOOD_DESCRIPTION, draw)
    if draw(st.integers(0, 9)) == 0 and isinstance(d.get("obstacles"), list):  # many obstacles
        d["obstacles"] = d["obstacles"] * draw(st.integers(2, 50))
    return dumps(d)


def _bounded(value) -> bool:
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if type(v) is int and len(str(abs(v))) > MAX_INT_DIGITS:
            return False
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
    return True


def _one_short_line(exc: BaseException) -> None:
    text = str(exc)
    assert "\n" not in text and len(text) < 400, text[:500]


# --- the JSON topics -----------------------------------------------------------------------------------
@pytest.mark.slow
@FUZZ
@given(st.one_of(json_like_text, records(), descriptions(), st.binary(max_size=100)))
def test_parse_json_refuses_with_a_record_error_or_returns_bounded_numbers(text):
    try:
        value = parse_json(text, "fuzz", 1 << 20)
    except RecordError as exc:
        _one_short_line(exc)
        return
    assert _bounded(value)


@pytest.mark.slow
@FUZZ
@given(st.one_of(records(), json_like_text))
def test_step_records_feed_every_node_or_are_refused(text):
    """What policy_node (its observation gate), cockpit_node (its driver, the page's episode figures) and
    teleop_node do with a record never raises once parse_step_record accepted it."""
    from nac_ros.nodes.cockpit.driver import Driver
    from nac_ros.nodes.episode_stats import EpisodeStats
    from nac_ros.nodes.policy_node import ObservationGate

    try:
        record = parse_step_record(text)
    except RecordError as exc:
        _one_short_line(exc)
        return
    gate, stats, driver = ObservationGate(), EpisodeStats(), Driver()
    gate.record(int(record["next_obs_stamp_ns"]), record.get("terminated", False) or record.get("truncated", False))
    stats.on_step(record)
    driver.on_step(record)
    assert 0.0 <= driver.command()[1].linear_x <= 4.0
    json.dumps(stats.as_dict(), allow_nan=False)  # the page's figures are strict JSON


@FUZZ
@given(st.one_of(descriptions(), json_like_text))
def test_track_descriptions_give_a_bounded_track_or_one_line(text):
    """policy_node's and cockpit_node's parse of track/description: a Track whose texture and geometry
    stay small and finite, or one ValueError line; never OverflowError, TypeError, KeyError..."""
    from nac_ros.nodes.cockpit.page_data import parse_description
    from nac_ros.nodes.policy_node import track_from_message
    from sim.observation import state_observation

    try:
        track = track_from_message(text)
    except ValueError as exc:
        _one_short_line(exc)
        with pytest.raises(RecordError):  # the cockpit refuses the same
            parse_description(text)
        return
    assert len(track.obstacles) <= MAX_OBSTACLES
    w, h = track.ground_texture_size()
    assert w * h <= MAX_TEXTURE_PIXELS
    x, y, yaw = track.pose_at(track.length / 3, 0.2)
    assert np.isfinite(state_observation(track, x, y, yaw, 1.0, 1.0)).all()
    page = parse_description(text)  # the cockpit's page gets the track as rebuilt: strict JSON
    assert Track.from_description(json.loads(json.dumps(page, allow_nan=False))).config == track.config


@FEW
@given(st.one_of(json_like_text, st.builds(dumps, st.fixed_dictionaries({"type": st.sampled_from(
    ["input", "record", "reset", "pause", "bags", "ping", "?"])}, optional={"steer": numbers, "throttle": numbers,
                                                                          "on": json_values, "t": json_values}))))
def test_cockpit_page_messages_are_refused_as_value_errors(text):
    """A page's websocket message: parse_json then parse_input; the cockpit replies with the ValueError."""
    from nac_ros.nodes.cockpit.driver import parse_input

    try:
        msg = parse_json(text, "page message")
        if isinstance(msg, dict) and msg.get("type") == "input":
            steer, throttle = parse_input(msg)
            assert 0 <= steer <= 2 and 0 <= throttle <= 2
    except ValueError as exc:
        _one_short_line(exc)


# --- message fields: Odometry, Image, CompressedImage ------------------------------------------------
def odometry(x, y, q, speed, yaw_rate, stamp=(0, 0)):
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = speed, yaw_rate
    return msg


floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-20, 20),
                   st.sampled_from([0.0, -0.0, 1e308, -1e308, 1e4, 1.0001e4, 100.0, 5e-324]))
unitish = st.one_of(floats, st.floats(-1.0, 1.0))
odometries = st.builds(odometry, floats, floats, st.tuples(unitish, unitish, unitish, unitish), floats, floats)


@FUZZ
@given(odometries)
def test_odometry_is_acted_on_only_within_physical_bounds(msg):
    from nac_ros.nodes.cockpit.page_data import odom_dict
    from nac_ros.nodes.policy_node import odometry_on_track
    from sim.observation import state_observation

    track = Track()
    try:
        x, y, yaw, speed = odometry_on_track(msg, track)
    except RecordError as exc:
        _one_short_line(exc)
    else:
        assert all(math.isfinite(v) for v in (x, y, yaw, speed)) and abs(speed) <= 100
        assert np.isfinite(state_observation(track, x, y, yaw, speed, 0.0)).all()
    try:
        shown = odom_dict(msg)
    except RecordError as exc:
        _one_short_line(exc)
    else:
        json.dumps(shown, allow_nan=False)


def image(height, width, encoding, step, data, stamp=(0, 0)):
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.height, msg.width, msg.encoding, msg.step, msg.data = height, width, encoding, step, data
    return msg


def _png(width: int, height: int, body: bytes) -> bytes:
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)) \
        + chunk(b"IDAT", zlib.compress(body)) + chunk(b"IEND", b"")


def _jpeg(width: int, height: int, tail: bytes) -> bytes:
    return b"\xff\xd8\xff\xc0\x00\x11\x08" + struct.pack(">HH", height, width) + b"\x01\x01\x11\x00" + tail


def compressed(fmt, data):
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage()
    msg.format, msg.data = fmt, data
    return msg


sides = st.one_of(st.integers(0, 300), st.sampled_from([8294400, 8294401, 65535, 2**32 - 1, 3840, 2160, 1]))
encodings = st.one_of(st.sampled_from(["mono8", "rgb8", "bgr8", "rgba8", "bgra8", "yuv422", "16UC1", "", "MONO8"]),
                      st.text(max_size=12))
images = st.builds(image, sides, sides, encodings, st.one_of(st.integers(0, 1200), st.just(2**32 - 1)),
                   st.binary(max_size=20_000))
compressed_images = st.builds(
    compressed, st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8", "", "x"]),
    st.one_of(st.binary(max_size=300),
              st.builds(_png, sides, sides, st.binary(max_size=200)),
              st.builds(_jpeg, st.integers(0, 65535), st.integers(0, 65535), st.binary(max_size=200))))


@FUZZ
@given(st.one_of(images, compressed_images), st.sampled_from(["center_crop", "stretch", "pad"]))
def test_camera_messages_give_the_policys_frame_or_one_line(msg, fit):
    """policy_node's frame of any Image / CompressedImage (every image_fit), and cockpit_node's page
    packet of any Image: the frame, or ImageFormatError; never a cv2.error or MemoryError."""
    from nac_ros.nodes.cockpit.page_data import image_packet
    from nac_ros.nodes.policy_node import frame_from_message

    try:
        frame = frame_from_message(msg, 84, fit)
    except ImageFormatError as exc:
        _one_short_line(exc)
    else:
        assert frame.shape == (84, 84) and frame.dtype == np.uint8
    if hasattr(msg, "encoding"):
        try:
            packet = image_packet(msg)
        except ImageFormatError as exc:
            _one_short_line(exc)
        else:
            assert len(packet) == 8 + msg.width * msg.height * (1 if msg.encoding == "mono8" else 3)


def test_a_thin_frame_padded_square_is_refused_not_a_69_terabyte_allocation():
    """Found by the fuzzing above: with image_fit:=pad a 1x8294400 mono8 frame (8 MB, within the 4K pixel
    bound) was padded to an 8294400² square: cv2.error 'Failed to allocate 68797071360000 bytes', which
    would kill a pixel policy_node."""
    from nac_ros.nodes.policy_node import frame_from_message

    thin = image(8294400, 1, "mono8", 1, bytes(8294400))
    with pytest.raises(ImageFormatError, match="padded to a 8294400x8294400 square"):
        frame_from_message(thin, 84, "pad")
    assert frame_from_message(thin, 84, "center_crop").shape == (84, 84)


# --- the observation gate's stamps ------------------------------------------------------------------------
stamps = st.one_of(st.integers(0, 2**63 - 1), st.integers(0, 40_000_000_000),
                   st.sampled_from([0, 1, 2**31 * 10**9, 2**63 - 1, 10_000_000_000]))


@FUZZ
@given(st.lists(st.one_of(st.tuples(st.just("offer"), stamps), st.tuples(st.just("record"), stamps, st.booleans()),
                          st.tuples(st.just("ready"), st.integers(0, 10**9))), max_size=40))
def test_the_gate_acts_on_a_fresh_observation_after_any_sequence_of_stamps(events):
    """No silent stop from stamps: whatever came before, a new observation 0.2 s after the newest one (that
    no record calls final) is acted on once its wait is over."""
    from nac_ros.nodes.policy_node import ObservationGate

    gate, now = ObservationGate(), 0
    for event in events:
        if event[0] == "offer":
            assert gate.offer(event[1], None, now) in ("queued", "repeat", "stale", "ahead", "restart")
        elif event[0] == "record":
            gate.record(event[1], event[2])
        else:
            now += event[1]
            gate.ready(now)
    newest = max([gate.last_stamp, *(s for s, _, _ in gate.pending)])
    probe = max(newest, 0) + 200_000_000
    while gate.final.get(probe) is True:
        probe += 1
    assert gate.offer(probe, "probe", now) in ("queued", "restart")
    acted = gate.ready(now + gate.timeout_ns + 1)
    assert [obs for _, obs, _ in acted].count("probe") == 1


# --- policy_node's real callbacks, in this process ------------------------------------------------------
def untrained_pixel_policy(folder):
    """An untrained Nature-CNN policy (``folder/policy.pt``): what it decides does not matter here, that it
    decides does."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from sim.env import TrackEnv

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "policy.pt"
    env = TrackEnv(obs_mode="pixels")
    cfg = LearnerConfig(method="nac", network="cnn", progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    env.close()
    return path


@pytest.fixture(scope="module")
def pixel_checkpoint(tmp_path_factory):
    return untrained_pixel_policy(tmp_path_factory.mktemp("pixels"))


class LiveCallbacks:
    """A real PolicyNode in this process (own rclpy context, nothing listening): its subscription callbacks
    are called straight with fuzzed messages; ``acted`` lists the stamps of the commands it really publishes."""

    def __init__(self, checkpoint, **parameters):
        import rclpy
        from rclpy.parameter import Parameter

        from nac_ros.nodes.policy_node import PolicyNode

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        overrides = [Parameter("checkpoint", value=str(checkpoint)), Parameter("wait_for_subscribers", value=0)]
        overrides += [Parameter(k, value=v) for k, v in parameters.items()]
        self.node = PolicyNode(context=self.context, parameter_overrides=overrides)
        self.acted: list[int] = []
        act = self.node._act

        def counted(obs, stamp):  # the real publish, noted
            self.acted.append(stamp)
            act(obs, stamp)

        self.node._act = counted
        self.clock = 10_000_000_000

    def next_stamp(self) -> tuple[int, int]:
        gate = self.node.gate
        self.clock = max([self.clock, gate.last_stamp, *(s for s, _, _ in gate.pending)]) + 200_000_000
        while gate.final.get(self.clock) is True:
            self.clock += 1
        return divmod(self.clock, 1_000_000_000)

    def probe_acts(self, observe) -> bool:
        """A well-formed observation after the hostile ones is acted on, once (released by the gate's
        timeout, with any hostile but valid one still waiting before it)."""
        stamp = self.next_stamp()
        observe(stamp)
        self.node.gate.timeout_ns = -1  # no record will explain it in this test: act at once
        self.node._release()
        self.node.gate.timeout_ns = 500_000_000
        return self.acted.count(stamp[0] * 1_000_000_000 + stamp[1]) == 1

    def close(self):
        import rclpy

        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _string(text):
    from std_msgs.msg import String

    return String(data=text)


@pytest.fixture(scope="module")
def state_node(state_policy):
    live = LiveCallbacks(state_policy)
    live.node._on_track(_string(json.dumps(GOOD_DESCRIPTION)))
    assert live.node.track is not None
    yield live
    live.close()


@pytest.fixture(scope="module", params=["center_crop", "pad"])
def pixel_node(pixel_checkpoint, request):
    live = LiveCallbacks(pixel_checkpoint, image_fit=request.param)
    yield live
    live.close()


def _good_odom(live):
    x, y, _ = live.node.track.pose_at(live.node.track.length / 4, 0.0)  # on whatever track it now uses
    return lambda stamp: live.node._on_odom(odometry(x, y, (0.0, 0.0, 0.0, 1.0), 1.0, 0.0, stamp))


@FEW
@given(st.lists(st.one_of(st.tuples(st.just("record"), st.one_of(records(), json_like_text)),
                          st.tuples(st.just("track"), st.one_of(descriptions(), json_like_text)),
                          st.tuples(st.just("odom"), odometries)), min_size=1, max_size=6))
def test_state_policy_node_callbacks_survive_and_act_on_the_next_good_odometry(state_node, messages):
    for kind, msg in messages:
        if kind == "record":
            state_node.node._on_episode_step(_string(msg))
        elif kind == "track":
            state_node.node._on_track(_string(msg))
        else:
            state_node.node._on_odom(msg)
    assert state_node.node.track is not None  # a good track is never replaced by a refused one
    assert state_node.probe_acts(_good_odom(state_node))


@FEW
@given(st.lists(st.one_of(st.tuples(st.just("record"), st.one_of(records(), json_like_text)),
                          st.tuples(st.just("image"), st.one_of(images, compressed_images))), min_size=1, max_size=4))
@pytest.mark.slow
def test_pixel_policy_node_callbacks_survive_and_act_on_the_next_good_frame(pixel_node, messages):
    for kind, msg in messages:
        if kind == "record":
            pixel_node.node._on_episode_step(_string(msg))
        else:  # (a raw-transport node subscribes Image only; the callback takes either)
            msg.header.stamp.sec, msg.header.stamp.nanosec = pixel_node.next_stamp()
            pixel_node.node._on_image(msg)
    good = np.random.default_rng(0).integers(0, 256, 84 * 84, dtype=np.uint8).tobytes()
    assert pixel_node.probe_acts(lambda stamp: pixel_node.node._on_image(image(84, 84, "mono8", 84, good, stamp)))


# --- what cockpit_node sends its page ---------------------------------------------------------------------
@FEW
@given(st.lists(st.one_of(st.tuples(st.just("record"), st.one_of(records(), json_like_text)),
                          st.tuples(st.just("track"), st.one_of(descriptions(), json_like_text)),
                          st.tuples(st.just("odom"), odometries)), min_size=1, max_size=8))
def test_cockpit_page_state_stays_strict_json_and_follows_the_next_good_input(messages):
    """cockpit_node's ROS callbacks parse (in the executor thread), then its web state takes what passed:
    whatever came, the page's track and state messages are strict JSON (a NaN would break JSON.parse in
    the browser: a silent stop of the page) and the next good odometry is what the page shows."""
    from nac_ros.nodes.cockpit.page_data import odom_dict, parse_description
    from nac_ros.nodes.cockpit.web import CockpitWeb

    web = CockpitWeb(None, rate_hz=5.0, drive=False)
    web.loop = asyncio.new_event_loop()
    try:
        for kind, msg in messages:
            try:
                if kind == "record":
                    web.on_step(parse_step_record(msg))
                elif kind == "track":
                    web.on_track(parse_description(msg))
                else:
                    web.on_odom(odom_dict(msg))
            except RecordError as exc:
                _one_short_line(exc)
        json.dumps({"type": "track", "description": web.track}, allow_nan=False)
        web.on_odom(odom_dict(odometry(1.25, -5.0, (0.0, 0.0, 0.0, 1.0), 0.5, 0.0)))
        state = json.loads(json.dumps(web.state(), allow_nan=False))
        assert state["odom"]["x"] == 1.25
    finally:
        web.loop.close()
