"""The person-like keyboard driver (sim/person.py): taps, a held set-point, a reaction delay, slips that
are marked, stops; and its bags through nac-demos (no behaviour_prob, slips as mistakes)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from sim import actions as A
from sim.env import TrackEnv
from sim.person import STYLES, PersonDriver


def _drive(style: str, steps: int, seed: int = 3, **kw):
    env = TrackEnv(obs_mode="state", time_limit=steps)
    env.reset(seed=seed)
    driver = PersonDriver(style, seed=seed, **kw)
    driver.reset(env, seed=seed)
    acts, slips, setpoints, reason = [], [], [], None
    while True:
        a, slip, mu = driver.act_labelled(env)
        assert mu is None  # a person's behaviour policy is not known
        _, _, term, trunc, info = env.step(a)
        acts.append(a), slips.append(slip), setpoints.append(env.speed_setpoint)
        if term or trunc:
            reason = info["termination_reason"]
            break
    env.close()
    return np.array(acts), np.array(slips), np.array(setpoints), reason


def test_a_normal_driver_without_slips_keeps_the_car_on_the_track_and_taps_its_keys():
    acts, slips, setpoints, reason = _drive("normal", 300, slip_rate=0.0, stop_probability=0.0)
    assert reason == "time_limit" and not slips.any()
    steer = np.array([A.decompose(int(a))[0] for a in acts])
    left = steer == 0
    assert 0.1 < left.mean() < 0.6 and (steer == 1).mean() > 0.3  # taps: neither held nor never pressed
    presses = np.flatnonzero(np.diff(left.astype(int)) == 1)
    assert len(presses) > 20  # many separate taps of the left key, not a few long holds
    assert np.median(setpoints[50:]) == STYLES["normal"].cruise_speed  # holds the set-point it chose


def test_the_first_key_comes_after_the_reaction_delay():
    acts, *_ = _drive("normal", 5, delay=2, slip_rate=0.0, stop_probability=0.0)
    assert list(acts[:2]) == [A.action_index(1, 1)] * 2
    assert acts[2] == A.action_index(1, 0)  # then ↑, decided two steps earlier


def test_slips_are_marked_and_a_stopping_driver_stops():
    _, slips, _, _ = _drive("fast", 150, slip_rate=0.2, stop_probability=0.0)
    assert 0.1 < slips.mean() < 0.8
    env = TrackEnv(obs_mode="state", time_limit=400)
    env.reset(seed=1)
    driver = PersonDriver("careful", seed=1, slip_rate=0.0, stop_probability=1.0)
    driver.reset(env, seed=1)
    speeds = []
    for _ in range(400):
        _, _, term, trunc, _ = env.step(driver.act_labelled(env)[0])
        speeds.append(env.car_velocity()[0])
        if term or trunc:
            break
    env.close()
    speeds = np.array(speeds)
    stopped = np.flatnonzero(speeds[driver.stop_at:] < 0.05)
    assert len(stopped) and speeds[driver.stop_at + stopped[-1]:].max() > 1.0  # stops, then drives on


def test_nac_demos_records_a_person_without_behaviour_probabilities(tmp_path):
    out = tmp_path / "person"
    r = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--out", str(out), "--driver", "person",
                        "--person-style", "normal,fast", "--transitions", "120", "--time-limit", "60",
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    with AnyReader([out]) as reader:
        conns = [c for c in reader.connections if c.topic == "/episode/step"]
        records = [json.loads(reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages(conns)]
    assert len(records) >= 120 and not any("behaviour_prob" in rec for rec in records)
    assert all(isinstance(rec["mistake"], bool) for rec in records)
    # as the real-time sim, no step is recorded while the car stands and the command keeps it standing:
    # each episode starts with ↑ although the driver reacts two steps late
    assert all(rec["action"] == A.action_index(1, 0) for rec in records if rec["step"] == 0)
    assert all(rec["linear_x"] > 0 for rec in records)  # (a stop comes after step 60: none in these episodes)
    refused = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--out", str(tmp_path / "x"), "--driver",
                              "person", "--corrupt", "0.3"], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "corrupt" in refused.stderr and "Traceback" not in refused.stderr


@pytest.mark.parametrize("bad", [{"style": "sporty"}, {"style": "normal", "delay": 99}])
def test_bad_arguments_are_refused(bad):
    with pytest.raises(ValueError):
        PersonDriver(**bad)
