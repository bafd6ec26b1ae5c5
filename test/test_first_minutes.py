"""What a newcomer meets in the first minutes (issue 29), through the documented commands: a mistyped
path refused at once in one line, no PyBullet banner, a terminal without a browser told what to do,
and a loop that stops cleanly whichever way it is stopped (Ctrl-C while starting, a closed terminal)."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rosgraph import ROOT, ros_env, tmux, wait_for

BIN = Path(sys.executable).parent
HEAVY = ("torch", "pybullet")


def imported_modules(importtime_stderr: str) -> set[str]:
    """Top-level package names in ``python -X importtime`` output."""
    names = set()
    for line in importtime_stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return names


@pytest.mark.parametrize("argv", [
    ["nac-train", "--bag", "bags/mistyped", "--obs", "state", "--out", "runs/never"],
    ["nac-inspect", "--bag", "bags/mistyped"],
    ["nac-loop", "drive", "--checkpoint", "runs/mistyped/policy.pt"],
])
def test_a_mistyped_path_is_one_line_before_torch_or_pybullet_load(argv, tmp_path):
    """The console script as installed, run with ``-X importtime``: it refuses the path in one line naming
    it, having imported neither torch nor PyBullet (they took 8-13 s before the check on a loaded machine)."""
    proc = subprocess.run([sys.executable, "-X", "importtime", str(BIN / argv[0]), *argv[1:]], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    said = [line for line in (proc.stdout + proc.stderr).splitlines() if not line.startswith("import time:")]
    assert proc.returncode == 2, said
    assert len(said) == 1 and said[0].startswith(f"{argv[0]}: error:") and "mistyped" in said[0], said
    assert not imported_modules(proc.stderr) & set(HEAVY), sorted(imported_modules(proc.stderr) & set(HEAVY))


def test_no_pybullet_banner_in_a_command_that_simulates(tmp_path):
    """nac-demos runs the PyBullet sim in-process: its output starts with its own words."""
    proc = subprocess.run([str(BIN / "nac-demos"), "--transitions", "40", "--time-limit", "20",
                           "--out", str(tmp_path / "bag")], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "pybullet build time" not in proc.stdout + proc.stderr


def own_nodes(launcher_pid: int) -> list[int]:
    """Pids of the processes whose parent is ``launcher_pid`` (the nodes it started)."""
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout.split("\n")[1:]
    return [int(p) for p, pp in (line.split() for line in out if line.strip()) if int(pp) == launcher_pid]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] if Path(f"/proc/{pid}").exists() else "X"
    return state not in ("Z", "X")


needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (.ci/run installs it)")


def start_in_terminal(session: str, argv: list[str], log: Path, env_path: str | None = None) -> None:
    """``nac-loop`` typed into a real terminal (tmux), its output to ``log`` (a pipe through tee would share
    the terminal's Ctrl-C)."""
    env = ros_env()
    exports = " ".join(f"{k}={v}" for k, v in env.items() if k.startswith(("ROS_", "FASTDDS", "RMW_", "NAC_ROS")))
    path = f" PATH={env_path}" if env_path is not None else ""
    cmd = f"env {exports}{path} {BIN / 'nac-loop'} {' '.join(argv)} > {log} 2>&1; echo exited $? >> {log}; sleep 600"
    tmux("new-session", "-d", "-s", session, "-x", "200", "-y", "20", "-c", str(ROOT), cmd)


def launcher_pid_of(session: str) -> int:
    shell = int(tmux("display-message", "-p", "-t", session, "#{pane_pid}").strip())
    out = subprocess.run(["ps", "-ww", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout
    for line in out.splitlines()[1:]:
        pid, ppid, args = line.split(None, 2)
        if "nac-loop" in args and int(ppid) in (shell, *own_nodes(shell)):
            return int(pid)
    raise AssertionError(f"no nac-loop under the terminal: {out[-2000:]}")


@needs_tmux
def test_ctrl_c_while_starting_is_quiet_and_leaves_no_node(tmp_path):
    """Ctrl-C right after sim_node is ready, while cockpit_node is still importing: no traceback (the
    launcher stopped it with SIGINT, raised as KeyboardInterrupt inside an import), and no node left."""
    session, log, port = f"nac-first-{os.getpid()}", tmp_path / "loop.log", 18765 + os.getpid() % 1000
    start_in_terminal(session, ["teleop", "--port", str(port), "--bag-dir", str(tmp_path / "bags")], log)
    try:
        wait_for(lambda: log.exists() and "sim_node ready" in log.read_text(), 120, "sim_node ready")
        launcher = launcher_pid_of(session)
        nodes = own_nodes(launcher)
        tmux("send-keys", "-t", session, "C-c")
        wait_for(lambda: "exited" in log.read_text(), 60, "nac-loop to exit")
        text = log.read_text()
        assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
        assert "interrupted while starting" in text and "exited 130" in text, text
        wait_for(lambda: not any(alive(pid) for pid in nodes), 15, f"the nodes {nodes} to go")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)


@needs_tmux
def test_a_closed_terminal_stops_every_node_and_a_browserless_machine_is_told_what_to_do(tmp_path):
    """nac-loop teleop on a machine without a browser (PATH without one) says how to open the page; closing
    its terminal (SIGHUP) stops both nodes, so the next nac-loop can take the port. Before: the nodes, in
    sessions of their own, kept running and the next start failed with "address already in use"."""
    session, log, port = f"nac-hup-{os.getpid()}", tmp_path / "loop.log", 19765 + os.getpid() % 1000
    start_in_terminal(session, ["teleop", "--port", str(port), "--bag-dir", str(tmp_path / "bags")], log,
                      env_path="/nonexistent")
    try:
        wait_for(lambda: log.exists() and "Ctrl-C stops every node" in log.read_text(), 180, "nac-loop teleop ready")
        text = log.read_text()
        assert f"open http://127.0.0.1:{port}/ in a browser" in text
        assert "no web browser on this machine" in text and "sudo apt install chromium" in text, text
        assert f"ssh -L {port}:127.0.0.1:{port}" in text, text
        nodes = own_nodes(launcher_pid_of(session))
        assert len(nodes) == 2, nodes
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)  # the terminal closes
    assert_gone(nodes, "after their terminal closed")
    wait_for(lambda: "sim_node stopped" in log.read_text(), 30, "nac-loop's stop")
    text = log.read_text()  # stopped in order, as on Ctrl-C: the cockpit (its recording) before the sim
    assert "cockpit_node stopped (exit 0)" in text and "sim_node stopped (exit 0)" in text, text


def test_nodes_stop_when_their_launcher_is_killed(tmp_path):
    """kill -9 of nac-loop (no handler can run): each node still gets SIGTERM from the kernel and stops."""
    log, port = tmp_path / "loop.log", 20765 + os.getpid() % 1000
    with open(log, "w") as out:
        loop = subprocess.Popen([str(BIN / "nac-loop"), "teleop", "--port", str(port), "--bag-dir",
                                 str(tmp_path / "bags")], cwd=ROOT, env=ros_env(), stdout=out, stderr=out)
    try:
        wait_for(lambda: "Ctrl-C stops every node" in log.read_text(), 180, "nac-loop teleop ready")
        nodes = own_nodes(loop.pid)
        assert len(nodes) == 2, nodes
    finally:
        loop.kill()
        loop.wait()
    assert_gone(nodes, "after nac-loop was killed")


def assert_gone(nodes: list[int], when: str) -> None:
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in nodes) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [pid for pid in nodes if alive(pid)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"nodes still running {when}: {left}"


@pytest.mark.slow  # a nac-train run: the full suite
def test_every_evaluation_prints_a_line_when_it_happens(tmp_path):
    """nac-train as the README runs it (progress bars on): each greedy evaluation is a line of its own with
    its interval, crash share and episode length, not only the bar's ``eval_return=``."""
    proc = subprocess.run([str(BIN / "nac-train"), "--bag", "bags/demo_mixed", "--obs", "state", "--pretrain-steps",
                           "20", "--online-steps", "20", "--eval-interval", "10", "--eval-episodes", "2",
                           "--out", str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("evaluation (")]
    assert [line.split(":")[0] for line in lines] == [
        "evaluation (pretrain, update 10, env step 0)", "evaluation (pretrain, update 20, env step 0)",
        "evaluation (online, update 20, env step 10)", "evaluation (online, update 20, env step 20)"], proc.stdout
    for line in lines:
        assert " ± " in line and "crashed" in line and "of 2, mean length" in line, line
