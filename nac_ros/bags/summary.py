"""A quick summary of a demonstration bag from its ``episode/step`` records alone (no images).

For lists of bags (the cockpit's) that must come back in well under a second: only the records'
connection is read and only their JSON is parsed, so a bag of camera frames costs little more than
its index. The numbers describe the records as recorded; ``nac-train`` (nac_ros/bags/reader.py)
decides which of them become transitions.

``episodes`` counts the distinct episode indices in the bag (a recording that starts or stops
mid-episode holds partial ones); ``mean_return`` is the mean over those episodes of the sum of their
recorded rewards; ``finished`` counts the episodes whose last record ended them (terminated or
truncated), ``end_reasons`` why each episode ended: its reason, ``reset`` for one a reset cut short
and ``recording stopped`` for a last one still under way when the recording stopped.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags import topics
from nac_ros.bags.schema import end_reason

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@dataclass
class BagSummary:
    path: str
    name: str
    episodes: int = 0
    steps: int = 0
    finished: int = 0
    mean_return: float | None = None
    returns: list[float] = field(default_factory=list)
    end_reasons: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0  # bag time from the first to the last message
    size_bytes: int = 0
    error: str | None = None  # why it could not be read (then the counts are 0)

    def as_dict(self) -> dict:
        return asdict(self)


def is_bag(path: Path) -> bool:
    """A rosbag2 folder (metadata.yaml, or a lone .mcap/.db3 inside) or a single .mcap file."""
    if path.is_dir():
        return (path / "metadata.yaml").exists() or any(path.glob("*.mcap")) or any(path.glob("*.db3"))
    return path.suffix == ".mcap" and path.is_file()


def list_bags(folder: str | Path) -> list[Path]:
    """The bags directly inside ``folder``, newest first (a missing folder has none)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    bags = [p for p in folder.iterdir() if not p.name.startswith(".") and is_bag(p)]
    return sorted(bags, key=lambda p: (p.stat().st_mtime, p.name), reverse=True)


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else path.stat().st_size


def summarize_records(records: list[dict]) -> dict:
    """The counts of :class:`BagSummary` from ``episode/step`` records (in any order)."""
    by_episode: dict[int, list[dict]] = {}
    for r in records:
        by_episode.setdefault(int(r["episode"]), []).append(r)
    returns, reasons, finished = [], Counter(), 0
    for episode in sorted(by_episode):
        steps = sorted(by_episode[episode], key=lambda r: int(r["step"]))
        returns.append(float(sum(float(r["reward"]) for r in steps)))
        last = steps[-1]
        if last.get("terminated") or last.get("truncated"):
            finished += 1
            reasons[end_reason(last)] += 1
        else:  # a later episode in the bag: someone reset it; the last one: the recording stopped first
            reasons["reset" if episode != max(by_episode) else "recording stopped"] += 1
    return {
        "episodes": len(returns), "steps": len(records), "finished": finished, "returns": returns,
        "mean_return": (sum(returns) / len(returns)) if returns else None, "end_reasons": dict(reasons),
    }


def summarize_bag(path: str | Path, step_topic: str = topics.EPISODE_STEP.absolute) -> BagSummary:
    """Summary of one bag; a bag that cannot be read gives a summary whose ``error`` says why."""
    path = Path(path)
    out = BagSummary(str(path), path.name)
    try:
        out.size_bytes = _size(path)
        with AnyReader([path], default_typestore=_TYPESTORE) as reader:
            conns = [c for c in reader.connections if c.topic == step_topic]
            if reader.message_count:
                out.duration_s = max(0.0, (reader.end_time - reader.start_time) * 1e-9)
            if not conns:
                out.error = f"no {step_topic} records (not a recording of sim_node)"
                return out
            records = [json.loads(reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages(conns)]
        for key, value in summarize_records(records).items():
            setattr(out, key, value)
    except Exception as exc:  # an unclosed or damaged bag: say so in the list, never fail the list
        out.error = f"cannot read: {type(exc).__name__}: {exc}"
    return out
