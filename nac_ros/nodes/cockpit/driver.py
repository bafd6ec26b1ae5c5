"""The cockpit as a driver: held input from the page → the command it sends (an action index and its
Twist, sim/actions.py), on the set-point the sim applied last."""
from __future__ import annotations

from sim import actions

NEUTRAL = (1, 1)  # straight + hold: what a released key / centred stick means


class Driver:
    """Held input → the command to send (an action index and its Twist).

    The base set-point is the one the sim applied last (from its ``episode/step`` records), 0 at the
    start of every episode; every command until the next step is ``action_to_twist(action, base)``.
    From a reset's request on, records of the episodes seen so far are ignored: the reset's reply and
    the records travel separately, and one still in flight, before or after the reply, would carry the
    old set-point into the new episode's first command."""

    def __init__(self) -> None:
        self.steer, self.throttle = NEUTRAL
        self.base = 0.0
        self.first_episode: int | None = None  # records of episodes before it are stale
        self.episode_seen: int | None = None  # the latest episode a record came from
        self._first_episode_before_reset: int | None = None

    def set_input(self, steer: int, throttle: int) -> bool:
        """Store the held input; whether it changed."""
        changed = (steer, throttle) != (self.steer, self.throttle)
        self.steer, self.throttle = steer, throttle
        return changed

    def command(self) -> tuple[int, actions.Twist2D]:
        action = actions.action_index(self.steer, self.throttle)
        return action, actions.action_to_twist(action, self.base)

    def on_step(self, record: dict) -> None:
        if self.first_episode is not None and int(record.get("episode", self.first_episode)) < self.first_episode:
            return
        if "episode" in record:
            self.episode_seen = int(record["episode"])
        ended = record.get("terminated") or record.get("truncated")
        self.base = 0.0 if ended else actions.clamp_speed_setpoint(record["linear_x"])

    def new_episode(self, episode: int | None = None) -> None:
        """Start from rest; ``episode``: the sim said which one starts (its reset reply)."""
        self.base = 0.0
        if episode is not None:
            self.first_episode = episode

    def reset_requested(self) -> None:
        """A reset is under way: start from rest and take no more records of the episodes seen so far."""
        self._first_episode_before_reset = self.first_episode
        self.new_episode(None if self.episode_seen is None else self.episode_seen + 1)

    def reset_failed(self) -> None:
        """The reset did not happen (or its reply is lost): the old episode's records count again."""
        self.first_episode = self._first_episode_before_reset


def parse_input(msg: dict) -> tuple[int, int]:
    """``{"steer": 0..2, "throttle": 0..2}`` from the page; ValueError otherwise."""
    steer, throttle = msg.get("steer"), msg.get("throttle")
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 2 for v in (steer, throttle)):
        raise ValueError(f"input needs steer and throttle in 0..2, got {steer!r}, {throttle!r}")
    return steer, throttle
