"""Recordings of the live loop always train: recorder_node stopped at many moments (Ctrl-C or
SIGTERM), started before or after the sim, on a lock-step sim driven by policy_node — every bag reads
in both observation modes, any step without its observation is dropped and counted, and nac-train
trains on one of them. All real processes on a private DDS domain."""
import json
import random
import signal
import subprocess
import sys
import time

import numpy as np

from nac_ros.bags import reader as R
from nac_ros.bags import topics
from nac_ros.bags.reader import read_bags
from nac_ros.nodes.recorder_node import MATCHED_LINE
from rosgraph import ROOT, log_has, ros_env, start_node, stop, wait_for, wait_steps
from sim.observation import STATE_FIELDS

# What the recorder must hear before its bag can hold a transition in both observation modes.
HEARD = (topics.IMAGE.absolute, topics.EPISODE_STEP.absolute)


def record_for(env, bag, log, seconds: float, sig: int) -> None:
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=log)
    try:
        # From the recorder's first step record and first image on (discovery of a busy sim can take
        # seconds, and each topic is matched on its own) and three more steps (so that the bag holds at
        # least one complete transition however loaded the machine is), then an arbitrary moment.
        for topic in HEARD:
            wait_for(lambda: log_has(log, f"first message on {topic}"), 60, f"{bag.name}: the sim's {topic}")
        wait_steps(env, 3)
        time.sleep(seconds)  # the moment to stop at (the test's input), not a synchronisation
    finally:
        rc = stop(rec, sig)
    assert rc == 0, log.read_text()


def records_in(bag) -> int:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return sum(c.msgcount for c in reader.connections if c.topic == "/episode/step")


def check_trains(bag) -> dict:
    """The bag reads in both observation modes; returns what was dropped."""
    pixels = read_bags([bag], obs="pixels")
    state = read_bags([bag], obs="state")
    assert pixels.transitions >= 1 and state.transitions >= 1
    # Images are best effort (sensor-data QoS): under load some are lost, odometry (reliable) is not,
    # so the two modes may drop different records; every record is either a transition or counted.
    for data in (pixels, state):
        assert set(data.dropped) <= {R.DROP_START, R.DROP_END, R.DROP_LOST}
        assert data.transitions + sum(data.dropped.values()) == records_in(bag)
    assert pixels.obs_shape == (84, 84) and state.obs_shape == (len(STATE_FIELDS),)
    assert all(len(ep.observations) == len(ep) + 1 for ep in pixels.episodes)
    return pixels.dropped


def test_a_recorder_stopped_at_any_moment_leaves_a_bag_that_trains(tmp_path, state_policy):
    env = ros_env()
    rng = random.Random(7)
    first = tmp_path / "bag-first"
    # The recorder first, the sim and the policy after it (an order that matters to the old reader).
    rec = start_node("recorder_node", f"output:={first}", env=env, log=tmp_path / "rec-first.log")
    procs = []
    try:
        wait_for(lambda: log_has(tmp_path / "rec-first.log", "recording"), 30, "recorder start")
        procs.append(start_node("sim_node", "mode:=lockstep", "seed:=3", "time_limit:=40", env=env,
                                log=tmp_path / "sim.log"))
        wait_for(lambda: log_has(tmp_path / "sim.log", "sim_node ready"), 60, "sim start")
        # The drive starts once the recorder is connected to the sim, as nac-loop does (DDS delivers a
        # volatile topic only from its match on: a loaded CI run once recorded 15 steps and no image).
        for topic in HEARD:
            wait_for(lambda: log_has(tmp_path / "rec-first.log", f"{MATCHED_LINE} {topic} "), 120,
                     f"the recorder's match on {topic}")
        procs.append(start_node("policy_node", f"checkpoint:={state_policy}", "sample:=true", env=env,
                                log=tmp_path / "policy.log"))
        wait_for(lambda: log_has(tmp_path / "policy.log", "policy_node ready"), 60, "policy start")
        wait_steps(env, 15)  # the loop runs: 15 steps went by (the recorder saw them too)
        assert stop(rec, signal.SIGINT) == 0, (tmp_path / "rec-first.log").read_text()
        drops = {first.name: check_trains(first)}
        # Then the recorder joins the running loop and is stopped at arbitrary moments.
        bags = []
        for k in range(8):
            bag = tmp_path / f"bag-{k}"
            record_for(env, bag, tmp_path / f"rec-{k}.log", rng.uniform(0.1, 2.5),
                       signal.SIGTERM if k % 3 == 2 else signal.SIGINT)
            bags.append(bag)
        for bag in bags:
            drops[bag.name] = check_trains(bag)
        for p in procs:
            assert p.poll() is None, "a node of the loop died"
    finally:
        for p in procs:
            stop(p)
    print("dropped step records per bag:", drops)  # how often a cut lands mid-step varies with the load
    # nac-train trains on one of them, the documented way.
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bags[0]), "--obs", "pixels",
                           "--pretrain-steps", "20", "--online-steps", "10", "--eval-episodes", "1", "--no-progress",
                           "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["demonstrations"]["transitions"] >= 1
    assert np.isfinite(results["final_eval"]["mean_return"])
