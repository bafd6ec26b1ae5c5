"""The two driving rewards, as pure functions (docs/ARCHITECTURE.md), so a recorded bag can be re-rewarded.

* ``lane`` (the paper's TORCS reward, footnote in Sec. 5.1):
  ``r = (1 − d)·(cos θ − |sin θ| − lane_ratio)·speed + d·(−10)``
* ``speed2``: ``r = (1 − d)·max(speed, 0)² + d·(−10)``. Our choice where the paper is silent: the
  damage step is handled exactly as in ``lane`` (the penalty replaces the speed term), so the two
  rewards differ only in what they pay for driving; only forward speed is paid.

``d`` is the damage indicator of the step (1.0 = the car touched a wall or an obstacle during it),
``θ`` the heading error against the road direction, ``lane_ratio`` = distance to the nearest lane
centre / lane width, ``speed`` the forward speed in m/s.
"""
from __future__ import annotations

import math

from sim.track import Track

DAMAGE_PENALTY = 10.0
REWARD_KINDS = ("lane", "speed2")


def _check_damage(damage: float) -> float:
    d = float(damage)
    if not 0.0 <= d <= 1.0 or math.isnan(d):
        raise ValueError(f"damage must be in [0, 1] (an indicator), got {damage!r}")
    return d


def lane_reward(theta: float, lane_ratio: float, speed: float, damage: float,
                damage_penalty: float = DAMAGE_PENALTY) -> float:
    """The paper's reward: ``(1 − d)(cos θ − |sin θ| − lane_ratio)·speed − d·damage_penalty``."""
    d = _check_damage(damage)
    if lane_ratio < 0 or math.isnan(lane_ratio):
        raise ValueError(f"lane_ratio must be >= 0, got {lane_ratio!r}")
    drive = (math.cos(theta) - abs(math.sin(theta)) - lane_ratio) * speed
    return (1.0 - d) * drive - d * damage_penalty


def speed2_reward(speed: float, damage: float = 0.0, damage_penalty: float = DAMAGE_PENALTY) -> float:
    """``(1 − d)·max(speed, 0)² − d·damage_penalty``."""
    d = _check_damage(damage)
    return (1.0 - d) * max(float(speed), 0.0) ** 2 - d * damage_penalty


def compute_reward(kind: str, track: Track, x: float, y: float, yaw: float, speed: float,
                   damage: float, damage_penalty: float = DAMAGE_PENALTY) -> tuple[float, dict]:
    """Reward of one step from its end pose, forward speed and damage indicator, plus its terms."""
    if kind not in REWARD_KINDS:
        raise ValueError(f"reward kind must be one of {REWARD_KINDS}, got {kind!r}")
    q = track.query(x, y, yaw)
    if kind == "lane":
        r = lane_reward(q.heading_error, q.lane_ratio, speed, damage, damage_penalty)
    else:
        r = speed2_reward(speed, damage, damage_penalty)
    terms = {
        "kind": kind,
        "reward": r,
        "theta": q.heading_error,
        "cos_theta": math.cos(q.heading_error),
        "abs_sin_theta": abs(math.sin(q.heading_error)),
        "lane_ratio": q.lane_ratio,
        "speed": float(speed),
        "damage": float(damage),
        "damage_penalty": float(damage_penalty),
    }
    return r, terms
