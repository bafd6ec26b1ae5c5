"""A small launcher for the loop's nodes (there is no ros2 launch in the PyPI wheels): start node
processes, prefix their output with their name, stop them all in order on Ctrl-C / SIGTERM or when
one of them dies.

Each node runs as ``python -m nac_ros.nodes.<name> --ros-args -p k:=v ...`` in a session of its own,
so a Ctrl-C in the terminal reaches only the launcher, which then stops the nodes in reverse start
order (a recorder started first records to the end; a cockpit started after the sim closes its
recording before the sim goes away): SIGTERM (run_node's clean stop, and a silent exit for a node still
importing), then SIGKILL after ``grace_s``. A closed terminal (SIGHUP) stops them the same way, and a
launcher killed outright takes its nodes along (``LAUNCHER_PID``: each node asks the kernel for a
SIGTERM when the launcher goes), so no node is left holding the cockpit's port. DDS stays on this machine: the nodes get the loopback-only Fast DDS profile
(nac_ros/nodes/dds) unless the caller's environment names a profile or sets ``NAC_ROS_DDS=network``
(then ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST``, as before).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO

from nac_ros.nodes.dds import apply_dds_defaults

# Set in the nodes' environment: the launcher's pid, so that run_node stops the node when it goes.
LAUNCHER_PID = "NAC_ROS_LAUNCHER_PID"
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # Ctrl-C, kill, a closed terminal


@dataclass
class NodeSpec:
    name: str  # module in nac_ros/nodes (and its executable)
    params: dict[str, object] = field(default_factory=dict)

    def argv(self) -> list[str]:
        args = [sys.executable, "-m", f"nac_ros.nodes.{self.name}"]
        if self.params:
            args.append("--ros-args")
            for key, value in self.params.items():
                text = str(value).lower() if isinstance(value, bool) else str(value)
                args += ["-p", f"{key}:={text}"]
        return args


def loop_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ if env is None else env)
    if apply_dds_defaults(env) == "network":  # NAC_ROS_DDS=network: the rmw's defaults, discovery as the user set it
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"  # node output reaches the terminal as it happens
    return env


class Launcher:
    """The running nodes; :meth:`stop_all` stops them."""

    def __init__(self, out: IO[str] = sys.stdout, grace_s: float = 10.0, env: dict[str, str] | None = None):
        self.out = out
        self.grace_s = grace_s
        self.env = loop_environment(env)
        self.env[LAUNCHER_PID] = str(os.getpid())
        self.procs: list[tuple[NodeSpec, subprocess.Popen]] = []
        self._lock = threading.Lock()
        self._watchers: list[threading.Thread] = []
        self.lines: dict[str, list[str]] = {}  # every line each node printed

    def say(self, text: str) -> None:
        with self._lock:
            self.out.write(text + "\n")
            self.out.flush()

    def start(self, spec: NodeSpec) -> subprocess.Popen:
        proc = subprocess.Popen(spec.argv(), env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True)
        self.procs.append((spec, proc))
        self.lines[spec.name] = []
        watcher = threading.Thread(target=self._relay, args=(spec.name, proc), daemon=True)
        watcher.start()
        self._watchers.append(watcher)
        return proc

    def _relay(self, name: str, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            line = line.rstrip("\n")
            self.say(f"[{name}] {line}")
            self.lines[name].append(line)  # after it is shown: what nac-loop says on seeing it comes after it

    def wait_for_line(self, name: str, text: str, timeout: float) -> bool:
        """Whether node ``name`` printed a line containing ``text`` within ``timeout`` (False if it exited)."""
        deadline = time.monotonic() + timeout
        proc = dict((s.name, p) for s, p in self.procs)[name]
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines[name]):
                return True
            if proc.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def exited(self) -> list[tuple[str, int]]:
        """(name, exit code) of the nodes that have stopped."""
        return [(s.name, p.returncode) for s, p in self.procs if p.poll() is not None]

    def stop_all(self) -> list[tuple[str, int]]:
        """Stop every node, newest first; (name, exit code) of each, in that order."""
        codes = []
        for spec, proc in reversed(self.procs):
            codes.append((spec.name, self._stop(proc)))
        for watcher in self._watchers:
            watcher.join(timeout=2.0)
        self.procs = []
        return codes

    def _stop(self, proc: subprocess.Popen) -> int:
        # SIGTERM, not SIGINT: a node stopped while still importing then exits quietly instead of printing a
        # KeyboardInterrupt traceback; once run_node runs, both signals are the same clean stop.
        for sig, wait_s in ((signal.SIGTERM, self.grace_s), (signal.SIGKILL, 5.0)):
            if proc.poll() is not None:
                break
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                continue
        return proc.wait()


def run_until_interrupted(launcher: Launcher, poll_s: float = 0.2) -> int:
    """Block until Ctrl-C / SIGTERM / SIGHUP (exit 0 after a clean stop) or until a node dies (exit 1)."""
    stop = threading.Event()
    # Every stop signal gets a handler of ours: a process started in the background of a non-interactive
    # shell inherits SIGINT ignored, and Python then never raises KeyboardInterrupt (seen in CI-like runs).
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in STOP_SIGNALS}
    try:
        while not stop.is_set():
            dead = launcher.exited()
            if dead:
                name, rc = dead[0]
                launcher.say(f"nac-loop: {name} exited with status {rc}; stopping the others")
                return 1
            time.sleep(poll_s)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def interrupt_on_stop_signals() -> None:
    """While the nodes start: SIGTERM and SIGHUP end the start like Ctrl-C (KeyboardInterrupt), so the
    launcher stops what it started instead of dying and leaving it running."""
    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    for sig in STOP_SIGNALS:
        if sig != signal.SIGINT:  # Python's own handler raises it already
            signal.signal(sig, interrupt)
