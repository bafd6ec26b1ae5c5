"""A scripted coach: the person-like driver (sim/person.py) watching a policy drive, taking over when the
car is about to fail and handing back once it is safe, as a person coaching through the cockpit does.

Taking over (the first rule that holds, from the state a driver sees: sim/observation.py)
    collision   something ahead (the rays at 0° and ±20°) is nearer than ``ttc_s`` seconds at the
                car's speed (moving at 0.3 m/s or more)
    off_lane    the car is beyond ``max_offset`` of the road's half width from its centreline
    wrong_way   the heading is more than ``max_heading_deg`` off the road's direction
    stopped     the policy keeps the car standing for ``stand_steps`` steps (the sim would wait)

Handing back
    After ``calm_steps`` steps in a row without danger, the car well inside the road and heading along
    it. While the person drives, the person-like driver's keys act (its taps, reaction delay and
    slips included); it decides at every step, also while the policy drives, as a person follows the
    road in their head.

Arguments
    ``person``: the :class:`~sim.person.PersonDriver` that takes over; ``ttc_s``, ``max_offset``,
    ``max_heading_deg``, ``stand_steps``, ``calm_steps``: the thresholds above.
"""
from __future__ import annotations

import math

import numpy as np

from sim.observation import RAY_ANGLES_DEG, RAY_RANGE, STATE_FIELDS, state_observation
from sim.person import PersonDriver

_FIELD = {name: i for i, name in enumerate(STATE_FIELDS)}
_AHEAD = [_FIELD[f"ray_{'m' if a < 0 else 'p' if a > 0 else ''}{abs(int(a))}"] for a in RAY_ANGLES_DEG
          if abs(a) <= 20]
MOVING = 0.3  # m/s: slower, nothing is a collision in the making


class ScriptedCoach:
    """Decides who drives each step: :meth:`act` (the policy's wanted action in, the actor and action out)."""

    def __init__(self, person: PersonDriver, *, ttc_s: float = 1.0, max_offset: float = 0.85,
                 max_heading_deg: float = 60.0, stand_steps: int = 10, calm_steps: int = 5):
        self.person = person
        self.ttc_s, self.max_offset, self.stand_steps, self.calm_steps = ttc_s, max_offset, stand_steps, calm_steps
        self.min_cos = math.cos(math.radians(max_heading_deg))
        self.reset()

    def reset(self, env=None, seed: int | None = None) -> None:
        self.person.reset(env, seed=seed)
        self.driving = False  # the person has the car
        self.calm = self.standing = 0
        self.reason: str | None = None  # why the latest takeover began

    def danger(self, state: np.ndarray, speed: float) -> str | None:
        """The first takeover rule of the module docstring that ``state`` breaks, or None."""
        ahead = float(np.min(state[_AHEAD])) * RAY_RANGE
        if speed >= MOVING and ahead / speed < self.ttc_s:
            return "collision"
        if abs(float(state[_FIELD["offset"]])) > self.max_offset:
            return "off_lane"
        if float(state[_FIELD["cos_theta"]]) < self.min_cos:
            return "wrong_way"
        if self.standing >= self.stand_steps:
            return "stopped"
        return None

    def act(self, env, policy_action: int) -> tuple[str, int]:
        """``("person" | "policy", action)`` for this step of a ``sim.env.TrackEnv``."""
        env = env.unwrapped
        x, y, yaw = env.car_pose()
        speed, setpoint = float(env.car_velocity()[0]), float(env.speed_setpoint)
        person_action, _ = self.person.decide(env.track, x, y, yaw, speed, setpoint)
        state = state_observation(env.track, x, y, yaw, speed, setpoint)
        self.standing = self.standing + 1 if speed < MOVING / 3 and not self.driving else 0
        danger = self.danger(state, speed)
        if not self.driving and danger is not None:
            self.driving, self.reason, self.calm = True, danger, 0
        elif self.driving:
            safe = (danger is None and abs(float(state[_FIELD["offset"]])) < 0.7
                    and float(state[_FIELD["cos_theta"]]) > 0.9 and speed >= MOVING)
            self.calm = self.calm + 1 if safe else 0
            if self.calm >= self.calm_steps:
                self.driving = False
        return ("person", person_action) if self.driving else ("policy", int(policy_action))
