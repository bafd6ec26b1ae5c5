"""nac-loop brings the loop up with one command and down with Ctrl-C, leaving closed bags (real
processes: nac-loop starts the nodes itself)."""
import signal
import subprocess
import sys

from nac_ros.bags.reader import read_bags
from rosgraph import ROOT, ros_env, start_loop, wait_for, wait_steps


def test_drive_runs_the_policy_and_ctrl_c_leaves_a_closed_bag(tmp_path, state_policy):
    bag, log = tmp_path / "drive", tmp_path / "loop.log"
    env = ros_env()
    loop = start_loop(["drive", "--checkpoint", state_policy, "--no-cockpit", "--sample",
                       "--record", bag], log, env)
    try:
        wait_for(lambda: "the policy drives" in log.read_text(), 180, "nac-loop drive start")
        wait_for(lambda: "first message on /episode/step" in log.read_text(), 120, "the recorder's first step")
        wait_steps(env, 20)  # a subscriber of our own saw 20 steps of the loop (its recorder too)
    finally:
        loop.send_signal(signal.SIGINT)
        rc = loop.wait(180)  # a deadline: three nodes stop one after the other on a loaded machine
    text = log.read_text()
    assert rc == 0, text
    for name in ("recorder_node", "sim_node", "policy_node"):
        assert f"nac-loop: {name} stopped (exit 0)" in text, text
    # stopped newest first: the policy, the sim, then the recorder (started first, it records to the end)
    assert text.index("policy_node stopped") < text.index("sim_node stopped") < text.index("recorder_node stopped")
    assert "[recorder_node]" in text and "Traceback" not in text
    data = read_bags([bag], obs="state")
    assert data.transitions > 10 and all(len(ep) >= 1 for ep in data.episodes)
    # The drive waits for the recorder to be connected to each of the sim's topics, so the bag holds it from
    # the first step (before: a loaded machine's slow discovery cost a bag its first 41 steps).
    for topic in ("/camera/image_raw", "/odom", "/reward", "/episode/step", "/track/description"):
        assert text.index(f"publisher matched on {topic} ") < text.index("the drive starts") < text.index(
            "[policy_node]"), text
    assert first_step_record(bag)[:2] == (0, 0)


def first_step_record(bag):
    """(episode, step) of the bag's first episode/step message."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags.schema import parse_step_record

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == "/episode/step"]
        for connection, _, raw in reader.messages(connections=connections):
            record = parse_step_record(reader.deserialize(raw, connection.msgtype).data)
            return record["episode"], record["step"]
    raise AssertionError(f"{bag}: no episode/step message")


def test_refuses_what_it_cannot_start(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "nac_ros.cli.loop", "drive", "--checkpoint", tmp_path / "none.pt"],
                          cwd=ROOT, env=ros_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "nac-loop: error: --checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    bag = tmp_path / "exists"
    bag.mkdir()
    (tmp_path / "p.pt").write_bytes(b"x")
    proc = subprocess.run([sys.executable, "-m", "nac_ros.cli.loop", "drive", "--checkpoint", tmp_path / "p.pt",
                           "--record", bag], cwd=ROOT, env=ros_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "already exists" in proc.stderr


def test_a_node_that_fails_to_start_stops_the_loop(tmp_path):
    """A checkpoint file that is not a policy (a torch file without a network; nac-loop's own check of the
    file's kind passes it, so the node is the one to refuse it): policy_node exits 2, nac-loop says so
    and stops the sim."""
    import torch

    bad = tmp_path / "bad.pt"
    torch.save({"format": 1}, bad)
    log = tmp_path / "loop.log"
    loop = start_loop(["drive", "--checkpoint", bad, "--no-cockpit"], log)
    rc = loop.wait(180)
    text = log.read_text()
    assert rc == 1, text
    assert "policy_node did not start" in text and "cannot load checkpoint" in text
    assert "nac-loop: sim_node stopped (exit 0)" in text
