"""Helpers for tests that start real nac_ros nodes as separate processes on a private DDS domain."""
from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

ROOT = Path(__file__).resolve().parents[1]

# ROS domain ids 0-101 (215-232 are valid on Linux too, but Fast DDS runs out of ports there with a few
# participants: "Calculated port number is too high", seen in the suite). 0 is what every ROS user
# without ROS_DOMAIN_ID gets and 42 is the Makefile's default, so neither is handed out. Tests and benchmarks take a domain
# through lease_domain(): an exclusive lock file per id, held while the domain is in use, so two runs
# at once (two sessions, a test beside a benchmark) never share one.
RESERVED_DOMAINS = frozenset({0, 42})
DOMAIN_IDS = tuple(d for d in range(0, 102) if d not in RESERVED_DOMAINS)
LOCK_DIR = Path(tempfile.gettempdir())


@dataclass
class DomainLease:
    """One ROS domain id, ours until release() (or until this process exits)."""
    domain_id: int
    _file: IO[bytes]

    def release(self) -> None:
        if not self._file.closed:
            self._file.close()  # closing the file drops the flock


_next_start = (os.getpid() * 7) % len(DOMAIN_IDS)  # where the scan starts: different runs rarely race
_current: DomainLease | None = None  # the running test's domain (conftest.py); None outside a test
_process_lease: DomainLease | None = None


def lease_domain() -> DomainLease:
    """Lock the next free domain id (``LOCK_DIR/nac_ros-domain-<id>.lock``, fcntl.flock, non-blocking)."""
    global _next_start
    for k in range(len(DOMAIN_IDS)):
        i = (_next_start + k) % len(DOMAIN_IDS)
        domain = DOMAIN_IDS[i]
        f = open(LOCK_DIR / f"nac_ros-domain-{domain}.lock", "ab")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if processes_on_domain(domain):  # a process a finished test left behind still talks on it
            f.close()
            continue
        _next_start = i + 1  # the next lease moves on: a straggler of the last test meets nobody
        return DomainLease(domain, f)
    raise RuntimeError(f"no free ROS domain id: all {len(DOMAIN_IDS)} lock files in {LOCK_DIR} are held")


def processes_on_domain(domain: int) -> list[tuple[int, str]]:
    """Live processes started with ``ROS_DOMAIN_ID=<domain>`` in their environment: (pid, command line).
    A lock file says who leased a domain; this says who still uses it (a node a test failed to stop)."""
    needle = f"ROS_DOMAIN_ID={domain}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0"):
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
                if cmd:  # a zombie has none: it is gone, only not yet reaped
                    found.append((int(entry.name), cmd))
        except OSError:  # exited meanwhile, or not ours to read
            continue
    return found


def reap_domain(domain: int, grace_s: float = 10.0) -> list[str]:
    """Wait up to ``grace_s`` for the processes on ``domain`` to exit, SIGKILL the rest; their command lines."""
    deadline = time.monotonic() + grace_s
    while (left := processes_on_domain(domain)) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid, _ in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return [cmd[:200] for _, cmd in left]


def current_domain() -> int:
    """The running test's domain; outside a test, one leased for the life of this process."""
    global _process_lease
    if _current is not None:
        return _current.domain_id
    if _process_lease is None:
        _process_lease = lease_domain()
    return _process_lease.domain_id


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a node process: localhost-only discovery and a domain nobody else uses."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(current_domain())
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def start_node(module: str, *ros_params: str, env: dict[str, str], log: Path, cwd: Path | None = None) -> subprocess.Popen:
    """Start ``python -m nac_ros.nodes.<module> --ros-args -p k:=v ...`` with output to ``log``."""
    args = [sys.executable, "-m", f"nac_ros.nodes.{module}"]
    if ros_params:
        args += ["--ros-args"] + [x for p in ros_params for x in ("-p", p)]
    out = open(log, "wb")
    return subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=cwd or ROOT)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def wait_for(predicate, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def run_measured(cmd: list[str], *, timeout: float, env: dict[str, str] | None = None,
                 cwd: Path | None = None) -> tuple[int, str, int]:
    """Run ``cmd`` to its end: (exit status, its stdout and stderr together, its peak RSS in bytes, the
    kernel's ru_maxrss of that process). Killed (status -9) after ``timeout`` seconds, so a command that
    hangs on hostile input fails the test instead of hanging it."""
    with tempfile.TemporaryFile() as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=cwd or ROOT)
        deadline = time.monotonic() + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
        out.seek(0)
        return proc.returncode, out.read().decode(errors="replace"), usage.ru_maxrss * 1024


def start_loop(args, log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``nac-loop ARGS`` (as ``python -m nac_ros.cli.loop``) with its output to ``log``."""
    out = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", "nac_ros.cli.loop", *map(str, args)], cwd=ROOT,
                            env=env or ros_env(), stdout=out, stderr=subprocess.STDOUT, text=True)


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process (this one by default) in MiB, from /proc."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"/proc/{pid}/status: no VmRSS")


def tmux(*args: str) -> str:
    """Run one tmux command (the tests' real terminal: keys typed into a program as a person does)."""
    return subprocess.run(["tmux", *args], check=True, capture_output=True, text=True).stdout


def log_has(path: Path, text: str) -> bool:
    """Whether a node's log file exists and contains ``text`` yet."""
    return path.exists() and text.encode() in path.read_bytes()


_WAIT_IDLE = r"""
import sys, time, rclpy
from nav_msgs.msg import Odometry
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("wait_sim_idle"); stamps = []
node.create_subscription(Odometry, topics.ODOM.name, lambda m: stamps.append((m.header.stamp.sec, m.header.stamp.nanosec)),
                         profile(topics.ODOM))
end = time.monotonic() + float(sys.argv[1])
while not (len(stamps) >= 2 and stamps[-1] == stamps[-2]) and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
sys.exit(0 if len(stamps) >= 2 and stamps[-1] == stamps[-2] else 1)
"""


def wait_sim_idle(env: dict[str, str], timeout: float = 60.0) -> None:
    """Wait until sim_node re-sends an observation (odometry, reliable) with the stamp it already had: it is
    idle, and everything of its last step went out a republish period (0.5 s) before — a condition for
    "the last step's messages had time to arrive", not a sleep."""
    out = subprocess.run([sys.executable, "-c", _WAIT_IDLE, str(timeout)], env=env, capture_output=True, text=True,
                         timeout=timeout + 60)
    if out.returncode != 0:
        raise AssertionError(f"sim_node did not go idle within {timeout:.0f} s: {out.stderr[-1000:]}")


_WAIT_STEPS = r"""
import sys, time, rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("wait_steps"); got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(1), profile(topics.EPISODE_STEP))
end = time.monotonic() + float(sys.argv[2])
while len(got) < int(sys.argv[1]) and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(got))
sys.exit(0 if len(got) >= int(sys.argv[1]) else 1)
"""


def wait_steps(env: dict[str, str], n: int, timeout: float = 120.0) -> None:
    """Wait until a subscriber of its own has seen ``n`` episode/step records on the graph of ``env``."""
    out = subprocess.run([sys.executable, "-c", _WAIT_STEPS, str(n), str(timeout)], env=env, capture_output=True,
                         text=True, timeout=timeout + 60)
    if out.returncode != 0:
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {n} steps (saw {out.stdout.strip() or 0}): "
                             f"{out.stderr[-1000:]}")
