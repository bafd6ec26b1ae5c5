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
from rosgraph import ROOT, log_has, ros_env, start_node, stop, wait_for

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
            [sys.executable, str(ROOT / "test" / "publish_sequence.py"), "--count", "25", "--period", "0.2"],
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
    # Stamped with sim time at receipt (as `ros2 bag record` does): step i was published 0.1 s after
    # /clock = 0.2 i s. /clock is best effort and acknowledges nothing, so a recorder stalled past that
    # margin (a loaded machine) takes both at once and may stamp step i with the previous /clock; that is
    # receipt stamping, not an error. Every stamp is a /clock value, never wall time, and never later than
    # its own /clock nor more than one period earlier; most are exact.
    stamps = [t for t, _ in steps]
    assert all(t in (i * 200_000_000, (i - 1) * 200_000_000) for i, t in enumerate(stamps)), stamps
    assert stamps == sorted(stamps)
    assert sum(t == i * 200_000_000 for i, t in enumerate(stamps)) >= 20, stamps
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
    pub_log = tmp_path / "pub.log"
    pub = subprocess.Popen(
        [sys.executable, str(ROOT / "test" / "publish_sequence.py"), "--count", "400", "--period", "0.02"],
        env=env, stdout=open(pub_log, "wb"), stderr=subprocess.STDOUT,
    )
    try:
        # mid-stream: 50 steps acknowledged by the recorder, far from the end
        wait_for(lambda: log_has(pub_log, "published 50\n"), 120, "50 steps published")
        assert stop(rec, signal.SIGTERM) == 0, (tmp_path / "rec.log").read_text()
    finally:
        stop(pub, signal.SIGINT)
    _, msgs = read_bag(bag)
    steps = [json.loads(m.data)["step"] for topic, _, m in msgs if topic == "/episode/step"]
    assert 50 <= len(steps) < 400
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


def test_a_foreign_topic_that_appears_later_is_recorded_with_its_publishers_qos(tmp_path):
    """README: the recorder subscribes to other topics when they appear, with a QoS compatible with all
    their publishers, and writes the offered QoS into the bag. Here a best-effort topic (a reliable
    subscription would match nothing) appears after the recording started."""
    env = ros_env()
    bag = tmp_path / "bag"
    rec_log = tmp_path / "rec.log"
    rec = start_node("recorder_node", f"output:={bag}", "topics:=[episode/step,/extra/chatter]", env=env, log=rec_log)
    try:
        wait_for(lambda: log_has(rec_log, "recording"), 30, "recorder start")
        pub = subprocess.run(
            [sys.executable, str(ROOT / "test" / "publish_sequence.py"), "--count", "30", "--extra-topic",
             "/extra/chatter", "--extra-after", "5"], env=env, capture_output=True, text=True, timeout=120)
        assert pub.returncode == 0, pub.stdout + pub.stderr
    finally:
        rc = stop(rec, signal.SIGINT)
    log = rec_log.read_text()
    assert rc == 0, log
    # not there at start-up (so not subscribed by the start-up scan, which ends before the "recording" line),
    # subscribed once it appeared. (Not "after the first /episode/step message": a stalled recorder's executor
    # runs its pending scan timer before the messages that were waiting, as loaded pass 24 did.)
    assert log.index("subscribed /extra/chatter [std_msgs/msg/String]") > log.index("recording ['/episode/step'")
    conns, msgs = read_bag(bag)
    extra = [json.loads(m.data)["extra"] for topic, _, m in msgs if topic == "/extra/chatter"]
    # best effort on one machine: the first messages may go before the match completes both ways
    assert len(extra) >= 15 and extra == list(range(extra[0], 30)), extra
    offered = conns["/extra/chatter"].ext.offered_qos_profiles
    # what discovery tells about the publisher (history depth is not announced, as in ros2 bag record)
    assert len(offered) == 1 and offered[0].reliability.name == "BEST_EFFORT"
    assert offered[0].durability.name == "VOLATILE"
