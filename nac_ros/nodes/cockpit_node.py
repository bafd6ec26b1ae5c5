"""cockpit_node: drive, watch and record the sim from a web page (http://127.0.0.1:8765/ by default).

Usage: cockpit_node [--ros-args -p port:=8765 -p bag_dir:=bags -p host:=127.0.0.1 ...]
then open the URL it prints. Ctrl-C (or SIGTERM) closes a running recording and stops the server.

The page (plain files in nac_ros/web/, nothing fetched off this machine) shows the live camera frame
(scaled up, nearest-neighbour), a top-down map of the track from the latched ``track/description``
with the car, its trail and the obstacles, and speed / set-point / reward / episode return / why the
last episode ended (from ``odom`` and ``episode/step``). Buttons start and stop a recording, reset the
episode (sim_node's ``reset``) and pause it (sim_node's ``pause``); the bags in ``bag_dir`` are listed
with a summary each (nac_ros/bags/summary.py), and a link to a bag's ``nac-inspect`` report where one lies
beside it (``BAG.inspect/report.html``, served at ``/report/BAG``).

Driving: arrows or WASD, space brakes — held keys act, released keys are neutral (straight + hold),
using the browser's real keydown/keyup; or a gamepad (browser Gamepad API: left stick / d-pad steer,
right trigger or A accelerates, left trigger or B brakes). The cockpit is a driver like teleop_node:
it publishes ``cmd_action`` (UInt8) and then ``cmd_vel`` (Twist, sim/actions.py) every 1/rate_hz s
while a page is connected, and at once when the input changes. Its speed set-point follows the one
the sim applied (each ``episode/step`` record's ``linear_x``) and restarts at 0 with every episode, so
every command within one sim period is computed from the same base: a repeated or revised command
never adds a second set-point step, and the index the bag records is the one that was sent. Its
periodic sends are phase-locked half a period after the sim's steps, so each step sees a fresh one.

Recording runs in this process with recorder_node's :class:`BagRecorder` (same topics, QoS metadata
and closing) into ``bag_dir/teleop-YYYYmmdd-HHMMSS``; stopping it, quitting the node or closing it by
SIGTERM leaves a closed bag that ``nac-train --bag`` reads.

Every request (the page, /static, /api, /report, the websocket) must name a host this cockpit serves
in its ``Host`` header: ``localhost``, ``127.0.0.1`` or ``[::1]`` (and the ``host`` parameter's
address; any IP address when that is a wildcard such as 0.0.0.0), with the port it listens on.
Anything else is refused with 403 and one line (and a rate-limited warning in the log): a web page
whose own name an attacker rebinds to 127.0.0.1 (DNS rebinding) reaches the port, but its requests
carry its name. Websockets must also come from the page this server served (``Origin``).

Every message is untrusted: step records and the track description are parsed with limits
(nac_ros/bags/schema.py) and the description must pass sim/track.py's bounds (the page is sent the
track as sim/track.py rebuilt it); odometry outside physical bounds (schema.odometry_pose) and
camera frames that cannot be decoded are dropped with a rate-limited warning; the node keeps running.

Parameters (read at start-up; set_parameters on a running node refuses them):
  host (string, "127.0.0.1")  address the page listens on; anything but loopback exposes the driving
                              and recording controls to the network (a warning is logged)
  port (int, 8765)            TCP port (0 = any free port; the log line says which)
  bag_dir (string, "bags")    where recordings go and which bags the page lists
  storage (string, "mcap")    "mcap" or "sqlite3", as recorder_node
  rate_hz (double, 5.0)       command rate while a page is connected
  drive (bool, true)          false: watch only (no cmd_vel / cmd_action), e.g. while policy_node drives
  use_sim_time (bool, true)   bag messages are stamped with sim time, as recorder_node does

Threads: rclpy spins in the main thread (nodes/common.py run_node); the aiohttp server runs its own
asyncio loop in a second thread and owns the cockpit's state. ROS callbacks hand messages over with
``loop.call_soon_threadsafe``; work that creates or destroys ROS entities or calls services is handed
back to the executor thread through a guard condition (:class:`RosThread`). Publishing is thread-safe
in rclpy and is done straight from the web thread, so a key press reaches DDS without a thread hop.
"""
from __future__ import annotations

