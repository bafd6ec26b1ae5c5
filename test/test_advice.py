"""nac-train's advice on a recording and on its policy (nac_ros/experiments/advice.py): each rule fires on
the recording it describes and stays silent on a varied one."""
import numpy as np

from nac_ros.experiments import advice
from nac_ros.experiments.advice import Recording, policy_advice, recording_advice
from sim import actions as A

UP, HOLD, BRAKE = A.action_index(1, 0), A.action_index(1, 1), A.action_index(1, 2)
LEFT, RIGHT = A.action_index(0, 1), A.action_index(2, 1)


def _varied_episode(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acts = rng.choice([HOLD, LEFT, RIGHT], size=n, p=[0.6, 0.25, 0.15])
    acts[:4] = UP
    acts[n // 2::40] = UP  # speeds up and slows down now and then
    acts[n // 2 + 20::40] = BRAKE
    return acts


def _rules(lines: list[str]) -> set[str]:
    return {line.split(":")[0] for line in lines}


def test_a_varied_recording_that_ends_once_in_a_crash_gets_no_advice():
    rec = Recording(tuple(_varied_episode(400, s) for s in range(4)), (False, True, False, False))
    assert recording_advice(rec) == []


def test_each_rule_fires_on_the_recording_it_describes():
    steady = np.full(400, HOLD)
    steady[:4] = UP  # a person who sets 2 m/s at the start and holds it, never steering
    rec = Recording((steady,), (False,))
    assert _rules(recording_advice(rec)) == {"short", "narrow", "no speed-up", "steady", "no ends"}
    short = Recording(tuple(_varied_episode(300, s) for s in range(3)), (True, False, False))
    assert _rules(recording_advice(short)) == {"short"}  # 900 < 1000 steps
    assert advice.SHORT_STEPS == 1000


def test_a_policy_that_crashes_early_is_told_where_the_demonstrations_last():
    rec = Recording(tuple(_varied_episode(400, s) for s in range(4)), (False,) * 4)
    (line,) = policy_advice(0.9, 54.0, rec)
    assert line.startswith("crashes:") and "54 steps" in line and "last 400" in line
    assert policy_advice(0.9, 300.0, rec) == []  # crashes late: lives long enough
    assert policy_advice(0.1, 54.0, rec) == []  # short episodes that end by the time limit are not crashes
