import itertools

import pytest

from sim import actions as A


def test_index_layout():
    assert A.action_index(0, 0) == 0
    assert A.action_index(1, 1) == 4
    assert A.action_index(2, 2) == 8
    assert A.ACTION_NAMES[4] == "straight+hold"
    assert A.ACTION_NAMES[6] == "right+accelerate"
    for a in range(A.NUM_ACTIONS):
        assert A.action_index(*A.decompose(a)) == a


def test_twist_semantics_rep103():
    left = A.action_to_twist(A.action_index(0, 1), 2.0)
    right = A.action_to_twist(A.action_index(2, 1), 2.0)
    assert left.angular_z > 0 > right.angular_z
    assert left.linear_x == 2.0
    assert A.action_to_twist(A.action_index(1, 0), 2.0).linear_x == 2.0 + A.SPEED_STEP
    assert A.action_to_twist(A.action_index(1, 2), 2.0).linear_x == 2.0 - A.SPEED_STEP
    assert A.action_to_twist(A.action_index(1, 2), 0.0).linear_x == 0.0  # clamped
    assert A.action_to_twist(A.action_index(1, 0), A.MAX_SPEED).linear_x == A.MAX_SPEED


@pytest.mark.parametrize("a,setpoint", list(itertools.product(range(9), [0.5, 1.0, 2.5])))
def test_twist_roundtrip_away_from_clamps(a, setpoint):
    tw = A.action_to_twist(a, setpoint)
    assert A.twist_to_action(tw.linear_x, tw.angular_z, setpoint) == a


def test_clamped_commands_decode_as_hold():
    tw = A.action_to_twist(A.action_index(0, 2), 0.0)  # brake at standstill
    assert A.twist_to_action(tw.linear_x, tw.angular_z, 0.0) == A.action_index(0, 1)


def test_bad_index():
    with pytest.raises(ValueError, match="0..8"):
        A.decompose(9)
