"""Coaching: the policy drives, the person takes over by holding a key and hands back by letting go.

Who drives
    The policy, from its latest ``policy/action`` advice (policy_node drive:=false), once the person
    pressed start (or the cockpit started with ``autostart``). Holding any driving key hands the car to
    the person at once; after the last key is released the person keeps it for ``grace_s`` more (their
    straight + hold), so tapping keys does not flip the driver on every tap. No command goes out
    before start, or while the policy has said nothing for ``ADVICE_TIMEOUT_S`` (the sim then waits).

Counts
    A takeover is a hand-over from the policy to the person; takeover steps are the step records the
    sim made from the person's commands (their ``actor`` field, nac_ros/bags/schema.py).
"""
from __future__ import annotations

import math

from nac_ros.nodes.cockpit.driver import NEUTRAL, Driver
from sim import actions

GRACE_S = 1.0  # five steps at 5 Hz: the gap between a person's key taps is shorter
ADVICE_TIMEOUT_S = 1.0  # older advice is not the policy driving any more (policy_node stopped?)


class Coach:
    """Decides each command while coaching: (actor, action, the policy's action)."""

    def __init__(self, grace_s: float = GRACE_S, started: bool = False) -> None:
        self.grace_s, self.started = grace_s, started
        self.advice: dict | None = None
        self.advice_wall = -math.inf
        self.person_until = -math.inf  # wall time until which the person drives (holding a key: +inf)
        self.takeovers = 0
        self.steps = {"person": 0, "policy": 0}

    def person_driving(self, now: float) -> bool:
        return now < self.person_until

    def on_input(self, steer: int, throttle: int, now: float) -> None:
        if (steer, throttle) != NEUTRAL:
            if not self.person_driving(now):
                self.takeovers += 1
            self.person_until = math.inf
        elif self.person_until == math.inf:
            self.person_until = now + self.grace_s

    def on_advice(self, advice: dict, now: float) -> None:
        self.advice, self.advice_wall = advice, now

    def on_step(self, record: dict) -> None:
        actor = record.get("actor")
        if actor in self.steps:
            self.steps[actor] += 1

    def policy_action(self, now: float) -> int | None:
        fresh = self.advice is not None and now - self.advice_wall <= ADVICE_TIMEOUT_S
        return int(self.advice["action"]) if fresh else None

    def command(self, driver: Driver, now: float) -> tuple[str, int, actions.Twist2D, int | None] | None:
        """``(actor, action, twist, policy_action)`` to send now, or None: nothing to send."""
        if not self.started:
            return None
        policy_action = self.policy_action(now)
        if self.person_driving(now):
            action, twist = driver.command()
            return "person", action, twist, policy_action
        if policy_action is None:
            return None
        return "policy", policy_action, actions.action_to_twist(policy_action, driver.base), policy_action

    def as_dict(self, now: float) -> dict:
        """What the page shows."""
        advice = self.advice if self.policy_action(now) is not None else None
        return {"started": self.started, "driver": "person" if self.person_driving(now) else "policy",
                "advice": None if advice is None else {**advice, "name": actions.ACTION_NAMES[int(advice["action"])]},
                "takeovers": self.takeovers, "person_steps": self.steps["person"],
                "policy_steps": self.steps["policy"], "grace_s": self.grace_s}
