"""The person-like driver records through the real cockpit in Chromium (nac-demos --driver person --cockpit):
real sim_node and cockpit_node processes, real key events; the bag trains. Skips without chromium (as
test_cockpit.py does), fails instead under NAC_REQUIRE_BROWSER=1."""
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from nac_ros.bags.reader import read_bags
from nac_ros.experiments.cockpit_person import CockpitDriveError, chromium_path
from rosgraph import log_has, ros_env, start_node, stop, wait_for
from sim import actions


def need_chromium() -> None:
    """Skip without a Chromium; fail instead under NAC_REQUIRE_BROWSER=1."""
    try:
        chromium_path()
    except CockpitDriveError as exc:
        if os.environ.get("NAC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"NAC_REQUIRE_BROWSER=1 but {exc}")
        pytest.skip(str(exc))


@pytest.fixture
def cockpit(tmp_path):
    need_chromium()
    env = ros_env()
    logs = {name: tmp_path / f"{name}.log" for name in ("sim", "cockpit")}
    # episodes of 25 steps: a 60-step recording must drive on through episode ends (the car restarts at
    # rest, where the real-time sim waits for the driver to accelerate again)
    procs = {"sim": start_node("sim_node", "mode:=realtime", "seed:=0", "time_limit:=25", env=env, log=logs["sim"]),
             "cockpit": start_node("cockpit_node", "port:=0", f"bag_dir:={tmp_path / 'bags'}", env=env,
                                   log=logs["cockpit"])}
    try:
        def url():
            m = re.search(rb"cockpit at (http://\S+)", logs["cockpit"].read_bytes()) if logs["cockpit"].exists() else None
            return m and m.group(1).decode()
        found = wait_for(url, 60, "cockpit_node's URL in its log")
        wait_for(lambda: log_has(logs["sim"], "sim_node ready"), 60, "sim_node ready")
        yield {"url": found, "env": env, "bags": tmp_path / "bags"}
    finally:
        for name in ("cockpit", "sim"):
            stop(procs[name])


def test_the_person_driver_records_through_the_cockpit_and_the_bag_trains(cockpit, tmp_path):
    out = tmp_path / "person"
    r = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--driver", "person", "--cockpit", cockpit["url"],
                        "--transitions", "60", "--seed", "3", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=240, env=cockpit["env"])
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    assert "recorded" in r.stdout and "through" in r.stdout
    assert not list(cockpit["bags"].glob("teleop-*"))  # moved to --out, not left in the cockpit's folder
    data = read_bags([out], obs="state")
    acts = np.concatenate([ep.actions for ep in data.episodes])
    assert data.transitions >= 50 and len(data.episodes) >= 2  # drove on after an episode ended
    steer = np.array([actions.decompose(int(a))[0] for a in acts])
    throttle = np.array([actions.decompose(int(a))[1] for a in acts])
    assert (throttle == 0).any() and (steer != 1).any()  # it sped up and steered
    speeds = data.episodes[-1].observations[:, 3] * actions.MAX_SPEED
    assert speeds.max() > 1.0  # the car really drove


def test_an_unreachable_cockpit_is_one_line(tmp_path):
    try:
        chromium_path()
    except CockpitDriveError as exc:
        pytest.skip(str(exc))
    r = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--driver", "person", "--cockpit",
                        "http://127.0.0.1:9/", "--transitions", "10", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "cannot open the cockpit at http://127.0.0.1:9/" in r.stderr


def test_launch_cockpit_starts_the_nodes_on_the_named_track_and_stops_them(tmp_path):
    """nac-demos --launch-cockpit: teleop's sim_node (real time, --track-seed, --time-limit) and cockpit_node
    started by nac-demos itself, driven in Chromium, and gone once the bag is at --out."""
    need_chromium()
    out = tmp_path / "person"
    proc = subprocess.Popen([sys.executable, "-m", "nac_ros.cli.demos", "--driver", "person", "--launch-cockpit",
                             "--track-seed", "3", "--time-limit", "25", "--transitions", "40", "--seed", "3",
                             "--out", str(out), "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ros_env())
    children = set()
    try:
        while proc.poll() is None and len(children) < 2:  # the two nodes, while they run
            ps = subprocess.run(["ps", "-ww", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout
            children = {int(line.split()[0]) for line in ps.splitlines()[1:]
                        if line.split()[1] == str(proc.pid) and "nac_ros.nodes." in line}
            time.sleep(0.2)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 0, stdout[-1500:] + stderr[-1500:]
    assert len(children) == 2 and "recorded" in stdout
    data = read_bags([out], obs="state")
    assert data.track_description["config"]["seed"] == 3
    assert data.track_description["termination"]["time_limit"] == 25 and data.transitions >= 40
    for pid in children:
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()


def test_cockpit_and_launch_cockpit_together_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--driver", "person", "--launch-cockpit",
                        "--cockpit", "http://127.0.0.1:9/", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "give one of them" in r.stderr
    assert not (tmp_path / "x").exists()

