"""cockpit_node in a real browser: Debian's chromium driven by Playwright, with sim_node and
cockpit_node as separate processes on a private DDS domain and a watcher process that sees what the
car and the commands really do. Then nac-train on the bag the page recorded.

Without chromium (or the playwright package) the browser tests skip, unless NAC_REQUIRE_BROWSER=1
(CI, .ci/run) makes that a failure. The pure parts of the cockpit are tested without a browser.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nac_ros.bags.summary import list_bags, summarize_bag, summarize_records
from rosgraph import ROOT, log_has, ros_env, start_loop, start_node, stop, wait_for
from sim import actions

NEUTRAL = actions.action_index(1, 1)
ACCELERATE = actions.action_index(1, 0)


# What the car and the drivers really do, seen from a process of its own: JSON lines with wall time.
WATCHER = r"""
import json, sys, time, rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import String, UInt8
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("cockpit_test_watcher")
out = open(sys.argv[1], "a", buffering=1)
def emit(kind, **kw):
    out.write(json.dumps({"t": time.time(), "kind": kind, **kw}) + "\n")
node.create_subscription(Odometry, topics.ODOM.name, lambda m: emit("odom", speed=m.twist.twist.linear.x,
    stamp=m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), profile(topics.ODOM))
node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: emit("action", data=m.data), profile(topics.CMD_ACTION))
node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: emit("twist", linear=m.linear.x, angular=m.angular.z),
                         profile(topics.CMD_VEL))
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: emit("step", **{k: v for k, v in json.loads(m.data).items()
    if k in ("episode", "step", "action", "linear_x", "termination_reason")}), profile(topics.EPISODE_STEP))
emit("ready")
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


class Watcher:
    def __init__(self, path: Path, env: dict):
        self.path = path
        self.proc = subprocess.Popen([sys.executable, "-c", WATCHER, str(path)], env=env, cwd=ROOT)
        wait_for(lambda: path.exists() and "ready" in path.read_text(), 60, "the watcher process")

    def events(self, kind: str, since: float = 0.0, until: float = float("inf")) -> list[dict]:
        lines = self.path.read_text().splitlines()
        events = [json.loads(line) for line in lines if line.strip()]
        return [e for e in events if e["kind"] == kind and since <= e["t"] < until]


def cockpit_url(log: Path) -> str:
    def found():
        match = re.search(rb"cockpit at (http://\S+)", log.read_bytes()) if log.exists() else None
        return match and match.group(1).decode()
    return wait_for(found, 60, "cockpit_node's URL in its log")


@pytest.fixture
def graph(tmp_path):
    """sim_node (real time) + cockpit_node (any free port, bags under tmp) + the watcher."""
    env = ros_env()
    logs = {name: tmp_path / f"{name}.log" for name in ("sim", "cockpit")}
    procs = {"sim": start_node("sim_node", "mode:=realtime", "seed:=0", env=env, log=logs["sim"])}
    procs["cockpit"] = start_node("cockpit_node", "port:=0", f"bag_dir:={tmp_path / 'bags'}", env=env,
                                  log=logs["cockpit"])
    watcher = Watcher(tmp_path / "watch.jsonl", env)
    try:
        url = cockpit_url(logs["cockpit"])
        wait_for(lambda: log_has(logs["sim"], "sim_node ready"), 60, "sim_node ready")
        yield {"url": url, "env": env, "logs": logs, "procs": procs, "watcher": watcher, "bags": tmp_path / "bags"}
    finally:
        stop(watcher.proc)
        for name in ("cockpit", "sim"):
            stop(procs[name])


def open_page(browser, url: str):
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    page.wait_for_function("window.cockpit && cockpit.connected && cockpit.images > 0 && cockpit.track !== null",
                           timeout=60_000)
    return page, errors


def camera_pixels(page) -> str:
    return page.evaluate("document.getElementById('camera').toDataURL()")


def wait_reply(page, request: str, timeout_s: float = 30) -> dict:
    page.wait_for_function(f"cockpit.replies.some(r => r.request === {json.dumps(request)})", timeout=timeout_s * 1000)
    reply = page.evaluate(f"cockpit.replies.filter(r => r.request === {json.dumps(request)}).pop()")
    page.evaluate(f"cockpit.replies = cockpit.replies.filter(r => r.request !== {json.dumps(request)})")
    return reply


