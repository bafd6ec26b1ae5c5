"""cockpit_node: drive, watch and record the sim from a web page (http://127.0.0.1:8765/ by default).

Usage: cockpit_node [--ros-args -p port:=8765 -p bag_dir:=bags -p host:=127.0.0.1 ...]
then open the URL it prints. Ctrl-C (or SIGTERM) closes a running recording and stops the server.

The page
    Plain files in nac_ros/web/, nothing fetched off this machine: the live camera frame, a top-down map
    of the track (from the latched ``track/description``) with the car, its trail and the obstacles, and
    speed / set-point / reward / episode return / why the last episode ended. Buttons record, reset
    (sim_node's ``reset``) and pause (``pause``); the bags in ``bag_dir`` are listed with a summary each
    (nac_ros/bags/summary.py) and a link to a bag's ``nac-inspect`` report (``/report/BAG``).

Driving
    Arrows or WASD, space brakes (held keys act, released keys are straight + hold), or a gamepad. The
    cockpit publishes ``cmd_action`` then ``cmd_vel`` every 1/rate_hz s while a page is connected and at
    once when the input changes, on the set-point the sim applied last (cockpit/driver.py), half a period
    after the sim's steps.

Recording
    In this process with recorder_node's :class:`BagRecorder` into ``bag_dir/teleop-YYYYmmdd-HHMMSS``;
    stopping it, quitting or SIGTERM leaves a closed bag that ``nac-train --bag`` reads.

Security
    Every request must name a host this cockpit serves in its ``Host`` header (loopback names, the
    ``host`` parameter's address; any IP address when that is a wildcard) with its port, else 403 and
    one line: the DNS-rebinding guard (cockpit/hosts.py). Websockets must come from the page this server
    served (``Origin``). Every message is untrusted and bounded (nac_ros/bags/schema.py, sim/track.py);
    what fails is dropped with a rate-limited warning and the node keeps running.

Parameters (read at start-up; set_parameters on a running node refuses them)
    host (string, "127.0.0.1")  address the page listens on; anything but loopback exposes the driving
                                and recording controls to the network (a warning is logged)
    port (int, 8765)            TCP port (0 = any free port; the log line says which)
    bag_dir (string, "bags")    where recordings go and which bags the page lists
    storage (string, "mcap")    "mcap" or "sqlite3", as recorder_node
    rate_hz (double, 5.0)       command rate while a page is connected
    drive (bool, true)          false: watch only (no cmd_vel / cmd_action), e.g. while policy_node drives
    coach (bool, false)         coaching (cockpit/coach.py): the policy's ``policy/action`` drives, a held
                                key takes over; each command goes with a ``cmd_actor`` message
    autostart (bool, false)     coach: the policy drives from the start (else once start is pressed)
    grace_s (double, 1.0)       coach: how long the person keeps the car after releasing the keys
    use_sim_time (bool, true)   bag messages are stamped with sim time, as recorder_node does

Threads
    rclpy spins in the main thread (nodes/common.py run_node); the aiohttp server (cockpit/web.py) runs
    its own asyncio loop in a second thread and owns the cockpit's state. ROS callbacks hand messages
    over with ``loop.call_soon_threadsafe``; work that creates or destroys ROS entities or calls services
    goes back to the executor thread (cockpit/ros_thread.py). Publishing is thread-safe in rclpy and is
    done straight from the web thread, so a key press reaches DDS without a thread hop.
"""
from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from pathlib import Path

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String, UInt8
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import topics
from nac_ros.bags.images import ImageFormatError
from nac_ros.bags.schema import RecordError, parse_advice_record, parse_step_record
from nac_ros.nodes.cockpit.coach import GRACE_S, Coach
from nac_ros.nodes.cockpit.files import STATIC_FILES, static_dir
from nac_ros.nodes.cockpit.hosts import is_loopback, url_of
from nac_ros.nodes.cockpit.page_data import bag_path, image_packet, odom_dict, parse_description
from nac_ros.nodes.cockpit.ros_thread import RosThread, resolve
from nac_ros.nodes.cockpit.web import CockpitWeb
from nac_ros.nodes.common import NodeConfigError, RCLError, reject_fixed_parameters, run_node
from nac_ros.nodes.qos import profile
from nac_ros.nodes.recorder_node import STORAGES, BagRecorder, RecorderError
from sim import actions

