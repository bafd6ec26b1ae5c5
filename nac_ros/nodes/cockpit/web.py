"""The cockpit's web side: the aiohttp server in its own thread and event loop, which owns the
cockpit's state (the latest frame, odometry, episode, track and bag list) and sends it to each page."""
from __future__ import annotations

import asyncio
import logging
import math
import re
import threading
import time
from typing import TYPE_CHECKING

from aiohttp import WSMsgType, web
from std_srvs.srv import SetBool, Trigger

from nac_ros.bags import schema, topics
from nac_ros.bags.schema import parse_json
from nac_ros.nodes.cockpit.coach import Coach
from nac_ros.nodes.cockpit.driver import NEUTRAL, Driver, parse_input
from nac_ros.nodes.cockpit.files import STATIC_FILES, BagList, file_handler, static_dir
from nac_ros.nodes.cockpit.hosts import MalformedRequestLog, same_origin, served_host
from nac_ros.nodes.cockpit.loop_thread import LoopThread
from nac_ros.nodes.episode_stats import EpisodeStats
from nac_ros.nodes.recorder_node import RecorderError
from sim import actions

if TYPE_CHECKING:
    from nac_ros.nodes.cockpit_node import CockpitNode

RESET_JUMP_M = 1.0  # an odometry jump this large is a reset by someone else (the bag reader's rule too)
SEND_INTERVAL_S = 1 / 30  # at most this often to each page: a lock-step sim may step at hundreds of Hz
HEARTBEAT_S = 0.5  # state to every page at least this often (recording clock, "sim silent" hints)
SERVICE_TIMEOUT_S = 5.0


class Page:
    """One connected page: its websocket and what it has been sent."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.dirty = asyncio.Event()
        self.image_seq = -1
        self.track_version = -1
        self.bags_version = -1


class CockpitWeb(LoopThread):
    """The aiohttp app, in its own thread; every attribute below is only touched on its loop."""

    def __init__(self, node: CockpitNode, rate_hz: float, drive: bool, coach: Coach | None = None) -> None:
        self.node, self.period, self.drive, self.coach = node, 1.0 / rate_hz, drive, coach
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
        self._bag_list: BagList | None = None  # made on first use: the node's bag_dir
        self.recording: dict | None = None
        self.paused = False
        self.last_command: dict | None = None
        self.commands_sent = 0
        self.next_due = 0.0
        self._tasks: list[asyncio.Task] = []
        self._runner: web.AppRunner | None = None
        self.bound_host, self.port = "127.0.0.1", 0  # set once bound; port 0 admits no request before

    @property
    def bag_list(self) -> BagList:
        if self._bag_list is None:
            self._bag_list = BagList(self.node.bag_dir)
        return self._bag_list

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
        logging.getLogger("aiohttp.server").addFilter(MalformedRequestLog(self.node))
        web_dir = static_dir()
        app.router.add_get("/", file_handler(web_dir / "index.html"))
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/api/bags", self._api_bags)
        app.router.add_get("/report/{bag}", self._report)
        for name in STATIC_FILES:  # exactly the page's files, not whatever else lies in the folder
            app.router.add_get(f"/static/{name}", file_handler(web_dir / name))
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
            if self.coach is not None:
                self.coach.on_step(record)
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

    def on_advice(self, advice: dict) -> None:
        self.coach.on_advice(advice, self.loop.time())

    # --- driving --------------------------------------------------------------------------------
    def _send_command(self) -> None:
        if not self.drive:
            return
        actor = None
        if self.coach is None:
            action, twist = self.driver.command()
        elif (chosen := self.coach.command(self.driver, self.loop.time())) is None:
            return
        else:
            who, action, twist, policy_action = chosen
            actor = schema.actor_record(who, action, policy_action)
        if self.node.publish_command(action, twist, actor):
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
            if self.pages or (self.coach is not None and self.coach.started):  # the policy needs no page
                self._send_command()
            self.next_due = self.loop.time() + self.period

    def _on_input(self, page: Page, steer: int, throttle: int) -> None:
        self.driver_page = page
        if self.coach is not None:
            self.coach.on_input(steer, throttle, self.loop.time())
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
        if kind == "coach" and self.coach is not None:  # start / stop the policy's driving
            self.coach.started = bool(msg.get("on"))
            return {"ok": True, "message": "the policy drives; hold a key to take over" if self.coach.started
                    else "coaching stopped: nobody drives"}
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
        bags = await self.loop.run_in_executor(None, self.bag_list.scan, recording)
        if bags != self.bags:
            self.bags, self.bags_version = bags, self.bags_version + 1
            self._mark_dirty()

    async def _report(self, request: web.Request) -> web.StreamResponse:
        """The nac-inspect report of a bag in bag_dir (one self-contained HTML file), by the bag's name."""
        name = request.match_info["bag"]
        report = self.bag_list.report(name)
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
            "coach": None if self.coach is None else self.coach.as_dict(self.loop.time()),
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
        await ws.send_json({"type": "hello", "drive": self.drive, "coach": self.coach is not None, "rate_hz": 1 / self.period,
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
