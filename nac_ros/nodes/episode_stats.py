"""What ``episode/step`` records say about the episodes: the running one and the last that ended.
Shared by the drivers that show it (cockpit_node's page, teleop_node's status line); no rclpy."""
from __future__ import annotations

from nac_ros.bags.schema import end_reason


class EpisodeStats:
    """The running episode and the last one that ended, from ``episode/step`` records."""

    def __init__(self) -> None:
        self.episode: int | None = None
        self.steps = 0
        self.episode_return = 0.0
        self.reward: float | None = None
        self.last_end: dict | None = None
        self.episodes_ended = 0

    def on_step(self, record: dict) -> bool:
        """Take one (checked) record; True when it ended an episode or is the first of a new one that
        came without an end record (the sim was reset): a driver's set-point restarts then."""
        restarted = False
        if record["episode"] != self.episode:
            if self.episode is not None and self.steps:
                self._end("reset")  # a new episode without an end record: someone reset the sim
                restarted = True
            self.episode, self.episode_return = int(record["episode"]), 0.0
        self.steps = int(record["step"]) + 1
        self.reward = float(record["reward"])
        self.episode_return += self.reward
        if record.get("terminated") or record.get("truncated"):
            self._end(end_reason(record))
            return True
        return restarted

    def on_reset(self) -> None:
        if self.episode is not None and self.steps:
            self._end("reset")

    def _end(self, reason: str) -> None:
        self.last_end = {"episode": self.episode, "steps": self.steps, "return": self.episode_return, "reason": reason}
        self.episodes_ended += 1
        self.episode, self.steps, self.episode_return = None, 0, 0.0

    def as_dict(self) -> dict:
        return {"episode": self.episode, "steps": self.steps, "return": self.episode_return, "reward": self.reward,
                "last_end": self.last_end, "episodes_ended": self.episodes_ended}
