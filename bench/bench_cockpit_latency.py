"""cockpit latency: a key pressed in a real browser → the Twist it causes, received by a separate
subscriber process; side by side with the bare hops it is made of, measured in the same run:
the page ↔ cockpit_node websocket round trip alone, and one DDS hop between two processes alone.

Chromium (Debian's, through Playwright) shows the cockpit page served by cockpit_node; a real-time
sim_node runs beside it (the car stands still, so the sim waits; --no-sim leaves it out). Each press
holds ArrowLeft for a moment and releases it; a press is timed from the browser's keydown event
(its wall-clock timestamp) and, more pessimistically, from the moment this process asks Playwright
to press the key, to the arrival of the first cmd_vel with the new yaw rate in the subscriber.

Target (issue 11): p99 ≤ 50 ms. Run: .venv/bin/python bench/bench_cockpit_latency.py [-n 150] [--no-sim]
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--no-sandbox", "--headless=new", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

# The subscriber: prints "cmd <t_ns> <angular_z>" for every cmd_vel and "ref <t_ns> <sent_ns>" for
# every reference message (a Twist on bench/ref whose linear.x carries the sender's send time).
SUBSCRIBER = r"""
import sys, time, rclpy
from geometry_msgs.msg import Twist
from rclpy.executors import ExternalShutdownException
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("bench_cockpit_subscriber")
def cmd(m): print(f"cmd {time.time_ns()} {m.angular.z}", flush=True)
def ref(m): print(f"ref {time.time_ns()} {int(m.linear.x)}", flush=True)
node.create_subscription(Twist, topics.CMD_VEL.name, cmd, profile(topics.CMD_VEL))
node.create_subscription(Twist, "bench/ref", ref, profile(topics.CMD_VEL))
print("ready", flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def percentiles(ms) -> str:
    a = np.asarray(ms, dtype=float)
    return f"p50 {np.percentile(a, 50):6.2f} ms   p99 {np.percentile(a, 99):6.2f} ms   max {a.max():6.2f} ms   (n={a.size})"


class Subscriber:
    """The separate subscriber process and the lines it prints, collected by a thread."""

    def __init__(self, env: dict) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                     text=True, bufsize=1)
        self.cmds: list[tuple[int, float]] = []
        self.refs: list[tuple[int, int]] = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(60):
            raise RuntimeError("the subscriber process did not start")

    def _read(self) -> None:
        for line in self.proc.stdout:
            kind, *rest = line.split()
            if kind == "ready":
                self.ready.set()
            elif kind == "cmd":
                self.cmds.append((int(rest[0]), float(rest[1])))
            elif kind == "ref":
                self.refs.append((int(rest[0]), int(rest[1])))

    def first_cmd(self, since_ns: int, want, timeout: float = 2.0) -> int | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, angular in list(self.cmds):
                if t >= since_ns and want(angular):
                    return t
            time.sleep(0.0005)
        return None