import asyncio
import importlib.resources
import ipaddress
import logging
import math
import queue
import re
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from aiohttp import WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy._rclpy_pybind11 import RCLError
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String, UInt8
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import topics
from nac_ros.bags.images import ImageFormatError, decode_image
from nac_ros.bags.schema import MAX_DESCRIPTION_BYTES, RecordError, odometry_pose, parse_json, parse_step_record
from nac_ros.bags.summary import list_bags, summarize_bag
from nac_ros.experiments.inspect_files import report_of
from nac_ros.nodes.common import NodeConfigError, reject_fixed_parameters, run_node
from nac_ros.nodes.episode_stats import EpisodeStats
from nac_ros.nodes.qos import profile
from nac_ros.nodes.recorder_node import STORAGES, BagRecorder, RecorderError
from sim import actions
from sim.track import Track

PARAMETERS = {"host": "127.0.0.1", "port": 8765, "bag_dir": "bags", "storage": "mcap", "rate_hz": 5.0,
              "drive": True}
NEUTRAL = (1, 1)  # straight + hold: what a released key / centred stick means
RESET_JUMP_M = 1.0  # an odometry jump this large is a reset by someone else (the bag reader's rule too)
SEND_INTERVAL_S = 1 / 30  # at most this often to each page: a lock-step sim may step at hundreds of Hz
HEARTBEAT_S = 0.5  # state to every page at least this often (recording clock, "sim silent" hints)
SERVICE_TIMEOUT_S = 5.0
IMAGE_HEADER = struct.Struct("<HHB3x")  # width, height, channels; then the pixels, row-major
STATIC_FILES = ("cockpit.js", "cockpit.css")


# --- the cockpit's logic: small pure pieces ---------------------------------------------------------
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")  # the Host names a cockpit always serves ([::1] in a header)


def parse_description(text: str) -> dict:
    """A ``track/description`` message as the page draws it: the track sim/track.py rebuilds from it (its
    bounds checked), described again; RecordError (one line) otherwise."""
    description = parse_json(text, "track/description", MAX_DESCRIPTION_BYTES)
    try:
        return Track.from_description(description).description()
    except ValueError as exc:
        raise RecordError(f"track/description: {exc}") from None


class Driver:
    """Held input → the command to send (an action index and its Twist).

    The base set-point is the one the sim applied last (from its ``episode/step`` records), 0 at the
    start of every episode; every command until the next step is ``action_to_twist(action, base)``.
    From a reset's request on, records of the episodes seen so far are ignored: the reset's reply and
    the records travel separately, and one still in flight, before or after the reply, would carry the
    old set-point into the new episode's first command."""

    def __init__(self) -> None:
        self.steer, self.throttle = NEUTRAL
        self.base = 0.0
        self.first_episode: int | None = None  # records of episodes before it are stale
        self.episode_seen: int | None = None  # the latest episode a record came from
        self._first_episode_before_reset: int | None = None

    def set_input(self, steer: int, throttle: int) -> bool:
        """Store the held input; whether it changed."""
        changed = (steer, throttle) != (self.steer, self.throttle)
        self.steer, self.throttle = steer, throttle
        return changed

    def command(self) -> tuple[int, actions.Twist2D]:
        action = actions.action_index(self.steer, self.throttle)
        return action, actions.action_to_twist(action, self.base)

    def on_step(self, record: dict) -> None:
        if self.first_episode is not None and int(record.get("episode", self.first_episode)) < self.first_episode:
            return
        if "episode" in record:
            self.episode_seen = int(record["episode"])
        ended = record.get("terminated") or record.get("truncated")
        self.base = 0.0 if ended else actions.clamp_speed_setpoint(record["linear_x"])

    def new_episode(self, episode: int | None = None) -> None:
        """Start from rest; ``episode``: the sim said which one starts (its reset reply)."""
        self.base = 0.0
        if episode is not None:
            self.first_episode = episode

    def reset_requested(self) -> None:
        """A reset is under way: start from rest and take no more records of the episodes seen so far."""
        self._first_episode_before_reset = self.first_episode
        self.new_episode(None if self.episode_seen is None else self.episode_seen + 1)

    def reset_failed(self) -> None:
        """The reset did not happen (or its reply is lost): the old episode's records count again."""
        self.first_episode = self._first_episode_before_reset


def parse_input(msg: dict) -> tuple[int, int]:
    """``{"steer": 0..2, "throttle": 0..2}`` from the page; ValueError otherwise."""
    steer, throttle = msg.get("steer"), msg.get("throttle")
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 2 for v in (steer, throttle)):
        raise ValueError(f"input needs steer and throttle in 0..2, got {steer!r}, {throttle!r}")
    return steer, throttle


