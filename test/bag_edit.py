"""Make a hostile or damaged bag from a good one, the way the tests need it: copy a rosbag2 bag
message by message (raw CDR passed through), rewriting the JSON of one topic's String messages."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)


def rewrite_json(src: Path, dst: Path, topic: str, change: Callable[[dict], dict]) -> None:
    """``src`` copied to ``dst`` (MCAP), each ``std_msgs/String`` message on ``topic`` replaced by
    ``change(its parsed JSON)``; every other message as it was."""
    string = TS.types["std_msgs/msg/String"]
    with AnyReader([src], default_typestore=TS) as reader, \
            Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=TS) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic == topic:
                doc = change(json.loads(reader.deserialize(raw, c.msgtype).data))
                raw = TS.serialize_cdr(string(data=json.dumps(doc)), c.msgtype)
            writer.write(conns[c.id], t, raw)