def start(module: str, params: list[str], env: dict, log: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", f"nac_ros.nodes.{module}", "--ros-args"] + [x for p in params for x in ("-p", p)]
    return subprocess.Popen(args, env=env, cwd=ROOT, stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def wait_for_url(log: Path, timeout: float = 60) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        match = re.search(rb"cockpit at (http://\S+)", log.read_bytes()) if log.exists() else None
        if match:
            return match.group(1).decode()
        time.sleep(0.1)
    raise RuntimeError(f"cockpit_node printed no URL; see {log}")


def dds_reference(sub: Subscriber, n: int) -> list[float]:
    """One DDS hop alone: this process publishes, the subscriber process receives (wall clocks agree)."""
    import rclpy
    from geometry_msgs.msg import Twist

    from nac_ros.bags import topics
    from nac_ros.nodes.qos import profile

    rclpy.init()
    node = rclpy.create_node("bench_cockpit_ref")
    pub = node.create_publisher(Twist, "bench/ref", profile(topics.CMD_VEL))
    try:
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        for _ in range(n + 10):
            msg = Twist()
            msg.linear.x = float(time.time_ns())
            pub.publish(msg)
            time.sleep(0.03)
        time.sleep(0.5)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    # float64 carries ns since the epoch to ~256 ns: plenty for millisecond figures
    return [(t - sent) / 1e6 for t, sent in sub.refs[10:]]


def websocket_reference(page, n: int) -> list[float]:
    """page → cockpit_node → page over the open websocket, timed in the page."""
    return page.evaluate("""async (n) => {
        const out = [];
        for (let i = 0; i < n + 10; i++) {
            const rtt = await new Promise((resolve) => { cockpit.onPong = resolve; cockpit.ping(); });
            if (i >= 10) out.push(rtt);
            await new Promise((r) => setTimeout(r, 20));
        }
        cockpit.onPong = null;
        return out;
    }""", n)


def key_presses(page, sub: Subscriber, n: int, rng: np.random.Generator) -> dict[str, list[float]]:
    out = {"event→Twist (press)": [], "event→Twist (release)": [], "Playwright key→Twist (press)": []}
    for i in range(n + 5):
        log_before = page.evaluate("cockpit.inputLog.length")
        t0 = time.time_ns()
        page.keyboard.down("ArrowLeft")
        t_press = sub.first_cmd(t0, lambda a: a > 0)
        time.sleep(0.08)
        t1 = time.time_ns()
        page.keyboard.up("ArrowLeft")
        t_release = sub.first_cmd(t1, lambda a: a == 0)
        events = page.evaluate(f"cockpit.inputLog.slice({log_before})")
        time.sleep(float(rng.uniform(0.05, 0.15)))  # decorrelate from the 5 Hz periodic commands
        if i < 5 or t_press is None or t_release is None or len(events) < 2:
            continue  # warm-up, or a lost sample (counted below)
        press_ev, release_ev = events[0]["t"] * 1e6, events[1]["t"] * 1e6
        out["event→Twist (press)"].append((t_press - press_ev) / 1e6)
        out["event→Twist (release)"].append((t_release - release_ev) / 1e6)
        out["Playwright key→Twist (press)"].append((t_press - t0) / 1e6)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-n", type=int, default=150, help="key presses (default 150; at least 100 for a p99)")
    parser.add_argument("--no-sim", action="store_true", help="without a sim_node beside the cockpit")
    args = parser.parse_args()
    if shutil.which("chromium") is None:
        sys.exit("bench_cockpit_latency: chromium is not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
    from rosgraph import lease_domain  # a domain no test or other run holds (a lock per id, kept till exit)

    lease = lease_domain()
    domain = str(lease.domain_id)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain, PYTHONUNBUFFERED="1")
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        procs = []
        sub = None
        try:
            if not args.no_sim:
                procs.append(start("sim_node", ["mode:=realtime"], env, tmp / "sim.log"))
            procs.append(start("cockpit_node", ["port:=0", f"bag_dir:={tmp / 'bags'}"], env, tmp / "cockpit.log"))
            url = wait_for_url(tmp / "cockpit.log")
            sub = Subscriber(env)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_ARGS)
                page = browser.new_page()
                page.goto(url)
                page.wait_for_function("window.cockpit && cockpit.connected", timeout=60_000)
                time.sleep(1.0)
                ws_rtt = websocket_reference(page, args.n)
                presses = key_presses(page, sub, args.n, rng)
                browser.close()
            dds = dds_reference(sub, args.n)
        finally:
            for proc in ([sub.proc] if sub else []) + procs[::-1]:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
    print(f"cockpit key → Twist latency, chromium {browser_version()}, sim_node {'off' if args.no_sim else 'on'}, "
          f"{os.cpu_count()} CPUs")
    for name, ms in presses.items():
        print(f"  {name:<32} {percentiles(ms)}")
    lost = args.n - len(presses["event→Twist (press)"])
    print(f"  presses without a Twist within 2 s: {lost}")
    print("  bare references, same run:")
    print(f"    {'websocket round trip (page↔node)':<34} {percentiles(ws_rtt)}")
    print(f"    {'one DDS hop (process→process)':<34} {percentiles(dds)}")
    p99 = np.percentile(presses["event→Twist (press)"], 99)
    print(f"  target p99 <= 50 ms (keydown event → Twist): {'met' if p99 <= 50 else 'NOT met'} ({p99:.1f} ms)")


def browser_version() -> str:
    out = subprocess.run(["chromium", "--version"], capture_output=True, text=True)
    return (out.stdout.split() or ["?", "?"])[1]


if __name__ == "__main__":
    main()