PARAMETERS = {"host": "127.0.0.1", "port": 8765, "bag_dir": "bags", "storage": "mcap", "rate_hz": 5.0,
              "drive": True, "coach": False, "autostart": False, "grace_s": GRACE_S}


class CockpitNode(Node):
    def __init__(self) -> None:
        super().__init__("cockpit_node")
        p = self._read_parameters()
        self.bag_dir, self.storage = Path(p["bag_dir"]), p["storage"]
        self.recorder: BagRecorder | None = None
        self.ros_thread = RosThread(self)
        coach = Coach(float(p["grace_s"]), started=bool(p["autostart"])) if p["coach"] else None
        self.web = CockpitWeb(self, rate_hz=float(p["rate_hz"]), drive=bool(p["drive"]), coach=coach)
        self._create_interfaces(drive=bool(p["drive"]), coach=bool(p["coach"]))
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
        if not (isinstance(p["grace_s"], float) and 0.0 <= p["grace_s"] <= 60.0):
            raise NodeConfigError(f"cockpit_node: parameter 'grace_s' must be 0..60 s, got {p['grace_s']!r}")
        if p["coach"] and not p["drive"]:
            raise NodeConfigError("cockpit_node: parameter 'coach' needs drive:=true (the coach sends the commands)")
        if not p["rate_hz"] > 0:
            raise NodeConfigError(f"cockpit_node: parameter 'rate_hz' must be > 0, got {p['rate_hz']!r}")
        if not p["bag_dir"]:
            raise NodeConfigError("cockpit_node: parameter 'bag_dir' is empty")
        if Path(p["bag_dir"]).exists() and not Path(p["bag_dir"]).is_dir():
            raise NodeConfigError(f"cockpit_node: parameter 'bag_dir' {p['bag_dir']} exists and is not a folder")
        if not all((static_dir() / name).is_file() for name in ("index.html", *STATIC_FILES)):
            raise NodeConfigError(f"cockpit_node: the page's files are missing from {static_dir()} (a broken install?)")
        return p

    def _create_interfaces(self, drive: bool, coach: bool) -> None:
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
        self.pub_action = self.pub_twist = self.pub_actor = None
        if coach:
            self.create_subscription(String, topics.POLICY_ACTION.name,
                                     lambda m: self._json(m, parse_advice_record, self.web.on_advice),
                                     profile(topics.POLICY_ACTION))
            self.pub_actor = self.create_publisher(String, topics.CMD_ACTOR.name, profile(topics.CMD_ACTOR))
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
    def publish_command(self, action: int, twist: actions.Twist2D, actor: dict | None = None) -> bool:
        """(``cmd_actor`` while coaching,) ``cmd_action`` then ``cmd_vel`` (the index must not trail its
        Twist); False once shutting down."""
        if self.pub_twist is None or not self.context.ok():
            return False
        msg = Twist()
        msg.linear.x, msg.angular.z = float(twist.linear_x), float(twist.angular_z)
        try:
            if actor is not None and self.pub_actor is not None:
                self.pub_actor.publish(String(data=json.dumps(actor)))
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
                resolve(loop, fut, error=RuntimeError(f"service {client.srv_name} is not available (is sim_node running?)"))
                return
            client.call_async(request).add_done_callback(done)

        def done(ros_future) -> None:
            error = ros_future.exception()
            resolve(loop, fut, None if error is not None else ros_future.result(), error)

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


def main(args=None) -> int:
    return run_node(CockpitNode, args, param_defaults={"use_sim_time": "true"}, on_shutdown=lambda n: n.shutdown())


if __name__ == "__main__":
    raise SystemExit(main())
