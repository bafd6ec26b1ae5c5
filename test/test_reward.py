"""Reward values at hand-computed inputs and poses (docs/ARCHITECTURE.md formulas)."""
import math

import pytest

from sim.reward import compute_reward, lane_reward, speed2_reward
from sim.track import Track


def test_lane_reward_hand_values():
    assert lane_reward(0.0, 0.0, 2.0, 0.0) == pytest.approx(2.0)
    # θ = 30°: cos − |sin| = 0.8660 − 0.5; lane_ratio 0.25; speed 2
    assert lane_reward(math.pi / 6, 0.25, 2.0, 0.0) == pytest.approx((math.sqrt(3) / 2 - 0.5 - 0.25) * 2)
    assert lane_reward(-math.pi / 6, 0.25, 2.0, 0.0) == lane_reward(math.pi / 6, 0.25, 2.0, 0.0)
    assert lane_reward(0.1, 0.3, 3.0, 1.0) == pytest.approx(-10.0)  # damage replaces the driving term
    assert lane_reward(math.pi, 0.0, 1.0, 0.0) == pytest.approx(-1.0)  # driving backwards is paid negatively


def test_speed2_reward():
    assert speed2_reward(3.0) == pytest.approx(9.0)
    assert speed2_reward(3.0, damage=1.0) == pytest.approx(-10.0)
    assert speed2_reward(-1.0) == 0.0


def test_compute_reward_at_pose():
    t = Track()
    # right turn apex, 0.2 m outside the centreline, heading 0.3 rad left of the road
    x, y, yaw = 7.5 + 5.0 + 0.2, 0.0, math.pi / 2 + 0.3
    r, terms = compute_reward("lane", t, x, y, yaw, 2.0, 0.0)
    assert r == pytest.approx((math.cos(0.3) - math.sin(0.3) - 0.25) * 2.0)
    assert terms["theta"] == pytest.approx(0.3) and terms["lane_ratio"] == pytest.approx(0.25)
    assert terms["reward"] == r and terms["damage"] == 0.0
    r2, _ = compute_reward("speed2", t, x, y, yaw, 2.0, 0.0)
    assert r2 == pytest.approx(4.0)
    assert compute_reward("lane", t, x, y, yaw, 2.0, 1.0)[0] == pytest.approx(-10.0)


def test_bad_inputs():
    with pytest.raises(ValueError, match="damage"):
        lane_reward(0.0, 0.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="lane_ratio"):
        lane_reward(0.0, -0.1, 1.0, 0.0)
    with pytest.raises(ValueError, match="reward kind"):
        compute_reward("distance", Track(), 0.0, -5.4, 0.0, 1.0, 0.0)
