"""Helpers for tests that start real nac_ros nodes as separate processes on a private DDS domain."""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_domain_counter = itertools.count()


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a node process: localhost-only discovery and a domain of its own."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(10 + (os.getpid() * 7 + next(_domain_counter)) % 90)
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


def log_has(path: Path, text: str) -> bool:
    """Whether a node's log file exists and contains ``text`` yet."""
    return path.exists() and text.encode() in path.read_bytes()