def drive_pattern(page, seconds: float) -> None:
    """A newcomer's driving: bursts of throttle, some steering, braking; crashes start new episodes."""
    end = time.monotonic() + seconds
    pattern = [("ArrowUp", 0.8), (None, 0.6), ("ArrowLeft", 0.3), ("KeyW", 0.4), (None, 0.5), ("Space", 0.4),
               ("ArrowRight", 0.2), (None, 0.4)]
    while time.monotonic() < end:
        for key, hold in pattern:
            if time.monotonic() >= end:
                break
            if key is None:
                time.sleep(hold)
                continue
            page.keyboard.down(key)
            time.sleep(hold)
            page.keyboard.up(key)


def test_drive_in_the_browser_record_and_train(browser, graph, tmp_path):
    watcher = graph["watcher"]
    page, errors = open_page(browser, graph["url"])

    # Connected but nobody drives: the page sends straight+hold and the sim waits (no steps).
    t_open = time.time()
    wait_for(lambda: len(watcher.events("action", since=t_open)) >= 3, 60, "the page's periodic commands")
    t_idle = time.time()
    time.sleep(2.0)  # the window in which nothing may happen (an absence has no event to wait for)
    assert watcher.events("step", since=t_idle) == [], "the sim stepped while nobody drove"
    idle_actions = {e["data"] for e in watcher.events("action", since=t_idle)}
    assert idle_actions == {NEUTRAL}, idle_actions
    before = camera_pixels(page)
    images_before = page.evaluate("cockpit.images")

    # Hold ArrowUp for 2 s: the odometry speed rises, the camera image changes.
    t_down = time.time()
    page.keyboard.down("ArrowUp")
    time.sleep(2.0)
    t_up = time.time()
    page.keyboard.up("ArrowUp")
    speeds = [e["speed"] for e in watcher.events("odom", since=t_down, until=t_up + 0.5)]
    assert speeds and max(speeds) > 1.5, speeds
    # from the first accelerate command to the release, nothing else (ordered on one publisher, so a
    # neutral command still in flight at the key press cannot come after it)
    held = watcher.events("action", since=t_down, until=t_up)
    first = next(i for i, e in enumerate(held) if e["data"] == ACCELERATE)
    assert {e["data"] for e in held[first:]} == {ACCELERATE}
    page.wait_for_function(f"cockpit.images > {images_before + 3}", timeout=10_000)
    assert camera_pixels(page) != before, "the camera image did not change while driving"

    # Released: the throttle goes neutral (straight+hold) at once and stays there.
    def after_release():
        released = watcher.events("action", since=t_up)
        first = next((i for i, e in enumerate(released) if e["data"] == NEUTRAL), None)
        return None if first is None else released[first:]
    wait_for(lambda: len(after_release() or []) >= 6, 30, "6 commands after the release")
    after = after_release()
    assert {e["data"] for e in after} == {NEUTRAL}, after
    assert page.evaluate("cockpit.state.command.action") == NEUTRAL
    # the key → neutral command went out within a fraction of a second, not at a timeout
    first_neutral = min(e["t"] for e in watcher.events("action", since=t_up) if e["data"] == NEUTRAL)
    assert first_neutral - t_up < 0.5
    page.keyboard.down("Space")  # brake to a stop before recording
    wait_for(lambda: page.evaluate("Math.abs(cockpit.state.odom.speed) < 0.05"), 30, "the car to stop")
    page.keyboard.up("Space")

    # Record 20 s of driving, stop, and the bag is listed with its summary.
    page.click("#record")
    start = wait_reply(page, "record")
    assert start["ok"], start
    page.wait_for_function("cockpit.state.recording !== null", timeout=10_000)
    name = page.evaluate("cockpit.state.recording.name")
    assert re.fullmatch(r"teleop-\d{8}-\d{6}(-\d+)?", name), name
    drive_pattern(page, 20.0)
    page.keyboard.down("Space")
    wait_for(lambda: page.evaluate("Math.abs(cockpit.state.odom.speed) < 0.05"), 30, "the car to stop")
    page.keyboard.up("Space")
    steps_shown = page.evaluate("cockpit.state.recording.steps")
    assert steps_shown > 20, steps_shown
    assert page.text_content("#recording").startswith(name)
    page.click("#record")
    stop_reply = wait_reply(page, "record")
    assert stop_reply["ok"] and "closed" in stop_reply["message"], stop_reply
    bag = graph["bags"] / name
    assert bag.is_dir() and (bag / "metadata.yaml").exists()
    page.wait_for_function(f"cockpit.bags.some(b => b.name === {json.dumps(name)})", timeout=20_000)
    listed = page.evaluate(f"cockpit.bags.find(b => b.name === {json.dumps(name)})")
    assert listed["error"] is None and listed["steps"] >= steps_shown and listed["episodes"] >= 1
    assert name in page.text_content("#bags")
    summary = summarize_bag(bag)
    assert summary.steps == listed["steps"] and summary.mean_return == pytest.approx(listed["mean_return"])
    # at most 20 s of 5 Hz steps: standing time while the car waited for the throttle is not in it
    assert summary.steps <= 5 * 22
    assert errors == [], errors

    # nac-train on what the page recorded.
    run = tmp_path / "run"
    train = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bag), "--obs", "state",
                            "--pretrain-steps", "20", "--online-steps", "10", "--eval-episodes", "1", "--no-progress",
                            "--out", str(run)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert train.returncode == 0, train.stderr[-3000:]
    results = json.loads((run / "results.json").read_text())
    assert results["demonstrations"]["transitions"] >= 1
    # The page and nac-train count the same bag: equal, or each says why they differ (issue 29 item 4).
    assert "nac-train leaves out a step whose observation the bag lacks" in " ".join(page.text_content("#bags-note").split())
    dropped = re.search(r"dropped (\d+) step records? without", train.stdout)
    fewer = int(dropped.group(1)) if dropped else 0
    assert listed["steps"] == results["demonstrations"]["transitions"] + fewer, train.stdout
    if fewer:
        assert f"so it shows {fewer} more" in train.stdout, train.stdout
    page.close()