def bag_path(bag_dir: Path, when: time.struct_time, prefix: str = "teleop") -> Path:
    """``bag_dir/teleop-YYYYmmdd-HHMMSS``, with ``-2``, ``-3``, … if that name is taken."""
    base = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S', when)}"
    path, n = bag_dir / base, 1
    while path.exists():
        n += 1
        path = bag_dir / f"{base}-{n}"
    return path


def image_packet(msg) -> bytes:
    """A camera frame as the page draws it: IMAGE_HEADER + grey or RGB pixels."""
    pixels = decode_image(msg.height, msg.width, msg.encoding, msg.step, msg.data)
    if pixels.ndim == 3:
        pixels = pixels[..., 2::-1] if msg.encoding.startswith("bgr") else pixels[..., :3]
    channels = 1 if pixels.ndim == 2 else 3
    return IMAGE_HEADER.pack(msg.width, msg.height, channels) + np.ascontiguousarray(pixels).tobytes()


def odom_dict(msg: Odometry) -> dict:
    """What the page shows of an odometry message; RecordError if it is outside physical bounds."""
    q, pos, twist = msg.pose.pose.orientation, msg.pose.pose.position, msg.twist.twist
    x, y, yaw, speed = odometry_pose(pos.x, pos.y, q.x, q.y, q.z, q.w, twist.linear.x, twist.angular.z)
    return {"x": x, "y": y, "yaw": yaw, "speed": speed, "yaw_rate": float(twist.angular.z),
            "stamp_ns": msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def same_origin(origin: str | None, host_header: str | None) -> bool:
    """A websocket is accepted from the page this server served (or a client that sends no Origin):
    another web site open in the same browser must not drive the car or start recordings."""
    if origin is None:
        return True
    return bool(host_header) and urlsplit(origin).netloc == host_header


def served_host(host_header: str | None, bound_host: str, port: int) -> bool:
    """Whether a request's ``Host`` header names this cockpit: a loopback name or the bound address (any
    IP address when bound to a wildcard: no DNS name can be rebound onto an address literal), with the
    port it listens on (or none on port 80). The DNS-rebinding guard of every request."""
    if not host_header:
        return False
    try:
        parts = urlsplit(f"//{host_header}")
        name, header_port = parts.hostname, parts.port
    except ValueError:  # a port that is no number, an unclosed [ ...
        return False
    if name is None or parts.netloc != host_header or "@" in host_header:  # a path, a query, user info
        return False
    if (header_port if header_port is not None else 80) != port:
        return False
    bound = bound_host.strip("[]").lower()
    if name in LOOPBACK_NAMES or name == bound:
        return True
    return _is_ip(name) and _is_ip(bound) and ipaddress.ip_address(bound).is_unspecified


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def url_of(host: str, port: int) -> str:
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def static_dir() -> Path:
    """nac_ros/web/ (located by path: the page's folder is data, not code this layer imports)."""
    return Path(str(importlib.resources.files("nac_ros"))) / "web"


class _MalformedRequestLog(logging.Filter):
    """aiohttp logs a malformed request (no Host header, a garbled request line) with a traceback: that is
    the client's fault and gets one line in the node's log instead; anything else (a bug here) keeps its
    traceback."""

    def __init__(self, node: Node) -> None:
        super().__init__()
        self.node = node

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            self.node.get_logger().warn(f"refused a malformed HTTP request: {' '.join(str(exc).split())[:200]}",
                                        throttle_duration_sec=10.0)
            return False
        return True


def _file_handler(path: Path):
    async def handler(request: web.Request) -> web.FileResponse:
        # no-store: after an update the browser must not keep running an old cockpit.js
        return web.FileResponse(path, headers={"Cache-Control": "no-store"})
    return handler


# --- ROS side -----------------------------------------------------------------------------------------
class RosThread:
    """Runs callables on the executor's thread, for the web thread: rclpy entities are created and
    destroyed there, and the bag writer is only touched there, never while a callback writes."""

    def __init__(self, node: Node) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._node = node
        self._guard = node.create_guard_condition(self._drain)

    def submit(self, fn: Callable[[], None]) -> None:
        self._queue.put(fn)
        self._guard.trigger()

    def call(self, loop: asyncio.AbstractEventLoop, fn: Callable):
        """An asyncio future (of ``loop``) for ``fn()`` run on the executor thread."""
        fut = loop.create_future()

        def run() -> None:
            try:
                result, error = fn(), None
            except Exception as exc:  # handed to the awaiting coroutine, which reports it
                result, error = None, exc
            _resolve(loop, fut, result, error)

        self.submit(run)
        return fut

    def _drain(self) -> None:
        while True:
            try:
                fn = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                fn()
            except Exception as exc:
                self._node.get_logger().error(f"cockpit: {type(exc).__name__}: {exc}")


def _resolve(loop: asyncio.AbstractEventLoop, fut, result=None, error: BaseException | None = None) -> None:
    def apply() -> None:
        if fut.done():
            return
        if error is not None:
            fut.set_exception(error)
        else:
            fut.set_result(result)

    try:
        loop.call_soon_threadsafe(apply)
    except RuntimeError:  # the web loop is already closed (shutdown): nobody waits any more
        pass


class CockpitNode(Node):
    def __init__(self) -> None:
        super().__init__("cockpit_node")
        p = self._read_parameters()
        self.bag_dir, self.storage = Path(p["bag_dir"]), p["storage"]
        self.recorder: BagRecorder | None = None
        self.ros_thread = RosThread(self)
        self.web = CockpitWeb(self, rate_hz=float(p["rate_hz"]), drive=bool(p["drive"]))
        self._create_interfaces(drive=bool(p["drive"]))
        try:
            host, port = self.web.start(p["host"], int(p["port"]))
        except OSError as exc:
            raise NodeConfigError(f"cockpit_node: cannot listen on {p['host']}:{p['port']} (parameters 'host', "
                                  f"'port'): {exc}") from exc
        if not is_loopback(p["host"]):
            self.get_logger().warn(f"host {p['host']!r} is not loopback: anyone who can reach it can drive and record")
        self.get_logger().info(f"cockpit at {url_of(host, port)} (bags in {self.bag_dir}, drive={p['drive']})")

    def _read_parameters(self) -> dict:
        for name, default in PARAMETERS.items():
            self.declare_parameter(name, default)
        reject_fixed_parameters(self, PARAMETERS)
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        if not isinstance(p["port"], int) or not 0 <= p["port"] <= 65535:
            raise NodeConfigError(f"cockpit_node: parameter 'port' must be 0..65535, got {p['port']!r}")
        if not p["host"]:
            raise NodeConfigError("cockpit_node: parameter 'host' is empty")
        if p["storage"] not in STORAGES:
            raise NodeConfigError(f"cockpit_node: parameter 'storage' must be one of {sorted(STORAGES)}, got {p['storage']!r}")
        if not p["rate_hz"] > 0:
            raise NodeConfigError(f"cockpit_node: parameter 'rate_hz' must be > 0, got {p['rate_hz']!r}")
        if not p["bag_dir"]:
            raise NodeConfigError("cockpit_node: parameter 'bag_dir' is empty")
        if Path(p["bag_dir"]).exists() and not Path(p["bag_dir"]).is_dir():
            raise NodeConfigError(f"cockpit_node: parameter 'bag_dir' {p['bag_dir']} exists and is not a folder")
        if not all((static_dir() / name).is_file() for name in ("index.html", *STATIC_FILES)):
            raise NodeConfigError(f"cockpit_node: the page's files are missing from {static_dir()} (a broken install?)")
        return p

    def _create_interfaces(self, drive: bool) -> None:
        post = self.web.post
        self.create_subscription(Image, topics.IMAGE.name, lambda m: post(self.web.on_image, self._image(m)),
                                 profile(topics.IMAGE))
        self.create_subscription(Odometry, topics.ODOM.name, self._odom, profile(topics.ODOM))
        self.create_subscription(String, topics.EPISODE_STEP.name,
                                 lambda m: self._json(m, parse_step_record, self.web.on_step), profile(topics.EPISODE_STEP))
        self.create_subscription(String, topics.TRACK_DESCRIPTION.name,
                                 lambda m: self._json(m, parse_description, self.web.on_track),
                                 profile(topics.TRACK_DESCRIPTION))
        self.reset_client = self.create_client(Trigger, "reset")
        self.pause_client = self.create_client(SetBool, "pause")
        self.pub_action = self.pub_twist = None
        if drive:
            self.pub_action = self.create_publisher(UInt8, topics.CMD_ACTION.name, profile(topics.CMD_ACTION))
            self.pub_twist = self.create_publisher(Twist, topics.CMD_VEL.name, profile(topics.CMD_VEL))

    def _image(self, msg: Image) -> bytes | None:
        try:
            return image_packet(msg)
        except ImageFormatError as exc:
            self.get_logger().warn(f"cannot show camera image: {exc}", throttle_duration_sec=10.0)
            return None

    def _odom(self, msg: Odometry) -> None:
        try:
            odom = odom_dict(msg)
        except RecordError as exc:
            self.get_logger().warn(f"dropping odometry: {exc}", throttle_duration_sec=10.0)
            return
        self.web.post(self.web.on_odom, odom)

    def _json(self, msg: String, parse: Callable[[str], dict], handler: Callable[[dict], None]) -> None:
        try:
            data = parse(msg.data)  # untrusted: limits and field checks in nac_ros/bags/schema.py
        except RecordError as exc:
            self.get_logger().warn(f"ignoring a message: {exc}", throttle_duration_sec=10.0)
            return
        self.web.post(handler, data)

    # --- called from the web thread ---------------------------------------------------------------
    def publish_command(self, action: int, twist: actions.Twist2D) -> bool:
        """``cmd_action`` then ``cmd_vel`` (the index must not trail its Twist); False once shutting down."""
        if self.pub_twist is None or not self.context.ok():
            return False
        msg = Twist()
        msg.linear.x, msg.angular.z = float(twist.linear_x), float(twist.angular_z)
        try:
            self.pub_action.publish(UInt8(data=action))
            self.pub_twist.publish(msg)
        except RCLError:  # the context went away between the check and the publish (Ctrl-C)
            return False
        return True

    def call_service(self, loop: asyncio.AbstractEventLoop, client, request):
        """An asyncio future of the service response; fails at once if sim_node does not offer it."""
        fut = loop.create_future()

        def start() -> None:
            if not client.service_is_ready():
                _resolve(loop, fut, error=RuntimeError(f"service {client.srv_name} is not available (is sim_node running?)"))
                return
            client.call_async(request).add_done_callback(done)

        def done(ros_future) -> None:
            error = ros_future.exception()
            _resolve(loop, fut, None if error is not None else ros_future.result(), error)

        self.ros_thread.submit(start)
        return fut

    # --- recording (executor thread) -------------------------------------------------------------
    def start_recording(self) -> BagRecorder:
        if self.recorder is not None:
            raise RecorderError(f"already recording to {self.recorder.path}")
        try:
            self.bag_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create bag_dir {self.bag_dir}: {exc}") from exc
        self.recorder = BagRecorder(self, bag_path(self.bag_dir, time.localtime()), self.storage)
        self.get_logger().info(f"recording to {self.recorder.path} ({self.storage})")
        return self.recorder

    def stop_recording(self) -> str | None:
        recorder, self.recorder = self.recorder, None
        if recorder is None:
            return None
        summary = recorder.close()
        self.get_logger().info(summary)
        return summary

    def shutdown(self) -> None:
        """Ctrl-C / SIGTERM: stop the page first (no more commands), then close the bag."""
        self.web.stop()
        summary = self.stop_recording()
        if summary:
            print(f"cockpit_node: {summary}", flush=True)


# --- web side -----------------------------------------------------------------------------------------
class Page:
    """One connected page: its websocket and what it has been sent."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.dirty = asyncio.Event()
        self.image_seq = -1
        self.track_version = -1
        self.bags_version = -1


class CockpitWeb:
    """The aiohttp app, in its own thread; every attribute below is only touched on its loop."""

    def __init__(self, node: CockpitNode, rate_hz: float, drive: bool) -> None:
        self.node, self.period, self.drive = node, 1.0 / rate_hz, drive
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread: threading.Thread | None = None
        self.pages: set[Page] = set()
        self.driver_page: Page | None = None
        self.driver = Driver()
        self.stats = EpisodeStats()
        self.image: bytes | None = None
        self.image_seq = 0
        self.odom: dict | None = None
        self.odom_wall: float | None = None
        self.step_wall: float | None = None
        self.track: dict | None = None
        self.track_version = 0
        self.bags: list[dict] = []
        self.bags_version = 0
        self._summaries: dict[tuple, dict] = {}
        self.recording: dict | None = None
        self.paused = False
        self.last_command: dict | None = None
        self.commands_sent = 0
        self.next_due = 0.0
        self._tasks: list[asyncio.Task] = []
        self._runner: web.AppRunner | None = None
        self.bound_host, self.port = "127.0.0.1", 0  # set once bound; port 0 admits no request before

    # --- lifecycle (called from the ROS thread) ------------------------------------------------
    def start(self, host: str, port: int) -> tuple[str, int]:
        """Bind and serve in a new thread; returns the bound address. OSError if it cannot bind."""
        ready: dict = {}
        started = threading.Event()

        def main() -> None:
            loop = asyncio.new_event_loop()
            self.loop = loop
            try:
                ready["address"] = loop.run_until_complete(self._serve(host, port))
            except OSError as exc:
                ready["error"] = exc
                started.set()
                loop.run_until_complete(self._cleanup())
                loop.close()
                return
            started.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._cleanup())
                loop.close()

        self.thread = threading.Thread(target=main, name="cockpit-web", daemon=True)
        self.thread.start()
        started.wait()
        if "error" in ready:
            self.thread.join()
            raise ready["error"]
        return ready["address"]

    def stop(self) -> None:
        if self.loop is None or self.thread is None or not self.thread.is_alive():
            return
        try:
            self.loop.call_soon_threadsafe(self.loop.stop)
        except RuntimeError:
            return
        self.thread.join(timeout=10)

    def post(self, fn: Callable, *args) -> None:
        """Run ``fn(*args)`` on the web loop (from ROS callbacks)."""
        loop = self.loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # closed between the check and the call
                pass

    @web.middleware
    async def _only_served_hosts(self, request: web.Request, handler):
        """Every request names this cockpit in its Host header, or gets 403 (served_host: DNS rebinding)."""
        host = request.headers.get("Host")
        if not served_host(host, self.bound_host, self.port):
            shown = repr(host[:80]) if host is not None else "none"
            self.node.get_logger().warn(f"refused a request for {request.path[:80]!r} with Host {shown}: not a name "
                                        "this cockpit serves (DNS rebinding?)", throttle_duration_sec=10.0)
            return web.Response(status=403, text=f"cockpit_node: Host {shown} is not a name this cockpit serves "
                                                 f"(localhost, 127.0.0.1, [::1] on port {self.port})\n")
        return await handler(request)

    async def _serve(self, host: str, port: int) -> tuple[str, int]:
        app = web.Application(middlewares=[self._only_served_hosts])
        logging.getLogger("aiohttp.server").addFilter(_MalformedRequestLog(self.node))
        web_dir = static_dir()
        app.router.add_get("/", _file_handler(web_dir / "index.html"))
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/api/bags", self._api_bags)
        app.router.add_get("/report/{bag}", self._report)
        for name in STATIC_FILES:  # exactly the page's files, not whatever else lies in the folder
            app.router.add_get(f"/static/{name}", _file_handler(web_dir / name))
        self._runner = web.AppRunner(app, handle_signals=False)  # rclpy owns SIGINT / SIGTERM
        await self._runner.setup()
        await web.TCPSite(self._runner, host, port).start()
        bound = self._runner.addresses[0]
        self.bound_host, self.port = host, int(bound[1])  # what served_host admits, from the first request on
        self._tasks = [asyncio.ensure_future(self._periodic_commands()), asyncio.ensure_future(self._heartbeat())]
        asyncio.ensure_future(self._refresh_bags())
        return host, int(bound[1])

    async def _cleanup(self) -> None:
        for task in self._tasks:
            task.cancel()
        for page in list(self.pages):
            await page.ws.close(code=1001, message=b"cockpit_node stopped")
        if self._runner is not None:
            await self._runner.cleanup()
        rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in rest:
            task.cancel()
        await asyncio.gather(*rest, return_exceptions=True)

    # --- ROS → page --------------------------------------------------------------------------
    def _mark_dirty(self) -> None:
        for page in self.pages:
            page.dirty.set()

    def on_image(self, packet: bytes | None) -> None:
        if packet is not None:
            self.image, self.image_seq = packet, self.image_seq + 1
            self._mark_dirty()

    def on_odom(self, odom: dict) -> None:
        prev, self.odom, self.odom_wall = self.odom, odom, time.monotonic()
        if prev is not None and math.hypot(odom["x"] - prev["x"], odom["y"] - prev["y"]) > RESET_JUMP_M:
            self.driver.new_episode()  # someone reset the sim: its set-point is 0 again
        self._mark_dirty()

    def on_step(self, record: dict) -> None:
        try:
            self.stats.on_step(record)
            self.driver.on_step(record)
        except (KeyError, TypeError, ValueError):
            return
        self.step_wall = time.monotonic()
        # Phase lock: the next periodic command goes out half a period after this step, well clear
        # of the sim's next tick, so each tick sees exactly one fresh command.
        self.next_due = self.loop.time() + self.period / 2
        self._mark_dirty()

    def on_track(self, description: dict) -> None:
        self.track, self.track_version = description, self.track_version + 1
        self._mark_dirty()

    # --- driving --------------------------------------------------------------------------------
    def _send_command(self) -> None:
        if not self.drive:
            return
        action, twist = self.driver.command()
        if self.node.publish_command(action, twist):
            self.commands_sent += 1
            self.last_command = {"action": action, "name": actions.ACTION_NAMES[action], "linear_x": twist.linear_x,
                                 "angular_z": twist.angular_z, "steer": self.driver.steer,
                                 "throttle": self.driver.throttle}

    async def _periodic_commands(self) -> None:
        """Every period while a page is connected (sleeping in short slices: on_step may move the phase)."""
        self.next_due = self.loop.time()
        while True:
            delay = self.next_due - self.loop.time()
            if delay > 0:
                await asyncio.sleep(min(delay, 0.02))
                continue
            if self.pages:
                self._send_command()
            self.next_due = self.loop.time() + self.period

    def _on_input(self, page: Page, steer: int, throttle: int) -> None:
        self.driver_page = page
        if self.driver.set_input(steer, throttle):
            self._send_command()  # at once: key → Twist latency is this call, not the next period
            self._mark_dirty()

    # --- page requests -------------------------------------------------------------------------
    async def _request(self, page: Page, msg: dict) -> dict:
        kind = msg.get("type")
        if kind == "record":
            return await (self._start_recording() if msg.get("on") else self._stop_recording())
        if kind == "reset":
            # From now on commands start from rest: one sent while the call is under way must not carry
            # the old episode's set-point into the new one, nor may a record of it that arrives meanwhile
            # (if the reset fails, the next step record gives the base back).
            self.driver.reset_requested()
            try:
                response = await asyncio.wait_for(
                    self.node.call_service(self.loop, self.node.reset_client, Trigger.Request()), SERVICE_TIMEOUT_S)
            except BaseException:
                self.driver.reset_failed()
                raise
            if response.success:
                started = re.match(r"episode (\d+) started", response.message)
                self.driver.new_episode(int(started[1]) if started else None)
                self.stats.on_reset()
            else:
                self.driver.reset_failed()
            return {"ok": bool(response.success), "message": response.message}
        if kind == "pause":
            response = await asyncio.wait_for(
                self.node.call_service(self.loop, self.node.pause_client, SetBool.Request(data=bool(msg.get("on")))),
                SERVICE_TIMEOUT_S)
            if response.success:
                self.paused = bool(msg.get("on"))
            return {"ok": bool(response.success), "message": response.message}
        if kind == "bags":
            await self._refresh_bags()
            return {"ok": True, "message": f"{len(self.bags)} bag(s) in {self.node.bag_dir}"}
        raise ValueError(f"unknown request type {kind!r}")

    async def _start_recording(self) -> dict:
        if self.recording is not None:
            return {"ok": False, "message": f"already recording to {self.recording['path']}"}
        recorder = await self.node.ros_thread.call(self.loop, self.node.start_recording)
        self.recording = {"recorder": recorder, "path": str(recorder.path), "name": recorder.path.name,
                          "started": time.monotonic()}
        self._mark_dirty()
        return {"ok": True, "message": f"recording to {recorder.path}"}

    async def _stop_recording(self) -> dict:
        if self.recording is None:
            return {"ok": False, "message": "not recording"}
        summary = await self.node.ros_thread.call(self.loop, self.node.stop_recording)
        self.recording = None
        await self._refresh_bags()
        return {"ok": True, "message": summary or "stopped"}

    async def _refresh_bags(self) -> None:
        recording = self.recording["path"] if self.recording else None
        bags = await self.loop.run_in_executor(None, self._scan_bags, recording)
        if bags != self.bags:
            self.bags, self.bags_version = bags, self.bags_version + 1
            self._mark_dirty()

    def _scan_bags(self, recording: str | None) -> list[dict]:
        """Summaries of the bags in bag_dir (a worker thread: reading bags must not stall driving);
        cached by path, size and modification time."""
        out = []
        for path in list_bags(self.node.bag_dir):
            if str(path) == recording:
                continue
            try:
                files = [path] if path.is_file() else sorted(f for f in path.iterdir() if f.is_file())
                key = (str(path), tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files))
            except OSError:
                continue
            if key not in self._summaries:
                self._summaries[key] = summarize_bag(path).as_dict()
            entry = self._summaries[key]
            if report_of(path) is not None:  # nac-inspect wrote a report beside the bag: the page links it
                entry = {**entry, "report": f"/report/{path.name}"}
            out.append(entry)
        return out

    async def _report(self, request: web.Request) -> web.StreamResponse:
        """The nac-inspect report of a bag in bag_dir (one self-contained HTML file), by the bag's name."""
        name = request.match_info["bag"]
        bag = self.node.bag_dir / name
        report = report_of(bag) if name not in ("", ".", "..") and "/" not in name and "\\" not in name else None
        if report is None:
            raise web.HTTPNotFound(text=f"no nac-inspect report for a bag {name!r} in {self.node.bag_dir}")
        return web.FileResponse(report, headers={"Content-Type": "text/html; charset=utf-8"})

    # --- page connection -------------------------------------------------------------------------
    def state(self) -> dict:
        now = time.monotonic()
        rec = self.recording
        return {
            "type": "state",
            "odom": self.odom,
            "episode": self.stats.as_dict(),
            "command": self.last_command,
            "commands_sent": self.commands_sent,
            "drive": self.drive,
            "paused": self.paused,
            "recording": None if rec is None else {
                "name": rec["name"], "path": rec["path"], "seconds": now - rec["started"],
                "steps": rec["recorder"].count(topics.EPISODE_STEP.name),
                "images": rec["recorder"].count(topics.IMAGE.name)},
            "odom_age_s": None if self.odom_wall is None else now - self.odom_wall,
            "step_age_s": None if self.step_wall is None else now - self.step_wall,
            "pages": len(self.pages),
        }

    async def _heartbeat(self) -> None:
        while True:
            await asyncio.sleep(HEARTBEAT_S)
            self._mark_dirty()

    async def _api_bags(self, request: web.Request) -> web.Response:
        await self._refresh_bags()
        return web.json_response({"bag_dir": str(self.node.bag_dir), "bags": self.bags})

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not same_origin(request.headers.get("Origin"), request.headers.get("Host")):
            return web.Response(status=403, text="cockpit_node: websocket from another origin refused")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=1 << 16)
        await ws.prepare(request)
        page = Page(ws)
        self.pages.add(page)
        await ws.send_json({"type": "hello", "drive": self.drive, "rate_hz": 1 / self.period,
                            "bag_dir": str(self.node.bag_dir), "actions": list(actions.ACTION_NAMES)})
        sender = asyncio.ensure_future(self._send_loop(page))
        page.dirty.set()
        try:
            async for message in ws:
                if message.type != WSMsgType.TEXT:
                    continue
                await self._on_message(page, message.data)
        finally:
            sender.cancel()
            self.pages.discard(page)
            if page is self.driver_page or not self.pages:
                # A page that goes away with a key held must not leave the car accelerating.
                self.driver_page = None
                if self.driver.set_input(*NEUTRAL):
                    self._send_command()
        return ws

    async def _on_message(self, page: Page, data: str) -> None:
        msg: dict = {}
        try:
            parsed = parse_json(data, "page message")  # same-origin, still bounded like every message
            if not isinstance(parsed, dict):
                raise ValueError("a message must be a JSON object")
            msg = parsed
            if msg.get("type") == "input":
                self._on_input(page, *parse_input(msg))
                return
            if msg.get("type") == "ping":  # the bench's websocket round-trip reference
                await page.ws.send_json({"type": "pong", "t": msg.get("t")})
                return
            reply = await self._request(page, msg)
        except (ValueError, RecorderError, RuntimeError, asyncio.TimeoutError) as exc:
            reply = {"ok": False, "message": str(exc) or type(exc).__name__}
        if not page.ws.closed:
            await page.ws.send_json({"type": "reply", "request": msg.get("type"), "id": msg.get("id"), **reply})
        self._mark_dirty()

    async def _send_loop(self, page: Page) -> None:
        ws = page.ws
        while not ws.closed:
            await page.dirty.wait()
            page.dirty.clear()
            try:
                if page.track_version != self.track_version and self.track is not None:
                    page.track_version = self.track_version
                    await ws.send_json({"type": "track", "description": self.track})
                if page.bags_version != self.bags_version:
                    page.bags_version = self.bags_version
                    await ws.send_json({"type": "bags", "bag_dir": str(self.node.bag_dir), "bags": self.bags})
                if page.image_seq != self.image_seq and self.image is not None:
                    page.image_seq = self.image_seq
                    await ws.send_bytes(self.image)
                await ws.send_json(self.state())
            except (ConnectionError, RuntimeError):  # the page went away mid-send
                return
            await asyncio.sleep(SEND_INTERVAL_S)


def main(args=None) -> int:
    return run_node(CockpitNode, args, param_defaults={"use_sim_time": "true"}, on_shutdown=lambda n: n.shutdown())


if __name__ == "__main__":
    raise SystemExit(main())
