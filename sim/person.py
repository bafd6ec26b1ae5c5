"""A person-like driver: what someone at a keyboard records, for recordings like a user's.

People do not drive the scripted expert's exact action. At a keyboard they can press left, nothing or
right, so to turn by a fraction of the full yaw rate they **tap** the steering key; they pick a speed
and **hold** it, pressing ↑/↓ once per half-metre-per-second of change; they react **late**; they
**slip** now and then (a key held too long, the wrong key, a moment of not steering) and recover; and
some **stop** the car and start again. :class:`PersonDriver` does all of that from what the cockpit
page shows a person (the car's pose and speed, the set-point and the track description), so the same
driver records through ``nac-demos --driver person`` in-process and through the browser cockpit.

Action Space
    The project's 9 actions (``sim/actions.py``): ``a = 3*steer + throttle``.

Steering
    A lane-keeping law (the scripted expert's, ``lane_keeping_yaw_rate``) asks for a yaw rate toward
    the target lane (the expert's lane choice, with the style's look-ahead). The demand, in units of
    what one key press does at this speed (``YAW_RATE``, capped by the car's grip as a driver feels it),
    is integrated; a steering key goes down for a step when the sum passes
    half a press and the press is taken off it (a sigma-delta duty cycle): at a demand of 0.3 the key is
    down 3 steps in 10, as a person's taps are.

Speed
    The style's cruise set-point (careful 1.5, normal 2.0, fast 2.5 m/s), capped before and in the
    turns for ``fast`` only (``careful`` and ``normal`` are slow enough for them); one ↑/↓ press per
    step at most and at least ``PRESS_GAP`` steps between presses, as a finger does.

Reaction
    The key pressed at step *t* is what the driver decided ``delay`` steps earlier (0.2 s a step).

Slips (``mistake=True`` on those steps)
    With a per-step hazard ``slip_rate`` a slip of 1-3 steps begins, one of: the wrong steering key,
    no steering, or the steering key held down. The law then recovers from wherever the car went.

Stops
    With probability ``stop_probability`` per episode the driver brakes to 0 at a random moment, waits
    3-12 steps (under the sim's 5 s ``stuck`` rule) and drives on (not a mistake: people do this).

Arguments
    ``style``: one of :data:`STYLES`; ``seed``: the driver's RNG (reseeded per episode by
    :meth:`reset`); ``slip_rate``, ``stop_probability``, ``delay``: override the style's values.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sim import actions
from sim.car import DriveConfig
from sim.demonstrator import lane_keeping_yaw_rate, target_lane
from sim.track import Track

STEP_S = 0.2  # s, one control period (5 Hz)
PRESS_GAP = 2  # steps between two presses of ↑/↓ (a tap, release, tap)
_GRIP = DriveConfig()  # the car's yaw-rate cap at speed, which a driver learns by feel
SLIP_KINDS = ("wrong_key", "no_steering", "held_key")


@dataclass(frozen=True)
class PersonStyle:
    cruise_speed: float  # m/s set-point the driver holds
    lookahead_time: float  # s of look-ahead for choosing a lane around obstacles
    delay: int  # steps between deciding and pressing
    slip_rate: float  # per step
    stop_probability: float  # per episode
    turn_lateral_accel: float | None  # m/s² the driver accepts in the turns; None: never slows for them


STYLES = {
    "careful": PersonStyle(1.5, 3.0, 1, 1 / 600, 0.3, None),
    "normal": PersonStyle(2.0, 2.5, 1, 1 / 300, 0.2, None),
    "fast": PersonStyle(2.5, 2.0, 1, 1 / 200, 0.1, 1.2),
}


def _felt_yaw_rate(speed: float) -> float:
    """The yaw rate one steering key gives at ``speed``: the car caps it at the grip limit."""
    return min(actions.YAW_RATE, _GRIP.max_lateral_accel / max(abs(speed), _GRIP.min_steer_speed))


class PersonDriver:
    """A keyboard driver (module docstring): :meth:`decide` from what the cockpit shows, or
    :meth:`act_labelled` on a ``sim.env.TrackEnv``."""

    def __init__(self, style: str = "normal", seed: int = 0, *, slip_rate: float | None = None,
                 stop_probability: float | None = None, delay: int | None = None):
        if style not in STYLES:
            raise ValueError(f"style must be one of {tuple(STYLES)}, got {style!r}")
        overrides = {k: v for k, v in (("slip_rate", slip_rate), ("stop_probability", stop_probability),
                                       ("delay", delay)) if v is not None}
        self.style_name = style
        self.style = replace(STYLES[style], **overrides)
        if not 0 <= self.style.slip_rate <= 1 or not 0 <= self.style.stop_probability <= 1:
            raise ValueError("slip_rate and stop_probability must be in [0, 1]")
        if not 0 <= int(self.style.delay) <= 10:
            raise ValueError(f"delay must be 0..10 steps, got {self.style.delay!r}")
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.episode_style = {"kind": style}
        self.reset(None)

    def reset(self, env=None, seed: int | None = None) -> None:
        """Start of an episode (the car at rest): optionally reseed; draws whether and when to stop."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.steer_sum = 0.0
        self.pending: deque[tuple[int, bool]] = deque()
        self.since_press = PRESS_GAP
        self.step = 0
        self.slip: tuple[str, int] | None = None  # (kind, steps left)
        self.stop_at = int(self.rng.integers(60, 300)) if self.rng.random() < self.style.stop_probability else None
        self.stopped_for = 0
        self.stop_length = int(self.rng.integers(3, 13))

    # ----- what the person wants ------------------------------------------------------------------
    def _wanted_speed(self, track: Track, x: float, y: float) -> float:
        if self.stop_at is not None and self.step >= self.stop_at and self.stopped_for < self.stop_length:
            return 0.0
        v = self.style.cruise_speed
        if self.style.turn_lateral_accel is not None:  # slow for the turns: v² = v_turn² + 2·b·distance
            ahead = float(track.distance_to_turn(track.frame(x, y).s))
            v_turn = math.sqrt(self.style.turn_lateral_accel * (track.config.radius - track.config.lane_width / 2))
            v = min(v, math.sqrt(v_turn ** 2 + 2 * 1.5 * max(ahead - 1.0, 0.0)))
        return v

    def _throttle(self, setpoint: float, wanted: float) -> int:
        self.since_press += 1
        if self.since_press <= PRESS_GAP:
            return 1
        if wanted >= setpoint + actions.SPEED_STEP / 2 and setpoint < actions.MAX_SPEED:
            self.since_press = 0
            return 0
        if wanted <= setpoint - actions.SPEED_STEP / 2 and setpoint > 0.0:
            self.since_press = 0
            return 2
        return 1

    def _steer(self, demand: float) -> int:
        """Sigma-delta: one press (a step with the key down) for every whole unit of integrated demand."""
        self.steer_sum = float(np.clip(self.steer_sum + demand, -1.5, 1.5))
        if self.steer_sum > 0.5:
            self.steer_sum -= 1.0
            return 0  # left
        if self.steer_sum < -0.5:
            self.steer_sum += 1.0
            return 2  # right
        return 1

    def _slipped(self, steer: int, demand: float) -> tuple[int, bool]:
        if self.slip is None and self.rng.random() < self.style.slip_rate:
            self.slip = (SLIP_KINDS[int(self.rng.integers(len(SLIP_KINDS)))], int(self.rng.integers(1, 4)))
        if self.slip is None:
            return steer, False
        kind, left = self.slip
        self.slip = (kind, left - 1) if left > 1 else None
        toward = 0 if demand >= 0 else 2
        if kind == "wrong_key":
            return 2 - toward, True
        if kind == "no_steering":
            return 1, True
        return toward, True  # held_key

    def _anticipated(self, x: float, y: float, yaw: float, speed: float) -> tuple[float, float, float]:
        """Where the car will be when this decision is pressed: the pose carried on through the keys
        already decided but not yet pressed (a person allows for their own reaction time)."""
        felt = _felt_yaw_rate(speed)
        for action, _ in self.pending:
            yaw += (1.0, 0.0, -1.0)[actions.decompose(action)[0]] * felt * STEP_S
            x, y = x + speed * math.cos(yaw) * STEP_S, y + speed * math.sin(yaw) * STEP_S
        return x, y, yaw

    def decide(self, track: Track, x: float, y: float, yaw: float, speed: float, setpoint: float) -> tuple[int, bool]:
        """(action, whether it is a slip) for the state the page shows; pressed ``delay`` steps later."""
        x, y, yaw = self._anticipated(x, y, yaw, speed)
        lane = target_lane(track, x, y, speed, self.style.lookahead_time)
        demand = float(lane_keeping_yaw_rate(track, x, y, yaw, speed, track.lane_offset(lane))) / _felt_yaw_rate(speed)
        steer, slip = self._slipped(self._steer(demand), demand)
        if self.stop_at is not None and self.step >= self.stop_at and speed < 0.05 and setpoint == 0.0:
            self.stopped_for += 1
        decision = (actions.action_index(steer, self._throttle(setpoint, self._wanted_speed(track, x, y))), slip)
        self.step += 1
        self.pending.append(decision)
        if len(self.pending) <= self.style.delay:
            return actions.action_index(1, 1), False  # still reacting: no key yet
        return self.pending.popleft()

    def act_labelled(self, env) -> tuple[int, bool, None]:
        """(action, mistake, None) on a ``sim.env.TrackEnv``; the behaviour policy of a person is not
        known, so no μ (a person's recording has no ``behaviour_prob`` either)."""
        env = env.unwrapped
        x, y, yaw = env.car_pose()
        action, slip = self.decide(env.track, x, y, yaw, float(env.car_velocity()[0]), float(env.speed_setpoint))
        return action, slip, None