def test_reset_pause_and_sigterm_while_recording(browser, graph):
    watcher = graph["watcher"]
    page, errors = open_page(browser, graph["url"])
    page.click("#record")  # a person's double click starts one recording, without an error (issue 27)
    time.sleep(0.15)
    page.click("#record", force=True)  # force: on the button even if it is disabled, as a mouse would
    assert wait_reply(page, "record")["ok"]
    page.wait_for_function("cockpit.state.recording !== null", timeout=10_000)
    name = page.evaluate("cockpit.state.recording.name")
    page.keyboard.down("ArrowUp")
    time.sleep(1.0)
    assert page.evaluate("cockpit.replies.filter(r => r.request === 'record').length") == 0  # no second reply
    assert "error" not in page.get_attribute("#notice", "class")
    page.keyboard.up("ArrowUp")

    # pause: the sim stops stepping although the car is moving and commands keep coming
    page.click("#pause")
    paused = wait_reply(page, "pause")
    assert paused["ok"], paused
    match = re.fullmatch(r"paused in episode (\d+) after (\d+) steps", paused["message"])
    assert match, paused
    time.sleep(1.5)  # the window in which no new step may come (an absence has no event to wait for)
    # a record still in flight may arrive in the window; none may be later than the step the reply names
    late = [e for e in watcher.events("step") if (e["episode"], e["step"] + 1) > (int(match[1]), int(match[2]))]
    assert late == [], late
    assert page.evaluate("cockpit.state.paused") is True
    page.click("#pause")
    assert wait_reply(page, "pause")["ok"]
    t_resumed = time.time()
    wait_for(lambda: watcher.events("step", since=t_resumed), 10, "steps after resuming")

    # reset: a new episode whose first command starts from set-point 0
    page.click("#reset")
    reset = wait_reply(page, "reset")
    assert reset["ok"] and reset["message"].startswith("episode "), reset
    new_episode = int(reset["message"].split()[1])
    t_reset = time.time()
    page.keyboard.down("ArrowUp")
    time.sleep(0.8)  # held for 0.8 s: the input, not a synchronisation
    page.keyboard.up("ArrowUp")
    wait_for(lambda: [e for e in watcher.events("step", since=t_reset) if e["episode"] == new_episode], 30,
             "the new episode's steps")
    steps = [e for e in watcher.events("step", since=t_reset) if e["episode"] == new_episode]
    assert steps and steps[0]["step"] == 0 and steps[0]["linear_x"] == pytest.approx(actions.SPEED_STEP)
    assert steps[0]["action"] == ACCELERATE
    assert page.evaluate("cockpit.state.episode.last_end.reason") == "reset"

    # a gamepad (the Gamepad API, standard mapping): stick left + right trigger = left+accelerate
    page.evaluate("""() => {
        const button = (v) => ({ value: v, pressed: v > 0.5, touched: v > 0 });
        window.testPads = [{ id: "test pad", mapping: "standard", connected: true, axes: [-0.9, 0, 0, 0],
                             buttons: Array.from({ length: 17 }, (_, i) => button(i === 7 ? 1 : 0)) }];
        Object.defineProperty(navigator, "getGamepads", { value: () => window.testPads, configurable: true });
    }""")
    t_pad = time.time()
    page.wait_for_function("document.getElementById('gamepad').textContent.includes('test pad')", timeout=10_000)
    wait_for(lambda: any(e["data"] == actions.action_index(0, 0) for e in watcher.events("action", since=t_pad)), 10,
             "left+accelerate from the gamepad")
    page.evaluate("window.testPads = []")  # unplugged: neutral again
    t_unplugged = time.time()
    wait_for(lambda: [e["data"] for e in watcher.events("action", since=t_unplugged)][-1:] == [NEUTRAL], 10,
             "neutral after the gamepad went away")

    # SIGTERM mid-recording: the cockpit exits 0 and leaves a closed bag
    assert stop(graph["procs"]["cockpit"], signal.SIGTERM) == 0, graph["logs"]["cockpit"].read_text()
    log = graph["logs"]["cockpit"].read_text()
    assert f"closed {graph['bags'] / name}" in log and "Traceback" not in log
    summary = summarize_bag(graph["bags"] / name)
    assert summary.error is None and summary.steps >= 5, summary
    assert errors == [], errors
    page.close()


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loop_url(log: Path) -> str:
    def found():
        match = re.search(r"open (http://\S+) in a browser", log.read_text()) if log.exists() else None
        return match and match.group(1)
    return wait_for(found, 180, f"nac-loop's address in {log.name}")


