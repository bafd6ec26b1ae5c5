"""The person-like driver records through the real cockpit in Chromium (nac-demos --driver person --cockpit):
real sim_node and cockpit_node processes, real key events; the bag trains. Skips without chromium (as
test_cockpit.py does), fails instead under NAC_REQUIRE_BROWSER=1."""
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from nac_ros.bags.reader import read_bags
from nac_ros.experiments.cockpit_person import CockpitDriveError, chromium_path
from rosgraph import log_has, ros_env, start_node, stop, wait_for
from sim import actions


@pytest.fixture
def cockpit(tmp_path):
    try:
        chromium_path()
    except CockpitDriveError as exc:
        if os.environ.get("NAC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"NAC_REQUIRE_BROWSER=1 but {exc}")
        pytest.skip(str(exc))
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
