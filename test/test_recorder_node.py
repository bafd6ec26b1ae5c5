"""recorder_node as a real process: records a real publisher's topics to a bag that reads back."""
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import topics
from nac_ros.bags.writer import spec_qos
from rosgraph import ROOT, ros_env, start_node, stop, wait_for

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def read_bag(path: Path):
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        conns = {c.topic: c for c in reader.connections}
        msgs = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    return conns, msgs


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_records_in_order_with_sim_time_and_qos(tmp_path, storage):
    env = ros_env()
    bag = tmp_path / "bag"
    rec = start_node("recorder_node", f"output:={bag}", f"storage:={storage}", env=env, log=tmp_path / "rec.log")
    try:
        pub = subprocess.run(
            [sys.executable, str(ROOT / "test" / "publish_sequence.py"), "--count", "25"],
            env=env, capture_output=True, text=True, timeout=60,
        )
        assert pub.returncode == 0, pub.stderr
    finally:
        rc = stop(rec, signal.SIGINT)
    log = (tmp_path / "rec.log").read_text()
    assert rc == 0, log
    conns, msgs = read_bag(bag)
    steps = [(t, json.loads(m.data)["step"]) for topic, t, m in msgs if topic == "/episode/step"]
    assert [s for _, s in steps] == list(range(25))
    # stamped with sim time: step i was published after /clock = 0.2 i s
    assert [t for t, _ in steps] == [i * 200_000_000 for i in range(25)]
    latched = [m for topic, _, m in msgs if topic == "/track/description"]
    assert [json.loads(m.data) for m in latched] == [{"seed": 0}]
    qos = conns["/track/description"].ext.offered_qos_profiles[0]
    assert qos.durability.name == "TRANSIENT_LOCAL"
    assert conns["/episode/step"].ext.offered_qos_profiles[0].reliability.name == "RELIABLE"
    # the same QoS metadata nac-demos writes for our topics
    assert conns["/episode/step"].ext.offered_qos_profiles == [spec_qos(topics.EPISODE_STEP)]


def test_sigterm_leaves_readable_bag(tmp_path):
    env = ros_env()
    bag = tmp_path / "bag"
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=tmp_path / "rec.log")
    pub = subprocess.Popen(
        [sys.executable, str(ROOT / "test" / "publish_sequence.py"), "--count", "400", "--period", "0.02"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    try:
        wait_for(lambda: b"subscribed /episode/step" in (tmp_path / "rec.log").read_bytes(), 30, "recorder subscription")
        import time
        time.sleep(2.0)  # mid-stream
        assert stop(rec, signal.SIGTERM) == 0, (tmp_path / "rec.log").read_text()
    finally:
        stop(pub, signal.SIGINT)
    _, msgs = read_bag(bag)
    steps = [json.loads(m.data)["step"] for topic, _, m in msgs if topic == "/episode/step"]
    assert 10 < len(steps) < 400
    assert steps == list(range(len(steps)))


def test_existing_output_is_refused(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "keep.txt").write_text("precious")
    rec = start_node("recorder_node", f"output:={bag}", env=ros_env(), log=tmp_path / "rec.log")
    assert rec.wait(30) == 2
    log = (tmp_path / "rec.log").read_text()
    assert "already exists" in log and str(bag) in log and "Traceback" not in log
    assert (bag / "keep.txt").read_text() == "precious"


def test_bad_storage_is_refused(tmp_path):
    rec = start_node("recorder_node", f"output:={tmp_path/'b'}", "storage:=zip", env=ros_env(), log=tmp_path / "rec.log")
    assert rec.wait(30) == 2
    log = (tmp_path / "rec.log").read_text()
    assert "'storage'" in log and "zip" in log and "Traceback" not in log
    assert not (tmp_path / "b").exists()