def stop_loop(proc: subprocess.Popen, log: Path, nodes: tuple[str, ...]) -> None:
    proc.send_signal(signal.SIGINT)
    assert proc.wait(180) == 0, log.read_text()[-3000:]  # a deadline for a loaded machine
    text = log.read_text()
    for name in nodes:
        assert f"nac-loop: {name} stopped (exit 0)" in text, text[-3000:]
    assert "Traceback" not in text, text


def test_the_newcomer_flow_teleop_record_train_drive(browser, tmp_path):
    """The README's first steps, each as a user runs it: nac-loop teleop, drive and record in the
    browser, nac-train on that bag, nac-loop drive with the cockpit watching; Ctrl-C ends each loop."""
    env = ros_env()
    bags = tmp_path / "bags"
    log = tmp_path / "teleop.log"
    loop = start_loop(["teleop", "--port", free_port(), "--bag-dir", bags], log, env)
    try:
        page, errors = open_page(browser, loop_url(log))
        page.click("#record")
        assert wait_reply(page, "record")["ok"]
        page.wait_for_function("cockpit.state.recording !== null", timeout=10_000)
        name = page.evaluate("cockpit.state.recording.name")
        drive_pattern(page, 12.0)
        page.click("#record")
        assert wait_reply(page, "record")["ok"]
        page.wait_for_function(f"cockpit.bags.some(b => b.name === {json.dumps(name)})", timeout=20_000)
        assert errors == [], errors
        page.close()
    finally:
        stop_loop(loop, log, ("cockpit_node", "sim_node"))
    bag = bags / name
    assert summarize_bag(bag).steps >= 10

    run = tmp_path / "run"
    train = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bag), "--obs", "state",
                            "--pretrain-steps", "50", "--online-steps", "10", "--eval-episodes", "1", "--no-progress",
                            "--out", str(run)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert train.returncode == 0, train.stderr[-3000:]

    log = tmp_path / "drive.log"
    loop = start_loop(["drive", "--checkpoint", run / "policy.pt", "--port", free_port(), "--sample"], log, env)
    try:
        page, errors = open_page(browser, loop_url(log))
        assert page.evaluate("cockpit.state.drive") is False  # the cockpit only watches
        images = page.evaluate("cockpit.images")
        page.wait_for_function(f"cockpit.images > {images + 20}", timeout=60_000)  # the policy steps the sim
        page.wait_for_function("cockpit.state.episode.steps > 5 || cockpit.state.episode.last_end !== null",
                               timeout=60_000)
        assert errors == [], errors
        page.close()
    finally:
        stop_loop(loop, log, ("cockpit_node", "policy_node", "sim_node"))


# --- without a browser ----------------------------------------------------------------------------------
def test_driver_commands_follow_the_sims_set_point():
    from nac_ros.nodes.cockpit.driver import Driver

    d = Driver()
    assert d.command() == (NEUTRAL, actions.Twist2D(0.0, 0.0))
    assert d.set_input(1, 0) and not d.set_input(1, 0)
    # every command until the sim's next step is the same: a repeat never adds a second step
    assert d.command() == d.command() == (ACCELERATE, actions.Twist2D(0.5, 0.0))
    d.on_step({"linear_x": 0.5, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 1.0
    d.set_input(0, 2)
    assert d.command() == (actions.action_index(0, 2), actions.Twist2D(0.0, actions.YAW_RATE))
    d.on_step({"linear_x": 3.0, "terminated": True, "truncated": False})  # the episode ended: the sim reset
    d.set_input(1, 0)
    assert d.command()[1].linear_x == 0.5
    d.on_step({"linear_x": 9.0, "terminated": False, "truncated": False})  # clamped like the sim does
    assert d.command()[1].linear_x == actions.MAX_SPEED
    d.new_episode()
    assert d.command()[1].linear_x == 0.5
    # a reset to episode 4 (its reply): a record of episode 3 still in flight does not carry its set-point over
    d.new_episode(4)
    d.on_step({"episode": 3, "step": 17, "linear_x": 2.0, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 0.5
    d.on_step({"episode": 4, "step": 0, "linear_x": 0.5, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 1.0
    # a reset under way (its reply not in yet): a record of episode 4 that arrives meanwhile is stale too
    # (seen on loaded cores: the new episode's first step took the old set-point 1.0 instead of 0.5)
    d.reset_requested()
    d.on_step({"episode": 4, "step": 1, "linear_x": 1.0, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 0.5
    d.new_episode(5)  # the reply
    d.on_step({"episode": 5, "step": 0, "linear_x": 0.5, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 1.0
    # a reset that failed: the episode goes on, and its records give the base back
    d.reset_requested()
    d.reset_failed()
    d.on_step({"episode": 5, "step": 1, "linear_x": 1.5, "terminated": False, "truncated": False})
    assert d.command()[1].linear_x == 2.0


def test_episode_stats_and_bag_summary_of_records():
    from nac_ros.nodes.episode_stats import EpisodeStats

    records = [{"episode": 0, "step": i, "reward": 1.0, "terminated": i == 2, "truncated": False,
                "termination_reason": "crash" if i == 2 else None} for i in range(3)]
    records += [{"episode": 1, "step": i, "reward": 2.0, "terminated": False, "truncated": False,
                 "termination_reason": None} for i in range(2)]
    stats = EpisodeStats()
    for r in records:
        stats.on_step(r)
    d = stats.as_dict()
    assert d["episode"] == 1 and d["steps"] == 2 and d["return"] == 4.0
    assert d["last_end"] == {"episode": 0, "steps": 3, "return": 3.0, "reason": "crash"}
    stats.on_reset()
    assert stats.as_dict()["last_end"]["reason"] == "reset" and stats.as_dict()["episode"] is None
    stats.on_step({"episode": 2, "step": 0, "reward": 0.5})
    stats.on_step({"episode": 3, "step": 0, "reward": 0.5})  # episode 2 ended by someone else's reset
    assert stats.as_dict()["last_end"] == {"episode": 2, "steps": 1, "return": 0.5, "reason": "reset"}
    fresh = EpisodeStats()  # what a driver's set-point restarts on: an end record, or a reset without one
    assert [fresh.on_step(r) for r in records] == [False, False, True, False, False]
    assert fresh.on_step({"episode": 5, "step": 0, "reward": 0.0}) is True  # episode 1 was reset away
    s = summarize_records(records[::-1])
    assert s["episodes"] == 2 and s["steps"] == 5 and s["finished"] == 1 and s["mean_return"] == 3.5
    assert s["end_reasons"] == {"crash": 1, "recording stopped": 1}  # episode 1 was under way at the end
    cut = summarize_records(records[3:] + [{"episode": 2, "step": 0, "reward": 0.0}])
    assert cut["end_reasons"] == {"reset": 1, "recording stopped": 1}  # episode 1 was reset, 2 under way


def test_summary_reads_a_demo_bag_and_reports_unreadable_ones(tmp_path):
    from nac_ros.bags.demos import DemoConfig, record_demonstrations

    bag = tmp_path / "demo"
    record_demonstrations(bag, DemoConfig(transitions=40, corrupt=(0.0,), seed=2, time_limit=15), progress=False)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.mcap").write_bytes(b"not an mcap file")
    (tmp_path / "notes").mkdir()
    assert {p.name for p in list_bags(tmp_path)} == {"demo", "junk"}
    s = summarize_bag(bag)
    assert s.error is None and s.steps >= 40 and s.episodes >= 2 and s.mean_return is not None
    bad = summarize_bag(tmp_path / "junk")
    assert bad.error and bad.error.startswith("cannot read") and bad.steps == 0


def test_small_pieces():
    from nac_ros.nodes.cockpit.driver import parse_input
    from nac_ros.nodes.cockpit.hosts import is_loopback, same_origin

    assert parse_input({"steer": 0, "throttle": 2}) == (0, 2)
    for bad in ({"steer": 3, "throttle": 0}, {"steer": True, "throttle": 1}, {"throttle": 1}, {"steer": "0", "throttle": 1}):
        with pytest.raises(ValueError):
            parse_input(bad)
    assert same_origin(None, "127.0.0.1:8765") and same_origin("http://127.0.0.1:8765", "127.0.0.1:8765")
    assert not same_origin("http://evil.example", "127.0.0.1:8765")
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and not is_loopback("0.0.0.0")


def test_bag_names_never_collide(tmp_path):
    from nac_ros.nodes.cockpit.page_data import bag_path

    when = time.strptime("2026-01-02 03:04:05", "%Y-%m-%d %H:%M:%S")
    first = bag_path(tmp_path, when)
    assert first.name == "teleop-20260102-030405"
    first.mkdir()
    assert bag_path(tmp_path, when).name == "teleop-20260102-030405-2"


def test_bad_parameters_and_a_foreign_origin(tmp_path):
    env = ros_env()
    bad = start_node("cockpit_node", "storage:=zip", env=env, log=tmp_path / "bad.log")
    assert bad.wait(60) == 2
    text = (tmp_path / "bad.log").read_text()
    assert "cockpit_node: parameter 'storage'" in text and "zip" in text and "Traceback" not in text

    log = tmp_path / "cockpit.log"
    cockpit = start_node("cockpit_node", "port:=0", f"bag_dir:={tmp_path / 'bags'}", env=env, log=log)
    try:
        url = cockpit_url(log)
        port = int(url.rsplit(":", 1)[1].strip("/"))
        # the port is taken now: a second cockpit says so in one line
        taken = start_node("cockpit_node", f"port:={port}", env=env, log=tmp_path / "taken.log")
        assert taken.wait(60) == 2
        text = (tmp_path / "taken.log").read_text()
        assert f"cannot listen on 127.0.0.1:{port}" in text and "'port'" in text and "Traceback" not in text
        check = subprocess.run([sys.executable, "-c", ORIGIN_CHECK, url], capture_output=True, text=True, timeout=60)
        assert check.returncode == 0, check.stderr
        assert json.loads(check.stdout) == {"foreign": 403, "same": "hello", "bags": [], "index": 200}
    finally:
        assert stop(cockpit) == 0, log.read_text()


ORIGIN_CHECK = r"""
import asyncio, json, sys
import aiohttp
url = sys.argv[1]
async def main():
    out = {}
    async with aiohttp.ClientSession() as s:
        try:
            async with s.ws_connect(url + "ws", headers={"Origin": "http://evil.example"}):
                out["foreign"] = "accepted"
        except aiohttp.WSServerHandshakeError as exc:
            out["foreign"] = exc.status
        async with s.ws_connect(url + "ws", headers={"Origin": url.rstrip("/")}) as ws:
            out["same"] = (await ws.receive_json())["type"]
        async with s.get(url + "api/bags") as r:
            out["bags"] = (await r.json())["bags"]
        async with s.get(url) as r:
            out["index"] = r.status
    print(json.dumps(out))
asyncio.run(main())
"""


def _http_status(port: int, path: str, host: str | None, extra: dict | None = None) -> tuple[int, str]:
    """(status, body's first line) of one raw HTTP/1.1 request with exactly this Host header (None: none)."""
    import socket

    lines = [f"GET {path} HTTP/1.1"] + ([f"Host: {host}"] if host is not None else [])
    lines += [f"{k}: {v}" for k, v in (extra or {"Connection": "close"}).items()]
    with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        length = re.search(rb"(?im)^content-length: *(\d+)", head)
        while length and len(body) < int(length[1]):  # a 101 has no body; others say their length
            chunk = s.recv(65536)
            if not chunk:
                break
            body += chunk
    return int(head.split()[1]), body.decode(errors="replace").split("\n", 1)[0]


def test_dns_rebinding_a_foreign_host_is_refused_on_every_request(tmp_path):
    """Item 10: a request whose Host names another site (a page that rebinds its own DNS name to
    127.0.0.1) got the page, /api/bags and a websocket (101) that records and drives. Now every request
    must name a host the cockpit serves, with its port; else 403 and one line."""
    env = ros_env()
    log = tmp_path / "cockpit.log"
    cockpit = start_node("cockpit_node", "port:=0", f"bag_dir:={tmp_path / 'bags'}", env=env, log=log)
    try:
        port = int(cockpit_url(log).rsplit(":", 1)[1].strip("/"))
        paths = ("/", "/static/cockpit.js", "/api/bags", "/report/x", "/ws")

        def upgrade(host):
            return {"Connection": "Upgrade", "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                    "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==", "Origin": f"http://{host}"}

        def request(path, host):
            return _http_status(port, path, host, upgrade(host) if path == "/ws" else None)

        foreign = [f"evil.example:{port}", f"127.0.0.1.evil.example:{port}", f"localhost:{port + 1}",
                   f"localhost@evil.example:{port}", "evil.example"]
        for host in foreign:
            for path in paths:
                status, line = request(path, host)
                assert status == 403, (path, host, status, line)
                assert "is not a name this cockpit serves" in line, line
        assert all(request(path, None)[0] == 400 for path in paths)  # no Host at all: aiohttp refuses it itself
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"):
            assert [request(path, host)[0] for path in paths] == [200, 200, 200, 404, 101], host
        assert cockpit.poll() is None
    finally:
        assert stop(cockpit) == 0, log.read_text()
    text = log.read_text()
    assert "refused a request" in text and "Traceback" not in text
    assert not (tmp_path / "bags").exists() or not any((tmp_path / "bags").iterdir())


@pytest.mark.parametrize("header, bound, port, served", [
    ("127.0.0.1:8765", "127.0.0.1", 8765, True), ("localhost:8765", "127.0.0.1", 8765, True),
    ("[::1]:8765", "127.0.0.1", 8765, True), ("LOCALHOST:8765", "127.0.0.1", 8765, True),
    ("127.0.0.1", "127.0.0.1", 80, True), ("192.168.1.5:8765", "192.168.1.5", 8765, True),
    ("10.0.0.2:8765", "0.0.0.0", 8765, True), ("[2001:db8::1]:8765", "::", 8765, True),
    ("evil.example:8765", "127.0.0.1", 8765, False), ("evil.example:8765", "0.0.0.0", 8765, False),
    ("127.0.0.1:8766", "127.0.0.1", 8765, False), ("127.0.0.1", "127.0.0.1", 8765, False),
    ("192.168.1.5:8765", "127.0.0.1", 8765, False), ("127.0.0.2:8765", "127.0.0.1", 8765, False),
    ("a@127.0.0.1:8765", "127.0.0.1", 8765, False), ("127.0.0.1:8765/x", "127.0.0.1", 8765, False),
    ("127.0.0.1:port", "127.0.0.1", 8765, False), ("[::1", "127.0.0.1", 8765, False), ("", "127.0.0.1", 8765, False),
    (None, "127.0.0.1", 8765, False),
])
def test_served_host_names(header, bound, port, served):
    from nac_ros.nodes.cockpit.hosts import served_host

    assert served_host(header, bound, port) is served
